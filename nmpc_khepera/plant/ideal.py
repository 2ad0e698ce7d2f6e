"""The ideal plant: the continuous unicycle with each command held over the sample.

For a held (v, ω) the continuous model (eq. 1) has a closed-form solution,
which is the arcs map (eq. 10 with R = v/ω, and its exact ω → 0 limit). The
plant therefore integrates exactly, with the CasADi arcs function.
"""

from __future__ import annotations

import numpy as np

from ..command import Command
from ..fastcall import FastFunction
from ..model import AXLE_LENGTH_M, Discretisation, UnicycleModel
from ..problem import Mismatch


class IdealPlant:
    """Exact unicycle; the heading is kept continuous (not wrapped).

    Parameters
    ----------
    axle_length : float
        Only used to report wheel speeds, m.
    mismatch : Mismatch, optional
        Applied to every command: (v_gain·v, ω + omega_bias).
    """

    def __init__(self, axle_length: float = AXLE_LENGTH_M, mismatch: Mismatch | None = None) -> None:
        self.model = UnicycleModel(axle_length)
        self.mismatch = mismatch or Mismatch()
        self._step = FastFunction(self.model.step(Discretisation.ARCS))
        self.state = np.zeros(3)

    def reset(self, x0) -> np.ndarray:
        """Place the robot at pose ``x0`` = (x, y, θ)."""
        self.state = np.asarray(x0, dtype=float).copy()
        return self.state.copy()

    def derivative(self, state: np.ndarray, v: float, omega: float) -> np.ndarray:
        """ẋ of the continuous model (eq. 1) under the mismatch, for joint integration with a controller."""
        v, omega = self.mismatch.v_gain * v, omega + self.mismatch.omega_bias
        return np.array([v * np.cos(state[2]), v * np.sin(state[2]), omega])

    def apply(self, command: Command, dt: float) -> np.ndarray:
        """Hold ``command`` for ``dt`` seconds and return the new pose."""
        applied = [self.mismatch.v_gain * command.v, command.omega + self.mismatch.omega_bias]
        self.state = self._step(self.state, applied, dt)[0].copy()
        return self.state.copy()
