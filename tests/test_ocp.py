import casadi as ca
import numpy as np
import pytest

from nmpc_khepera.controllers import configure
from nmpc_khepera.controllers.ocp import Integrator, OcpLayout, TrackingOcp
from nmpc_khepera.model import Discretisation, UnicycleModel
from nmpc_khepera.problem import load_problem


def small_ocp(integrator=Integrator.RK4, extra=()):
    problem = configure(load_problem("sine"), "nmpc", ["horizon.Np=4", "horizon.Nc=2", *extra])
    return problem, TrackingOcp.build(problem, integrator, 1, 10.0)


def test_layout_split_join_round_trip_and_held_inputs():
    layout = OcpLayout(Np=4, Nc=2)
    assert layout.n_w == 3 * 5 + 2 * 3
    w = np.arange(layout.n_w, dtype=float)
    X, U = layout.split(w)
    assert X.shape == (5, 3) and U.shape == (4, 2)
    np.testing.assert_array_equal(U[3], U[2])  # held after Nc
    np.testing.assert_array_equal(layout.join(X, U), w)


def test_cost_equals_hand_computed_residuals():
    problem, ocp = small_ocp(extra=["weights.R=0.3,0.2"])
    rng = np.random.default_rng(4)
    w = rng.standard_normal(ocp.layout.n_w) * 0.1
    refs = rng.standard_normal((5, 3)) * 0.1
    u_refs = rng.standard_normal((4, 2)) * 0.1
    u_prev = np.array([0.02, -0.1])
    p = ocp.parameters(w[:3], refs, u_refs, u_prev)
    cost = float(ca.Function("J", [ocp.w, ocp.p], [ocp.cost])(w, p))
    X, U = ocp.layout.split(w)
    Q, L, R = (np.asarray(v)[:n] for v, n in ((problem.weights.Q, 3), (problem.weights.Lambda, 2),
                                             (problem.weights.R, 2)))
    expected, previous = 0.0, u_prev
    for j in range(4):
        e = X[j] - refs[j]
        expected += Q[0] * e[0] ** 2 + Q[1] * e[1] ** 2 + 2 * Q[2] * (1 - np.cos(e[2]))
        expected += np.sum(L * (U[j] - u_refs[j]) ** 2)
        if j <= 2:
            expected += np.sum(R * (U[j] - previous) ** 2)
            previous = U[j]
    e = X[4] - refs[4]
    expected += 10.0 * (Q[0] * e[0] ** 2 + Q[1] * e[1] ** 2 + 2 * Q[2] * (1 - np.cos(e[2])))
    assert cost == pytest.approx(expected, rel=1e-12)


def test_heading_cost_is_continuous_across_pi():
    problem, ocp = small_ocp()
    J = ca.Function("J", [ocp.w, ocp.p], [ocp.cost])
    X = np.zeros((5, 3))
    U = np.zeros((4, 2))
    refs = np.zeros((5, 3))
    costs = []
    for heading in (np.pi - 1e-6, np.pi + 1e-6, -np.pi + 1e-6):
        X[:, 2] = heading
        costs.append(float(J(ocp.layout.join(X, U), ocp.parameters(X[0], refs, U, np.zeros(2)))))
    assert costs[0] == pytest.approx(costs[1], rel=1e-9) == pytest.approx(costs[2], rel=1e-9)


@pytest.mark.parametrize("integrator", list(Integrator))
def test_shooting_gaps_use_the_chosen_discretisation(integrator):
    problem, ocp = small_ocp(integrator)
    x, u = np.array([0.1, 0.2, 0.3]), np.array([0.2, 1.1])
    got = np.asarray(ocp.dynamics(x, u)).ravel()
    method = Discretisation.ARCS if integrator is Integrator.ARCS else Discretisation.RK4
    expected = np.asarray(UnicycleModel().step(method)(x, u, problem.prediction_dt)).ravel()
    np.testing.assert_allclose(got, expected, atol=1e-15)


def test_constraints_are_stage_ordered_with_wheel_bounds():
    problem, ocp = small_ocp()
    lower, upper = ocp.bounds
    assert ocp.constraints.shape[0] == 3 + 4 * 3 + 3 * 2
    assert np.all(upper[~ocp.is_equality] == problem.limits.wheel_speed)
    assert np.all(lower[ocp.is_equality] == 0) and np.all(upper[ocp.is_equality] == 0)


def test_constraints_are_laid_out_stage_by_stage_for_fatrop():
    """g = (X_0 − x̂, then per stage X_{j+1} − F(X_j, U_j) and the wheel rows B U_j for j ≤ Nc), by hand."""
    problem, ocp = small_ocp()
    rng = np.random.default_rng(7)
    w = rng.standard_normal(ocp.layout.n_w) * 0.2
    x_hat = rng.standard_normal(3) * 0.1
    p = ocp.parameters(x_hat, np.zeros((5, 3)), np.zeros((4, 2)), np.zeros(2))
    g = np.asarray(ca.Function("g", [ocp.w, ocp.p], [ocp.constraints])(w, p)).ravel()
    X, U = ocp.layout.split(w)
    step = UnicycleModel().step(Discretisation.RK4)
    expected, kinds = [X[0] - x_hat], [True] * 3
    for j in range(4):
        expected.append(X[j + 1] - np.asarray(step(X[j], U[j], problem.prediction_dt)).ravel())
        kinds += [True] * 3
        if j <= 2:
            expected.append(ocp.wheel_matrix @ U[j])
            kinds += [False] * 2
    np.testing.assert_allclose(g, np.concatenate(expected), atol=1e-14)
    np.testing.assert_array_equal(ocp.is_equality, kinds)
    # The RTI's gaps keep their sign: F(X_j, U_j) − X_{j+1}.
    gaps = np.asarray(ca.Function("e", [ocp.w, ocp.p], [ocp.equalities])(w, p)).ravel()[3:].reshape(4, 3)
    np.testing.assert_allclose(gaps, -np.array(expected[1::2]), atol=1e-14)
