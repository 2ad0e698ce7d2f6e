"""The nonlinear MPCs' terminal mode at a point target: hold still inside the noise, resume beyond it.

At a fixed target (:class:`~nmpc_khepera.references.Point`) the robot is
stabilised on an *estimate*. On the twin (and the robot) the wheel commands
are integers of 8 mm/s, so near the target every sample moves the robot by
about half a millimetre or nothing, while the EKF's estimate of a robot at
rest wanders by a fraction of the camera's σ. An MPC that keeps chasing
that wander turns the wheels back and forth for ever (the thesis's chatter,
§9.3). The terminal mode stops it instead, with hysteresis:

* *enter*: the estimated distance to the target is at most
  ``hold_enter`` · σ (σ: the camera's position noise, ``twin.camera_sigma_m``,
  the noise the estimate is made of); from then on the command is zero;
* *stay*: while the robot holds, the estimates are averaged (the robot does
  not move, so their mean converges on the true position, where a single
  estimate keeps its wander);
* *resume*: when that mean is farther than ``hold_resume`` · σ from the
  target (a pushed robot, or a stop that the averaged estimate shows was
  short) the MPC takes over again, from a fresh plan.

The defaults are 1 σ both: the hysteresis is in what is compared (one
estimate to enter, their mean to resume), and a stop whose mean shows it
more than 1 σ off is corrected. Both radii are in units of the measurement
noise (at most 3 σ), so the default stop ball is the noise itself. The hold
needs a final approach that can reach the ball: at a point target the OCP's
heading residual aims at the target (``controller.point_heading=aim``,
:func:`.ocp.state_residual`), otherwise a lateral offset of a millimetre
cannot be driven off (turning costs more than the error) and the estimate
never enters. Without
noise (the ideal plant, where the controller sees the truth) σ = 0 and the
mode never engages: the MPC converges on its own. The state is an immutable
:class:`HoldState`, rebound per sample (the controllers' snapshot rule,
:class:`~nmpc_khepera.controllers.base.Controller`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..problem import PlantKind, Problem
from ..references import Point, Reference


@dataclass(frozen=True)
class HoldState:
    """Whether the robot holds, and the running mean of the position estimates since it stopped.

    Parameters
    ----------
    holding : bool
    samples : int
        Estimates averaged since the hold began.
    mean : tuple of 2 floats
        Their mean (x, y), m.
    """

    holding: bool = False
    samples: int = 0
    mean: tuple[float, float] = (0.0, 0.0)


def position_noise(problem: Problem) -> float:
    """The σ of the noise the position estimate is made of, m: the twin camera's; zero when the loop feeds the truth."""
    return problem.twin.camera_sigma_m if problem.plant is PlantKind.KHEPERA else 0.0


def target_of(reference: Reference) -> tuple[float, float] | None:
    """The fixed target (x, y) of a point reference, None for a moving one."""
    return (reference.x, reference.y) if isinstance(reference, Point) else None


def next_state(state: HoldState, position: np.ndarray, target: tuple[float, float], enter_m: float,
               resume_m: float) -> HoldState:
    """The hold state after the estimate ``position`` (x, y): enter within ``enter_m``, resume beyond ``resume_m``."""
    x, y = float(position[0]), float(position[1])
    if not state.holding:
        if math.hypot(x - target[0], y - target[1]) <= enter_m:
            return HoldState(True, 1, (x, y))
        return state
    n = state.samples + 1
    mean = (state.mean[0] + (x - state.mean[0]) / n, state.mean[1] + (y - state.mean[1]) / n)
    if math.hypot(mean[0] - target[0], mean[1] - target[1]) > resume_m:
        return HoldState()
    return HoldState(True, n, mean)
