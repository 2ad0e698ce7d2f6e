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
import dataclasses
import math
from dataclasses import dataclass
from functools import cached_property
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
            if value is not None and not math.isfinite(value):  # None: an optional parameter left out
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
        out = ca.vertcat(x, y, theta, v, omega, dx, dy, ddx, ddy)
        return ca.Function(f"reference_{self.kind}", [t], [out], ["t"], ["sample"])

    def sample(self, t) -> ReferenceSample:
        """Evaluate at the times ``t`` (scalar or 1-D array, s)."""
        times = np.atleast_1d(np.asarray(t, dtype=float))
        values = np.asarray(self.function(times.reshape(1, -1))).reshape(len(_SAMPLE_FIELDS), -1)
        return ReferenceSample(times, *values)

    def pose(self, t) -> np.ndarray:
        """Reference poses (x, y, θ) at times ``t``, shape (len(t), 3)."""
        return self.sample(t).pose

    def __getstate__(self):
        # The CasADi function is rebuilt on demand; only parameters travel.
        state = dict(self.__dict__)
        state.pop("function", None)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)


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


REFERENCE_TYPES: dict[str, type[Reference]] = {cls.kind: cls for cls in (Sine, Line, Circle, FigureEight, Point)}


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
