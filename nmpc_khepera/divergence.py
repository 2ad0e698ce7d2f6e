"""Divergence detection in the loop: a run that runs away is stopped, never averaged (docs/design.md §6.5).

:class:`DivergenceWatch` is asked once per sample, before the controller, with
the pose the loop knows (the truth, or without one the estimate) and the
reference at that time. It says a run has diverged when

- the distance from the pose to the reference position grows past
  :data:`DIVERGED_FACTOR` × the initial distance + :data:`DIVERGED_MARGIN_M`, or
- the body (a disc of :data:`~nmpc_khepera.world.BODY_RADIUS_M`) leaves the
  problem's arena (``Problem.arena``; never without one). A body held at a wall
  by the contact (:func:`~nmpc_khepera.world.contact`) is still inside.

Once it has said so it keeps saying so: the loop then stops the robot for the
rest of the run (status ``diverged``).
"""

from __future__ import annotations

import math

import numpy as np

from .problem import Problem
from .world import BODY_RADIUS_M

#: A run diverges once its distance to the reference exceeds this many times its initial distance …
DIVERGED_FACTOR = 3.0
#: … plus this margin, m.
DIVERGED_MARGIN_M = 0.1
#: Slack on the arena's walls, m: a body this far past a wall (rounding) still counts as inside.
ARENA_SLACK_M = 1e-9


class DivergenceWatch:
    """Watches one run for divergence; see the module's docstring.

    Parameters
    ----------
    problem : Problem
        Its ``arena`` (None: no walls to leave).

    Attributes
    ----------
    bound_m : float or None
        The distance bound, m, fixed by the first finite pose checked (None before).
    diverged_at_s : float or None
        The time of the first check that said diverged, s (None while the run is fine).
    reason : str
        Why, in words, for the log ("" while the run is fine).
    """

    def __init__(self, problem: Problem) -> None:
        self.arena = problem.arena
        self.bound_m: float | None = None
        self.diverged_at_s: float | None = None
        self.reason = ""

    @property
    def diverged(self) -> bool:
        """Whether a check has said diverged."""
        return self.diverged_at_s is not None

    def check(self, t: float, pose, reference_pose) -> bool:
        """Whether the run has diverged by time ``t`` (s), given the pose and the reference pose then.

        Parameters
        ----------
        t : float
            The sample's time, s.
        pose : array of 3 floats or None
            (x, y, θ), m, m, rad; None or non-finite (nothing known yet) is not checked.
        reference_pose : array of 3 floats
            The reference (x, y, θ) at ``t``.

        Returns
        -------
        bool
            True from the first sample that diverged on (it latches).
        """
        if self.diverged:
            return True
        if pose is None:
            return False
        x, y = float(np.asarray(pose)[0]), float(np.asarray(pose)[1])
        if not (math.isfinite(x) and math.isfinite(y)):
            return False
        reference = np.asarray(reference_pose, dtype=float)
        distance = math.hypot(x - float(reference[0]), y - float(reference[1]))
        if self.bound_m is None:
            self.bound_m = DIVERGED_FACTOR * distance + DIVERGED_MARGIN_M
        if distance > self.bound_m:
            self.reason = (f"{distance:.3f} m from the reference, beyond {DIVERGED_FACTOR:g} × the initial "
                           f"distance + {DIVERGED_MARGIN_M:g} m = {self.bound_m:.3f} m")
        elif self.arena is not None and not self._inside(x, y):
            self.reason = f"the body left the arena {self.arena.describe()} at ({x:.3f}, {y:.3f}) m"
        else:
            return False
        self.diverged_at_s = float(t)
        return True

    def _inside(self, x: float, y: float) -> bool:
        arena = self.arena
        assert arena is not None
        r = BODY_RADIUS_M - ARENA_SLACK_M
        return arena.contains(x, y, r)
