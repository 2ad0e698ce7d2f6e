"""The bounded QP of a real-time iteration step, shared by the condensed and the structured RTI.

Both factorisations condense, when they need it, onto the input deviations δU:

    min ½ δUᵀ H δU + gᵀ δU   s.t.   lower ≤ W δU ≤ upper          (the wheel bounds)

and, with keep-out rows (:mod:`.keepout`), their linearisation o + N δU ≥ 0
softened by slacks s ≥ 0 (one per obstacle slot and wall per stage, E maps
them onto the rows):

    + (ρ₁/2)·Σ s + ½ ρ₂ Σ s²        s.t.   o + N δU + E s ≥ 0,   s ≥ 0.

The prices are half the NLP's (ρ₁ Σ s + ρ₂ Σ s²) because the Gauss–Newton QP
is ½‖r‖² of the NLP's Σ r². The QP is solved by DAQP (dual active set), with
at most ``qp_iterations`` iterations per variable; a capped or failed solve is
reported as not ok, and the controller falls back on its shifted plan.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from .keepout import KeepOut

#: How far DAQP may leave a keep-out row violated, m (a µm: its primal tolerance, on rows in metres).
ROW_TOLERANCE_M = 1e-6


def bounded_step(H, g, W, lower, upper, du_free, limit: float, qp_iterations: int,
                 keepout: KeepOut | None = None, N=None, o=None, stages: int = 0):
    """The bounded QP's (δU, largest slack, ok).

    Parameters
    ----------
    H, g : casadi.MX
        The condensed Hessian (n_u × n_u) and gradient.
    W, lower, upper
        The wheel rows W δU and their bounds.
    du_free : casadi.MX
        The unconstrained step, DAQP's starting point.
    limit : float
        The wheel limit, m/s (the feasibility check's scale).
    qp_iterations : int
        Active-set iterations allowed per variable.
    keepout : KeepOut, optional
        The keep-out rows' structure and prices; with ``N`` (rows × n_u) and
        ``o`` (rows) their linearisation o + N δU ≥ 0 over ``stages`` stages.

    Returns
    -------
    du : casadi.MX
        The step.
    slack : casadi.MX
        The largest slack, m (0 without keep-out rows).
    ok : casadi.MX
        Finite, and within the wheel bounds to 1e-6·limit (and the keep-out rows to :data:`ROW_TOLERANCE_M`).
    """
    n_u = H.shape[0]
    soft = keepout if keepout is not None and keepout.rows > 0 else None
    if soft is not None:
        assert N is not None and o is not None, "keep-out rows need their linearisation"
        n_s = stages * soft.slack_rows
        E = ca.DM(np.kron(np.eye(stages), soft.expansion))
        H_qp = ca.vertcat(ca.horzcat(H, ca.MX(n_u, n_s)),
                          ca.horzcat(ca.MX(n_s, n_u), ca.MX(ca.DM.eye(n_s) * soft.slack_l2)))
        g_qp = ca.vertcat(g, ca.DM.ones(n_s) * (soft.slack_l1 / 2))
        A = ca.vertcat(ca.horzcat(ca.MX(W), ca.MX(W.shape[0], n_s)), ca.horzcat(N, ca.MX(E)))
        lba, uba = ca.vertcat(lower, -o), ca.vertcat(upper, ca.DM.inf(o.shape[0]))
        lbx = ca.vertcat(-ca.DM.inf(n_u), ca.DM.zeros(n_s))
        x0 = ca.vertcat(du_free, ca.DM.zeros(n_s))
    else:
        n_s = 0
        H_qp, g_qp, A, lba, uba, x0 = H, g, W, lower, upper, du_free
        lbx = -ca.DM.inf(n_u)
    n = n_u + n_s
    # DAQP (dual active set): qrqp returned "success" with bounds violated on these ill-conditioned QPs.
    # Its iterates are infeasible until it ends, so a capped solve fails the bound check: the plan's fallback.
    qp = ca.conic("rti_qp", "daqp", {"h": ca.Sparsity.dense(n_u, n_u) if soft is None else H_qp.sparsity(),
                                     "a": A.sparsity()},
                  {"error_on_fail": False, "daqp": {"iter_limit": qp_iterations * n}})
    solution = qp(h=H_qp, g=g_qp, a=A, lba=lba, uba=uba, lbx=lbx, ubx=ca.DM.inf(n), x0=x0)["x"]
    du, slack = solution[:n_u], solution[n_u:]
    total = ca.sum1(solution)
    finite = ca.logic_and(total == total, ca.fabs(total) < np.inf)
    wheels = ca.mtimes(W, du)
    excess = ca.mmax(ca.fmax(wheels - upper, lower - wheels))
    ok = ca.logic_and(finite, excess <= 1e-6 * limit)
    if soft is None:
        return du, ca.MX(0), ok
    rows = o + ca.mtimes(N, du) + ca.mtimes(E, slack)
    ok = ca.logic_and(ok, ca.mmin(rows) >= -ROW_TOLERANCE_M)
    return du, ca.mmax(slack), ok
