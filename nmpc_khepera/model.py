"""The unicycle model of the Khepera, once, in CasADi symbols.

Everything numeric in the package (plant steps, prediction matrices, Jacobians,
wheel maps) is a :class:`casadi.Function` generated from the expressions in this
module, so there is a single source for the equations (thesis §2).

State ``x = (x, y, θ)`` in m, m, rad; input ``u = (v, ω)`` in m/s, rad/s;
wheel speeds ``(V_l, V_r)`` in m/s.
"""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass
from functools import cached_property

import casadi as ca
import numpy as np

from . import jsonio
from .bounds import bounded, check_ranges

#: Axle length of the Khepera, thesis Table 1 (53 mm).
AXLE_LENGTH_M = 0.053
#: One Khepera speed unit is one encoder pulse per 10 ms = 8 mm/s.
SPEED_UNIT_M_S = 0.008
#: Largest wheel command of the K-Team protocol, in speed units.
MAX_WHEEL_UNITS = 127
#: Largest wheel speed, 127 units × 8 mm/s.
MAX_WHEEL_SPEED_M_S = MAX_WHEEL_UNITS * SPEED_UNIT_M_S
#: One encoder pulse is 0.08 mm of wheel travel.
ENCODER_PULSE_M = 0.08e-3
#: Diameter of the Khepera's body (about 55 mm).
BODY_DIAMETER_M = 0.055

NX = 3
NU = 2

# Below this |ω·h/2| the arc map uses the Taylor series of sin(a)/a, which is
# exact to double precision there (error a⁶/5040 < 1e-22) and keeps the
# function and its derivatives free of 0/0.
_SINC_SERIES_BELOW = 1e-3


class Discretisation(enum.Enum):
    """How one sample of length ``h`` with the input held is predicted."""

    EULER = "euler"  # straight segments, eq. 7–8
    ARCS = "arcs"  # circular arcs, eq. 10; exact for a held input
    RK4 = "rk4"  # classical Runge–Kutta on the continuous model


def continuous_rhs(state: ca.SX, control: ca.SX) -> ca.SX:
    """Unicycle kinematics, eq. 1: ẋ = v cos θ, ẏ = v sin θ, θ̇ = ω."""
    theta = state[2]
    v, omega = control[0], control[1]
    return ca.vertcat(v * ca.cos(theta), v * ca.sin(theta), omega)


def _sinc(a: ca.SX) -> ca.SX:
    safe = ca.if_else(ca.fabs(a) < _SINC_SERIES_BELOW, 1.0, a)
    series = 1 - a**2 / 6 + a**4 / 120
    return ca.if_else(ca.fabs(a) < _SINC_SERIES_BELOW, series, ca.sin(safe) / safe)


def euler_step(state: ca.SX, control: ca.SX, h: ca.SX) -> ca.SX:
    """Straight-segment model, eq. 7: the heading is held at θ(k) over the step."""
    return state + h * continuous_rhs(state, control)


def arcs_step(state: ca.SX, control: ca.SX, h: ca.SX | float) -> ca.SX:
    """Circular-arc model, eq. 10, with the radius R = v/ω.

    ``R (sin θ⁺ − sin θ) = v h cos(θ + hω/2) sinc(hω/2)`` (and likewise for
    y), which is the same expression written without the division, so the
    ω → 0 limit is the straight segment exactly.
    """
    theta = state[2]
    v, omega = control[0], control[1]
    half_turn = h * omega / 2
    chord = v * h * _sinc(half_turn)
    mid_heading = theta + half_turn
    return state + ca.vertcat(chord * ca.cos(mid_heading), chord * ca.sin(mid_heading), h * omega)


def rk4_step(state: ca.SX, control: ca.SX, h: ca.SX | float, substeps: int = 1) -> ca.SX:
    """Classical RK4 on eq. 1 with ``substeps`` equal sub-intervals."""
    dt = h / substeps
    x = state
    for _ in range(substeps):
        k1 = continuous_rhs(x, control)
        k2 = continuous_rhs(x + dt / 2 * k1, control)
        k3 = continuous_rhs(x + dt / 2 * k2, control)
        k4 = continuous_rhs(x + dt * k3, control)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


_STEPS = {
    Discretisation.EULER: euler_step,
    Discretisation.ARCS: arcs_step,
    Discretisation.RK4: rk4_step,
}


def wrap_angle(angle):
    """Wrap an angle or array of angles to (−π, π]."""
    wrapped = np.mod(np.asarray(angle, dtype=float) + np.pi, 2 * np.pi) - np.pi
    # np.mod maps +π to −π; the convention here is (−π, π].
    return np.where(wrapped == -np.pi, np.pi, wrapped)


@dataclass(frozen=True)
class UnicycleModel:
    """Numeric functions of the unicycle, generated from the symbols above.

    Parameters
    ----------
    axle_length : float
        Distance between the wheels, m (``L`` of eq. 9).

    Notes
    -----
    Every property is a :class:`casadi.Function`, built on first use.
    """

    axle_length: float = AXLE_LENGTH_M

    @cached_property
    def _symbols(self):
        return ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("h")

    @cached_property
    def rhs(self) -> ca.Function:
        """``rhs(x, u) -> ẋ``, eq. 1."""
        x, u, _ = self._symbols
        return ca.Function("unicycle_rhs", [x, u], [continuous_rhs(x, u)], ["x", "u"], ["xdot"])

    def step(self, method: Discretisation) -> ca.Function:
        """``step(x, u, h) -> x⁺`` for the given discretisation."""
        return self._step_functions[Discretisation(method)]

    def jacobians(self, method: Discretisation) -> ca.Function:
        """``jac(x, u, h) -> (A, B)`` with A = ∂x⁺/∂x and B = ∂x⁺/∂u."""
        return self._jacobian_functions[Discretisation(method)]

    @cached_property
    def _step_functions(self) -> dict[Discretisation, ca.Function]:
        x, u, h = self._symbols
        return {
            method: ca.Function(f"step_{method.value}", [x, u, h], [build(x, u, h)], ["x", "u", "h"], ["x_next"])
            for method, build in _STEPS.items()
        }

    @cached_property
    def _jacobian_functions(self) -> dict[Discretisation, ca.Function]:
        x, u, h = self._symbols
        functions = {}
        for method, build in _STEPS.items():
            x_next = build(x, u, h)
            functions[method] = ca.Function(
                f"jac_{method.value}",
                [x, u, h],
                [ca.jacobian(x_next, x), ca.jacobian(x_next, u)],
                ["x", "u", "h"],
                ["A", "B"],
            )
        return functions

    @cached_property
    def wheels_to_unicycle(self) -> ca.Function:
        """``(V_l, V_r) -> (v, ω)``, eq. 9: v = (V_r + V_l)/2, ω = (V_r − V_l)/L."""
        wheels = ca.SX.sym("wheels", 2)
        v_left, v_right = wheels[0], wheels[1]
        out = ca.vertcat((v_right + v_left) / 2, (v_right - v_left) / self.axle_length)
        return ca.Function("wheels_to_unicycle", [wheels], [out], ["wheels"], ["u"])

    @cached_property
    def unicycle_to_wheels(self) -> ca.Function:
        """``(v, ω) -> (V_l, V_r)``, the inverse of eq. 9."""
        u = ca.SX.sym("u", NU)
        v, omega = u[0], u[1]
        half_axle = self.axle_length / 2
        out = ca.vertcat(v - half_axle * omega, v + half_axle * omega)
        return ca.Function("unicycle_to_wheels", [u], [out], ["u"], ["wheels"])

    @cached_property
    def wheel_matrix(self) -> np.ndarray:
        """The constant 2 × 2 matrix W with (V_l, V_r) = W (v, ω): the Jacobian of :attr:`unicycle_to_wheels`."""
        u = ca.SX.sym("u", NU)
        jac = ca.Function("wheel_jacobian", [u], [ca.jacobian(self.unicycle_to_wheels(u), u)])
        return np.asarray(jac(np.zeros(NU)))

    def within_wheel_limit(self, u: np.ndarray, limit: float) -> np.ndarray:
        """(v, ω) with each wheel speed clipped to ±limit: a guard against solver tolerances."""
        v, omega = float(u[0]), float(u[1])
        half_axle = self.axle_length / 2
        # Plain floats: the loop's hot path (a numpy round trip costs tens of µs here).
        if abs(v - half_axle * omega) <= limit and abs(v + half_axle * omega) <= limit:
            return np.array([v, omega])
        wheels = self.wheel_matrix @ np.array([v, omega])
        return np.linalg.solve(self.wheel_matrix, np.clip(wheels, -limit, limit))

    def wheel_speeds(self, v, omega) -> np.ndarray:
        """Wheel speeds (V_l, V_r) in m/s for arrays of v and ω; shape (N, 2).

        The same arithmetic as :attr:`unicycle_to_wheels` (bit for bit, tested), in numpy:
        a CasADi call costs a hundred times more in the loop's hot path.
        """
        v = np.atleast_1d(np.asarray(v, dtype=float))
        omega = np.atleast_1d(np.asarray(omega, dtype=float))
        half_axle = self.axle_length / 2
        return np.column_stack([v - half_axle * omega, v + half_axle * omega])


# --------------------------------------------------------------------------
# The dynamic model: wheel speeds are states, driven by the motors (thesis §10.2)
# --------------------------------------------------------------------------

#: Width of the smooth dry-friction term tanh(V/ε) of the optimisation model, m/s.
FRICTION_SMOOTHING_M_S = 0.002
#: Number of states of the dynamic model: (x, y, θ, V_l, V_r).
NX_DYNAMIC = 5


@dataclass(frozen=True)
class WheelMotor:
    """One wheel's motor, in protocol command units u (1 unit = 8 mm/s).

    A moving wheel obeys τ V̇ = k·s·(u − d·sign V) − V (s = 8 mm/s): a first-order
    lag of gain k and time constant τ with dry (Coulomb) friction worth d units,
    so a held command runs at k·s·(|u| − d) and |u| ≤ d lets the wheel stop.
    From rest it starts only when |u| > b, the break-away threshold (stiction;
    b is taken as at least d).

    Parameters
    ----------
    gain : float
        k, dimensionless.
    time_constant_s : float
        τ, s.
    dead_zone_units : float
        d, units.
    breakaway_units : float
        b, units.
    """

    gain: float = bounded(1.0, 0.0, 2.0, low_open=True)
    time_constant_s: float = bounded(0.03, 0.0, 10.0, "s", low_open=True)
    dead_zone_units: float = bounded(0.0, 0.0, MAX_WHEEL_UNITS, "units")
    breakaway_units: float = bounded(0.0, 0.0, MAX_WHEEL_UNITS, "units")

    @property
    def threshold_units(self) -> float:
        """The effective break-away command max(b, d)."""
        return max(self.breakaway_units, self.dead_zone_units)

    def steady_speed(self, units: float) -> float:
        """The speed (m/s) a held command reaches once the wheel moves (0 inside the dead zone)."""
        magnitude = max(abs(units) - self.dead_zone_units, 0.0)
        return float(np.sign(units) * self.gain * SPEED_UNIT_M_S * magnitude)


@dataclass(frozen=True)
class Motors:
    """Both wheels' motors; JSON files of this are what ``nmpc-khepera identify`` writes."""

    left: WheelMotor = WheelMotor()
    right: WheelMotor = WheelMotor(gain=0.98)

    def __post_init__(self) -> None:
        for side in ("left", "right"):
            check_ranges(getattr(self, side), f"motors.{side}.")

    def as_dict(self) -> dict:
        """Plain nested dict (the parameter file's content)."""
        return {side: dataclasses.asdict(getattr(self, side)) for side in ("left", "right")}

    def save(self, path) -> None:
        """Write the parameter file (strict JSON, atomically)."""
        from pathlib import Path

        jsonio.write(Path(path), self.as_dict())

    @classmethod
    def load(cls, path) -> "Motors":
        """Read a parameter file; a ProblemError names the file and what is wrong with it."""
        import json
        from pathlib import Path

        from .errors import ProblemError

        expected = (f"motors file {path}: expected {{'left': {{gain, time_constant_s, dead_zone_units, "
                    f"breakaway_units}}, 'right': {{…}}}} with numbers")
        try:
            data = json.loads(Path(path).read_text())
        except OSError as error:
            raise ProblemError(f"motors file {path}: cannot read it ({error.strerror})") from None
        except (ValueError, UnicodeDecodeError) as error:
            raise ProblemError(f"{expected} ({error})") from None
        wheels = {}
        for side in ("left", "right"):
            fields = data.get(side) if isinstance(data, dict) else None
            if not isinstance(fields, dict) or not all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) for v in fields.values()):
                raise ProblemError(f"{expected} (at {side!r})")
            try:
                wheels[side] = WheelMotor(**{k: float(v) for k, v in fields.items()})
            except TypeError as error:
                raise ProblemError(f"{expected} ({error})") from None
        try:
            return cls(**wheels)
        except ProblemError as error:
            raise ProblemError(f"motors file {path}: {error}") from None


def wheel_step(gain, time_constant, dead_zone, threshold, speed, units, h) -> tuple[ca.SX, ca.SX]:
    """The exact speed and travel of one wheel after ``h`` s with ``units`` held: the twin's ground truth.

    The motor's parameters (k, τ, d and max(b, d) of :class:`WheelMotor`) are
    numbers or symbols, so identification can differentiate with respect to them.

    Within the step the friction's sign is that of the motion (or, from rest, of
    the command), so the lag is solved exactly. A wheel at rest with
    |u| ≤ max(b, d) stays there; one that passes through zero stops there and,
    if |u| > max(b, d), starts again the other way within the same step. The
    step is exact for any ``h``.

    Returns
    -------
    (V⁺, distance) : speed in m/s and wheel travel in m over the step.
    """
    s = SPEED_UNIT_M_S
    tau = time_constant
    at_rest = ca.fabs(speed) < 1e-9
    direction = ca.if_else(at_rest, ca.sign(units), ca.sign(speed))
    target = gain * s * (units - dead_zone * direction)
    decay = ca.exp(-h / tau)
    moved = target + (speed - target) * decay
    travel = target * h + (speed - target) * tau * (1 - decay)
    breaks_away = ca.fabs(units) > threshold
    held = ca.logic_and(at_rest, ca.logic_not(breaks_away))
    crossed = moved * direction < 0
    # Through zero: standstill at t* (V(t*) = 0), travel target·t* + τ·V until then; then, if the
    # command breaks it away, a start from rest the other way for the rest of the step.
    ratio = ca.if_else(crossed, (speed - target) / (-target), 1.0)
    t_stop = tau * ca.log(ca.fmax(ratio, 1.0))
    rest = ca.fmax(h - t_stop, 0.0)
    target_back = gain * s * (units - dead_zone * ca.sign(units))
    decay_back = ca.exp(-rest / tau)
    speed_back = ca.if_else(breaks_away, target_back * (1 - decay_back), 0.0)
    travel_back = ca.if_else(breaks_away, target_back * (rest - tau * (1 - decay_back)), 0.0)
    speed_next = ca.if_else(held, 0.0, ca.if_else(crossed, speed_back, moved))
    distance = ca.if_else(held, 0.0, ca.if_else(crossed, target * t_stop + tau * speed + travel_back, travel))
    return speed_next, distance


def _parameters(motor: WheelMotor) -> tuple[float, float, float, float]:
    return motor.gain, motor.time_constant_s, motor.dead_zone_units, motor.threshold_units


def smooth_drive(motor: WheelMotor, speed: ca.SX, units: ca.SX) -> ca.SX:
    """The speed the lag pulls towards in the optimisation model: k·s·(u − d·tanh(V/ε)), smooth dry friction."""
    return motor.gain * SPEED_UNIT_M_S * (units - motor.dead_zone_units * ca.tanh(speed / FRICTION_SMOOTHING_M_S))


def wheel_rhs(motor: WheelMotor, speed: ca.SX, units: ca.SX) -> ca.SX:
    """V̇ of the optimisation model: the lag towards :func:`smooth_drive`, no stiction."""
    return (smooth_drive(motor, speed, units) - speed) / motor.time_constant_s


@dataclass(frozen=True)
class DynamicModel:
    """The unicycle with motor dynamics: state (x, y, θ, V_l, V_r), input the wheel commands (u_l, u_r) in units.

    ``truth_step`` is the twin's exact hybrid step (lag, dry friction, stiction);
    ``rhs`` is the smooth model the NMPC optimises over.
    """

    motors: Motors = Motors()
    axle_length: float = AXLE_LENGTH_M

    @cached_property
    def _symbols(self):
        return ca.SX.sym("z", NX_DYNAMIC), ca.SX.sym("u", NU), ca.SX.sym("h")

    def _pose_rates(self, z: ca.SX) -> ca.SX:
        v = (z[3] + z[4]) / 2
        omega = (z[4] - z[3]) / self.axle_length
        return continuous_rhs(z[:NX], ca.vertcat(v, omega))

    @cached_property
    def rhs(self) -> ca.Function:
        """``rhs(z, u) -> ż`` of the smooth model."""
        z, u, _ = self._symbols
        wheels = ca.vertcat(wheel_rhs(self.motors.left, z[3], u[0]), wheel_rhs(self.motors.right, z[4], u[1]))
        return ca.Function("dynamic_rhs", [z, u], [ca.vertcat(self._pose_rates(z), wheels)], ["z", "u"], ["zdot"])

    @cached_property
    def wheel_steps(self) -> ca.Function:
        """``wheel_steps(V, u, h) -> (V⁺, travel)``: both wheels' exact hybrid step."""
        wheels, u, h = ca.SX.sym("V", 2), ca.SX.sym("u", NU), ca.SX.sym("h")
        left = wheel_step(*_parameters(self.motors.left), wheels[0], u[0], h)
        right = wheel_step(*_parameters(self.motors.right), wheels[1], u[1], h)
        return ca.Function("wheel_steps", [wheels, u, h],
                           [ca.vertcat(left[0], right[0]), ca.vertcat(left[1], right[1])],
                           ["V", "u", "h"], ["V_next", "travel"])

    @cached_property
    def truth_step(self) -> ca.Function:
        """``truth_step(z, u, h) -> (z⁺, travel)``: the wheels' exact step, then the arc of their mean speeds.

        ``travel`` is each wheel's distance (m) over the step, what the encoders count.
        """
        z, u, h = self._symbols
        wheels, travel = self.wheel_steps(z[3:], u, h)
        v = (travel[0] + travel[1]) / (2 * h)
        omega = (travel[1] - travel[0]) / (self.axle_length * h)
        pose = arcs_step(z[:NX], ca.vertcat(v, omega), h)
        return ca.Function("dynamic_truth_step", [z, u, h], [ca.vertcat(pose, wheels), travel],
                           ["z", "u", "h"], ["z_next", "travel"])

    def smooth_step(self, z: ca.SX, u: ca.SX, h: float | ca.SX, substeps: int = 1) -> ca.SX:
        """The smooth model over ``h`` s for the OCP, in ``substeps`` exponential-integrator steps.

        Each substep solves the lag exactly with the smooth friction k·s·d·tanh(V/ε)
        frozen at the substep's start (exact when d = 0), and moves the pose along
        the arc of the wheels' mean speeds over the substep. Unlike RK4 it is
        stable for any step, however short the motors' time constant.
        """
        step = h / substeps
        pose, wheels = z[:NX], [z[3], z[4]]
        for _ in range(substeps):
            travel = []
            for i, motor in enumerate((self.motors.left, self.motors.right)):
                target = smooth_drive(motor, wheels[i], u[i])
                decay = ca.exp(-step / motor.time_constant_s)  # step is symbolic within a stage (keep-out instants)
                travel.append(target * step + (wheels[i] - target) * motor.time_constant_s * (1 - decay))
                wheels[i] = target + (wheels[i] - target) * decay
            v = (travel[0] + travel[1]) / (2 * step)
            omega = (travel[1] - travel[0]) / (self.axle_length * step)
            pose = arcs_step(pose, ca.vertcat(v, omega), step)
        return ca.vertcat(pose, wheels[0], wheels[1])
