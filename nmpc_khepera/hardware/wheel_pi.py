"""Per-wheel PI speed loops on encoder odometry, in the fast inner loop (thesis §10.2).

The controller asks for wheel speeds at Ts; every ``period_s`` the inner loop
reads the encoders, takes each wheel's speed over the last period (in speed
units, 1 unit = 1 pulse per 10 ms) and sends the integer command

    u = u_d + K_p (u_d − u_meas) + I,    I ← I + K_i (u_d − u_meas) · period,

where u_d is the desired speed in units. The integral of the speed error is
the position error in pulses, which the encoders measure exactly, so the
mean speed follows u_d even when a wheel sticks (dry friction, break-away)
or its gain is off, which no open-loop command (rounded or dithered) can do.
Anti-windup: the integrator is frozen while the command is saturated at
±127 units in the error's direction, and clipped to ±127.
"""

from __future__ import annotations

import numpy as np

from ..model import ENCODER_PULSE_M, MAX_WHEEL_UNITS, SPEED_UNIT_M_S
from ..problem import WheelPiSettings
from .dithering import quantise


class WheelPi:
    """Both wheels' PI loops; ``step(desired_units, encoders, now)`` returns the integer commands.

    ``now`` is the time of the encoder read on any one clock (simulated or wall): the speed is
    measured over the time since the previous read, whatever the sample and the period.
    """

    def __init__(self, settings: WheelPiSettings) -> None:
        self.settings = settings
        self.reset()

    def reset(self, encoders=None, now: float = 0.0) -> None:
        """Zero the integrators; ``encoders`` are the counts, read at ``now``, the first period starts from."""
        self.integral = np.zeros(2)
        self._last = None if encoders is None else np.asarray(encoders, dtype=float).copy()
        self._last_time = now

    def measured_units(self, encoders, now: float) -> np.ndarray:
        """Each wheel's speed since the previous read, in units (0 on the first call)."""
        encoders = np.asarray(encoders, dtype=float)
        elapsed = now - self._last_time
        if self._last is None or elapsed <= 0:
            speed = np.zeros(2)
        else:
            speed = (encoders - self._last) * ENCODER_PULSE_M / elapsed / SPEED_UNIT_M_S
        self._last, self._last_time = encoders.copy(), now
        return speed

    def step(self, desired_units, encoders, now: float) -> tuple[int, int]:
        """The commands for the next period from the desired speeds (units) and the encoder counts read at ``now``."""
        s = self.settings
        desired = np.asarray(desired_units, dtype=float)
        elapsed = max(now - self._last_time, 0.0)
        error = desired - self.measured_units(encoders, now)
        raw = desired + s.kp * error + self.integral
        saturated = (np.abs(raw) >= MAX_WHEEL_UNITS) & (np.sign(raw) == np.sign(error))
        self.integral = np.where(saturated, self.integral, self.integral + s.ki * error * elapsed)
        self.integral = np.clip(self.integral, -MAX_WHEEL_UNITS, MAX_WHEEL_UNITS)
        # A wheel asked to stand still is left alone: no integrator creep at zero.
        self.integral[desired == 0] = 0.0
        command = desired + s.kp * error + self.integral
        command[desired == 0] = 0.0
        return quantise(command[0]), quantise(command[1])
