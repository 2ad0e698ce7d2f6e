"""The loop's command type: what a controller returns and a plant or link applies."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass


class Status(enum.Enum):
    """Outcome of one controller step, as written in the ``status`` column."""

    OK = "ok"
    MAX_ITER = "max_iter"
    FALLBACK = "fallback"  # the controller failed; a safe command was used instead
    STOPPED = "stopped"  # the robot was commanded to stand still
    DIVERGED = "diverged"  # the run diverged (nmpc_khepera.divergence): stopped, the controller no longer called


@dataclass(frozen=True)
class SolveInfo:
    """Solver report for one step: status, iteration count, solve time (s) and the keep-out slack used (m).

    ``slack_m`` is the largest slack of the step's soft keep-out rows (obstacles, walls): how far, in m,
    the plan lets the body into a keep-out zone; 0 for controllers without such rows.
    """

    status: Status = Status.OK
    iterations: int = 0
    solve_time_s: float = 0.0
    slack_m: float = 0.0


@dataclass(frozen=True)
class Command:
    """Linear speed v (m/s) and turn rate ω (rad/s), with the solver's report."""

    v: float
    omega: float
    info: SolveInfo = SolveInfo()

    @property
    def is_finite(self) -> bool:
        """True when both v and ω are finite numbers."""
        return math.isfinite(self.v) and math.isfinite(self.omega)

    @classmethod
    def stop(cls, status: Status = Status.STOPPED, solve_time_s: float = 0.0) -> "Command":
        """Zero speed and zero turn rate."""
        return cls(0.0, 0.0, SolveInfo(status=status, solve_time_s=solve_time_s))
