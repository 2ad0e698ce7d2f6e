"""Keep-out constraints of the nonlinear MPCs: the body outside each obstacle and inside the arena, softly.

For a prediction node with position (x, y), each obstacle o (centre (x_o, y_o),
radius r_o) and each wall of the arena give one row h ≥ 0:

* obstacle: h = (d² − ρ²) / (2ρ), d² = (x − x_o)² + (y − y_o)², ρ = r_o + R + margin
  (R the body radius, :data:`~nmpc_khepera.world.BODY_RADIUS_M`). It is the
  constraint d² ≥ ρ² of the issue, divided by 2ρ so that near the circle it
  reads in metres (h ≈ d − ρ): the slack of a row is how far the body is inside;
* walls: x − (x_min + R + margin), (x_max − R − margin) − x, and the same in y.

Every row is soft: h + s ≥ 0 with a slack s ≥ 0 priced by the exact L1 penalty
``slack_l1``·s plus ``slack_l2``·s² in the cost. The L1 term keeps the
constraint exact whenever the problem is feasible and ``slack_l1`` exceeds the
constraint's multiplier (the NMPC's position weights are 1e8 per m², so a
violation of a few cm is worth about 1e7 per m: the default 1e9 is a hundred
times that); the quadratic term makes the penalty strictly convex, so the
Gauss–Newton QP of the RTI stays positive definite.

The obstacles and the walls are *parameters* of the OCP (:func:`world_values`),
not constants: moving, adding or removing obstacles within
``controller.max_obstacles`` slots changes no generated code. An unused slot
holds an obstacle far away (:data:`ABSENT_AT_M`) whose row is never active.
The number of slots and whether there are walls are the code's structure
(:attr:`KeepOut.signature`, in the compiled code's cache kind).

A row of node j + 1 is evaluated on the stage's own prediction F(X_j, U_j)
(equal to X_{j+1} wherever the dynamics hold), so that each stage's rows use
only its own state and input: the structure fatrop and the stage-wise Riccati
recursion need (docs/design.md §3.10).

Between nodes the robot moves up to ``limits.wheel_speed``·h (10 cm at the
NMPC's 0.1 s step): more than a post's diameter, so rows at the nodes alone
let a plan jump over a post. Each obstacle is therefore checked at
:attr:`KeepOut.points` instants inside each stage, spaced so the robot moves
at most ``spacing`` between them (``controller.keepout_spacing``, 2 cm: a
chord of 2 cm cuts at most 2²/(8·ρ) ≈ 1 mm into a keep-out circle of radius
ρ = 5 cm, well inside the margin). The instants of an obstacle share its
slack. Walls are checked at the nodes (the box is convex).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..bounds import bounded
from ..errors import ProblemError
from ..problem import Problem
from ..world import BODY_RADIUS_M

#: Where an unused obstacle slot sits, m: so far that its row (≈ 1e6 m) is never active.
ABSENT_AT_M = 1e3
#: Rows of the arena: x_min, x_max, y_min, y_max.
WALL_ROWS = 4


@dataclass(frozen=True)
class KeepOutParams:
    """The ``controller.<param>`` settings of every controller with keep-out rows (the NMPCs, ``lmpc-qp``).

    Parameters
    ----------
    max_obstacles : int or None
        Obstacle slots (:class:`KeepOut`); None (default): the problem's
        count. Obstacles are parameters: any number up to it, moved anywhere,
        use the same generated code. A problem with more is refused.
    obstacle_margin : float
        Distance kept between the body and each obstacle or wall, m.
    slack_l1, slack_l2 : float
        The keep-out slacks' prices: the exact L1 penalty per m, and the
        quadratic term per m² (> 0: it keeps the QPs strictly convex).
    """

    max_obstacles: int | None = bounded(None, 0, 64, integer=True)
    obstacle_margin: float = bounded(0.005, 0.0, 0.1, "m")
    slack_l1: float = bounded(1e9, 0.0, 1e15, "per m")
    slack_l2: float = bounded(1e11, 0.0, 1e15, "per m²", low_open=True)

    def keepout(self, problem: Problem, spacing: float) -> "KeepOut":
        """The keep-out rows of ``problem`` under these settings (:meth:`KeepOut.for_problem`)."""
        return KeepOut.for_problem(problem, self.max_obstacles, self.obstacle_margin, self.slack_l1, self.slack_l2,
                                   spacing)


@dataclass(frozen=True)
class KeepOut:
    """The keep-out rows of one OCP: how many obstacle slots, whether there are walls, and their prices.

    Parameters
    ----------
    slots : int
        Obstacle slots (``controller.max_obstacles``, else the problem's count).
    walls : bool
        Whether the arena's walls are rows.
    margin : float
        Extra distance kept from obstacles and walls, m.
    slack_l1, slack_l2 : float
        The slack's prices: per m and per m².
    points : int
        Instants per stage at which each obstacle is checked (the node after the stage included).
    """

    slots: int = 0
    walls: bool = False
    margin: float = 0.0
    slack_l1: float = 0.0
    slack_l2: float = 0.0
    points: int = 1

    @classmethod
    def for_problem(cls, problem: Problem, max_obstacles: int | None, margin: float, slack_l1: float,
                    slack_l2: float, spacing: float) -> "KeepOut":
        """The rows ``problem`` needs: one slot per obstacle (at least ``max_obstacles``), walls with an arena.

        ``spacing`` (m): the most the robot may move, at ``limits.wheel_speed``, between two instants at
        which an obstacle is checked.

        Raises
        ------
        ProblemError
            More obstacles than ``max_obstacles``.
        """
        count = len(problem.obstacles)
        if max_obstacles is not None and count > max_obstacles:
            raise ProblemError(f"controller.max_obstacles: the problem has {count} obstacles, more than "
                               f"controller.max_obstacles = {max_obstacles}; valid: an integer ≥ {count}")
        slots = count if max_obstacles is None else max_obstacles
        points = max(1, math.ceil(problem.limits.wheel_speed * problem.prediction_dt / spacing - 1e-9))
        return cls(slots, problem.arena is not None, margin, slack_l1, slack_l2, points)

    @property
    def slack_rows(self) -> int:
        """Slacks per stage: one per obstacle slot, one per wall."""
        return self.slots + (WALL_ROWS if self.walls else 0)

    @property
    def rows(self) -> int:
        """Keep-out rows per stage: each obstacle at :attr:`points` instants, each wall at the node."""
        return self.slots * self.points + (WALL_ROWS if self.walls else 0)

    @property
    def expansion(self) -> np.ndarray:
        """E (rows × slack_rows): the slack of each row, h + E s ≥ 0 (an obstacle's instants share its slack)."""
        E = np.zeros((self.rows, self.slack_rows))
        for i in range(self.slots):
            E[i * self.points : (i + 1) * self.points, i] = 1.0
        for k in range(WALL_ROWS if self.walls else 0):
            E[self.slots * self.points + k, self.slots + k] = 1.0
        return E

    @property
    def n_world(self) -> int:
        """Length of the world parameters: (x_o, y_o, ρ_o) per slot, then the four wall lines."""
        return 3 * self.slots + (WALL_ROWS if self.walls else 0)

    @property
    def signature(self) -> str:
        """What the generated code depends on, for its cache kind: ``""`` without rows, else ``-keepout3w``."""
        if not self.rows:
            return ""
        return f"-keepout{self.slots}x{self.points}" + ("w" if self.walls else "")

    def world_values(self, problem: Problem) -> np.ndarray:
        """The world parameters of ``problem``: each obstacle's centre and keep-out radius, then the walls' lines.

        The keep-out radius is r_o + R + margin; an unused slot is at (ABSENT_AT_M, ABSENT_AT_M) with radius 1 m.
        The walls' lines are the centre's limits x_min + R + margin, x_max − R − margin, and the same in y.
        """
        values = np.empty(self.n_world)
        clear = BODY_RADIUS_M + self.margin
        for i in range(self.slots):
            if i < len(problem.obstacles):
                obstacle = problem.obstacles[i]
                values[3 * i : 3 * i + 3] = (obstacle.x, obstacle.y, obstacle.radius + clear)
            else:
                values[3 * i : 3 * i + 3] = (ABSENT_AT_M, ABSENT_AT_M, 1.0)
        if self.walls:
            arena = problem.arena
            assert arena is not None, "walls are rows only with an arena"
            values[3 * self.slots :] = (arena.x_min + clear, arena.x_max - clear, arena.y_min + clear,
                                        arena.y_max - clear)
        return values

    def instants(self, h: float) -> list[float]:
        """The times within a stage of length ``h`` (s) at which obstacles are checked: h/points … h."""
        return [h * (i + 1) / self.points for i in range(self.points)]

    def constraint(self, positions: list, world: ca.SX) -> ca.SX:
        """The rows h ≥ 0 (:attr:`rows` of them): obstacles at each of ``positions`` (x, y), walls at the last."""
        rows = []
        for i in range(self.slots):
            cx, cy, radius = world[3 * i], world[3 * i + 1], world[3 * i + 2]
            rows += [((position[0] - cx) ** 2 + (position[1] - cy) ** 2 - radius**2) / (2 * radius)
                     for position in positions]
        position = positions[-1]
        if self.walls:
            low_x, high_x, low_y, high_y = (world[3 * self.slots + k] for k in range(WALL_ROWS))
            rows += [position[0] - low_x, high_x - position[0], position[1] - low_y, high_y - position[1]]
        return ca.vertcat(*rows) if rows else ca.SX(0, 1)

    def slack_needed(self, rows: ca.SX) -> ca.SX:
        """The smallest slacks that satisfy ``rows`` + E s ≥ 0 (a warm start): per slack, its worst row."""
        E = self.expansion
        return ca.vertcat(*[ca.fmax(0, -ca.mmin(rows[np.flatnonzero(E[:, k]).tolist()]))
                            for k in range(self.slack_rows)]) if self.rows else ca.SX(0, 1)

    def penalty(self, slack: ca.SX) -> ca.SX:
        """The slack's price: ``slack_l1``·Σ s + ``slack_l2``·Σ s²."""
        return self.slack_l1 * ca.sum1(slack) + self.slack_l2 * ca.sumsqr(slack)
