"""The world around the robot: a rectangular arena with walls, round obstacles, and what the IR sensors see of them.

An :class:`Arena` is an axis-aligned box in the world frame, in metres
(``Problem.arena``; none by default: an open table). An :class:`Obstacle` is a
disc on the table (``Problem.obstacles``: a post, a cup). Walls and obstacles
are a physical contact: :func:`contact` holds the body (a disc of radius
:data:`BODY_RADIUS_M`) inside the walls and outside every obstacle. A robot
driven into a wall stays at it, its centre one body radius from the wall; one
driven into an obstacle stays at it, its centre pushed back radially to one
body radius from the obstacle's rim. Its wheels keep their speeds and slip
(the encoders keep counting) and the heading still turns as the wheels
command, so a robot pressing on a wall or a post at an angle slides along it.
Where a post stands near a wall the two act in turn, a few passes, ending
with the walls (the body never leaves the arena; in a pocket narrower than
the body it may stay within a few µm of the post). The twin
(:class:`~nmpc_khepera.plant.khepera.KheperaTwin`) and the emulator apply it
after each physics substep.

:func:`proximity` is what the ``N`` command reports: eight readings in the
Khepera's units (0 – 1023, larger is nearer) from a simple IR model of the
walls and obstacles: one ray per sensor, from its place on the body's rim,
meeting the nearest wall or obstacle (ray–box and ray–circle intersection); a
smooth decreasing response of that distance, about 5 cm of range
(:data:`PROXIMITY_RANGE_M`), optional Gaussian noise. It is a simple model,
not K-Team's calibration (an obstacle reflects as a white wall does). With
nothing in range a sensor reads its floor: "nothing near".
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .bounds import WORLD_M, Range, check_ranges
from .errors import ProblemError
from .model import BODY_DIAMETER_M

#: Radius of the Khepera's body, m (55 mm diameter, ``model.BODY_DIAMETER_M``).
BODY_RADIUS_M = BODY_DIAMETER_M / 2
#: Tolerance within which a body counts as touching a wall, m.
_TOUCH_M = 1e-9

#: Directions of the 8 IR proximity sensors in the robot frame (x forward, counter-clockwise positive), rad, in the
#: order of the ``N`` reply: 0 left (+90°), 1 front left (+45°), 2 and 3 front (+10°, −10°), 4 front right (−45°),
#: 5 right (−90°), 6 back right (−170°), 7 back left (+170°). The layout of the Khepera II manual's figure, with
#: approximate angles (the manual gives no exact ones). Every sensor sits on the body's rim, at BODY_RADIUS_M.
PROXIMITY_ANGLES_RAD = tuple(math.radians(a) for a in (90.0, 45.0, 10.0, -10.0, -45.0, -90.0, -170.0, 170.0))
#: Range of the IR model, m: beyond it a wall is not seen (the Khepera sees a white wall from about 5 cm).
PROXIMITY_RANGE_M = 0.05
#: Largest proximity reading (10 bits).
PROXIMITY_MAX = 1023
#: Reading with nothing near, in units (the sensors' dark level; a guess).
PROXIMITY_FLOOR = 5.0
#: Noise σ of a reading, in units (a guess).
PROXIMITY_SIGMA = 2.0
#: Decay length of the IR response, m: the response falls by e every 1 cm.
_DECAY_M = PROXIMITY_RANGE_M / 5
#: A wall's declared range (``bounded`` without a default: every wall must be given).
_WALL = {"range": Range(-WORLD_M, WORLD_M, "m")}


@dataclass(frozen=True)
class Arena:
    """A rectangular arena: walls at x = x_min, x_max and y = y_min, y_max, in m, world frame.

    Parameters
    ----------
    x_min, x_max, y_min, y_max : float
        The walls, m, each in [−WORLD_M, WORLD_M]; the box must hold the
        robot's body (at least 2·BODY_RADIUS_M wide in x and in y).

    Raises
    ------
    ProblemError
        A wall out of range, or a box empty, inverted or narrower than the body.
    """

    x_min: float = field(metadata=_WALL)
    x_max: float = field(metadata=_WALL)
    y_min: float = field(metadata=_WALL)
    y_max: float = field(metadata=_WALL)

    def __post_init__(self) -> None:
        check_ranges(self, "arena.")
        for name in ("x_min", "x_max", "y_min", "y_max"):
            object.__setattr__(self, name, float(getattr(self, name)))
        body = 2 * BODY_RADIUS_M
        if not (self.x_max - self.x_min >= body and self.y_max - self.y_min >= body):
            raise ProblemError(f"arena: the box must have x_min < x_max and y_min < y_max and hold the robot's "
                               f"body ({body:g} m across), got {self.describe()}")

    def describe(self) -> str:
        """The box as people read it: ``[x_min, x_max] × [y_min, y_max] m``."""
        return f"[{self.x_min:g}, {self.x_max:g}] × [{self.y_min:g}, {self.y_max:g}] m"

    def contains(self, x: float, y: float, radius: float = 0.0) -> bool:
        """Whether a disc of ``radius`` (m) centred at (x, y) lies inside the walls (touching them counts)."""
        return (self.x_min + radius <= x <= self.x_max - radius) and (self.y_min + radius <= y <= self.y_max - radius)

    def clearance(self, x: float, y: float) -> float:
        """Distance from (x, y) to the nearest wall, m: positive inside, minus the distance to the box outside."""
        if self.contains(x, y):
            return min(x - self.x_min, self.x_max - x, y - self.y_min, self.y_max - y)
        dx = max(self.x_min - x, 0.0, x - self.x_max)
        dy = max(self.y_min - y, 0.0, y - self.y_max)
        return -math.hypot(dx, dy)


#: An obstacle's radius range, m: a post of up to a metre (``bounded`` without a default: every field is given).
_RADIUS = {"range": Range(0.0, WORLD_M, "m", low_open=True)}
#: An obstacle centre's range, m.
_CENTRE = {"range": Range(-WORLD_M, WORLD_M, "m")}


@dataclass(frozen=True)
class Obstacle:
    """A round obstacle (a post, a cup) on the table: a disc of ``radius`` centred at (x, y), in m, world frame.

    The body clears it when the centres are at least ``radius`` + :data:`BODY_RADIUS_M` apart. Like the
    walls it is a physical contact for the twin and the emulator, and what the IR sensors see; the
    constrained controllers keep a margin from it (docs/design.md §3.10).

    Raises
    ------
    ProblemError
        A centre out of [−WORLD_M, WORLD_M] or a radius ≤ 0, naming the field.
    """

    x: float = field(metadata=_CENTRE)
    y: float = field(metadata=_CENTRE)
    radius: float = field(metadata=_RADIUS)

    def __post_init__(self) -> None:
        for name in ("x", "y", "radius"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ProblemError(f"obstacles.{name}: must be a finite number, got {value!r}")
            object.__setattr__(self, name, float(value))
        check_ranges(self, "obstacles.")

    def describe(self) -> str:
        """The obstacle as people read it: ``(x, y) r = radius m``."""
        return f"({self.x:g}, {self.y:g}) m, radius {self.radius:g} m"

    def clearance(self, x: float, y: float, radius: float = BODY_RADIUS_M) -> float:
        """Gap between a disc of ``radius`` at (x, y) and the obstacle, m: negative when they overlap."""
        return math.hypot(x - self.x, y - self.y) - self.radius - radius


#: Passes of the walls and obstacles acting in turn in :func:`contact` (a post near a wall needs a few).
_CONTACT_PASSES = 16


def obstacle_clearance(obstacles: Sequence[Obstacle], x, y, radius: float = BODY_RADIUS_M) -> np.ndarray:
    """The smallest gap between a disc of ``radius`` at (x, y) and any of ``obstacles``, m (elementwise).

    The gap of :meth:`Obstacle.clearance`, for arrays of centres: negative where the disc overlaps an
    obstacle, +inf without obstacles.
    """
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    gap = np.full(np.broadcast(x, y).shape, np.inf)
    for obstacle in obstacles:
        gap = np.minimum(gap, np.hypot(x - obstacle.x, y - obstacle.y) - obstacle.radius - radius)
    return gap


def _pushed_out(obstacle: Obstacle, x: float, y: float, radius: float, arena: Arena | None) -> tuple[float, float]:
    """The point nearest (x, y) on the circle of radius ``obstacle.radius + radius`` about the obstacle, in the walls.

    Radially outwards when that point lies inside the walls (along +x from a centre exactly on the
    obstacle's); else the nearest point inside the walls where the circle meets a wall's line (the
    body slides along the wall to the post's edge); radially when there is none.
    """
    reach = obstacle.radius + radius
    dx, dy = x - obstacle.x, y - obstacle.y
    distance = math.hypot(dx, dy)
    ux, uy = (dx / distance, dy / distance) if distance > 0 else (1.0, 0.0)
    radial = (obstacle.x + reach * ux, obstacle.y + reach * uy)
    if arena is None or arena.contains(*radial, radius - _TOUCH_M):
        return radial
    candidates = []
    for wall_x in (arena.x_min + radius, arena.x_max - radius):
        half = reach**2 - (wall_x - obstacle.x) ** 2
        if half >= 0:
            candidates += [(wall_x, obstacle.y + sign * math.sqrt(half)) for sign in (-1.0, 1.0)]
    for wall_y in (arena.y_min + radius, arena.y_max - radius):
        half = reach**2 - (wall_y - obstacle.y) ** 2
        if half >= 0:
            candidates += [(obstacle.x + sign * math.sqrt(half), wall_y) for sign in (-1.0, 1.0)]
    inside = [point for point in candidates if arena.contains(*point, radius - _TOUCH_M)]
    return min(inside, key=lambda point: math.hypot(point[0] - x, point[1] - y)) if inside else radial


def contact(arena: Arena | None, pose: np.ndarray, radius: float = BODY_RADIUS_M,
            obstacles: Sequence[Obstacle] = ()) -> tuple[np.ndarray, bool]:
    """The pose held inside the walls and outside the obstacles: both as a physical contact.

    Parameters
    ----------
    arena : Arena or None
        The walls; None is an open table.
    pose : array of 3 floats
        (x, y, θ) in m, m, rad (further elements are kept as they are).
    radius : float
        The body's radius, m.
    obstacles : sequence of Obstacle
        The obstacles on the table.

    Returns
    -------
    pose : ndarray
        A copy of ``pose`` with the centre pushed out of each obstacle it
        overlaps to ``obstacle.radius + radius`` from its centre: radially, or
        along a wall where the radial push would cross it; then clamped to
        [x_min + radius, x_max − radius] × [y_min + radius, y_max − radius].
        Repeated while either acts, up to 16 passes (posts close together);
        the heading unchanged.
    touching : bool
        Whether the body is at a wall or an obstacle (a push acted, or it lies
        within 1e-9 m of one). Always False on an open table without obstacles.
    """
    held = np.array(pose, dtype=float)
    if arena is None and not obstacles:
        return held, False
    x, y = float(held[0]), float(held[1])
    for _ in range(_CONTACT_PASSES):
        start = (x, y)
        for obstacle in obstacles:
            if math.hypot(x - obstacle.x, y - obstacle.y) < obstacle.radius + radius:
                x, y = _pushed_out(obstacle, x, y, radius, arena)
        if arena is not None:
            x = min(max(x, arena.x_min + radius), arena.x_max - radius)
            y = min(max(y, arena.y_min + radius), arena.y_max - radius)
        if (x, y) == start:
            break
    held[0], held[1] = x, y
    at_wall = arena is not None and not arena.contains(x, y, radius + _TOUCH_M)
    return held, bool(at_wall or obstacle_clearance(obstacles, x, y, radius) <= _TOUCH_M)


def _ray_to_wall(arena: Arena, px: float, py: float, cx: float, cy: float) -> float:
    """Distance along the unit ray from (px, py) in direction (cx, cy) to the box's walls, m (0 if outside)."""
    if not arena.contains(px, py):
        return 0.0
    distance = math.inf
    if cx > 0:
        distance = min(distance, (arena.x_max - px) / cx)
    elif cx < 0:
        distance = min(distance, (arena.x_min - px) / cx)
    if cy > 0:
        distance = min(distance, (arena.y_max - py) / cy)
    elif cy < 0:
        distance = min(distance, (arena.y_min - py) / cy)
    return distance


def _ray_to_obstacle(obstacle: Obstacle, px: float, py: float, cx: float, cy: float) -> float:
    """Distance along the unit ray from (px, py) in direction (cx, cy) to the obstacle's rim, m.

    The smaller root t ≥ 0 of |p + t·c − o|² = r²; 0 when p lies in the obstacle, inf when the ray misses it.
    """
    ox, oy = px - obstacle.x, py - obstacle.y
    inside = ox * ox + oy * oy - obstacle.radius**2
    if inside <= 0:
        return 0.0
    along = cx * ox + cy * oy  # (p − o)·c: negative when the ray heads towards the obstacle
    discriminant = along * along - inside
    if along >= 0 or discriminant < 0:  # heading away (both roots behind), or passing by
        return math.inf
    return -along - math.sqrt(discriminant)


def response(distance: float) -> float:
    """The IR model's response to a wall ``distance`` m from the sensor: 1 at contact, 0 from PROXIMITY_RANGE_M.

    f(d) = (e^(−d/λ) − e^(−D/λ)) / (1 − e^(−D/λ)) for d < D = PROXIMITY_RANGE_M,
    λ = D/5 (1 cm), else 0: smooth, decreasing, continuous at D. A simple
    model, not K-Team's calibration.
    """
    if distance >= PROXIMITY_RANGE_M:
        return 0.0
    tail = math.exp(-PROXIMITY_RANGE_M / _DECAY_M)
    return (math.exp(-max(distance, 0.0) / _DECAY_M) - tail) / (1.0 - tail)


def sensor_distances(arena: Arena | None, pose, obstacles: Sequence[Obstacle] = ()) -> tuple[float, ...]:
    """Per sensor, the distance along its ray from the body's rim to the nearest wall or obstacle, m (inf if none)."""
    x, y, theta = (float(v) for v in np.asarray(pose, dtype=float)[:3])
    distances = []
    for angle in PROXIMITY_ANGLES_RAD:
        cx, cy = math.cos(theta + angle), math.sin(theta + angle)
        px, py = x + BODY_RADIUS_M * cx, y + BODY_RADIUS_M * cy
        nearest = _ray_to_wall(arena, px, py, cx, cy) if arena is not None else math.inf
        for obstacle in obstacles:
            nearest = min(nearest, _ray_to_obstacle(obstacle, px, py, cx, cy))
        distances.append(nearest)
    return tuple(distances)


def proximity(arena: Arena | None, pose, rng: np.random.Generator | None = None, floor: float = PROXIMITY_FLOOR,
              sigma: float = PROXIMITY_SIGMA, obstacles: Sequence[Obstacle] = ()) -> tuple[int, ...]:
    """The 8 proximity readings of the ``N`` command at ``pose``, in the Khepera's units (0 – 1023).

    A simple IR model, not K-Team's calibration: each sensor (directions
    :data:`PROXIMITY_ANGLES_RAD`, on the body's rim) casts one ray; with d the
    distance along it to the nearest wall or obstacle (:func:`sensor_distances`),
    the reading is floor + (1023 − floor)·f(d) (:func:`response`: 1 at contact,
    0 beyond :data:`PROXIMITY_RANGE_M`), plus Gaussian noise of ``sigma`` units when
    ``rng`` is given, rounded and clipped to [0, 1023]. With no wall or
    obstacle in range, a sensor reads ``floor`` (plus noise): nothing near.

    Parameters
    ----------
    arena : Arena or None
        The walls; None is an open table.
    pose : array of 3 floats
        (x, y, θ) in m, m, rad.
    rng : numpy.random.Generator, optional
        The source of the noise; None for noiseless readings.
    floor : float
        Reading with nothing near, units, in [0, 1023].
    sigma : float
        Noise σ, units, ≥ 0 (used only with ``rng``).
    obstacles : sequence of Obstacle
        The obstacles on the table, seen as the walls are.

    Returns
    -------
    tuple of 8 ints
        Sensors 0 … 7, in the order of the ``N`` reply.
    """
    if not 0.0 <= floor <= PROXIMITY_MAX:
        raise ProblemError(f"proximity floor: must be in [0, {PROXIMITY_MAX}] units, got {floor!r}")
    if not 0.0 <= sigma < math.inf:
        raise ProblemError(f"proximity sigma: must be a finite number ≥ 0 units, got {sigma!r}")
    distances = sensor_distances(arena, pose, obstacles)
    readings = np.array([floor + (PROXIMITY_MAX - floor) * response(d) for d in distances])
    if rng is not None and sigma > 0:
        readings = readings + rng.normal(0.0, sigma, readings.size)
    return tuple(int(v) for v in np.clip(np.rint(readings), 0, PROXIMITY_MAX))


__all__ = ["BODY_RADIUS_M", "PROXIMITY_ANGLES_RAD", "PROXIMITY_RANGE_M", "Arena", "Obstacle", "contact",
           "obstacle_clearance", "proximity", "response", "sensor_distances"]
