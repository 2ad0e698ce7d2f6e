"""The unicycle model of the Khepera, once, in CasADi symbols.

Everything numeric in the package (plant steps, prediction matrices, Jacobians,
wheel maps) is a :class:`casadi.Function` generated from the expressions in this
module, so there is a single source for the equations (thesis §2).

State ``x = (x, y, θ)`` in m, m, rad; input ``u = (v, ω)`` in m/s, rad/s;
wheel speeds ``(V_l, V_r)`` in m/s.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from functools import cached_property

import casadi as ca
import numpy as np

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


def arcs_step(state: ca.SX, control: ca.SX, h: ca.SX) -> ca.SX:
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


def rk4_step(state: ca.SX, control: ca.SX, h: ca.SX, substeps: int = 1) -> ca.SX:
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
        wheels = self.wheel_matrix @ np.asarray(u, dtype=float)
        if np.all(np.abs(wheels) <= limit):
            return np.asarray(u, dtype=float)
        return np.linalg.solve(self.wheel_matrix, np.clip(wheels, -limit, limit))

    def wheel_speeds(self, v, omega) -> np.ndarray:
        """Wheel speeds (V_l, V_r) in m/s for arrays of v and ω; shape (N, 2)."""
        u = np.vstack([np.atleast_1d(v), np.atleast_1d(omega)]).astype(float)
        return np.asarray(self.unicycle_to_wheels(u)).T
