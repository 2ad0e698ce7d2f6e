"""Flat-output maps of the unicycle (thesis §4.1, eq. 33–34, with the errata).

The flat output is the position (x, y). From its first and second time
derivatives the state and input follow:

* θ = atan2(ẏ, ẋ)  (the thesis prints arctan(y/x) but means the derivatives),
* v = √(ẋ² + ẏ²),
* ω = (ẋ ÿ − ẏ ẍ) / (ẋ² + ẏ²).

Policy at the singularity v = 0: below :data:`STANDSTILL_SPEED_M_S` the
heading is not defined by the derivatives, so the maps return θ = 0 (callers
that know a better heading, such as a fixed-point reference, supply it) and
ω = 0. No division by zero happens and no NaN is produced.
"""

from __future__ import annotations

import casadi as ca

#: Below this speed (m/s) the flat map treats the robot as standing still.
STANDSTILL_SPEED_M_S = 1e-9


def flat_to_unicycle(dx, dy, ddx, ddy):
    """Heading, speed and turn rate from the flat output's derivatives.

    Parameters
    ----------
    dx, dy : casadi.SX or float
        First time derivatives of x and y, m/s.
    ddx, ddy : casadi.SX or float
        Second time derivatives of x and y, m/s².

    Returns
    -------
    theta, v, omega : casadi.SX
        Heading (rad, in (−π, π]), speed (m/s) and turn rate (rad/s).
    """
    speed_sq = dx**2 + dy**2
    moving = speed_sq > STANDSTILL_SPEED_M_S**2
    theta = ca.if_else(moving, ca.atan2(dy, dx), 0.0)
    v = ca.sqrt(speed_sq)
    omega = ca.if_else(moving, (dx * ddy - dy * ddx) / ca.if_else(moving, speed_sq, 1.0), 0.0)
    return theta, v, omega


def unicycle_to_flat(theta, v, omega, dv):
    """The flat output's derivatives from heading, speed, turn rate and acceleration (eq. 33 inverted).

    ẋ = v cos θ, ẏ = v sin θ, ẍ = v̇ cos θ − v ω sin θ, ÿ = v̇ sin θ + v ω cos θ.

    Returns
    -------
    dx, dy, ddx, ddy : casadi.SX
    """
    c, s = ca.cos(theta), ca.sin(theta)
    return v * c, v * s, dv * c - v * omega * s, dv * s + v * omega * c


def flat_functions() -> tuple[ca.Function, ca.Function]:
    """Numeric ``to_unicycle(ẋ, ẏ, ẍ, ÿ) -> (θ, v, ω)`` and ``to_flat(θ, v, ω, v̇) -> (ẋ, ẏ, ẍ, ÿ)``."""
    dx, dy, ddx, ddy = (ca.SX.sym(n) for n in ("dx", "dy", "ddx", "ddy"))
    theta, v, omega, dv = (ca.SX.sym(n) for n in ("theta", "v", "omega", "dv"))
    to_unicycle = ca.Function("flat_to_unicycle", [dx, dy, ddx, ddy], list(flat_to_unicycle(dx, dy, ddx, ddy)),
                              ["dx", "dy", "ddx", "ddy"], ["theta", "v", "omega"])
    to_flat = ca.Function("unicycle_to_flat", [theta, v, omega, dv], list(unicycle_to_flat(theta, v, omega, dv)),
                          ["theta", "v", "omega", "dv"], ["dx", "dy", "ddx", "ddy"])
    return to_unicycle, to_flat
