"""``lmpc-qp``: the linear MPC as a constrained QP, condensed, solved by OSQP.

Same prediction model as the closed form (B(θ) from the CasADi Jacobians,
θ from the reference or the measurement, the same corrections) and the same
cost, with x̂ = x̂⁰ + F û (App. B.4, :mod:`.linear_kernel`) condensed onto
the Nc + 1 inputs û:

    minimise   ½ ûᵀ H û − gᵀ û,   H = FᵀQF + Λ + DᵀRD,   g = FᵀQ (r − x̂⁰) + DᵀR c
    subject to |V_l|, |V_r| ≤ limits.wheel_speed  for every input of û    (eq. 9, linear in (v, ω))
               |u_i − u_{i−1}| ≤ du_max                                    (optional, u_{−1} = u(k−1))

H depends on the headings θ_j at which B(θ) is evaluated and on nothing
else; g on the measurement (through x̂⁰ and the unwrapped targets); the
constraint matrix is constant. The variables are pre-scaled (û = S ũ, S
from H's diagonal) and OSQP warm-starts each solve from the last solution.

Why condensed: the sparse form (the 3·Np predicted states as variables, tied
by 3·Np equality rows) took OSQP 50–100 ADMM iterations, each a solve with
its (6 Np + 4 (Nc + 1))-dimensional KKT matrix, plus polishing, to give the
closed form's inputs to 1e-6: some 4–8 times the closed form's step however
it was compiled. Condensed, an iteration is a 4 (Nc + 1)-dimensional solve
and ~30 warm-started iterations reach 1e-9 without polishing (which
generated OSQP lacks).

Feedback and preparation
------------------------
Writing new values into P makes OSQP refactorise its KKT matrix, so where
it happens matters:

``heading=reference`` (without the §8 generator)
    θ_j = θ_ref(k+j): H is known before the measurement.
    :meth:`QpLinearMpc.prepare` (``t_next``) writes H at the next sample's
    reference into P and OSQP refactorises there;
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
    when θ(k) equals the heading of the loaded matrix (a robot at rest).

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
#: Bumped when the shim below changes: part of the cache key.
_SHIM_VERSION = 1
_PREFIX = "lmpc_"
_SHIM = r"""/* nmpc_khepera's entry points into OSQP's generated solver (embedded mode 2). */
#include "osqp.h"
#include "PREFIXworkspace.h"

#define NMPC_EXPORT __attribute__((visibility("default")))

/* New values of P's upper triangle (CSC order, all nnz of them): OSQP rescales and refactorises. */
NMPC_EXPORT int lmpc_qp_update_matrix(const OSQPFloat *Px, int nnz) {
    return (int)osqp_update_data_mat(&PREFIXsolver, Px, OSQP_NULL, (OSQPInt)nnz, OSQP_NULL, OSQP_NULL, 0);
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
class QpParams(LinearMpcParams):
    """Settings of ``lmpc-qp``: the linear family's, Δu bounds (m/s and rad/s per sample), and the compiled solver.

    Parameters
    ----------
    du_max_v, du_max_omega : float
        Bounds on |u_i − u_{i−1}| (inf: none).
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


class _PythonOsqp:
    """The QP through OSQP's Python interface."""

    def __init__(self, solver: osqp.OSQP, interrupted: Callable[[], bool]) -> None:
        self._solver = solver
        self._interrupted = interrupted

    def update_matrix(self, Px: np.ndarray) -> None:
        """New values of P's upper triangle (refactorises)."""
        self._solver.update(Px=Px)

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

    def __init__(self, library: ctypes.CDLL, n_vars: int, n_rows: int, nnz: int) -> None:
        self._update = library.lmpc_qp_update_matrix
        self._update.argtypes, self._update.restype = [ctypes.c_void_p, ctypes.c_int], ctypes.c_int
        self._solve = library.lmpc_qp_solve
        self._solve.argtypes, self._solve.restype = [ctypes.c_void_p] * 5, ctypes.c_int
        self._nnz = nnz
        self._Px = np.zeros(nnz)
        self._q, self._x = np.zeros(n_vars), np.zeros(n_vars)
        self._l, self._u = np.zeros(n_rows), np.zeros(n_rows)
        self._info = np.zeros(2, dtype=np.intc)
        # Addresses taken once: .ctypes.data costs a microsecond per call.
        self._Px_ptr = self._Px.ctypes.data
        self._pointers = [a.ctypes.data for a in (self._q, self._l, self._u, self._x, self._info)]

    def update_matrix(self, Px: np.ndarray) -> None:
        """New values of P's upper triangle (refactorises)."""
        self._Px[:] = Px
        flag = self._update(self._Px_ptr, self._nnz)
        if flag:
            raise RuntimeError(f"lmpc-qp: the generated OSQP rejected the matrix update (error {flag})")

    def solve(self, q: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray | None, int, int]:
        """New vectors and a warm-started solve: (x, status value, iterations); x is None if OSQP refused them."""
        self._q[:], self._l[:], self._u[:] = q, lower, upper
        if self._solve(*self._pointers):
            return None, int(osqp.SolverStatus.OSQP_UNSOLVED), 0
        return self._x, int(self._info[0]), int(self._info[1])


class _Loaded:
    """What the solver's P was computed for: changed in place, since a feedback's rollback does not undo the solver."""

    def __init__(self) -> None:
        self.key: tuple | None = None
        self.reference: Reference | None = None


class QpLinearMpc(LinearPredictive):
    """Constrained linear MPC (condensed QP, OSQP); see the module docstring."""

    name = "lmpc-qp"
    Params = QpParams
    takes_solver_options = True

    def export(self, problem: Problem) -> codegen.Export:
        """OSQP's own code generation of this QP (P updatable) and its C shim, set up for ``problem``."""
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
                    f"Hessian's values with `osqp_update_data_mat` (embedded mode 2), then `osqp_solve`; "
                    f"`osqp/lmpc_qp_shim.c` wraps both as `lmpc_qp_update_matrix` and `lmpc_qp_solve`.\n")

        plain = dataclasses.replace(self.params, compiled=False)
        # The generated code changes with OSQP's version and with the shim, not only with the problem.
        kind = f"lmpc-qp/osqp-{osqp.__version__}/shim-{_SHIM_VERSION}"
        return codegen.Export(library="lmpc_qp", kind=kind, problem=problem, params=plain, readme=readme,
                              sources=sources, libraries=())

    def reset(self, problem: Problem) -> None:
        """Build the condensed QP and its OSQP solver (Python, or the compiled one) for this run."""
        if self.params.compiled:
            library = codegen.load_shared(self.export(problem))
            self._qp: _PythonOsqp | _CompiledOsqp = _CompiledOsqp(
                library, self._P_upper.shape[0], len(self._lower), self._P_upper.nnz)
        else:
            self._build(problem)
            # Looked up on each solve: OSQP's flag, or what a test puts in its place.
            self._interrupted = osqp_interrupt_flag(self._solver.ext.__file__)
            self._qp = _PythonOsqp(self._solver, lambda: self._interrupted())

    def _build(self, problem: Problem) -> None:
        """The kernel, the QP's matrices and the Python OSQP solver set up on them; clear the memory."""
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
        self.preparation_times: list[float] = []  # s, one per prepared matrix update
        self.feedback_refactorisations = 0  # matrix updates the feedback had to do itself

    def build_kernel(self) -> ca.Function:
        """Condense the QP; return the function of its gradient, keep that of its Hessian's values."""
        problem = self.problem
        Np, Nc = self._Np, self._Nc
        n_u = NU * (Nc + 1)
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
        upper = ca.triu(ca.mtimes([S, hessian, S]))  # OSQP takes P's upper triangle, in CSC order
        sparsity = upper.sparsity()
        self._matrix_values = ca.Function("lmpc_qp_hessian", [headings], [upper.nz[:]], ["headings"], ["Px"])
        self._matrix = FastFunction(self._matrix_values)
        P0 = np.asarray(self._matrix_values(np.zeros(Np))).ravel()
        self._P_upper = sp.csc_matrix((P0, np.asarray(sparsity.row()), np.asarray(sparsity.colind())),
                                      shape=(n_u, n_u))
        # |V_l|, |V_r| ≤ limit on every input of û: the Jacobian of the CasADi wheel map, constant in (v, ω).
        # Kept: the model's property builds a CasADi function on every access.
        self._wheel_matrix = UnicycleModel(problem.model.axle_length).wheel_matrix
        self._wheel_rows = self._wheel_matrix.tolist()
        blocks = [np.kron(np.eye(Nc + 1), self._wheel_matrix)]
        limit = problem.limits.wheel_speed
        lower, upper_bound = [np.full(n_u, -limit)], [np.full(n_u, limit)]
        self._n_wheel = n_u
        self._with_du = math.isfinite(self.params.du_max_v) or math.isfinite(self.params.du_max_omega)
        if self._with_du:  # |u_i − u_{i−1}| ≤ du_max, u_{−1} = u(k−1) entering the bounds
            blocks.append(self._D)
            self._du_bound = np.tile([self.params.du_max_v, self.params.du_max_omega], Nc + 1)
            lower.append(-self._du_bound)
            upper_bound.append(self._du_bound.copy())
        self._A_matrix = sp.csc_matrix(np.vstack(blocks) * self._scale)  # constant: scaled columns
        self._lower, self._upper = np.concatenate(lower), np.concatenate(upper_bound)
        q = -ca.mtimes(S, gradient)
        return ca.Function("lmpc_qp_gradient", [x, targets, headings, u_prev, disturbance, offset],
                           [ca.densify(q)], ["x", "targets", "headings", "u_prev", "disturbance", "offset"], ["q"])

    def _matrix_on_reference(self, reference: Reference) -> FastFunction:
        """``Px(t)``: the Hessian's values at θ_ref(t + j·h), from the reference alone."""
        entry = self._reference_matrices.get(id(reference))
        if entry is None or entry[0] is not reference:
            t = ca.SX.sym("t")
            # With heading=reference the preview's headings do not depend on θ: evaluate it at 0.
            _, headings = preview_function(reference, self._h, self._Np, False)(t, 0)
            function = ca.Function("lmpc_qp_hessian_at", [t], [self._matrix_values(headings)], ["t"], ["Px"])
            entry = (reference, FastFunction(function))
            self._reference_matrices[id(reference)] = entry
        return entry[1]

    def _load_matrix(self, key: tuple, reference: Reference | None, values: np.ndarray) -> None:
        self._qp.update_matrix(values)
        self._loaded.key, self._loaded.reference = key, reference

    def prepare(self, t_next: float) -> None:
        """With θ_ref: write H at the reference of ``t_next`` into P (OSQP refactorises here).

        The reference is the last feedback's. With the measured heading there is nothing to prepare.
        """
        reference = self._reference
        if not self._from_reference or reference is None:
            return
        started = time.perf_counter()
        self._load_matrix(("t", t_next), reference, self._matrix_on_reference(reference)(t_next)[0])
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
            return Command.stop(Status.STOPPED, time.perf_counter() - started)
        if self._from_reference:
            if not self._loaded_for(("t", t), reference):  # not prepared: the first sample, or another reference
                self._load_matrix(("t", t), reference, self._matrix_on_reference(reference)(t)[0])
                self.feedback_refactorisations += 1
        else:
            theta = float(x_hat[2])
            if not self._loaded_for(("theta", theta), None):
                self._load_matrix(("theta", theta), None, self._matrix(np.full(self._Np, theta))[0])
                self.feedback_refactorisations += 1
        return self.command(t, outputs, started)

    def command(self, t: float, outputs: list[np.ndarray], started: float) -> Command:
        """Update the QP's vectors (q from the kernel, the Δu bounds from u(k−1)), solve, take the first input."""
        (q,) = outputs
        lower, upper = self._lower, self._upper
        if self._with_du:
            first = slice(self._n_wheel, self._n_wheel + NU)
            lower[first], upper[first] = self._u_prev - self._du_bound[:NU], self._u_prev + self._du_bound[:NU]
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
            return Command.stop(Status.FALLBACK, elapsed)
        limit = self.problem.limits.wheel_speed
        (a, b), (c, d) = self._wheel_rows
        if max(abs(a * v + b * omega), abs(c * v + d * omega)) > limit:  # the solver's tolerance, as UnicycleModel
            wheels = np.clip(self._wheel_matrix @ np.array([v, omega]), -limit, limit)
            v, omega = (float(w) for w in np.linalg.solve(self._wheel_matrix, wheels))
        u = np.array([v, omega])
        self._remember(u)
        return Command(v, omega, SolveInfo(status, iterations, elapsed))
