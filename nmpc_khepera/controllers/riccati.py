"""The structured real-time iteration: a Riccati recursion over the OCP's stages.

The Gauss–Newton QP of one RTI step (:mod:`.rti`) is a linear-quadratic
optimal control problem. Solved stage by stage, its work grows linearly in
the horizon, where condensing it onto the inputs grows with Np³.

The stage state is augmented with the input applied before it,
z_j = (x_j, u_{j−1}), so that the input-increment residual √R (u_j − u_{j−1})
and move blocking (stages j > Nc hold u_Nc) are stage-wise:

* a *decision* stage j ≤ Nc has the input u_j; z_{j+1} = (F(x_j, u_j), u_j);
* a *held* stage j > Nc has none;                z_{j+1} = (F(x_j, c_j), c_j),
  with c_j the carried input;
* z_0 = (x̂, u(k−1)): the carried part is a parameter, its deviation zero.

Around the guess w̄ each stage gives residual rows r + J_z δz + J_u δu and
dynamics δz⁺ = A δz + B δu + d (d: the shooting gap F(x̄, ū) − x̄⁺). The
backward pass, in the preparation (no measurement needed), is the Riccati
recursion of the value function ½ δzᵀ P δz + pᵀ δz:

    Q_zz = J_zᵀJ_z + AᵀPA,   Q_uu = J_uᵀJ_u + BᵀPB,   Q_uz = J_uᵀJ_z + BᵀPA,
    q_z = J_zᵀr + Aᵀ(P d + p),   q_u = J_uᵀr + Bᵀ(P d + p),
    K = −Q_uu⁻¹ Q_uz,   k = −Q_uu⁻¹ q_u,
    P ← Q_zz + Q_uzᵀ K,   p ← q_z + Q_uzᵀ k,

starting from the terminal residual. The feedback, when x̂ arrives, is the
forward pass δu_j = K_j δz_j + k_j, δz_{j+1} = A_j δz_j + B_j δu_j + d_j from
δz_0 = (x̂ − x̄_0, 0): u_0 = K_0 δz_0 + k_0 is its first line.

Each stage is one small SX function; the recursions chain Np calls to it in
MX, so the generated C holds each stage function once and its size does not
grow with Np (Np = 100 compiles in seconds).

With a wheel bound or a keep-out row (:mod:`.keepout`: c + C_z δz + C_u δu ≥ 0,
each stage's own, linearised with its residual) violated anywhere in the
horizon, the bounded step condenses the stage data it was given onto the
inputs (only then, in the feedback) and solves that dense QP, its keep-out
rows softened by slacks, with DAQP under an iteration cap
(:func:`.rti_qp.bounded_step`); a capped or failed QP makes the controller
fall back on its shifted plan. Without a violated row the step is the
Riccati one, and its slack is zero.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..problem import Problem
from .ocp import TrackingOcp, state_residual
from .rti_qp import bounded_step


@dataclass(frozen=True)
class _Block:
    """One piece of a stage's packed data: its name and shape."""

    name: str
    rows: int
    cols: int

    @property
    def size(self) -> int:
        return self.rows * self.cols


class _StageData:
    """Where each stage's blocks sit in the packed data vector."""

    def __init__(self, Np: int, Nc: int, nz: int, decision: list[_Block], held: list[_Block]) -> None:
        self.nz = nz
        self.offsets: list[dict[str, tuple[int, _Block]]] = []
        offset = 0
        for j in range(Np):
            entry = {}
            for block in decision if j <= Nc else held:
                entry[block.name] = (offset, block)
                offset += block.size
            self.offsets.append(entry)
        self.terminal_offset = offset  # then the terminal value function: P_N (nz × nz), p_N (nz)
        self.size = offset + nz * nz + nz

    def get(self, data: ca.MX, j: int, name: str) -> ca.MX:
        """Block ``name`` of stage j, reshaped, from the packed ``data``."""
        offset, block = self.offsets[j][name]
        return ca.reshape(data[offset : offset + block.size], block.rows, block.cols)

    def terminal(self, data: ca.MX) -> tuple[ca.MX, ca.MX]:
        """The terminal value function's P_N and p_N from the packed ``data``."""
        start, nz = self.terminal_offset, self.nz
        return ca.reshape(data[start : start + nz * nz], nz, nz), data[start + nz * nz : start + nz * nz + nz]


def _riccati_update(Jz, Ju, r, A, B, d, P, p):
    """One backward Riccati step: (P, p) of the stage before, and the gain (K, k)."""
    Pd_p = ca.mtimes(P, d) + p
    Q_zz = ca.mtimes(Jz.T, Jz) + ca.mtimes([A.T, P, A])
    q_z = ca.mtimes(Jz.T, r) + ca.mtimes(A.T, Pd_p)
    if B is None:  # a held stage: no input to minimise over
        return Q_zz, q_z, None, None
    PA = ca.mtimes(P, A)
    Q_uu = ca.mtimes(Ju.T, Ju) + ca.mtimes([B.T, P, B])
    Q_uz = ca.mtimes(Ju.T, Jz) + ca.mtimes(B.T, PA)
    q_u = ca.mtimes(Ju.T, r) + ca.mtimes(B.T, Pd_p)
    gains = -ca.solve(Q_uu, ca.horzcat(Q_uz, q_u))
    K, k = gains[:, :-1], gains[:, -1]
    P_new = Q_zz + ca.mtimes(Q_uz.T, K)
    return (P_new + P_new.T) / 2, q_z + ca.mtimes(Q_uz.T, k), K, k


def structured_functions(problem: Problem, ocp: TrackingOcp, terminal_weight: float,
                         qp_iterations: int) -> tuple[ca.Function, ca.Function, ca.Function, int]:
    """The structured RTI's functions, with the signatures of :func:`.rti.condensed_functions`.

    ``qp_iterations`` caps the bounded QP's active-set iterations per decision variable. The residuals'
    weights are the OCP's own (``ocp.weights``, built with ``terminal_weight``).

    Returns
    -------
    linearise : casadi.Function
        ``(w̄, p) -> data``: the stages linearised around w̄ and the backward pass.
    feedback : casadi.Function
        ``(data, w̄, x̂) -> (w, violated)``: the forward pass, and whether a wheel bound or keep-out row is violated.
    feedback_qp : casadi.Function
        ``(data, w̄, x̂) -> (w, ok, slack)``: the step of the bounded QP (condensed from the stage data, DAQP),
        and its largest keep-out slack (m).
    n_data : int
        Length of the packed data.
    """
    layout, model = ocp.layout, ocp.model
    Np, Nc, nx, nu = layout.Np, layout.Nc, ocp.nx, ocp.nu
    nz = nx + nu
    weights = ocp.weights  # the OCP's own (a free heading at a point target included)
    T, W = ca.DM(model.to_unicycle), ca.DM(ocp.wheel_matrix)
    increments = bool(np.any(weights.increments))

    # --- one stage, symbolic -------------------------------------------------------------------------------
    x, carried, u = ca.SX.sym("x", nx), ca.SX.sym("carried", nu), ca.SX.sym("u", nu)
    x_next, pose_ref, u_ref = ca.SX.sym("x_next", nx), ca.SX.sym("pose_ref", 3), ca.SX.sym("u_ref", nu)
    P, p = ca.SX.sym("P", nz, nz), ca.SX.sym("p", nz)
    world = ca.SX.sym("world", ocp.keepout.n_world)
    n_o = ocp.keepout.rows
    z = ca.vertcat(x, carried)

    def stage(applied, decision: bool):
        rows = [state_residual(x, pose_ref, weights.state, weights.aim), weights.inputs * ca.mtimes(T, applied - u_ref)]
        if decision and increments:
            rows.append(weights.increments * ca.mtimes(T, applied - carried))
        r = ca.vertcat(*rows)
        f = ocp.dynamics(x, applied)
        z_next = ca.vertcat(f, applied)
        A = ca.jacobian(z_next, z)
        d = ca.vertcat(f - x_next, ca.DM.zeros(nu))
        c = ocp.keepout_rows(x, applied, world)  # the stage's keep-out rows, c + C_z δz (+ C_u δu) ≥ 0
        return r, ca.jacobian(r, z), z_next, A, d, c, ca.jacobian(c, z)

    r, Jz, z_next, A, d, c, Cz = stage(u, True)
    Ju, B = ca.jacobian(r, u), ca.jacobian(z_next, u)
    P_prev, p_prev, K, k = _riccati_update(Jz, Ju, r, A, B, d, P, p)
    decision_outputs = {"K": K, "k": k, "A": A, "B": B, "d": d, "Jz": Jz, "Ju": Ju, "r": r}
    if n_o:
        decision_outputs.update({"c": c, "Cz": Cz, "Cu": ca.jacobian(c, u)})
    decision_step = ca.Function("rti_stage", [x, carried, u, x_next, pose_ref, u_ref, P, p, world],
                                [ca.densify(P_prev), ca.densify(p_prev)]
                                + [ca.densify(ca.vec(v)) for v in decision_outputs.values()])
    r_h, Jz_h, _, A_h, d_h, c_h, Cz_h = stage(carried, False)
    P_held, p_held, _, _ = _riccati_update(Jz_h, None, r_h, A_h, None, d_h, P, p)
    held_outputs = {"A": A_h, "d": d_h, "Jz": Jz_h, "r": r_h}
    if n_o:
        held_outputs.update({"c": c_h, "Cz": Cz_h})
    held_step = ca.Function("rti_stage_held", [x, carried, x_next, pose_ref, u_ref, P, p, world],
                            [ca.densify(P_held), ca.densify(p_held)]
                            + [ca.densify(ca.vec(v)) for v in held_outputs.values()])
    r_N = weights.terminal * state_residual(x, pose_ref, weights.state, weights.aim)
    J_N = ca.jacobian(r_N, z)
    terminal = ca.Function("rti_terminal", [x, carried, pose_ref],
                           [ca.densify(ca.mtimes(J_N.T, J_N)), ca.densify(ca.mtimes(J_N.T, r_N))])
    blocks = _StageData(Np, Nc, nz, [_Block(name, *value.shape) for name, value in decision_outputs.items()],
                        [_Block(name, *value.shape) for name, value in held_outputs.items()])

    # --- linearise + backward pass: Np chained stage calls (MX) ---------------------------------------------
    w_bar, params = ca.MX.sym("w_bar", layout.n_w), ca.MX.sym("p", ocp.n_p)
    X = [w_bar[layout.state_index(j)] for j in range(Np + 1)]
    U = [w_bar[layout.input_index(j)] for j in range(Np)]
    refs = ca.reshape(params[nx : nx + 3 * (Np + 1)], 3, Np + 1)
    u_refs = ca.reshape(params[nx + 3 * (Np + 1) : nx + 3 * (Np + 1) + nu * Np], nu, Np)
    u_prev = params[ocp.u_prev_index]
    world_p = params[ocp.world_index]
    carried_at = [u_prev] + [U[j] for j in range(Np)]  # the input applied before stage j
    P_N, p_N = terminal(X[Np], carried_at[Np], refs[:, Np])
    P_j, p_j = P_N, p_N
    packed: list = [None] * Np
    for j in reversed(range(Np)):
        if j <= Nc:
            P_j, p_j, *out = decision_step(X[j], carried_at[j], U[j], X[j + 1], refs[:, j], u_refs[:, j], P_j, p_j,
                                           world_p)
        else:
            P_j, p_j, *out = held_step(X[j], carried_at[j], X[j + 1], refs[:, j], u_refs[:, j], P_j, p_j, world_p)
        packed[j] = ca.vertcat(*out)
    packed.append(ca.vertcat(ca.vec(P_N), p_N))
    linearise = ca.Function("rti_linearise", [w_bar, params], [ca.densify(ca.vertcat(*packed))], ["w_bar", "p"],
                            ["data"])

    # --- forward pass (feedback) -----------------------------------------------------------------------------
    data, w_in, x_hat = ca.MX.sym("data", blocks.size), ca.MX.sym("w_bar", layout.n_w), ca.MX.sym("x_hat", nx)
    limit = ocp.wheel_limit
    U_bar = [w_in[layout.input_index(j)] for j in range(Nc + 1)]
    dz0 = ca.vertcat(x_hat - w_in[layout.state_index(0)], ca.MX.zeros(nu))

    # One SX function per kind of forward step, called once per stage: compact C for any Np.
    gain_len = sum(blocks.offsets[0][name][1].size for name in ("K", "k", "A", "B", "d"))
    held_len = nz * nz + nz
    stage_in, dz_in, du_in = ca.SX.sym("stage", gain_len), ca.SX.sym("dz", nz), ca.SX.sym("du", nu)
    sizes = [nu * nz, nu, nz * nz, nz * nu, nz]
    K_s, k_s, A_s, B_s, d_s = ca.vertsplit(stage_in, list(np.cumsum([0, *sizes])))
    K_s, A_s, B_s = ca.reshape(K_s, nu, nz), ca.reshape(A_s, nz, nz), ca.reshape(B_s, nz, nu)
    du_gain = ca.mtimes(K_s, dz_in) + k_s
    gain_forward = ca.Function("rti_forward", [stage_in, dz_in],
                               [du_gain, ca.mtimes(A_s, dz_in) + ca.mtimes(B_s, du_gain) + d_s])
    input_forward = ca.Function("rti_forward_input", [stage_in, dz_in, du_in],
                                [ca.mtimes(A_s, dz_in) + ca.mtimes(B_s, du_in) + d_s])
    held_in = ca.SX.sym("stage", held_len)
    held_forward = ca.Function("rti_forward_held", [held_in, dz_in],
                               [ca.mtimes(ca.reshape(held_in[: nz * nz], nz, nz), dz_in) + held_in[nz * nz :]])

    def step_from(dz, j, du=None):
        """δz_{j+1} (and δu_j of the gain when ``du`` is None) at stage j."""
        start = blocks.offsets[j]["A" if j > Nc else "K"][0]
        if j > Nc:
            return held_forward(data[start : start + held_len], dz), None
        if du is None:
            return tuple(reversed(gain_forward(data[start : start + gain_len], dz)))
        return input_forward(data[start : start + gain_len], dz, du), du

    def updated(dz_all, du_all):
        parts = []
        for j in range(Np + 1):
            parts.append(w_in[layout.state_index(j)] + dz_all[j][:nx])
            if j <= Nc:
                parts.append(U_bar[j] + du_all[j])
        return ca.densify(ca.vertcat(*parts))  # the layout's order: X_0, U_0, X_1, U_1, …

    # The keep-out rows of a stage after a step: one SX function per kind of stage, called once per stage.
    dz_s = ca.SX.sym("dz", nz)
    if n_o:
        c_s, Cz_s, Cu_s = ca.SX.sym("c", n_o), ca.SX.sym("Cz", n_o * nz), ca.SX.sym("Cu", n_o * nu)
        rows_decision = ca.Function("rti_keepout", [c_s, Cz_s, Cu_s, dz_s, du_in],
                                    [c_s + ca.mtimes(ca.reshape(Cz_s, n_o, nz), dz_s)
                                     + ca.mtimes(ca.reshape(Cu_s, n_o, nu), du_in)])
        rows_held = ca.Function("rti_keepout_held", [c_s, Cz_s, dz_s],
                                [c_s + ca.mtimes(ca.reshape(Cz_s, n_o, nz), dz_s)])

    def block(j, name):
        offset, item = blocks.offsets[j][name]
        return data[offset : offset + item.size]

    def keepout_after(dz_all, du_all):
        """The keep-out rows of every stage after the step (δz_j, δu_j)."""
        rows = []
        for j in range(Np):
            if j <= Nc:
                rows.append(rows_decision(block(j, "c"), block(j, "Cz"), block(j, "Cu"), dz_all[j], du_all[j]))
            else:
                rows.append(rows_held(block(j, "c"), block(j, "Cz"), dz_all[j]))
        return ca.vertcat(*rows)

    dz_all, du_all, dz = [dz0], [], dz0
    for j in range(Np):
        dz, du = step_from(dz, j)
        dz_all.append(dz)
        if du is not None:
            du_all.append(du)
    wheels = ca.vertcat(*[ca.mtimes(W, U_bar[j] + du_all[j]) for j in range(Nc + 1)])
    violated = ca.mmax(ca.fabs(wheels)) > limit
    if n_o:
        violated = ca.logic_or(violated, ca.mmin(keepout_after(dz_all, du_all)) < 0)
    inputs, names = [data, w_in, x_hat], ["data", "w_bar", "x_hat"]
    feedback = ca.Function("rti_feedback", inputs, [updated(dz_all, du_all), ca.densify(violated)], names,
                           ["w", "violated"])

    # --- bounded step: condense the stage data onto δU, then DAQP --------------------------------------------
    n_u = nu * (Nc + 1)
    Phi = ca.densify(ca.MX.zeros(nz, n_u))  # ∂δz_j/∂δU, dense: one sparsity pattern for every stage
    free = dz0  # δz_j with δU = 0
    rows_N, rows_e, keepout_N, keepout_o = [], [], [], []
    for j in range(Np):
        Jz_j, r_j = blocks.get(data, j, "Jz"), blocks.get(data, j, "r")
        A_j, d_j = blocks.get(data, j, "A"), blocks.get(data, j, "d")
        if n_o:  # the keep-out rows in δU: C_z (Φ δU + free) + C_u δu_j + c
            Cz_j = blocks.get(data, j, "Cz")
            keepout_o.append(blocks.get(data, j, "c") + ca.mtimes(Cz_j, free))
        if j <= Nc:
            select = ca.DM.zeros(nu, n_u)
            select[:, nu * j : nu * (j + 1)] = ca.DM.eye(nu)
            Ju_j, B_j = blocks.get(data, j, "Ju"), blocks.get(data, j, "B")
            rows_N.append(ca.densify(ca.mtimes(Jz_j, Phi) + ca.mtimes(Ju_j, select)))
            if n_o:
                keepout_N.append(ca.densify(ca.mtimes(Cz_j, Phi) + ca.mtimes(blocks.get(data, j, "Cu"), select)))
            Phi = ca.densify(ca.mtimes(A_j, Phi) + ca.mtimes(B_j, select))
        else:
            rows_N.append(ca.mtimes(Jz_j, Phi))
            if n_o:
                keepout_N.append(ca.densify(ca.mtimes(Cz_j, Phi)))
            Phi = ca.mtimes(A_j, Phi)
        rows_e.append(r_j + ca.mtimes(Jz_j, free))
        free = ca.mtimes(A_j, free) + d_j
    P_N, p_N = blocks.terminal(data)
    # ½‖N δU + e‖² over the stages, and the terminal ½ δz_Nᵀ P_N δz_N + p_Nᵀ δz_N, δz_N = Φ δU + free.
    H = ca.mtimes([Phi.T, P_N, Phi]) + sum(ca.mtimes(N_j.T, N_j) for N_j in rows_N)
    g = ca.mtimes(Phi.T, ca.mtimes(P_N, free) + p_N) + sum(ca.mtimes(N_j.T, e_j) for N_j, e_j in zip(rows_N, rows_e))
    W_all = ca.DM(np.kron(np.eye(Nc + 1), ocp.wheel_matrix))
    U_bar_all = ca.vertcat(*U_bar)
    wheels_bar = ca.mtimes(W_all, U_bar_all)
    lower, upper = -limit - wheels_bar, limit - wheels_bar
    du_free = ca.vertcat(*du_all)
    du_qp, slack, ok = bounded_step((H + H.T) / 2, g, W_all, lower, upper, du_free, limit, qp_iterations,
                                    ocp.keepout, ca.vertcat(*keepout_N) if n_o else None,
                                    ca.vertcat(*keepout_o) if n_o else None, Np)
    du_list = [du_qp[nu * j : nu * (j + 1)] for j in range(Nc + 1)]
    dz_all, dz = [dz0], dz0
    for j in range(Np):
        dz, _ = step_from(dz, j, du_list[j] if j <= Nc else None)
        dz_all.append(dz)
    feedback_qp = ca.Function("rti_feedback_qp", inputs, [updated(dz_all, du_list), ca.densify(ok),
                                                          ca.densify(slack)], names, ["w", "ok", "slack"])
    return linearise, feedback, feedback_qp, blocks.size
