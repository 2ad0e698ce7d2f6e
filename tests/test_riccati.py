"""The structured RTI's Riccati recursion against two other solutions of the same Gauss–Newton QP.

The condensed RTI (:func:`nmpc_khepera.controllers.rti.condensed_functions`) eliminates
the states; the sparse KKT system below keeps them all. Both are independent
formulations of the QP that the stage-wise recursion solves.
"""

import casadi as ca
import numpy as np
import pytest

from nmpc_khepera.controllers import configure
from nmpc_khepera.controllers.ocp import Integrator, ModelKind, TrackingOcp
from nmpc_khepera.controllers.riccati import structured_functions
from nmpc_khepera.controllers.rti import condensed_functions
from nmpc_khepera.problem import load_problem

CASES = [  # Np, Nc, model, input-increment weights R
    (6, 5, ModelKind.KINEMATIC, None),
    (12, 11, ModelKind.KINEMATIC, "0.1,0.1"),
    (12, 3, ModelKind.KINEMATIC, "0.1,0.1"),  # move blocking: held stages
    (8, 7, ModelKind.DYNAMIC, None),
    (8, 2, ModelKind.DYNAMIC, "0.2,0.1"),
]


def _case(Np, Nc, kind, R, seed=0):
    settings = [f"horizon.Np={Np}", f"horizon.Nc={Nc}", "limits.wheel_speed=0.05"] + ([f"weights.R={R}"] if R else [])
    problem = configure(load_problem("sine"), "nmpc-rti", settings)
    ocp = TrackingOcp.build(problem, Integrator.RK4, 1, 10.0, kind)
    rng = np.random.default_rng(seed)
    layout = ocp.layout
    w_bar = rng.normal(size=layout.n_w) * 0.05
    p = rng.normal(size=ocp.n_p) * 0.05
    x_hat = w_bar[layout.state_index(0)] + rng.normal(size=ocp.nx) * 0.01
    return problem, ocp, w_bar, p, x_hat


def _sparse_kkt_step(ocp, w_bar, p, x_hat):
    """The Gauss–Newton step from the full KKT system: min ½‖r + J δw‖² s.t. linearised equalities."""
    residual = ca.Function("r", [ocp.w, ocp.p], [ocp.residual])
    equalities = ca.Function("c", [ocp.w, ocp.p], [ocp.equalities])
    J = np.asarray(ca.Function("J", [ocp.w, ocp.p], [ca.jacobian(ocp.residual, ocp.w)])(w_bar, p))
    C = np.asarray(ca.Function("C", [ocp.w, ocp.p], [ca.jacobian(ocp.equalities, ocp.w)])(w_bar, p))
    p_hat = p.copy()
    p_hat[: ocp.nx] = x_hat
    r = np.asarray(residual(w_bar, p)).ravel()
    c = np.asarray(equalities(w_bar, p_hat)).ravel()
    n, m = len(w_bar), len(c)
    kkt = np.block([[J.T @ J, C.T], [C, np.zeros((m, m))]])
    solution = np.linalg.solve(kkt, -np.concatenate([J.T @ r, c]))
    return w_bar + solution[:n]


@pytest.mark.parametrize("Np, Nc, kind, R", CASES)
def test_the_riccati_step_is_the_sparse_kkt_step(Np, Nc, kind, R):
    problem, ocp, w_bar, p, x_hat = _case(Np, Nc, kind, R)
    linearise, feedback, _, _ = structured_functions(problem, ocp, 10.0, 4)
    w = np.asarray(feedback(linearise(w_bar, p), w_bar, x_hat)[0]).ravel()
    np.testing.assert_allclose(w, _sparse_kkt_step(ocp, w_bar, p, x_hat), atol=1e-9)


@pytest.mark.parametrize("Np, Nc, kind, R", CASES)
def test_structured_and_condensed_give_the_same_free_and_bounded_steps(Np, Nc, kind, R):
    problem, ocp, w_bar, p, x_hat = _case(Np, Nc, kind, R)
    structured = structured_functions(problem, ocp, 10.0, 4)
    condensed = condensed_functions(ocp, 4)
    data_s, data_c = structured[0](w_bar, p), condensed[0](w_bar, p)
    w_s, violated_s = structured[1](data_s, w_bar, x_hat)
    w_c, violated_c = condensed[1](data_c, w_bar, x_hat)
    np.testing.assert_allclose(np.asarray(w_s), np.asarray(w_c), atol=1e-10)
    assert bool(violated_s) == bool(violated_c)
    qp_s, ok_s, _ = structured[2](data_s, w_bar, x_hat)
    qp_c, ok_c, _ = condensed[2](data_c, w_bar, x_hat)
    assert bool(ok_s) and bool(ok_c)
    np.testing.assert_allclose(np.asarray(qp_s), np.asarray(qp_c), atol=1e-8)


def test_the_bounded_step_holds_the_bounds_where_the_free_step_breaks_them():
    problem, ocp, w_bar, p, x_hat = _case(12, 11, ModelKind.KINEMATIC, "0.1,0.1", seed=3)
    linearise, feedback, feedback_qp, _ = structured_functions(problem, ocp, 10.0, 4)
    data = linearise(w_bar, p)
    layout, W = ocp.layout, ocp.wheel_matrix

    def wheels(w):
        w = np.asarray(w).ravel()
        return np.array([W @ w[layout.input_index(j)] for j in range(layout.Nc + 1)])

    free, violated = feedback(data, w_bar, x_hat)
    assert bool(violated) and np.abs(wheels(free)).max() > ocp.wheel_limit
    bounded, ok, slack = feedback_qp(data, w_bar, x_hat)
    assert bool(ok)
    assert np.abs(wheels(bounded)).max() <= ocp.wheel_limit * (1 + 1e-9)
    assert np.isclose(np.abs(wheels(bounded)).max(), ocp.wheel_limit)  # a bound is active, exactly
