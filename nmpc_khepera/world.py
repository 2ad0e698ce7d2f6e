"""The world around the robot: a rectangular arena with walls, and what the IR sensors see of them.

An :class:`Arena` is an axis-aligned box in the world frame, in metres
(``Problem.arena``; none by default: an open table). Its walls are a physical
contact, not a constraint the controllers know of: :func:`contact` holds the
body (a disc of radius :data:`BODY_RADIUS_M`) inside them. A robot driven into a
wall stays at it, its centre one body radius from the wall; its wheels keep
their speeds and slip (the encoders keep counting) and the heading still turns
as the wheels command, so a robot pressing on a wall at an angle slides along
it. The twin (:class:`~nmpc_khepera.plant.khepera.KheperaTwin`) and the
emulator apply it after each physics substep.

:func:`proximity` is what the ``N`` command reports: eight readings in the
Khepera's units (0 – 1023, larger is nearer) from a simple IR model of the
walls: one ray per sensor, a smooth decreasing response of the distance to the
wall, about 5 cm of range (:data:`PROXIMITY_RANGE_M`), optional Gaussian
noise. It is a simple model, not K-Team's calibration. Without an arena, or
with no wall in range, a sensor reads its floor: "nothing near".
"""

from __future__ import annotations

import math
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


def contact(arena: Arena | None, pose: np.ndarray, radius: float = BODY_RADIUS_M) -> tuple[np.ndarray, bool]:
    """The pose held inside the walls: the walls as a physical contact.

    Parameters
    ----------
    arena : Arena or None
        The walls; None is an open table.
    pose : array of 3 floats
        (x, y, θ) in m, m, rad (further elements are kept as they are).
    radius : float
        The body's radius, m.

    Returns
    -------
    pose : ndarray
        A copy of ``pose`` with the centre clamped to [x_min + radius, x_max −
        radius] × [y_min + radius, y_max − radius]; the heading unchanged.
    touching : bool
        Whether the body is at a wall (a clamp acted, or it lies within 1e-9 m
        of one). Always False without an arena.
    """
    held = np.array(pose, dtype=float)
    if arena is None:
        return held, False
    x, y = float(held[0]), float(held[1])
    low_x, high_x = arena.x_min + radius, arena.x_max - radius
    low_y, high_y = arena.y_min + radius, arena.y_max - radius
    cx = min(max(x, low_x), high_x)
    cy = min(max(y, low_y), high_y)
    held[0], held[1] = cx, cy
    touching = (cx - low_x <= _TOUCH_M or high_x - cx <= _TOUCH_M
                or cy - low_y <= _TOUCH_M or high_y - cy <= _TOUCH_M)
    return held, touching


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


def sensor_distances(arena: Arena | None, pose) -> tuple[float, ...]:
    """Per sensor, the distance along its ray from the body's rim to the nearest wall, m (inf if none)."""
    if arena is None:
        return (math.inf,) * len(PROXIMITY_ANGLES_RAD)
    x, y, theta = (float(v) for v in np.asarray(pose, dtype=float)[:3])
    distances = []
    for angle in PROXIMITY_ANGLES_RAD:
        cx, cy = math.cos(theta + angle), math.sin(theta + angle)
        distances.append(_ray_to_wall(arena, x + BODY_RADIUS_M * cx, y + BODY_RADIUS_M * cy, cx, cy))
    return tuple(distances)


def proximity(arena: Arena | None, pose, rng: np.random.Generator | None = None, floor: float = PROXIMITY_FLOOR,
              sigma: float = PROXIMITY_SIGMA) -> tuple[int, ...]:
    """The 8 proximity readings of the ``N`` command at ``pose``, in the Khepera's units (0 – 1023).

    A simple IR model, not K-Team's calibration: each sensor (directions
    :data:`PROXIMITY_ANGLES_RAD`, on the body's rim) casts one ray; with d the
    distance along it to the nearest wall, the reading is floor + (1023 −
    floor)·f(d) (:func:`response`: 1 at contact, 0 beyond
    :data:`PROXIMITY_RANGE_M`), plus Gaussian noise of ``sigma`` units when
    ``rng`` is given, rounded and clipped to [0, 1023]. Without an arena, or
    with no wall in range, a sensor reads ``floor`` (plus noise): nothing near.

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

    Returns
    -------
    tuple of 8 ints
        Sensors 0 … 7, in the order of the ``N`` reply.
    """
    if not 0.0 <= floor <= PROXIMITY_MAX:
        raise ProblemError(f"proximity floor: must be in [0, {PROXIMITY_MAX}] units, got {floor!r}")
    if not 0.0 <= sigma < math.inf:
        raise ProblemError(f"proximity sigma: must be a finite number ≥ 0 units, got {sigma!r}")
    readings = np.array([floor + (PROXIMITY_MAX - floor) * response(d) for d in sensor_distances(arena, pose)])
    if rng is not None and sigma > 0:
        readings = readings + rng.normal(0.0, sigma, readings.size)
    return tuple(int(v) for v in np.clip(np.rint(readings), 0, PROXIMITY_MAX))


__all__ = ["BODY_RADIUS_M", "PROXIMITY_ANGLES_RAD", "PROXIMITY_RANGE_M", "Arena", "Obstacle", "contact", "proximity",
           "response", "sensor_distances"]
