"""``nmpc``: full nonlinear MPC, the thesis's recommended future work (§10.2).

Solves the multiple-shooting OCP of :mod:`.ocp` to convergence at every
sample with a CasADi NLP solver (``controller.solver``):

* ``ipopt``: the interior-point reference;
* ``sqp-qrqp``: CasADi's ``sqpmethod`` with its active-set ``qrqp`` QP solver
  (structure-agnostic, but code-generatable to self-contained C);
* ``sqp-osqp``: ``sqpmethod`` with OSQP.

(fatrop's automatic structure detection rejected this OCP's constraint
layout in CasADi 3.8, so it is not offered.)

``solver.<option>`` settings pass through to the solver (``solver.max_iter``,
``solver.ipopt.tol``, …).

Warm start: the previous solution, shifted by the time that has passed (the
loop's ``dt`` may be finer than ``horizon.dt``). Failure: when the solver fails
or hits its iteration limit, the input of the previous plan at the current
time is applied (status ``fallback`` or ``max_iter``); when there is no plan
left, the robot stops. A non-finite measurement is never passed to the solver.
"""

from __future__ import annotations

import enum
import logging
import math
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..command import Command, SolveInfo, Status
from ..errors import ProblemError
from ..model import NU, NX, UnicycleModel
from ..problem import Problem
from ..references import Reference
from .base import Controller
from .ocp import Integrator, TrackingOcp

log = logging.getLogger(__name__)


class NlpSolver(enum.Enum):
    """NLP solvers for ``nmpc``."""

    IPOPT = "ipopt"
    SQP_QRQP = "sqp-qrqp"
    SQP_OSQP = "sqp-osqp"


@dataclass(frozen=True)
class NmpcParams:
    """``controller.<param>`` settings of the nonlinear MPCs.

    Parameters
    ----------
    integrator : Integrator
        ``rk4`` or ``arcs`` (exact for held inputs).
    substeps : int
        RK4 sub-steps per prediction step.
    terminal_weight : float
        Factor on the state residual at the end of the horizon.
    solver : NlpSolver
        For ``nmpc``: ``ipopt``, ``sqp-qrqp`` or ``sqp-osqp``.
    """

    integrator: Integrator = Integrator.RK4
    substeps: int = 1
    terminal_weight: float = 10.0
    solver: NlpSolver = NlpSolver.IPOPT

    def __post_init__(self) -> None:
        if self.substeps < 1:
            raise ValueError(f"controller.substeps: must be ≥ 1, got {self.substeps}")
        if not (math.isfinite(self.terminal_weight) and self.terminal_weight >= 0):
            raise ValueError(f"controller.terminal_weight: must be ≥ 0, got {self.terminal_weight}")


def _solver_options(kind: NlpSolver, user: dict) -> tuple[str, dict]:
    quiet_qp = {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False}
    if kind is NlpSolver.IPOPT:
        base = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.max_iter": 200,
                "ipopt.tol": 1e-10, "error_on_fail": False}
        plugin = "ipopt"
    else:
        qpsol = "qrqp" if kind is NlpSolver.SQP_QRQP else "osqp"
        qp_options = quiet_qp if qpsol == "qrqp" else {"osqp.verbose": False, "error_on_fail": False,
                                                       "osqp.eps_abs": 1e-10, "osqp.eps_rel": 1e-10}
        base = {"qpsol": qpsol, "qpsol_options": qp_options, "print_header": False, "print_iteration": False,
                "print_time": False, "print_status": False, "max_iter": 50, "tol_pr": 1e-10, "tol_du": 1e-10,
                "error_on_fail": False}
        plugin = "sqpmethod"
    return plugin, {**base, **user}


class Plan:
    """The last accepted solution, to warm-start and to fall back on."""

    def __init__(self, t: float, X: np.ndarray, U: np.ndarray, h: float) -> None:
        self.t, self.X, self.U, self.h = t, X, U, h

    def index(self, t: float) -> float:
        """Prediction steps elapsed since the plan was made."""
        return (t - self.t) / self.h

    def input_at(self, t: float) -> np.ndarray | None:
        """The planned input at time t, or None past the plan's end."""
        i = int(math.floor(self.index(t) + 1e-9))
        return self.U[i].copy() if 0 <= i < len(self.U) else None

    def shifted(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """States and inputs re-sampled on the grid t + j·h (holding the ends)."""
        s = self.index(t)
        nodes = np.arange(len(self.X))
        X = np.column_stack([np.interp(nodes + s, nodes, self.X[:, i]) for i in range(NX)])
        idx = np.minimum(np.floor(np.arange(len(self.U)) + s + 1e-9).astype(int), len(self.U) - 1)
        return X, self.U[idx]


class PredictiveBase(Controller):
    """Shared by the nonlinear MPCs: the OCP, the reference preview, plans and the fallback."""

    Params = NmpcParams

    def reset(self, problem: Problem) -> None:
        self.problem = problem
        self._h = problem.prediction_dt
        self._Np, self._Nc = problem.horizon.Np, problem.horizon.Nc
        self.ocp = TrackingOcp.build(problem, self.params.integrator, self.params.substeps,
                                     self.params.terminal_weight)
        self._u_prev = np.asarray(problem.u0, dtype=float)
        self._model = UnicycleModel(problem.model.axle_length)
        self.plan: Plan | None = None

    def accept(self, t: float, X: np.ndarray, U: np.ndarray, iterations: int, started: float,
               solve_time: float | None = None) -> Command:
        """Store a solved plan and command its first input (clipped to the wheel limit)."""
        self.plan = Plan(t, X, U, self._h)
        u = self._model.within_wheel_limit(U[0], self.problem.limits.wheel_speed)
        self._u_prev = u.copy()
        elapsed = time.perf_counter() - started if solve_time is None else solve_time
        return Command(float(u[0]), float(u[1]), SolveInfo(Status.OK, iterations, elapsed))

    def preview(self, t: float, reference: Reference) -> tuple[np.ndarray, np.ndarray]:
        """Reference poses at t + j·h (j = 0 … Np) and reference inputs (j = 0 … Np−1)."""
        sample = reference.sample(t + self._h * np.arange(self._Np + 1))
        return sample.pose, np.column_stack([sample.v, sample.omega])[:-1]

    def initial_guess(self, t: float, x_hat: np.ndarray, poses: np.ndarray,
                      inputs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The shifted previous plan, or a roll-out of the reference inputs from x̂."""
        if self.plan is not None and self.plan.input_at(t) is not None:
            X, U = self.plan.shifted(t)
            X = X.copy()
            X[0] = x_hat
            return X, U
        X = np.empty((self._Np + 1, NX))
        X[0] = x_hat
        for j in range(self._Np):
            X[j + 1] = np.asarray(self.ocp.dynamics(X[j], inputs[j])).ravel()
        return X, inputs.copy()

    def fallback(self, t: float, status: Status, iterations: int, started: float) -> Command:
        """Apply the previous plan's input at t, or stop when there is none."""
        u = self.plan.input_at(t) if self.plan is not None else None
        elapsed = time.perf_counter() - started
        if u is None or not np.all(np.isfinite(u)):
            log.warning("t=%.3f s: %s failed with no plan left; stopping the robot", t, self.name)
            self._u_prev = np.zeros(NU)
            return Command.stop(Status.STOPPED if status is Status.STOPPED else Status.FALLBACK, elapsed)
        log.info("t=%.3f s: %s %s; applying the previous plan", t, self.name, status.value)
        self._u_prev = u
        return Command(float(u[0]), float(u[1]), SolveInfo(status, iterations, elapsed))


class Nmpc(PredictiveBase):
    """Full NMPC: the OCP solved to convergence every sample."""

    name = "nmpc"
    summary = "nonlinear MPC, multiple shooting, solved to convergence"
    takes_solver_options = True

    def reset(self, problem: Problem) -> None:
        super().reset(problem)
        ocp = self.ocp
        nlp = {"x": ocp.w, "p": ocp.p, "f": ocp.cost, "g": ocp.constraints}
        plugin, options = _solver_options(self.params.solver, dict(problem.solver))
        try:
            self._solver = ca.nlpsol("nmpc", plugin, nlp, options)
        except RuntimeError as exc:
            first = str(exc).strip().splitlines()[-1]
            raise ProblemError(f"solver: {plugin} rejected the options {problem.solver}: {first}") from exc
        self._lbg, self._ubg = ocp.bounds
        self._lam_g = None

    def step(self, t: float, x_hat: np.ndarray, reference: Reference) -> Command:
        started = time.perf_counter()
        x_hat = np.asarray(x_hat, dtype=float)
        if not np.all(np.isfinite(x_hat)):
            log.warning("t=%.3f s: non-finite measurement %s", t, x_hat)
            return self.fallback(t, Status.FALLBACK, 0, started)
        poses, inputs = self.preview(t, reference)
        X0, U0 = self.initial_guess(t, x_hat, poses, inputs)
        layout = self.ocp.layout
        p = self.ocp.parameters(x_hat, poses, inputs, self._u_prev)
        arguments = {"x0": layout.join(X0, U0), "p": p, "lbg": self._lbg, "ubg": self._ubg}
        if self._lam_g is not None:
            arguments["lam_g0"] = self._lam_g
        result = self._solver(**arguments)
        stats = self._solver.stats()
        iterations = int(stats.get("iter_count", 0))
        w = np.asarray(result["x"]).ravel()
        if not stats.get("success", False) or not np.all(np.isfinite(w)):
            status = Status.MAX_ITER if "Maximum" in str(stats.get("return_status", "")) else Status.FALLBACK
            return self.fallback(t, status, iterations, started)
        X, U = layout.split(w)
        self._lam_g = np.asarray(result["lam_g"]).ravel()
        return self.accept(t, X, U, iterations, started)
