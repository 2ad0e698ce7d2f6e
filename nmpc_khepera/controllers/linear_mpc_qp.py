"""``lmpc-qp``: the linear MPC as a constrained QP, condensed, solved by OSQP.

Same prediction model as the closed form (B(θ) from the CasADi Jacobians,
θ from the reference or the measurement, the same corrections) and the same
cost, with x̂ = x̂⁰ + F û (App. B.4, :mod:`.linear_kernel`) condensed onto
the Nc + 1 inputs û:

    minimise   ½ ûᵀ H û − gᵀ û,   H = FᵀQF + Λ + DᵀRD,   g = FᵀQ (r − x̂⁰) + DᵀR c
    subject to |V_l|, |V_r| ≤ limits.wheel_speed  for every input of û    (eq. 9, linear in (v, ω))
               |u_i − u_{i−1}| ≤ du_max                                    (optional, u_{−1} = u(k−1))

H depends on the headings θ_j at which B(θ) is evaluated and on nothing
else; g on the measurement (through x̂⁰ and the unwrapped targets); without
obstacles or walls the constraint matrix is constant. The variables are
pre-scaled (û = S ũ, S from H's diagonal) and OSQP warm-starts each solve
from the last solution.

Obstacles and walls: half-planes around the predicted path
----------------------------------------------------------
The standard linear-MPC treatment of a keep-out circle (centre c, radius
ρ = r + R + ``controller.obstacle_margin``, R the body radius
:data:`~nmpc_khepera.world.BODY_RADIUS_M`): at each prediction step
j = 1 … Np it is replaced by the half-plane tangent to it that faces the
predicted position p̄_j,

    n_jᵀ (p_j − c) ≥ ρ,   n_j = (p̄_j − c) / ‖p̄_j − c‖,

linear in û since p_j = p⁰_j + F_j û. p̄_j is the last solution's path
(x(k) and p̂(k+i | k), i = 1 … Np) read at the new sample's times, held at
its end; the reference's positions when there is none (the first sample).
The arena (``Problem.arena``) gives four fixed half-planes per step,
x ≥ x_min + R + margin, x ≤ x_max − R − margin, and the same in y. The
rows, their slots and their prices are those of the nonlinear MPCs
(:class:`.keepout.KeepOut`): ``controller.max_obstacles`` slots (None: the
problem's count; a problem with more is refused), an unused slot far away.

Every row is soft, n_jᵀ(p_j − c) + s ≥ ρ with s ≥ 0, priced in J (the
cost above, whose half the QP minimises) by ``controller.slack_l1``·s +
``controller.slack_l2``·s². The L1 term is exact (s = 0 whenever the
half-planes can be met) while ``slack_l1`` exceeds the row's multiplier,
about 2 Σ_j Q_pos |e_j|: with the thesis's Q = 1e8 per m² the default
1e9 per m holds for tracking errors up to some 0.8 m at Np = 6; the
x_axis/y_axis tunings (Q = 1e10) need about 1e11. The slack is a variable
per row; the rows are divided by j·h (a mean speed, like the wheel rows) for
OSQP's sake. A row that no
input within the wheel limit can reach (its bound below −j·h·v_max, the
distance the horizon can cover) is loose (−∞), an exact simplification;
the step reports the largest slack of the plan, in m (``SolveInfo.slack_m``:
how far the planned path enters a half-plane; 0 without an active row).

Where the half-planes fail:

* They are conservative: a half-plane cuts away more than the circle, and
  an obstacle centred on the path is the worst case. Its normal then points
  back at the robot along the path, so the half-plane is a wall across it:
  the QP slows the robot down to stop in front of it, with no side
  preferred by the symmetric problem. The thesis's model has no lateral
  motion to offer either (below); the robot gets stuck there.
* They ignore the heading: B(θ) is evaluated at θ_ref (or θ(k)) and the
  predicted positions move only along those headings, so the QP cannot
  plan the turn that goes round an obstacle; a detour comes only from the
  reference moving on, turning the headings and the half-planes with it.
* The linearisation point is the last plan: after a poor prediction (a
  disturbance, the first sample's reference far from the robot) the
  half-planes face the wrong way and the path can cut a corner of the
  circle, the slack reporting it.

The obstacles and walls are QP data (A's values, the bounds), not code:
the compiled solver's structure depends only on the number of slots and on
whether there are walls (its cache kind), and it is set up on data that do
not depend on them (the canonical headings π/4 and normals), so moving an
obstacle reuses the same library and the Python and compiled solvers scale
the QP alike.

Why condensed: the sparse form (the 3·Np predicted states as variables, tied
by 3·Np equality rows) took OSQP 50–100 ADMM iterations, each a solve with
its (6 Np + 4 (Nc + 1))-dimensional KKT matrix, plus polishing, to give the
closed form's inputs to 1e-6: some 4–8 times the closed form's step however
it was compiled. Condensed, an iteration is a 4 (Nc + 1)-dimensional solve
and ~30 warm-started iterations reach 1e-9 without polishing (which
generated OSQP lacks).

Feedback and preparation
------------------------
Writing new values into P (or, with obstacles or walls, A) makes OSQP
refactorise its KKT matrix, so where it happens matters:

``heading=reference`` (without the §8 generator)
    θ_j = θ_ref(k+j): H is known before the measurement.
    :meth:`QpLinearMpc.prepare` (``t_next``) writes H at the next sample's
    reference into P, and the half-planes around the last plan into A,
    and OSQP refactorises there;
    :meth:`~QpLinearMpc.feedback` writes only the vectors ``q`` = −S g,
    ``l``, ``u`` (u(k−1) in the Δu bounds) and solves. A feedback at a time
    that was not prepared (the first sample, another reference) writes P
    itself.
``heading=measured``, or ``generator=true``
    θ_j = θ(k), the measured heading, for every step (§8): H depends on the
    measurement, so the feedback writes P and refactorises, as the closed
    form evaluates B(θ(k)) in its step. Linearising instead at the heading
    the last plan predicts for k would move the refactorisation to
    ``prepare``, but it is another control law (B(θ̂(k | k−1)), not §8's
    B(θ(k))): after a disturbance or a turn of the generator's targets the
    heading error would enter the model itself, and the commands would no
    longer be those of ``lmpc-thetameas``. The refactorisation is skipped
    when θ(k) and the half-planes equal those of the loaded matrices (a
    robot at rest).

Compiled solver
---------------
``controller.compiled=true`` runs OSQP's own generated C code (embedded
mode 2, so P can be updated) instead of its Python interface, with the
same settings, so the same iterates: the workspace of the solver set up in
``reset`` is generated with a two-call C shim (update P; update ``q``,
``l``, ``u``, solve and copy the solution), compiled by
:func:`nmpc_khepera.codegen.load_shared` on first use and cached
(:mod:`nmpc_khepera.cache`) under a key of the problem's code-relevant
settings (solver options included), the controller settings, the OSQP
version and the shim's.
"""

from __future__ import annotations

import ctypes
import dataclasses
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import casadi as ca
import numpy as np
import osqp
import scipy.sparse as sp

from .. import codegen
from ..bounds import bounded
from ..command import Command, SolveInfo, Status
from ..errors import ProblemError
from ..fastcall import FastFunction
from ..interrupts import osqp_interrupt_flag
from ..model import NU, NX, UnicycleModel
from ..problem import Problem
from ..references import Reference
from .keepout import WALL_ROWS, KeepOut, KeepOutParams
from .linear_kernel import preview_function, symbolic_prediction
from .linear_mpc import HeadingSource, InputForm, LinearMpcParams, LinearPredictive

log = logging.getLogger(__name__)

# eps_prim_inf: the default 1e-4 flags feasible problems as infeasible after the large state changes
# of the thesis's dead-beat-like transients; genuine infeasibility is still detected (tests).
# No polishing: generated OSQP cannot polish. Tolerances of 1e-9 cost some 30 warm-started iterations on
# the condensed QP (each a 2(Nc+1)-dimensional triangular solve) and keep the inputs within 1e-6 of an
# exact active-set solve where a wheel bound is just released (1e-8: 5e-6 there; tests).
# check_termination=5: the default 25 makes every solve take at least 25 iterations.
_OSQP_DEFAULTS = {
    "verbose": False, "eps_abs": 1e-9, "eps_rel": 1e-9, "eps_prim_inf": 1e-9, "max_iter": 4000, "polishing": False,
    "check_termination": 5,
}  # fmt: skip
_USABLE = {
    int(osqp.SolverStatus.OSQP_SOLVED): Status.OK,
    int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE): Status.OK,
    int(osqp.SolverStatus.OSQP_MAX_ITER_REACHED): Status.MAX_ITER,
}
#: OSQP's infinity: bounds beyond it are no bounds (the Python interface clips to it; the C code does not).
_INFINITY = float(osqp.constant("OSQP_INFTY"))
#: Headings (rad) and obstacle normals' angle at which the QP is set up: fixed, so that OSQP's scaling (and
#: the generated workspace) depend on no obstacle's position; π/4 leaves no row of the walls zero.
_CANONICAL_ANGLE = math.pi / 4
#: Bumped when the shim below changes: part of the cache key.
_SHIM_VERSION = 2
#: The slacks' coefficient in the half-planes' rows (each row in m/s, below): s = 0.01·j·h·s̃ m. Chosen by the
#: ADMM iterations measured on the sine with a post 1 cm beside the path: rows in m, or a slack coefficient
#: of 0.1 – 1, took OSQP thousands of iterations or failed to converge in the saturated start; with these,
#: at most about as many as the bounded QP without obstacles takes there (~1200).
_SLACK_COLUMN = 0.01
_PREFIX = "lmpc_"
_SHIM = r"""/* nmpc_khepera's entry points into OSQP's generated solver (embedded mode 2). */
#include "osqp.h"
#include "PREFIXworkspace.h"

#define NMPC_EXPORT __attribute__((visibility("default")))

/* New values of P's upper triangle and, when A_nnz > 0, of A (CSC order, all nnz of each): OSQP rescales
   and refactorises. */
NMPC_EXPORT int lmpc_qp_update_matrices(const OSQPFloat *Px, int P_nnz, const OSQPFloat *Ax, int A_nnz) {
    return (int)osqp_update_data_mat(&PREFIXsolver, Px, OSQP_NULL, (OSQPInt)P_nnz, A_nnz > 0 ? Ax : OSQP_NULL,
                                     OSQP_NULL, (OSQPInt)A_nnz);
}

/* New q, l, u, a warm-started solve; x (n values) and info = (status, iterations) out. */
NMPC_EXPORT int lmpc_qp_solve(const OSQPFloat *q, const OSQPFloat *l, const OSQPFloat *u, OSQPFloat *x,
                              int *info) {
    OSQPInt m, n, i;
    OSQPInt flag = osqp_update_data_vec(&PREFIXsolver, q, l, u);
    if (flag) return (int)flag;
    osqp_solve(&PREFIXsolver);
    osqp_get_dimensions(&PREFIXsolver, &m, &n);
    for (i = 0; i < n; i++) x[i] = PREFIXsolver.solution->x[i];
    info[0] = (int)PREFIXsolver.info->status_val;
    info[1] = (int)PREFIXsolver.info->iter;
    return 0;
}
""".replace("PREFIX", _PREFIX)


@dataclass(frozen=True)
class QpParams(LinearMpcParams, KeepOutParams):
    """Settings of ``lmpc-qp``: the linear family's, Δu bounds, the keep-out rows and the compiled solver.

    Parameters
    ----------
    du_max_v, du_max_omega : float
        Bounds on |u_i − u_{i−1}| (m/s and rad/s per sample; inf: none).
    max_obstacles, obstacle_margin, slack_l1, slack_l2
        The keep-out rows' (:class:`.keepout.KeepOutParams`); the prices are
        in J (module docstring).
    compiled : bool
        Solve with OSQP's generated C code (built on first use, then cached)
        instead of its Python interface.
    """

    du_max_v: float = bounded(math.inf, 0.0, math.inf, "m/s per sample (inf: no bound)", low_open=True)
    du_max_omega: float = bounded(math.inf, 0.0, math.inf, "rad/s per sample (inf: no bound)", low_open=True)
    compiled: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.form is not InputForm.ABSOLUTE:
            raise ValueError("controller.form: lmpc-qp decides the inputs themselves; valid: absolute")


class HalfPlanes:
    """The QP's keep-out rows nᵀp_j ≥ d: per prediction step j = 1 … Np, one per obstacle slot and wall.

    Row r = (j − 1)·rows + k, k running over the slots, then the walls x_min, x_max, y_min, y_max.

    Parameters
    ----------
    keepout : KeepOut
        The slots, the walls and their prices.
    world : ndarray
        ``keepout.world_values(problem)``: (x, y, ρ) per slot, then the walls' lines.
    Np : int
        Prediction steps.
    h : float
        Prediction step, s.
    speed : float
        Largest |v| the QP allows (the wheel limit), m/s.
    """

    def __init__(self, keepout: KeepOut, world: np.ndarray, Np: int, h: float, speed: float) -> None:
        slots = keepout.slots
        self.per_step = slots + (WALL_ROWS if keepout.walls else 0)
        self.count = Np * self.per_step
        circles = world[: 3 * slots].reshape(slots, 3)
        self._centres, self._radii = circles[:, :2], circles[:, 2]
        walls = world[3 * slots :] if keepout.walls else np.zeros(0)
        # x ≥ x_min', −x ≥ −x_max', y ≥ y_min', −y ≥ −y_max' (the centre's limits).
        self._wall_normals = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])[: walls.size]
        self._wall_offsets = walls * np.array([1.0, -1.0, 1.0, -1.0])[: walls.size]
        assert walls.size in (0, WALL_ROWS)
        # How far the predicted position can move by step j within the wheel limit: the unicycle's
        # ‖∂p/∂v‖ is h per step. 5 % more, for the solver's tolerance on the wheel bounds.
        self._reach = 1.05 * np.repeat(h * speed * np.arange(1, Np + 1), self.per_step)

    def around(self, path: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normals (count × 2) and offsets d (count) of the half-planes facing ``path`` (Np × 2 positions)."""
        away = path[:, None, :] - self._centres[None, :, :]
        distance = np.linalg.norm(away, axis=2, keepdims=True)
        # A predicted position at a centre has no direction away from it: any normal is a tangent.
        normals = np.where(distance > 0, away / np.where(distance > 0, distance, 1.0), np.array([1.0, 0.0]))
        offsets = (normals * self._centres[None, :, :]).sum(axis=2) + self._radii[None, :]
        return self._with_walls(normals, offsets)

    def canonical(self, Np: int) -> np.ndarray:
        """The normals the QP is set up with: every obstacle's at the angle :data:`_CANONICAL_ANGLE`."""
        direction = np.array([math.cos(_CANONICAL_ANGLE), math.sin(_CANONICAL_ANGLE)])
        normals = np.broadcast_to(direction, (Np, len(self._radii), 2))
        return self._with_walls(normals, np.zeros(normals.shape[:2]))[0]

    def _with_walls(self, normals: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        Np = normals.shape[0]
        walls = np.broadcast_to(self._wall_normals, (Np, *self._wall_normals.shape))
        wall_offsets = np.broadcast_to(self._wall_offsets, (Np, self._wall_offsets.size))
        return (np.concatenate([normals, walls], axis=1).reshape(self.count, 2),
                np.concatenate([offsets, wall_offsets], axis=1).reshape(self.count))

    def lower(self, normals: np.ndarray, offsets: np.ndarray, free: np.ndarray, scale: np.ndarray) -> np.ndarray:
        """The rows' lower bounds ``scale``·(d − nᵀp⁰_j) (a scale per row).

        ``free``: the free response's positions (Np × 2).

        A row no input within the wheel limit can reach is loose (−∞): an exact simplification.
        """
        bound = offsets - (normals * np.repeat(free, self.per_step, axis=0)).sum(axis=1)
        return np.where(bound > -self._reach, scale * bound, -_INFINITY)

    def slack(self, normals: np.ndarray, offsets: np.ndarray, lower: np.ndarray, path: np.ndarray) -> float:
        """The largest amount, m, by which the planned positions (Np × 2) enter an active row's half-plane."""
        inside = offsets - (normals * np.repeat(path, self.per_step, axis=0)).sum(axis=1)
        return float(np.max(inside, initial=0.0, where=lower > -_INFINITY))


class _PythonOsqp:
    """The QP through OSQP's Python interface."""

    def __init__(self, solver: osqp.OSQP, interrupted: Callable[[], bool]) -> None:
        self._solver = solver
        self._interrupted = interrupted

    def update_matrices(self, Px: np.ndarray, Ax: np.ndarray | None) -> None:
        """New values of P's upper triangle, and of A unless None (refactorises)."""
        if Ax is None:
            self._solver.update(Px=Px)
        else:
            self._solver.update(Px=Px, Ax=Ax)

    def solve(self, q: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray | None, int, int]:
        """New vectors and a warm-started solve: (x, status value, iterations)."""
        self._solver.update(q=q, l=lower, u=upper)
        result = self._solver.solve(raise_error=False)
        if result.info.status_val == osqp.SolverStatus.OSQP_SIGINT or self._interrupted():
            # OSQP's own SIGINT handler took the signal while it solved: Python never saw it.
            raise KeyboardInterrupt("lmpc-qp: OSQP interrupted")
        return result.x, int(result.info.status_val), int(result.info.iter)


class _CompiledOsqp:
    """The QP through OSQP's generated C code (the shim's two calls), with buffers bound once."""

    def __init__(self, library: ctypes.CDLL, n_vars: int, n_rows: int, P_nnz: int, A_nnz: int) -> None:
        self._update = library.lmpc_qp_update_matrices
        self._update.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_void_p, ctypes.c_int]
        self._update.restype = ctypes.c_int
        self._solve = library.lmpc_qp_solve
        self._solve.argtypes, self._solve.restype = [ctypes.c_void_p] * 5, ctypes.c_int
        self._P_nnz, self._A_nnz = P_nnz, A_nnz
        self._Px, self._Ax = np.zeros(P_nnz), np.zeros(A_nnz)
        self._q, self._x = np.zeros(n_vars), np.zeros(n_vars)
        self._l, self._u = np.zeros(n_rows), np.zeros(n_rows)
        self._info = np.zeros(2, dtype=np.intc)
        # Addresses taken once: .ctypes.data costs a microsecond per call.
        self._Px_ptr, self._Ax_ptr = self._Px.ctypes.data, self._Ax.ctypes.data
        self._pointers = [a.ctypes.data for a in (self._q, self._l, self._u, self._x, self._info)]

    def update_matrices(self, Px: np.ndarray, Ax: np.ndarray | None) -> None:
        """New values of P's upper triangle, and of A unless None (refactorises)."""
        self._Px[:] = Px
        if Ax is not None:
            self._Ax[:] = Ax
        flag = self._update(self._Px_ptr, self._P_nnz, self._Ax_ptr, 0 if Ax is None else self._A_nnz)
        if flag:
            raise RuntimeError(f"lmpc-qp: the generated OSQP rejected the matrix update (error {flag})")

    def solve(self, q: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray | None, int, int]:
        """New vectors and a warm-started solve: (x, status value, iterations); x is None if OSQP refused them."""
        self._q[:], self._l[:], self._u[:] = q, lower, upper
        if self._solve(*self._pointers):
            return None, int(osqp.SolverStatus.OSQP_UNSOLVED), 0
        return self._x, int(self._info[0]), int(self._info[1])


class _Loaded:
    """What the solver's P and A were computed for.

    Changed in place, since a feedback's rollback does not undo the solver.

    ``normals``, ``offsets``: the half-planes in A; ``positions``: the matrix (2·Np × inputs) of the scaled
    inputs' effect on the predicted positions at the loaded headings.
    """

    def __init__(self) -> None:
        self.key: tuple | None = None
        self.reference: Reference | None = None
        self.normals = np.zeros((0, 2))
        self.offsets = np.zeros(0)
        self.positions = np.zeros((0, 0))


class QpLinearMpc(LinearPredictive):
    """Constrained linear MPC (condensed QP, OSQP); see the module docstring."""

    name = "lmpc-qp"
    # mypy compares type[…] by constructor: the keep-out mixin's fields make QpParams' a different one.
    Params = QpParams  # type: ignore[assignment]
    takes_solver_options = True

    def export(self, problem: Problem) -> codegen.Export:
        """OSQP's own code generation of this QP (P and A updatable) and its C shim, set up for ``problem``."""
        self._build(problem)
        solver = self._solver  # the freshly set-up solver: its workspace is what gets generated

        def sources(out: Path) -> codegen.Sources:
            folder = out / "osqp"
            try:
                solver.codegen(str(folder), parameters="matrices", extension_name=None, force_rewrite=True,
                               prefix=_PREFIX)
            except Exception as exc:  # OSQP reports through assertions and RuntimeErrors
                raise codegen.CodegenError(f"codegen: OSQP code generation failed: {exc}") from exc
            (folder / "lmpc_qp_shim.c").write_text(_SHIM)
            return codegen.Sources(tuple(sorted(folder.iterdir())), tuple(sorted(folder.rglob("*.c"))),
                                   tuple(sorted({p.parent for p in folder.rglob("*.h")})))

        def readme(files) -> str:
            return (f"# Generated solver: lmpc-qp (OSQP code generation) for problem `{problem.name}`\n\n"
                    f"`osqp/` holds OSQP's generated workspace (`{_PREFIX}workspace.c/h`) and solver sources, "
                    f"compiled into `{files[-2].name}`. Update q, l, u with `osqp_update_data_vec` and the "
                    f"matrices' values with `osqp_update_data_mat` (embedded mode 2), then `osqp_solve`; "
                    f"`osqp/lmpc_qp_shim.c` wraps both as `lmpc_qp_update_matrices` and `lmpc_qp_solve`.\n")

        plain = dataclasses.replace(self.params, compiled=False)
        # The generated code changes with OSQP's version and with the shim, not only with the problem; the
        # obstacles and walls are data, and only their rows' count (the signature) shapes it.
        kind = f"lmpc-qp/osqp-{osqp.__version__}/shim-{_SHIM_VERSION}{self._keepout.signature}"
        return codegen.Export(library="lmpc_qp", kind=kind, problem=problem, params=plain, readme=readme,
                              sources=sources, libraries=())

    def reset(self, problem: Problem) -> None:
        """Build the condensed QP and its OSQP solver (Python, or the compiled one) for this run."""
        if self.params.compiled:
            library = codegen.load_shared(self.export(problem))
            self._qp: _PythonOsqp | _CompiledOsqp = _CompiledOsqp(
                library, self._P_upper.shape[0], len(self._lower), self._P_upper.nnz, self._A_matrix.nnz)
        else:
            self._build(problem)
            # Looked up on each solve: OSQP's flag, or what a test puts in its place.
            self._interrupted = osqp_interrupt_flag(self._solver.ext.__file__)
            self._qp = _PythonOsqp(self._solver, lambda: self._interrupted())

    def check(self, problem: Problem) -> None:
        """Refuse more obstacles than ``controller.max_obstacles`` before anything is built."""
        self.params.keepout(problem, math.inf)

    def _build(self, problem: Problem) -> None:
        """The kernel, the QP's matrices and the Python OSQP solver set up on them; clear the memory."""
        params = self.params
        # One half-plane per obstacle and prediction step (an unbounded spacing: no instants between the steps).
        self._keepout = params.keepout(problem, math.inf)
        self._planes = HalfPlanes(self._keepout, self._keepout.world_values(problem), problem.horizon.Np,
                                  problem.prediction_dt, problem.limits.wheel_speed)
        super().reset(problem)  # builds the kernel, and with it the QP's matrices
        settings = {**_OSQP_DEFAULTS, **problem.solver}
        self._solver = osqp.OSQP()
        try:
            self._solver.setup(self._P_upper, np.zeros(self._P_upper.shape[0]), self._A_matrix, self._lower,
                               self._upper, **settings)
        except Exception as exc:  # OSQP raises ValueError, TypeError or its own errors for bad settings
            valid = ", ".join(n for n in dir(self._solver.settings) if not n.startswith("_")) \
                if hasattr(self._solver, "settings") else ""
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ProblemError(f"solver: OSQP rejected {problem.solver}: {first}"
                               + (f"; valid options: {valid}" if valid else "")) from None
        self._from_reference = self.params.heading is HeadingSource.REFERENCE and not self.params.generator
        self._reference_matrices: dict[int, tuple[Reference, FastFunction]] = {}
        self._loaded = _Loaded()
        self._reference: Reference | None = None
        # The last plan: (t, positions at t + i·h, i = 0 … Np), the half-planes' linearisation point.
        self._path: tuple[float, np.ndarray] | None = None
        self._position = np.zeros(2)  # the measured (x, y) of the feedback under way
        self.preparation_times: list[float] = []  # s, one per prepared matrix update
        self.feedback_refactorisations = 0  # matrix updates the feedback had to do itself

    def build_kernel(self) -> ca.Function:
        """Condense the QP; return the function of its gradient and free response, keep that of its matrices."""
        problem = self.problem
        Np, Nc = self._Np, self._Nc
        n_u, n_c = NU * (Nc + 1), self._planes.count
        x, targets, headings = ca.SX.sym("x", NX), ca.SX.sym("targets", NX * Np), ca.SX.sym("headings", Np)
        u_prev, disturbance, offset = ca.SX.sym("u_prev", NU), ca.SX.sym("disturbance", NU), ca.SX.sym("offset", NX)
        _, _, free, F_full = symbolic_prediction(self._jacobians, headings, x, disturbance, offset, self._h)
        F = ca.mtimes(F_full, ca.DM(self._T))
        FtQ = ca.mtimes(F.T, ca.diag(ca.DM(self._Q)))
        DtR = self._D.T * self._R
        hessian = ca.mtimes(FtQ, F) + ca.DM(np.diag(self._Lambda) + DtR @ self._D)
        c = ca.vertcat(u_prev, ca.DM.zeros(n_u - NU))
        gradient = ca.mtimes(FtQ, targets - free) + ca.mtimes(ca.DM(DtR), c)
        # The thesis's weights span 14 decades in SI (Q on positions 1e8, Λ on ω 1e-6), which defeats
        # OSQP's own scaling. Substituting û = S ũ with S = diag(H)^(-1/2) (H at θ = 0: a preconditioner,
        # fixed so that warm starts keep their meaning) brings the Hessian's diagonal near one first.
        at_zero = ca.Function("hessian_at_zero", [headings], [hessian])(np.zeros(Np))
        diagonal = np.diag(np.asarray(at_zero))
        self._scale = np.where(diagonal > 0, 1.0 / np.sqrt(np.where(diagonal > 0, diagonal, 1.0)), 1.0)
        self._scale_v, self._scale_omega = float(self._scale[0]), float(self._scale[1])
        S = ca.DM(np.diag(self._scale))
        # The half-planes' rows are divided by j·h: the mean speed towards the half-plane over the j steps,
        # in m/s like the wheel rows (in m their entries were some 1e-5, and OSQP failed to converge on them).
        # The slacks s = σ s̃, σ = _SLACK_COLUMN·j·h, are priced by half of J's penalty: the QP is J/2.
        keepout = self._keepout
        steps = np.arange(n_c) // max(self._planes.per_step, 1)  # each row's prediction step j − 1
        self._row_scale = 1.0 / ((steps + 1) * self._h)
        sigma = _SLACK_COLUMN / self._row_scale
        self._q_slack = 0.5 * keepout.slack_l1 * sigma
        slack_hessian = keepout.slack_l2 * sigma**2
        upper = ca.triu(ca.mtimes([S, hessian, S]))  # OSQP takes P's upper triangle, in CSC order
        P = ca.diagcat(upper, ca.diag(ca.DM(slack_hessian)))
        # The rows: |V_l|, |V_r| ≤ limit on every input of û (the Jacobian of the CasADi wheel map, constant in
        # (v, ω); kept: the model's property builds a CasADi function on every access), the optional
        # |u_i − u_{i−1}| ≤ du_max (u_{−1} = u(k−1) entering the bounds), the half-planes
        # (nᵀ(F S ũ)_j + σ s̃ − d + nᵀp⁰_j) / (j·h) ≥ 0, and s̃ ≥ 0.
        self._wheel_matrix = UnicycleModel(problem.model.axle_length).wheel_matrix
        self._wheel_rows = self._wheel_matrix.tolist()
        limit = problem.limits.wheel_speed
        constant = [np.kron(np.eye(Nc + 1), self._wheel_matrix)]
        lower, upper_bound = [np.full(n_u, -limit)], [np.full(n_u, limit)]
        self._n_wheel = n_u
        self._with_du = math.isfinite(self.params.du_max_v) or math.isfinite(self.params.du_max_omega)
        if self._with_du:
            constant.append(self._D)
            self._du_bound = np.tile([self.params.du_max_v, self.params.du_max_omega], Nc + 1)
            lower.append(-self._du_bound)
            upper_bound.append(self._du_bound.copy())
        n_fixed = sum(len(block) for block in constant)
        self._planes_rows = slice(n_fixed, n_fixed + n_c)
        lower += [np.full(n_c, -_INFINITY), np.zeros(n_c)]
        upper_bound += [np.full(n_c, _INFINITY), np.full(n_c, _INFINITY)]
        self._lower, self._upper = np.concatenate(lower), np.concatenate(upper_bound)
        normals = ca.SX.sym("normals", 2 * n_c)
        FS = ca.mtimes(F, S)
        planes = [self._row_scale[r] * (normals[2 * r] * FS[NX * j, :] + normals[2 * r + 1] * FS[NX * j + 1, :])
                  for r, j in enumerate(steps.tolist())]
        A = ca.vertcat(
            ca.horzcat(ca.sparsify(ca.DM(np.vstack(constant) * self._scale)), ca.SX(n_fixed, n_c)),
            ca.horzcat(ca.sparsify(ca.vertcat(*planes)) if n_c else ca.SX(0, n_u),
                       _SLACK_COLUMN * ca.SX.eye(n_c)),
            ca.horzcat(ca.SX(n_c, n_u), ca.SX.eye(n_c)),
        )
        positions = FS[[NX * j + i for j in range(Np) for i in (0, 1)], :]
        self._matrix_values = ca.Function("lmpc_qp_matrices", [headings, normals],
                                          [P.nz[:], A.nz[:], ca.densify(positions)],
                                          ["headings", "normals"], ["Px", "Ax", "positions"])
        self._matrix = FastFunction(self._matrix_values)
        # Set up on data no obstacle changes: H at θ = 0 (as S), A at the canonical headings and normals.
        canonical = self._planes.canonical(Np).ravel()
        P0 = np.asarray(self._matrix_values(np.zeros(Np), canonical)[0]).ravel()
        A0 = np.asarray(self._matrix_values(np.full(Np, _CANONICAL_ANGLE), canonical)[1]).ravel()
        self._P_upper = _csc(P0, P.sparsity())
        self._A_matrix = _csc(A0, A.sparsity())
        self._no_planes = (np.zeros((0, 2)), np.zeros(0))
        q = -ca.mtimes(S, gradient)
        return ca.Function("lmpc_qp_gradient", [x, targets, headings, u_prev, disturbance, offset],
                           [ca.densify(q), ca.densify(free)],
                           ["x", "targets", "headings", "u_prev", "disturbance", "offset"], ["q", "free"])

    def _matrices_on_reference(self, reference: Reference) -> FastFunction:
        """``(t, normals) -> (Px, Ax, positions)``: the matrices' values at θ_ref(t + j·h), from the reference."""
        entry = self._reference_matrices.get(id(reference))
        if entry is None or entry[0] is not reference:
            t = ca.SX.sym("t")
            normals = ca.SX.sym("normals", 2 * self._planes.count)
            # With heading=reference the preview's headings do not depend on θ: evaluate it at 0.
            _, headings = preview_function(reference, self._h, self._Np, False)(t, 0)
            function = ca.Function("lmpc_qp_matrices_at", [t, normals], list(self._matrix_values(headings, normals)),
                                   ["t", "normals"], ["Px", "Ax", "positions"])
            entry = (reference, FastFunction(function))
            self._reference_matrices[id(reference)] = entry
        return entry[1]

    def _half_planes(self, t: float, reference: Reference) -> tuple[np.ndarray, np.ndarray]:
        """The half-planes (normals, offsets) for the sample at ``t``, facing the last plan read at t + j·h.

        Without a last plan, they face the reference's positions.
        """
        if not self._planes.count:
            return self._no_planes
        times = t + self._h * np.arange(1, self._Np + 1)
        if self._path is None:
            return self._planes.around(reference.pose(times)[:, :2])
        start, positions = self._path
        grid = start + self._h * np.arange(self._Np + 1)
        # Held at the plan's end (np.interp clamps): the horizon's last step is not predicted further.
        path = np.column_stack([np.interp(times, grid, positions[:, 0]), np.interp(times, grid, positions[:, 1])])
        return self._planes.around(path)

    def _load(self, key: tuple, reference: Reference | None, planes: tuple[np.ndarray, np.ndarray],
              values: list[np.ndarray]) -> None:
        Px, Ax, positions = values
        self._qp.update_matrices(Px, Ax if self._planes.count else None)
        loaded = self._loaded
        loaded.key, loaded.reference = key, reference
        loaded.normals, loaded.offsets = planes
        loaded.positions = positions.reshape((2 * self._Np, -1), order="F").copy()  # a FastFunction's buffer

    def prepare(self, t_next: float) -> None:
        """With θ_ref: write H at the reference of ``t_next`` into P, and the half-planes into A.

        The half-planes are taken around the last plan; OSQP refactorises here.

        The reference is the last feedback's. With the measured heading there is nothing to prepare.
        """
        reference = self._reference
        if not self._from_reference or reference is None:
            return
        started = time.perf_counter()
        planes = self._half_planes(t_next, reference)
        self._load(("t", t_next), reference, planes, self._matrices_on_reference(reference)(t_next, planes[0].ravel()))
        self.preparation_times.append(time.perf_counter() - started)

    def _loaded_for(self, key: tuple, reference: Reference | None) -> bool:
        loaded = self._loaded
        if loaded.key is None or loaded.reference is not reference or loaded.key[0] != key[0]:
            return False
        return abs(loaded.key[1] - key[1]) <= 1e-12 if key[0] == "t" else loaded.key[1] == key[1]

    def _step(self, t: float, x_hat: np.ndarray, reference: Reference) -> Command:
        started = time.perf_counter()
        self._reference = reference
        outputs = self.evaluate(t, x_hat, reference)
        if outputs is None:  # inside the generator's stop ball
            self._remember(np.zeros(NU))
            self._path = None
            return Command.stop(Status.STOPPED, time.perf_counter() - started)
        self._position = x_hat[:2].copy()
        if self._from_reference:
            # Prepared for t: H and the half-planes are in place.
            if not self._loaded_for(("t", t), reference):  # not prepared: the first sample, or another reference
                planes = self._half_planes(t, reference)
                self._load(("t", t), reference, planes, self._matrices_on_reference(reference)(t, planes[0].ravel()))
                self.feedback_refactorisations += 1
        else:
            theta = float(x_hat[2])
            planes = self._half_planes(t, reference)
            if not (self._loaded_for(("theta", theta), None) and np.array_equal(planes[0], self._loaded.normals)
                    and np.array_equal(planes[1], self._loaded.offsets)):
                self._load(("theta", theta), None, planes, self._matrix(np.full(self._Np, theta), planes[0].ravel()))
                self.feedback_refactorisations += 1
        return self.command(t, outputs, started)

    def command(self, t: float, outputs: list[np.ndarray], started: float) -> Command:
        """Update the QP's vectors, solve, take the first input and keep the plan's path.

        q comes from the kernel, the Δu bounds from u(k−1), the half-planes' bounds from the free response.
        """
        q, free = outputs
        lower, upper = self._lower, self._upper
        if self._with_du:
            first = slice(self._n_wheel, self._n_wheel + NU)
            lower[first], upper[first] = self._u_prev - self._du_bound[:NU], self._u_prev + self._du_bound[:NU]
        loaded = self._loaded
        if self._planes.count:
            free_positions = free.reshape(self._Np, NX)[:, :2]
            lower[self._planes_rows] = self._planes.lower(loaded.normals, loaded.offsets, free_positions,
                                                          self._row_scale)
            q = np.concatenate([q, self._q_slack])
        x, status_val, iterations = self._qp.solve(q, lower, upper)
        status = _USABLE.get(status_val)
        elapsed = time.perf_counter() - started
        # Scalars, not numpy: on two-element arrays each numpy call costs microseconds.
        v, omega = (float(x[0]) * self._scale_v, float(x[1]) * self._scale_omega) if x is not None else (math.nan,) * 2
        if status is None or not (math.isfinite(v) and math.isfinite(omega)):
            known = status_val in {s.value for s in osqp.SolverStatus}
            log.warning("t=%.3f s: OSQP returned %s; stopping the robot", t,
                        osqp.SolverStatus(status_val).name if known else status_val)
            self._remember(np.zeros(NU))
            self._path = None
            return Command.stop(Status.FALLBACK, elapsed)
        slack = 0.0
        if self._planes.count:
            assert x is not None, "a usable status has a solution"
            inputs = np.asarray(x[: loaded.positions.shape[1]])
            path = (free_positions.ravel() + loaded.positions @ inputs).reshape(self._Np, 2)
            slack = self._planes.slack(loaded.normals, loaded.offsets, lower[self._planes_rows], path)
            self._path = (t, np.vstack([self._position, path]))
        limit = self.problem.limits.wheel_speed
        (a, b), (c, d) = self._wheel_rows
        if max(abs(a * v + b * omega), abs(c * v + d * omega)) > limit:  # the solver's tolerance, as UnicycleModel
            wheels = np.clip(self._wheel_matrix @ np.array([v, omega]), -limit, limit)
            v, omega = (float(w) for w in np.linalg.solve(self._wheel_matrix, wheels))
        u = np.array([v, omega])
        self._remember(u)
        return Command(v, omega, SolveInfo(status, iterations, elapsed, slack))


def _csc(values: np.ndarray, sparsity: ca.Sparsity) -> sp.csc_matrix:
    """A scipy CSC matrix of CasADi's pattern, every structural entry kept (OSQP's updates write all of them)."""
    return sp.csc_matrix((values, np.asarray(sparsity.row()), np.asarray(sparsity.colind())), shape=sparsity.shape)
