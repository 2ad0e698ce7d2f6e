"""``nmpc-rti``: real-time iteration, one Gauss–Newton SQP step per sample.

The OCP is the one of :mod:`.ocp`. Each sample is split in two (Diehl's
real-time iteration):

*Preparation* (:meth:`RealTimeIteration.prepare`, before the next
measurement, right after a command is sent): shift the last solution by one
loop step, sample the reference over the horizon, linearise the
multiple-shooting dynamics and the residuals around the shifted plan, and
factorise the Gauss–Newton QP. That is one generated function,
``rti_prepare(w, p) -> (data, w̄)``; from Python it is one call with the
reference sampled inside CasADi (:func:`parameters_function`).

*Feedback* (:meth:`RealTimeIteration.feedback`, when x̂ arrives):
``rti_feedback(data, w̄, x̂) -> (w, violated)``, the unconstrained step from
δx₀ = x̂ − X̄₀; only if it violates a wheel bound is the bounded QP solved with
DAQP (``rti_feedback_qp``).

Two factorisations (``controller.structure``):

* ``riccati`` (default, :mod:`.riccati`): the stage-wise Riccati recursion;
  the backward pass in the preparation, the forward pass δu_j = K_j δz_j + k_j
  in the feedback. Its work and its generated code grow linearly in Np.
* ``condensed`` (:func:`condensed_functions`): the deviations condensed onto
  the inputs,

      δX = Γ δx₀ + Φ δU + c,    r ≈ a + M δx₀ + N δU,

  and H = NᵀN factorised with LDLᵀ: K₀ = H⁻¹Nᵀa and K_G = H⁻¹NᵀM, so the
  feedback is δU = −(K₀ + K_G δx₀). Fastest at small Np; its work grows
  with Np³.

Both give the same step (tests: to 1e-8 in closed loop, bounds active or not).
The phases are CasADi functions, so the controller can
:meth:`~RealTimeIteration.export` them to :mod:`nmpc_khepera.codegen` for C;
``controller.compiled=true`` loads the compiled library.
"""

from __future__ import annotations

import copy
import dataclasses
import enum
import functools
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .. import codegen
from ..bounds import bounded
from ..command import Command, Status
from ..fastcall import FastFunction
from ..problem import Problem
from ..references import Reference
from . import rti_main
from .nmpc import NmpcParams, Plan, PredictiveBase, export_kind
from .ocp import OcpLayout, TrackingOcp
from .riccati import structured_functions
from .rti_qp import bounded_step

#: Largest Np whose Gauss–Newton products are generated element by element (see rti_functions).
EXPAND_PRODUCTS_UP_TO = 30


def _stage_residuals(ocp: TrackingOcp):
    """The residual as a function of (w, p): used for its Jacobians."""
    return ca.Function("residual", [ocp.w, ocp.p], [ocp.residual])


class Structure(enum.Enum):
    """How the RTI factorises its Gauss–Newton QP (``controller.structure``)."""

    RICCATI = "riccati"  # stage-wise Riccati recursion: linear in Np
    CONDENSED = "condensed"  # dense condensing onto the inputs: Np³


@dataclass(frozen=True)
class RtiParams(NmpcParams):
    """``controller.<param>`` settings of ``nmpc-rti`` and ``nmpc-dyn``: the NMPC's, and the QP's structure.

    Parameters
    ----------
    structure : Structure
        ``riccati`` (default; work linear in Np) or ``condensed``.
    qp_iterations : int
        The cap on the bounded QP's work: DAQP's active-set iterations per
        decision variable. A capped QP is a failed step, and the controller
        applies its shifted plan (§9.2).
    """

    structure: Structure = Structure.RICCATI
    qp_iterations: int = bounded(4, 1, 1000, integer=True)


def condensed_functions(ocp: TrackingOcp, qp_iterations: int) -> tuple[ca.Function, ca.Function, ca.Function, int]:
    """The condensed RTI's linearisation and feedback functions.

    ``qp_iterations`` caps the bounded QP's active-set iterations per decision variable.

    Returns
    -------
    linearise : casadi.Function
        ``linearise(w̄, p) -> data`` (w̄: the shifted guess; p: parameters with
        x̂ ignored), data packed in one vector.
    feedback : casadi.Function
        ``feedback(data, w̄, x̂) -> (w, violated)``: the unconstrained step, and
        whether it violates a wheel bound or a keep-out row.
    feedback_qp : casadi.Function
        ``feedback_qp(data, w̄, x̂) -> (w, ok, slack)``: the step from the bounded QP
        (:func:`.rti_qp.bounded_step`), and its largest keep-out slack (m).
    n_data : int
        Length of the packed data vector.
    """
    layout = ocp.layout
    Np, Nc = layout.Np, layout.Nc
    nx, nu = ocp.nx, ocp.nu  # of the prediction model
    n_u = nu * (Nc + 1)
    n_x = nx * (Np + 1)
    w_bar = ca.SX.sym("w_bar", layout.n_w)
    p = ca.SX.sym("p", ocp.n_p)
    X = [w_bar[layout.state_index(j)] for j in range(Np + 1)]
    U_dec = [w_bar[layout.input_index(i)] for i in range(Nc + 1)]
    # Condensing: δx_j = Γ_j δx₀ + Φ_j δU + c_j along the shooting nodes.
    # Numbers at the first node, expressions after it.
    Gamma: list = [ca.DM.eye(nx)]
    Phi: list = [ca.DM.zeros(nx, n_u)]
    c: list = [ca.DM.zeros(nx)]
    for j in range(Np):
        i = min(j, Nc)
        x_next = ocp.dynamics(X[j], U_dec[i])
        A, B = ca.jacobian(x_next, X[j]), ca.jacobian(x_next, U_dec[i])
        select = ca.DM.zeros(nu, n_u)
        select[:, nu * i : nu * (i + 1)] = ca.DM.eye(nu)
        Gamma.append(ca.mtimes(A, Gamma[-1]))
        Phi.append(ca.mtimes(A, Phi[-1]) + ca.mtimes(B, select))
        c.append(ca.mtimes(A, c[-1]) + x_next - X[j + 1])
    # Residual linearisation in (δX, δU), then substitute the condensed δX.
    residual = _stage_residuals(ocp)(w_bar, p)
    J = ca.jacobian(residual, w_bar)
    # Keep-out rows of each stage (on its own prediction), linearised in (δX, δU) and condensed like the residual.
    world = p[ocp.world_index]
    keepout_rows = ca.vertcat(*[ocp.keepout_rows(X[j], U_dec[min(j, Nc)], world) for j in range(Np)])
    J_o = ca.jacobian(keepout_rows, w_bar)
    state_cols = np.concatenate([np.arange(layout.state_index(j).start, layout.state_index(j).stop)
                                 for j in range(Np + 1)])
    input_cols = np.concatenate([np.arange(layout.input_index(i).start, layout.input_index(i).stop)
                                 for i in range(Nc + 1)])
    J_x, J_u = J[:, state_cols.tolist()], J[:, input_cols.tolist()]
    Gamma_all, Phi_all, c_all = ca.vertcat(*Gamma), ca.vertcat(*Phi), ca.vertcat(*c)
    a = residual + ca.mtimes(J_x, c_all)
    M = ca.mtimes(J_x, Gamma_all)
    N = ca.mtimes(J_x, Phi_all) + J_u
    J_ox, J_ou = J_o[:, state_cols.tolist()], J_o[:, input_cols.tolist()]
    o_bar = keepout_rows + ca.mtimes(J_ox, c_all)  # the rows at δx₀ = 0, δU = 0
    M_o = ca.mtimes(J_ox, Gamma_all)
    N_o = ca.mtimes(J_ox, Phi_all) + J_ou
    n_o = keepout_rows.shape[0]
    W = np.kron(np.eye(Nc + 1), ocp.wheel_matrix)
    wheels_bar = ca.mtimes(ca.DM(W), ca.vertcat(*U_dec))
    # The Gauss–Newton products NᵀN, Nᵀa, NᵀM: expanded element by element (fastest code) up to
    # EXPAND_PRODUCTS_UP_TO; beyond, their Np³ expressions would make the C file too large to
    # compile in reasonable time, so they stay sparse matrix products (MX).
    w_mx, p_mx = ca.MX.sym("w_bar", layout.n_w), ca.MX.sym("p", ocp.n_p)
    if Np <= EXPAND_PRODUCTS_UP_TO:
        H, g0, G = ca.mtimes(N.T, N), ca.mtimes(N.T, a), ca.mtimes(N.T, M)
        condense = ca.Function("rti_condense", [w_bar, p], [H, g0, G, Gamma_all, Phi_all, c_all, wheels_bar,
                                                           o_bar, M_o, N_o])
        H_, g0_, G_, Gamma_, Phi_, c_, wheels_, o_, M_o_, N_o_ = condense(w_mx, p_mx)
    else:
        condense = ca.Function("rti_condense", [w_bar, p], [N, a, M, Gamma_all, Phi_all, c_all, wheels_bar,
                                                           o_bar, M_o, N_o])
        N_, a_, M_, Gamma_, Phi_, c_, wheels_, o_, M_o_, N_o_ = condense(w_mx, p_mx)
        H_, g0_, G_ = ca.mtimes(N_.T, N_), ca.mtimes(N_.T, a_), ca.mtimes(N_.T, M_)
    # Preparation: the condensing, then one LDLᵀ solve for both right-hand sides.
    K = ca.solve(H_, ca.horzcat(g0_, G_), "ldl")
    packed = [ca.vec(K), ca.vec(H_), g0_, ca.vec(G_), ca.vec(Gamma_), ca.vec(Phi_), c_, wheels_, o_, ca.vec(M_o_),
              ca.vec(N_o_)]
    sizes = [n_u * (1 + nx), n_u * n_u, n_u, n_u * nx, n_x * nx, n_x * n_u, n_x, n_u, n_o, n_o * nx, n_o * n_u]
    prepare = ca.Function("rti_linearise", [w_mx, p_mx], [ca.densify(ca.vertcat(*packed))], ["w_bar", "p"],
                          ["data"])
    n_data = int(sum(sizes))

    # Feedback in MX: unpack, unconstrained step, QP only when a bound is violated.
    data = ca.MX.sym("data", n_data)
    w_in, x_hat = ca.MX.sym("w_bar", layout.n_w), ca.MX.sym("x_hat", nx)
    parts, offset = [], 0
    for size in sizes:
        parts.append(data[offset : offset + size])
        offset += size
    K_, H_, g0_, G_, Gamma_, Phi_, c_, wheels_, o_, M_o_, N_o_ = parts
    M_o_, N_o_ = ca.reshape(M_o_, n_o, nx), ca.reshape(N_o_, n_o, n_u)
    K_ = ca.reshape(K_, n_u, 1 + nx)
    H_, G_ = ca.reshape(H_, n_u, n_u), ca.reshape(G_, n_u, nx)
    Gamma_, Phi_ = ca.reshape(Gamma_, n_x, nx), ca.reshape(Phi_, n_x, n_u)
    dx0 = x_hat - w_in[layout.state_index(0)]
    du_free = -(K_[:, 0] + ca.mtimes(K_[:, 1:], dx0))
    limit = ocp.wheel_limit
    W_dm = ca.DM(W)
    lower, upper = -limit - wheels_, limit - wheels_
    wheels_free = ca.mtimes(W_dm, du_free)
    violated = ca.mmax(ca.fmax(wheels_free - upper, lower - wheels_free)) > 0
    o_dx0 = o_ + ca.mtimes(M_o_, dx0)  # the keep-out rows at the measured δx₀, before δU
    if n_o:
        violated = ca.logic_or(violated, ca.mmin(o_dx0 + ca.mtimes(N_o_, du_free)) < 0)
    du_qp, slack, qp_ok = bounded_step(H_, g0_ + ca.mtimes(G_, dx0), W_dm, lower, upper, du_free, limit,
                                       qp_iterations, ocp.keepout, N_o_, o_dx0, Np)

    def updated(du):
        dX = ca.mtimes(Gamma_, dx0) + ca.mtimes(Phi_, du) + c_
        parts = []
        for j in range(Np + 1):
            index = layout.state_index(j)
            parts.append(w_in[index] + dX[nx * j : nx * (j + 1)])
            if j <= Nc:
                index = layout.input_index(j)
                parts.append(w_in[index] + du[nu * j : nu * (j + 1)])
        return ca.densify(ca.vertcat(*parts))  # the layout's order: X_0, U_0, X_1, U_1, …

    inputs, names = [data, w_in, x_hat], ["data", "w_bar", "x_hat"]
    feedback = ca.Function("rti_feedback", inputs, [updated(du_free), ca.densify(violated)], names,
                           ["w", "violated"])
    feedback_qp = ca.Function("rti_feedback_qp", inputs, [updated(du_qp), ca.densify(qp_ok), ca.densify(slack)],
                              names, ["w", "ok", "slack"])
    return prepare, feedback, feedback_qp, n_data


def shift_matrix(layout: OcpLayout, h: float, dt: float) -> ca.DM:
    """The (sparse) matrix S of the warm-start shift by one loop step: w̄ = S w, as :meth:`.nmpc.Plan.shifted` does."""
    columns = []
    for k in range(layout.n_w):
        X, U = layout.split(np.eye(layout.n_w)[k])
        columns.append(layout.join(*Plan(0.0, X, U, h).shifted(dt)))
    return ca.sparsify(ca.DM(np.column_stack(columns)))


def parameters_function(problem: Problem, ocp: TrackingOcp, reference: Reference) -> ca.Function:
    """``rti_parameters(t, x, u_prev) -> p``: the OCP's parameters at time t, the reference sampled in CasADi."""
    layout, h = ocp.layout, problem.prediction_dt
    t, x, u_prev = ca.SX.sym("t"), ca.SX.sym("x", ocp.nx), ca.SX.sym("u_prev", ocp.nu)
    samples = [reference.function(t + h * j) for j in range(layout.Np + 1)]
    poses = ca.vertcat(*[s[:3] for s in samples])
    inputs = ca.vertcat(*[ocp.model.input_reference(s[3:5]) for s in samples[:-1]])
    world = ca.DM(ocp.keepout.world_values(problem))  # the problem's obstacles and walls, as numbers
    return ca.Function("rti_parameters", [t, x, u_prev],
                       [ca.densify(ca.vertcat(x, poses, inputs, u_prev, world))], ["t", "x", "u_prev"], ["p"])


def rti_functions(problem: Problem, ocp: TrackingOcp, params: RtiParams) -> tuple[list[ca.Function], int]:
    """The RTI's four functions and the length of their packed data.

    ``rti_linearise(w̄, p) -> data`` (around a given guess: the first sample),
    ``rti_prepare(w, p) -> (data, w̄)`` (the last solution shifted by one loop
    step, then linearised), ``rti_feedback`` and ``rti_feedback_qp``.
    """
    if params.structure is Structure.RICCATI:
        linearise, feedback, feedback_qp, n_data = structured_functions(problem, ocp, params.terminal_weight,
                                                                        params.qp_iterations)
    else:
        linearise, feedback, feedback_qp, n_data = condensed_functions(ocp, params.qp_iterations)
    w, p = ca.MX.sym("w", ocp.layout.n_w), ca.MX.sym("p", ocp.n_p)
    w_bar = ca.mtimes(shift_matrix(ocp.layout, problem.prediction_dt, problem.dt), w)
    prepare = ca.Function("rti_prepare", [w, p], [linearise(w_bar, p), ca.densify(w_bar)], ["w", "p"],
                          ["data", "w_bar"])
    return [linearise, prepare, feedback, feedback_qp], n_data


class RealTimeIteration(PredictiveBase):
    """Gauss–Newton real-time iteration on the NMPC's OCP: ``feedback`` steps, ``prepare`` linearises."""

    name = "nmpc-rti"
    Params = RtiParams

    def reset(self, problem: Problem) -> None:
        """Build the RTI's functions (or load the compiled library) and clear the plan."""
        super().reset(problem)
        if self.params.compiled:
            linearise, prepare, feedback, feedback_qp = codegen.load(self.export(problem))
        else:
            (linearise, prepare, feedback, feedback_qp), _ = rti_functions(problem, self.ocp, self.params)
        self._linearise, self._feedback = FastFunction(linearise), FastFunction(feedback)
        self._feedback_qp = FastFunction(feedback_qp)
        # The steady state's one call: shift, reference preview (in CasADi) and linearisation.
        w, t, u_prev = ca.MX.sym("w", self.ocp.layout.n_w), ca.MX.sym("t"), ca.MX.sym("u_prev", self.ocp.nu)
        p = parameters_function(problem, self.ocp, problem.reference)(t, ca.MX.zeros(self.ocp.nx), u_prev)
        data, w_bar = prepare(w, p)
        self._prepare_next = FastFunction(ca.Function("rti_prepare_next", [w, t, u_prev], [data, w_bar]))
        # The generated shift moves the plan by one loop step, and keeps it inside the horizon.
        self._shift_within_plan = problem.dt < self._Np * self._h - 1e-12
        self._u_index = self.ocp.layout.input_index(0)
        self._data: np.ndarray | None = None
        self._w_bar: np.ndarray | None = None
        self._t_prepared: float | None = None
        # What the last feedback leaves the next preparation: (x̂, reference, whether it was accepted).
        self._pending: tuple[np.ndarray, Reference, bool] | None = None
        self.preparation_times: list[float] = []  # s, one per preparation phase

    # The accepted solution is kept as the decision vector; the Plan (for the fallback) is built only when asked.
    @property
    def plan(self) -> Plan | None:
        """The last accepted solution as a :class:`~.nmpc.Plan`, or None."""
        if self._solution is None:
            return None
        X, U = self.ocp.layout.split(self._solution)
        return Plan(self._solution_t, X, U, self._h)

    @plan.setter
    def plan(self, value: Plan | None) -> None:
        self._solution = None if value is None else self.ocp.layout.join(value.X, value.U)
        self._solution_t = 0.0 if value is None else value.t

    def export(self, problem: Problem) -> codegen.Export:
        """The library (``rti_linearise``, ``rti_prepare``, ``rti_feedback``, ``rti_feedback_qp``) and C ``main``."""
        plain = dataclasses.replace(self.params, compiled=False)
        # The first guess of main.c is the Python controller's: a plain copy, reset without its functions.
        guide = copy.copy(self)
        guide.params = plain
        PredictiveBase.reset(guide, problem)
        ocp = guide.ocp

        @functools.cache
        def functions() -> tuple[list[ca.Function], int]:
            return rti_functions(problem, ocp, plain)

        def main() -> str:
            poses, inputs = guide.preview(0.0, problem.reference)
            x0 = guide.full_state(np.asarray(problem.x0))
            X0, U0 = guide.initial_guess(0.0, x0, poses, inputs)
            return rti_main.main_source(self.name, problem, ocp, functions()[1], x0, ocp.layout.join(X0, U0))

        return codegen.Export(
            library="nmpc_rti", kind=export_kind("nmpc-rti", ocp), problem=problem, params=plain,
            readme=lambda files: rti_main.readme(self.name, problem, files),
            functions=lambda: functions()[0], loads=("rti_linearise", "rti_prepare", "rti_feedback", "rti_feedback_qp"),
            package_functions=lambda: rti_main.support_functions(
                problem, ocp, parameters_function(problem, ocp, problem.reference)),
            main=codegen.MainProgram(main, "rti_main"),
        )

    def _prepare_for(self, t: float, x_guess: np.ndarray, reference: Reference) -> None:
        """Preparation for the sample at time t around a guess built in Python (first sample, after a fallback)."""
        started = time.perf_counter()
        poses, inputs = self.preview(t, reference)
        X, U = self.initial_guess(t, x_guess, poses, inputs)
        self._w_bar = self.ocp.layout.join(X, U)
        p = self.ocp.parameters(x_guess, poses, inputs, self._u_prev, self._world)
        self._data = self._linearise(self._w_bar, p)[0].copy()
        self._t_prepared = t
        self.preparation_times.append(time.perf_counter() - started)

    def prepare(self, t_next: float) -> None:
        """Shift, linearise and factorise around the plan for the sample at ``t_next``.

        Only after a feedback that ran the law. After an accepted step, one
        generated call (``rti_prepare``) does it all, when the loop's step is
        the one it was generated for and the reference is the problem's;
        otherwise (after a fallback, another reference) the guess is built in
        Python, as on the first sample.
        """
        if self._pending is None:
            return
        x_hat, reference, accepted = self._pending
        self._pending = None
        started = time.perf_counter()
        if (accepted and self._shift_within_plan and abs(t_next - self._solution_t - self.problem.dt) < 1e-9
                and (reference is self.problem.reference or reference == self.problem.reference)):
            data, w_bar = self._prepare_next(self._solution, t_next, self._u_prev)
            self._data, self._w_bar, self._t_prepared = data.copy(), w_bar.copy(), t_next
            self.preparation_times.append(time.perf_counter() - started)
            return
        # Predicted from the plan: the measurement is not known yet.
        plan = self.plan
        x_guess = plan.shifted(t_next)[0][0] if plan is not None else x_hat
        self._prepare_for(t_next, x_guess, reference)

    def _step(self, t: float, x_hat: np.ndarray, reference: Reference) -> Command:
        held = self.hold_command(t, x_hat, reference)
        if held is not None:
            return held  # nothing pending: the next feedback after a resume prepares around its x̂
        x_hat = self.full_state(x_hat)
        if self._t_prepared is None or abs(self._t_prepared - t) > 1e-12:
            # First sample (or a missed preparation): prepare around the measurement itself.
            self._prepare_for(t, x_hat, reference)
        started = time.perf_counter()
        w, violated = self._feedback(self._data, self._w_bar, x_hat)
        ok, slack = True, 0.0
        if violated[0]:
            w, qp_ok, qp_slack = self._feedback_qp(self._data, self._w_bar, x_hat)
            ok, slack = bool(qp_ok[0]), float(qp_slack[0])
        feedback_time = time.perf_counter() - started
        accepted = ok and bool(np.isfinite(w).all())
        if accepted:
            self._solution, self._solution_t = w.copy(), t
            command = self._send(self._within_limits(w[self._u_index]), Status.OK, 1, feedback_time, slack)
        else:
            command = self.fallback(t, Status.FALLBACK, 1, started)
        self._pending = (x_hat, reference, accepted)
        return command
