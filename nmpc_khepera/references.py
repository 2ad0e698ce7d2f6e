"""Reference trajectories, defined once as CasADi expressions of time.

Each reference is a frozen dataclass whose flat output (x(t), y(t)) is a
CasADi expression; the first and second derivatives come from CasADi's
automatic differentiation of that expression (exact, not finite
differences), and θ, v, ω from the flat maps of :mod:`nmpc_khepera.flatness`.
Controllers sample their own preview at any times with :meth:`Reference.sample`.

Defaults follow docs/design.md §4.6, in SI units.
"""

from __future__ import annotations

import abc
import csv
import dataclasses
import math
import os
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import ClassVar

import casadi as ca
import numpy as np

from .bounds import HEADING_RAD, WORLD_M, bounded, check_ranges
from .errors import ProblemError, UnknownNameError
from .flatness import flat_to_unicycle
from .model import MAX_WHEEL_SPEED_M_S

_SAMPLE_FIELDS = ("x", "y", "theta", "v", "omega", "dx", "dy", "ddx", "ddy")


@dataclass(frozen=True)
class ReferenceSample:
    """A reference evaluated at times ``t``; every field is an array of len(t).

    Positions in m, heading in rad (in (−π, π]), v in m/s, ω in rad/s,
    dx/dy in m/s and ddx/ddy in m/s².
    """

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    theta: np.ndarray
    v: np.ndarray
    omega: np.ndarray
    dx: np.ndarray
    dy: np.ndarray
    ddx: np.ndarray
    ddy: np.ndarray

    @property
    def pose(self) -> np.ndarray:
        """Poses (x, y, θ), shape (len(t), 3)."""
        return np.column_stack([self.x, self.y, self.theta])


class Reference(abc.ABC):
    """Base of the reference trajectories (subclasses are frozen dataclasses)."""

    kind: ClassVar[str]
    summary: ClassVar[str]

    @abc.abstractmethod
    def flat_output(self, t: ca.SX) -> tuple[ca.SX, ca.SX]:
        """Position (x(t), y(t)) in m as CasADi expressions of time t in s."""

    def fixed_heading(self) -> float | None:
        """Heading that overrides atan2(ẏ, ẋ), for references that define their own."""
        return None

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):  # type: ignore[arg-type]  # every subclass is a dataclass
            value = getattr(self, field.name)
            if value is None or isinstance(value, tuple):  # an optional parameter left out; data its class checks
                continue
            if not math.isfinite(value):
                raise ProblemError(f"reference.{field.name}: must be a finite number, got {value}")
        check_ranges(self, "reference.")
        self.validate()

    def validate(self) -> None:
        """Raise :class:`ProblemError` for out-of-range parameters."""

    def params(self) -> dict[str, float]:
        """The parameters, by name."""
        return dataclasses.asdict(self)  # type: ignore[call-overload]  # every subclass is a dataclass

    @cached_property
    def function(self) -> ca.Function:
        """``f(t) -> [x, y, θ, v, ω, ẋ, ẏ, ẍ, ÿ]`` as one 9-vector."""
        t = ca.SX.sym("t")
        x, y = self.flat_output(t)
        dx, dy = ca.jacobian(x, t), ca.jacobian(y, t)
        ddx, ddy = ca.jacobian(dx, t), ca.jacobian(dy, t)
        theta, v, omega = flat_to_unicycle(dx, dy, ddx, ddy)
        heading = self.fixed_heading()
        if heading is not None:
            theta = ca.SX(heading)
        return _sample_function(self.kind, t, (x, y, theta, v, omega, dx, dy, ddx, ddy))

    def sample(self, t) -> ReferenceSample:
        """Evaluate at the times ``t`` (scalar or 1-D array, s)."""
        times = np.atleast_1d(np.asarray(t, dtype=float))
        values = np.asarray(self.function(times.reshape(1, -1))).reshape(len(_SAMPLE_FIELDS), -1)
        return ReferenceSample(times, *values)

    def pose(self, t) -> np.ndarray:
        """Reference poses (x, y, θ) at times ``t``, shape (len(t), 3)."""
        return self.sample(t).pose

    def __getstate__(self):
        # The CasADi function and other caches are rebuilt on demand; only parameters travel.
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    def __setstate__(self, state):
        self.__dict__.update(state)


def _sample_function(kind: str, t: ca.SX, outputs) -> ca.Function:
    """``f(t) -> [x, y, θ, v, ω, ẋ, ẏ, ẍ, ÿ]`` (the order of :data:`_SAMPLE_FIELDS`) as one 9-vector."""
    return ca.Function(f"reference_{kind}", [t], [ca.vertcat(*outputs)], ["t"], ["sample"])


def _speed(default: float):
    """A reference speed: no faster than the robot's wheels."""
    return bounded(default, 0.0, MAX_WHEEL_SPEED_M_S, "m/s")


def _position(default: float):
    return bounded(default, -WORLD_M, WORLD_M, "m")


def _size(default: float):
    return bounded(default, 0.0, WORLD_M, "m", low_open=True)


def _period(default: float):
    return bounded(default, 0.0, 1e4, "s", low_open=True)


def _heading(default: float | None):
    return bounded(default, -HEADING_RAD, HEADING_RAD, "rad")


@dataclass(frozen=True)
class Sine(Reference):
    """x = speed·t, y = amplitude·sin(2πt/period); slope 1 at the origin by default (§6)."""

    kind: ClassVar[str] = "sine"
    summary: ClassVar[str] = "sine wave along x"
    speed: float = _speed(0.05)
    amplitude: float = bounded(0.25 / math.pi, 0.0, WORLD_M, "m")
    period: float = _period(10.0)

    def flat_output(self, t):
        """The flat output x = speed·t, y = amplitude·sin(2πt/period)."""
        return self.speed * t, self.amplitude * ca.sin(2 * math.pi * t / self.period)


@dataclass(frozen=True)
class Line(Reference):
    """A straight line from (x0, y0) at a fixed heading and constant speed."""

    kind: ClassVar[str] = "line"
    summary: ClassVar[str] = "straight line at a fixed heading"
    heading: float = _heading(0.0)
    speed: float = _speed(0.05)
    x0: float = _position(0.0)
    y0: float = _position(0.0)

    def flat_output(self, t):
        """The line through (x0, y0) at the fixed heading, travelled at ``speed``."""
        return (
            self.x0 + self.speed * math.cos(self.heading) * t,
            self.y0 + self.speed * math.sin(self.heading) * t,
        )

    def fixed_heading(self) -> float:
        """The line's heading wrapped to (−π, π]."""
        return math.atan2(math.sin(self.heading), math.cos(self.heading))


@dataclass(frozen=True)
class Circle(Reference):
    """Counter-clockwise circle, starting at angle 0 (the point (cx + radius, cy))."""

    kind: ClassVar[str] = "circle"
    summary: ClassVar[str] = "counter-clockwise circle"
    radius: float = _size(0.2)
    speed: float = _speed(0.05)
    cx: float = _position(0.0)
    cy: float = _position(0.0)

    def flat_output(self, t):
        """The circle travelled counter-clockwise at ``speed``."""
        angle = self.speed / self.radius * t
        return self.cx + self.radius * ca.cos(angle), self.cy + self.radius * ca.sin(angle)


@dataclass(frozen=True)
class FigureEight(Reference):
    """Lissajous figure-eight: x = ax·sin(2πt/period), y = ay·sin(4πt/period)."""

    kind: ClassVar[str] = "figure_eight"
    summary: ClassVar[str] = "figure-eight (1:2 Lissajous curve)"
    ax: float = _size(0.2)
    ay: float = _size(0.1)
    period: float = _period(30.0)

    def flat_output(self, t):
        """The flat output x = ax·sin(2πt/period), y = ay·sin(4πt/period)."""
        phase = 2 * math.pi * t / self.period
        return self.ax * ca.sin(phase), self.ay * ca.sin(2 * phase)


@dataclass(frozen=True)
class Point(Reference):
    """A fixed target position, with an arrival heading only if one is given; v = ω = 0.

    The §8–9 experiments use (0.45, 0.45) m. ``heading=None`` (the default)
    leaves the arrival heading free: the reference's θ is then 0, as the flat
    maps give it at rest, and the nonlinear MPCs aim at the target instead of
    weighing θ (``controller.point_heading=auto``).
    """

    kind: ClassVar[str] = "point"
    summary: ClassVar[str] = "fixed target point"
    x: float = _position(0.45)
    y: float = _position(0.45)
    heading: float | None = _heading(None)

    def flat_output(self, t):
        """The fixed target point."""
        return self.x + 0 * t, self.y + 0 * t

    def fixed_heading(self) -> float | None:
        """The target's heading wrapped to (−π, π], or None when the arrival heading is free."""
        if self.heading is None:
            return None
        return math.atan2(math.sin(self.heading), math.cos(self.heading))


# --------------------------------------------------------------------------
# A course through waypoints
# --------------------------------------------------------------------------

#: Waypoints as given to :class:`Waypoints`: (x, y) pairs in m.
Points = tuple[tuple[float, float], ...]

#: The most waypoints of a course: every piece of the path adds to the reference's expression.
MAX_WAYPOINTS = 200
#: Consecutive waypoints closer than this (m) repeat a point.
MIN_SPACING_M = 1e-6
#: The arc-length map keeps | |dr/ds| − 1 | below this, checked at 15 interior points of every piece
#: (so s is the arc length to 1e-6 of it; each halving of the pieces gains 2⁵ in accuracy and doubles the cost).
ARC_LENGTH_TOLERANCE = 1e-6
#: Gauss–Legendre nodes per piece: the speed |dr/du| is smooth on a piece, so the arc length is exact to rounding.
_QUADRATURE_NODES = 16
#: Check points per piece of the arc-length map, and the most pieces per spline segment (2⁹).
_CHECKS_PER_PIECE = 15
_MAX_REFINEMENTS = 9
#: A path slower than this in its chord-length parameter (|dr/du|, which is about 1) has a cusp: it turns back.
_CUSP_SPEED = 1e-3


def _point_error(x: float, y: float) -> str | None:
    """Why (x, y) is no waypoint, or None."""
    if not (math.isfinite(x) and math.isfinite(y)):
        return f"x and y must be finite numbers in m, got ({x:g}, {y:g})"
    if max(abs(x), abs(y)) > WORLD_M:
        return f"x and y must be in [−{WORLD_M:g}, {WORLD_M:g}] m, got ({x:g}, {y:g})"
    return None


def read_points(path: str | os.PathLike[str]) -> Points:
    """Waypoints from a CSV file of ``x,y`` rows in m; a first line ``x,y`` is a header, blank lines are skipped.

    Raises
    ------
    ProblemError
        The file cannot be read, or a row is not two finite numbers (naming the file and line).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ProblemError(f"reference.points: cannot read {path}: {getattr(exc, 'strerror', None) or exc}") from None
    points = []
    for number, row in enumerate(csv.reader(text.splitlines()), start=1):
        cells = [cell.strip() for cell in row]
        if not any(cells) or (number == 1 and [c.lower() for c in cells] == ["x", "y"]):
            continue
        try:
            x, y = (float(cell) for cell in cells)
        except ValueError:
            raise ProblemError(f"{path}, line {number}: expected x,y in m, got {','.join(row)!r}") from None
        if (error := _point_error(x, y)) is not None:
            raise ProblemError(f"{path}, line {number}: {error}")
        points.append((x, y))
    if not points:
        raise ProblemError(f"{path}: no x,y rows")
    return tuple(points)


def _as_points(value) -> Points:
    """``value`` as a tuple of (x, y) float pairs, or a ProblemError (checks of the values follow in validate)."""
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        array = np.empty(0)
    if array.ndim != 2 or array.shape[1] != 2:
        raise ProblemError(f"reference.points: expected (x, y) pairs in m, got {value!r}")
    return tuple((float(x), float(y)) for x, y in array)


def _horner(coefficients, w):
    """Σₖ cₖ wᵏ, the coefficients from the constant term up (numbers, arrays or CasADi expressions)."""
    value = coefficients[-1]
    for c in reversed(coefficients[:-1]):
        value = value * w + c
    return value


def _derivative(coefficients):
    """The coefficients of the derivative of :func:`_horner`'s polynomial."""
    return [k * c for k, c in enumerate(coefficients)][1:]


def _quintic_hermite(h, p0, d0, a0, p1, d1, a1):
    """Coefficients (constant first) of the quintic on [0, h] with value, slope and curvature p, d, a at both ends."""
    e0 = p1 - (p0 + d0 * h + a0 * h**2 / 2)
    e1 = d1 - (d0 + a0 * h)
    e2 = a1 - a0
    return [p0, d0, a0 / 2, (20 * e0 - 8 * e1 * h + e2 * h**2) / (2 * h**3),
            (-15 * e0 + 7 * e1 * h - e2 * h**2) / h**4, (6 * e0 - 3 * e1 * h + e2 * h**2 / 2) / h**5]


@dataclass(frozen=True)
class ArcLengthPath:
    """A natural cubic spline through the waypoints, parametrised by its arc length s, as polynomial pieces.

    The spline r(u) = (x(u), y(u)) is natural (zero curvature at both ends)
    in the chord-length parameter u (the cumulative distance between the
    waypoints). Each spline segment is cut into pieces of equal u; on each
    piece the map s ↦ u is the quintic that matches u, du/ds = 1/|r'(u)| and
    d²u/ds² = −(r'·r'')/|r'|⁴ at both ends, at the ends' arc lengths from a
    Gauss–Legendre quadrature. The segments are cut finer until
    | |dr/ds| − 1 | < :data:`ARC_LENGTH_TOLERANCE` at the check points. The map
    is C² and meets the waypoints exactly, at the segments' ends.

    Attributes
    ----------
    pieces : numpy.ndarray, shape (7, P)
        One column per piece: its start s₀ (m) and the six coefficients of the
        spline parameter u (from its segment's knot) in powers of s − s₀.
    segments : numpy.ndarray, shape (8, n − 1)
        One column per spline segment: the four coefficients of x and of y in
        powers of u, constant term first.
    knot_lengths : numpy.ndarray
        The arc length at each waypoint, m (the last is the path's length).
    residual : float
        The largest | |dr/ds| − 1 | at the check points.
    """

    pieces: np.ndarray
    segments: np.ndarray
    knot_lengths: np.ndarray
    residual: float

    @classmethod
    def through(cls, points: Points) -> ArcLengthPath:
        """The path through ``points`` (at least 2, consecutive ones distinct)."""
        xy = np.asarray(points, dtype=float)
        knots = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
        from scipy.interpolate import CubicSpline  # here: 2 s of import that every process would pay otherwise

        coefficients = CubicSpline(knots, xy, bc_type="natural").c[::-1]  # (4, segments, 2), constant term first
        columns, lengths, residual = [], [0.0], 0.0
        for i, width in enumerate(np.diff(knots)):
            cx, cy = coefficients[:, i, 0], coefficients[:, i, 1]
            if _path_speed(cx, cy, np.linspace(0.0, width, 257)).min() < _CUSP_SPEED:
                raise ProblemError(f"reference.points: the path turns back between points {i} and {i + 1} (a cusp); "
                                   f"add points to round the turn")
            for refinement in range(_MAX_REFINEMENTS + 1):
                pieces, end, error = _arc_length_pieces(cx, cy, width, 2**refinement, lengths[-1])
                if error < ARC_LENGTH_TOLERANCE:
                    break
            else:
                raise ProblemError(f"reference.points: the path between points {i} and {i + 1} turns too sharply "
                                   f"to parametrise by arc length; space the points out")
            columns.append(pieces)
            lengths.append(end)
            residual = max(residual, error)
        segments = np.concatenate([coefficients[:, :, 0], coefficients[:, :, 1]])
        return cls(np.concatenate(columns, axis=1), segments, np.asarray(lengths), residual)

    @property
    def length(self) -> float:
        """The path's length, m."""
        return float(self.knot_lengths[-1])

    def evaluate(self, s):
        """The path at arc length ``s`` (a CasADi expression in [0, length]).

        Returns
        -------
        r, r_u, r_uu : tuple of two casadi.SX
            The position (m) and its first and second derivatives in the spline parameter.
        u_s : casadi.SX
            du/ds, the spline parameter's rate along the arc (so dr/ds = r_u·u_s).
        """
        piece, segment = _select(s, self.pieces[0], self.pieces), _select(s, self.knot_lengths[:-1], self.segments)
        u_poly = [piece[k] for k in range(1, 7)]
        u = _horner(u_poly, s - piece[0])
        u_s = _horner(_derivative(u_poly), s - piece[0])
        polys = ([segment[k] for k in range(4)], [segment[k] for k in range(4, 8)])
        r = tuple(_horner(c, u) for c in polys)
        r_u = tuple(_horner(_derivative(c), u) for c in polys)
        r_uu = tuple(_horner(_derivative(_derivative(c)), u) for c in polys)
        return r, r_u, r_uu, u_s


def _select(s, starts: np.ndarray, columns: np.ndarray) -> ca.SX:
    """The column of the last interval whose start ``s`` (a CasADi expression) reaches: an if_else chain."""
    column = ca.SX(ca.DM(columns[:, 0]))
    for j in range(1, len(starts)):
        column = ca.if_else(s >= starts[j], ca.DM(columns[:, j]), column)
    return column


def _path_speed(cx, cy, w):
    """|r'(w)| of the cubic segment with coefficients cx, cy (constant first)."""
    return np.hypot(_horner(_derivative(list(cx)), w), _horner(_derivative(list(cy)), w))


def _quadrature(cx, cy, a, b) -> np.ndarray:
    """Arc lengths of the segment over [aⱼ, bⱼ] (arrays), by Gauss–Legendre quadrature."""
    nodes, weights = np.polynomial.legendre.leggauss(_QUADRATURE_NODES)
    a, b = np.atleast_1d(a), np.atleast_1d(b)
    half, middle = (b - a) / 2, (b + a) / 2
    return half * (_path_speed(cx, cy, middle[:, None] + half[:, None] * nodes) @ weights)


def _arc_length_pieces(cx, cy, width: float, count: int, start: float) -> tuple[np.ndarray, float, float]:
    """One segment cut into ``count`` pieces: its columns of :attr:`ArcLengthPath.pieces`, end's s and residual."""
    w = np.linspace(0.0, width, count + 1)
    s = start + np.concatenate([[0.0], np.cumsum(_quadrature(cx, cy, w[:-1], w[1:]))])
    d1 = [_horner(_derivative(list(c)), w) for c in (cx, cy)]
    d2 = [_horner(_derivative(_derivative(list(c))), w) for c in (cx, cy)]
    speed = np.hypot(*d1)
    u_s, u_ss = 1 / speed, -(d1[0] * d2[0] + d1[1] * d2[1]) / speed**4
    h = np.diff(s)
    u_poly = np.array(_quintic_hermite(h, w[:-1], u_s[:-1], u_ss[:-1], w[1:], u_s[1:], u_ss[1:]))
    # |dr/ds| = |r'(u)|·du/ds between the ends, where the quintic only approximates the exact inverse.
    inner = h[:, None] * np.arange(1, _CHECKS_PER_PIECE + 1) / (_CHECKS_PER_PIECE + 1)
    u = _horner(list(u_poly[:, :, None]), inner)
    rate = _path_speed(cx, cy, u) * _horner(_derivative(list(u_poly[:, :, None])), inner)
    return np.vstack([s[:-1], u_poly]), float(s[-1]), float(np.abs(rate - 1).max())


@dataclass(frozen=True)
class SpeedProfile:
    """The time law s(t) along a path: from rest to ``peak``, cruising, and back to rest at ``length``.

    Each ramp lasts Tₐ = π·peak/(2a) with ṡ = peak·(1 − cos(πt/Tₐ))/2, whose
    acceleration a·sin(πt/Tₐ) peaks at a and vanishes at the ramp's ends, so
    s̈ is continuous (and so ω along the path). Before 0 s stays 0, after
    :attr:`duration` it stays ``length``.

    Attributes
    ----------
    length : float
        Path length, m.
    peak : float
        Cruising speed, m/s: the speed asked for, or less on a path too short to reach it.
    ramp : float
        Tₐ, s.
    """

    length: float
    peak: float
    ramp: float

    @classmethod
    def fit(cls, length: float, speed: float, acceleration: float) -> SpeedProfile:
        """The profile at ``speed`` (m/s) and peak ``acceleration`` (m/s²); slower if the ramps need more length."""
        # Each ramp covers peak·Tₐ/2 = π·peak²/(4a): both fit in the length up to peak = √(2·a·length/π).
        peak = min(speed, math.sqrt(2 * acceleration * length / math.pi))
        return cls(length, peak, math.pi * peak / (2 * acceleration))

    @property
    def duration(self) -> float:
        """When s reaches the length, s."""
        return self.ramp + self.length / self.peak

    def progress(self, t):
        """s(t) (m) as a CasADi expression of the time ``t`` (s)."""

        def ramp(tau):  # the distance covered τ after rest
            return self.peak / 2 * (tau - self.ramp / math.pi * ca.sin(math.pi * tau / self.ramp))

        clamped = ca.fmin(ca.fmax(t, 0.0), self.duration)
        cruise = self.peak * (clamped - self.ramp / 2)
        return ca.if_else(clamped < self.ramp, ramp(clamped),
                          ca.if_else(clamped <= self.duration - self.ramp, cruise,
                                     self.length - ramp(self.duration - clamped)))


@dataclass(frozen=True)
class Waypoints(Reference):
    """A course through waypoints: a C² path by arc length, driven from rest to rest at the last point.

    The path is a natural cubic spline (zero curvature at both ends) through
    the points, parametrised by arc length (:class:`ArcLengthPath`; | |dr/ds| − 1 |
    < :data:`ARC_LENGTH_TOLERANCE`). Along it s(t) follows
    :class:`SpeedProfile`: from rest at the first point, cruising at ``speed``
    (lower on a course too short to reach it), to rest at the last point after
    :attr:`duration`, with |s̈| ≤ ``acceleration``; the reference then holds the
    last point. θ and ω come from the path's tangent, not from atan2(ẏ, ẋ): so
    they stay defined at rest (the first tangent at 0 s, the last after the end):
    θ = atan2(y', x'), v = |r'|·ṡ and ω = κ·v with κ = (x'y'' − y'x'')/|r'|³.
    ẋ, ẏ, ẍ, ÿ are the exact time derivatives of x(t), y(t).

    On the command line the points are ``X,Y;X,Y;…`` in m, or ``@FILE`` for a
    CSV file of ``x,y`` rows (see :meth:`from_csv`).

    Parameters
    ----------
    points : sequence of (x, y)
        2 to :data:`MAX_WAYPOINTS` waypoints in m, consecutive ones distinct.
    speed : float
        Cruising speed along the path, m/s.
    acceleration : float
        Peak acceleration along the path, m/s².
    """

    kind: ClassVar[str] = "waypoints"
    summary: ClassVar[str] = "C² course through waypoints, from rest to rest"
    points: Points = ((0.0, 0.0), (0.2, 0.1), (0.4, 0.0))
    speed: float = bounded(0.05, 0.0, MAX_WHEEL_SPEED_M_S, "m/s", low_open=True)
    acceleration: float = bounded(0.05, 0.0, 10.0, "m/s²", low_open=True)

    def __post_init__(self) -> None:
        object.__setattr__(self, "points", _as_points(self.points))  # lists or arrays become hashable pairs
        super().__post_init__()

    def validate(self) -> None:
        """Raise :class:`ProblemError` for too few or many points, a point out of range, a repeat or a cusp."""
        if not 2 <= len(self.points) <= MAX_WAYPOINTS:
            raise ProblemError(f"reference.points: expected 2 to {MAX_WAYPOINTS} points, got {len(self.points)}")
        for i, (x, y) in enumerate(self.points):
            if (error := _point_error(x, y)) is not None:
                raise ProblemError(f"reference.points[{i}]: {error}")
            if i and math.dist(self.points[i - 1], (x, y)) < MIN_SPACING_M:
                raise ProblemError(f"reference.points[{i}]: repeats point {i - 1} ({x:g}, {y:g}); consecutive "
                                   f"points must be at least {MIN_SPACING_M:g} m apart")
        self.path  # noqa: B018  # building the path finds a cusp

    @classmethod
    def from_csv(cls, path: str | os.PathLike[str], **params: float) -> Waypoints:
        """The course through the ``x,y`` rows (m) of a CSV file (:func:`read_points`); ``params``: speed, etc."""
        return cls(read_points(path), **params)

    @cached_property
    def path(self) -> ArcLengthPath:
        """The path through the points, by arc length."""
        return ArcLengthPath.through(self.points)

    @cached_property
    def profile(self) -> SpeedProfile:
        """The time law s(t) along the path."""
        return SpeedProfile.fit(self.path.length, self.speed, self.acceleration)

    @property
    def duration(self) -> float:
        """When the reference arrives at the last point, s."""
        return self.profile.duration

    @property
    def end(self) -> tuple[float, float]:
        """The last waypoint (x, y), m: where the reference ends, at rest."""
        return self.points[-1]

    def flat_output(self, t):
        """The position along the path at s(t)."""
        return self.path.evaluate(self.profile.progress(t))[0]

    @cached_property
    def function(self) -> ca.Function:
        """``f(t) -> [x, y, θ, v, ω, ẋ, ẏ, ẍ, ÿ]``, θ and ω from the path's tangent and curvature."""
        t = ca.SX.sym("t")
        s = self.profile.progress(t)
        (x, y), (x_u, y_u), (x_uu, y_uu), u_s = self.path.evaluate(s)
        dx, dy = ca.jacobian(x, t), ca.jacobian(y, t)
        ddx, ddy = ca.jacobian(dx, t), ca.jacobian(dy, t)
        speed_u = ca.sqrt(x_u**2 + y_u**2)  # > 0: the path has no cusp
        v = speed_u * u_s * ca.jacobian(s, t)
        omega = (x_u * y_uu - y_u * x_uu) / speed_u**3 * v
        return _sample_function(self.kind, t, (x, y, ca.atan2(y_u, x_u), v, omega, dx, dy, ddx, ddy))


REFERENCE_TYPES: dict[str, type[Reference]] = {
    cls.kind: cls for cls in (Sine, Line, Circle, FigureEight, Point, Waypoints)
}


def x_axis(speed: float = 0.05) -> Line:
    """Along +x from the origin (docs/design.md §4.6: 0.05 m/s)."""
    return Line(heading=0.0, speed=speed)


def y_axis(speed: float = 0.05) -> Line:
    """Along +y from the origin (docs/design.md §4.6: 0.05 m/s)."""
    return Line(heading=math.pi / 2, speed=speed)


def make_reference(kind: str, **params: float) -> Reference:
    """Build a reference by its kind name (``sine``, ``line``, …)."""
    try:
        cls = REFERENCE_TYPES[kind]
    except KeyError:
        raise UnknownNameError(f"reference: unknown kind {kind!r}; valid: {', '.join(REFERENCE_TYPES)}") from None
    return cls(**params)
