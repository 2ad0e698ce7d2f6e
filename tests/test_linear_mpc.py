import dataclasses
import math

import numpy as np
import pytest
from scipy.optimize import least_squares

from nmpc_khepera import thesis
from nmpc_khepera.controllers import make_controller
from nmpc_khepera.controllers.linear_mpc import difference_matrix, hold_matrix
from nmpc_khepera.loop import run
from nmpc_khepera.metrics import tracking_errors
from nmpc_khepera.model import wrap_angle
from nmpc_khepera.problem import Horizon, apply_overrides, load_problem
from oracles import increment_matrices, mpc_gain, prediction_matrices, solve_condensed

RNG = np.random.default_rng(7)


def random_ltv(Np, n=3, m=2):
    A = np.eye(n) + 0.1 * RNG.standard_normal((Np, n, n))
    B = RNG.standard_normal((Np, n, m))
    return A, B


def test_hold_matrix_repeats_last_input():
    T = hold_matrix(Np=4, Nc=1, m=2)
    u_hat = np.array([1.0, 2.0, 3.0, 4.0])
    np.testing.assert_array_equal(T @ u_hat, [1, 2, 3, 4, 3, 4, 3, 4])


def test_prediction_matrices_match_step_by_step_simulation():
    Np, Nc = 6, 3
    A, B = random_ltv(Np)
    x0 = RNG.standard_normal(3)
    u_hat = RNG.standard_normal(2 * (Nc + 1))
    Z, F_full = prediction_matrices(A, B)
    predicted = Z @ x0 + F_full @ hold_matrix(Np, Nc) @ u_hat
    x, simulated = x0, []
    for j in range(Np):
        u = u_hat[2 * min(j, Nc) : 2 * min(j, Nc) + 2]
        x = A[j] @ x + B[j] @ u
        simulated.append(x)
    np.testing.assert_allclose(predicted, np.concatenate(simulated), rtol=1e-12, atol=1e-12)


def _j_residual(F, error, Q, Lambda, R=None, u_prev=None):
    """J as a sum of squares, for a generic least-squares optimiser."""

    def residual(u_hat):
        parts = [np.sqrt(Q) * (error - F @ u_hat), np.sqrt(Lambda) * u_hat]
        if R is not None:
            increments = u_hat - np.concatenate([u_prev, u_hat[:-2]])
            parts.append(np.sqrt(R) * increments)
        return np.concatenate(parts)

    return residual


@pytest.mark.parametrize(("Np", "Nc"), [(2, 1), (6, 5), (10, 1), (10, 9)])
def test_closed_form_gain_is_the_minimiser_of_j1(Np, Nc):
    A, B = random_ltv(Np)
    F = prediction_matrices(A, B)[1] @ hold_matrix(Np, Nc)
    Q = RNG.uniform(0.5, 5, 3 * Np)
    Lambda = RNG.uniform(0.1, 2, 2 * (Nc + 1))
    error = RNG.standard_normal(3 * Np)  # r − Z x(k)
    u_closed = mpc_gain(F, Q, Lambda) @ error
    found = least_squares(_j_residual(F, error, Q, Lambda), np.zeros(2 * (Nc + 1)),
                          jac="3-point", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    np.testing.assert_allclose(u_closed, found.x, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(solve_condensed(F, error, Q, Lambda), u_closed, rtol=1e-10)


def test_increment_weight_solution_is_the_minimiser():
    Np, Nc = 8, 4
    A, B = random_ltv(Np)
    F = prediction_matrices(A, B)[1] @ hold_matrix(Np, Nc)
    Q, Lambda, R = (RNG.uniform(0.5, 5, size) for size in (3 * Np, 2 * (Nc + 1), 2 * (Nc + 1)))
    error, u_prev = RNG.standard_normal(3 * Np), RNG.standard_normal(2)
    u_closed = solve_condensed(F, error, Q, Lambda, R, u_prev)
    found = least_squares(_j_residual(F, error, Q, Lambda, R, u_prev), np.zeros(2 * (Nc + 1)),
                          jac="3-point", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    np.testing.assert_allclose(u_closed, found.x, rtol=1e-8, atol=1e-10)
    D = difference_matrix(Nc)
    np.testing.assert_array_equal(D @ np.arange(4.0, 14.0), [4, 5] + [2] * 8)


def test_one_step_horizon_equals_hand_formula():
    # Np = 1, Nc = 0: u = (BᵀQB + Λ)⁻¹ BᵀQ (r − x) with B = B(θ_ref(k)), eq. 8c.
    problem = apply_overrides(load_problem("sine"), ["horizon.Np=1", "horizon.Nc=0"])
    controller = make_controller("lmpc-thetaref")
    controller.reset(problem)
    x = np.array([0.01, -0.02, 0.5])
    command = controller.step(0.0, x, problem.reference)
    h = problem.dt
    theta_ref = problem.reference.pose(0.0)[0, 2]
    B = np.array([[h * np.cos(theta_ref), 0], [h * np.sin(theta_ref), 0], [0, h]])
    r = problem.reference.pose(h)[0]
    Q, Lam = np.diag(problem.weights.Q), np.diag(problem.weights.Lambda)
    e = r - x
    e[2] = wrap_angle(e[2])
    expected = np.linalg.solve(B.T @ Q @ B + Lam, B.T @ Q @ e)
    np.testing.assert_allclose([command.v, command.omega], expected, rtol=1e-9)


def test_heading_error_is_wrapped():
    problem = load_problem("circle")
    controller = make_controller("lmpc-thetaref")
    x = np.array([0.2, 0.0, 1.4])
    commands = []
    for turns in (0, 1, -3):
        controller.reset(problem)
        c = controller.step(0.0, x + [0, 0, 2 * np.pi * turns], problem.reference)
        commands.append((c.v, c.omega))
    np.testing.assert_allclose(commands[1], commands[0], rtol=1e-9)
    np.testing.assert_allclose(commands[2], commands[0], rtol=1e-9)


def test_thesis_fig_20_21_lateral_error_freezes_on_x_axis():
    """Table 5 (Np=10, Nc=9, Q=1e4 converted), start (60 mm, 40 mm, π/4)."""
    problem = load_problem("x_axis")
    assert problem.horizon == Horizon(10, 9)
    assert problem.weights.Q == thesis.q_case("C", 10)
    assert problem.x0 == pytest.approx((0.06, 0.04, np.pi / 4))
    trajectory, _ = run(problem, "lmpc-thetaref")
    errors = tracking_errors(trajectory)
    after = trajectory.t >= 0.1 - 1e-12
    assert np.max(np.abs(errors["x"][after])) < 1e-4
    assert np.max(np.abs(errors["theta"][after])) < 1e-3
    last = trajectory.t >= trajectory.t[-1] - 5.0
    lateral = errors["lateral"][last]
    assert 0.005 < abs(lateral.mean()) < 0.030
    assert np.ptp(lateral) < 1e-4
    assert np.all(np.isfinite(trajectory.v)) and np.all(np.isfinite(trajectory.omega))


def test_thesis_6_2_longer_horizons_track_the_sine_better():
    base = load_problem("sine")
    rms = []
    for Np, Nc in [(2, 1), (6, 5), (10, 9)]:
        problem = dataclasses.replace(base, horizon=Horizon(Np, Nc))
        trajectory, _ = run(problem, "lmpc-thetaref")
        rms.append(np.sqrt(np.mean(tracking_errors(trajectory)["position"] ** 2)))
    assert rms[0] > rms[1] > rms[2]


def test_unconverted_weights_fail_as_design_says():
    # docs/design.md §10.3: unconverted, Q = I barely moves the robot and case E diverges (the loop stops it).
    converted, _ = run(load_problem("x_axis"), "lmpc-thetaref")
    slack, _ = run(apply_overrides(load_problem("x_axis"), ["weights.Q=1,1,1", "weights.Lambda=1,1"]), "lmpc-thetaref")
    final = [tracking_errors(t)["position"][-1] for t in (converted, slack)]
    assert final[1] > 10 * final[0]
    case_e, _ = run(apply_overrides(load_problem("sine"), ["weights.Q=50,1000,10", "weights.Lambda=1,1"]),
                    "lmpc-thetaref")
    assert np.any(case_e.status == "diverged") and np.max(tracking_errors(case_e)["position"]) > 0.2
    case_e_si, _ = run(apply_overrides(load_problem("sine"), ["weights.Q=" + ",".join(
        f"{q:g}" for q in thesis.q_case("E", 6))]), "lmpc-thetaref")
    assert np.max(tracking_errors(case_e_si)["position"]) < 0.1


# --------------------------------------------------------------------------
# The rest of the family: Δu form, corrections, measured θ with the generator
# --------------------------------------------------------------------------


def test_increment_matrices_match_simulation():
    Np, Nc = 7, 3
    A, B = random_ltv(Np)
    _, F_full = prediction_matrices(A, B)
    M, F_increment = increment_matrices(F_full, Nc)
    u_prev, du = RNG.standard_normal(2), RNG.standard_normal(2 * (Nc + 1))
    x, predicted = np.zeros(3), []
    u = u_prev.copy()
    for j in range(Np):
        if j <= Nc:
            u = u + du[2 * j : 2 * j + 2]
        x = A[j] @ x + B[j] @ u
        predicted.append(x)
    np.testing.assert_allclose(M @ u_prev + F_increment @ du, np.concatenate(predicted), atol=1e-12)


def test_increment_form_equals_absolute_form_with_increment_weight():
    # App. C.2's Δu law is J1 with Λ = 0 and Λ moved onto the increments (second formulation).
    base = load_problem("sine")
    du_problem = apply_overrides(base, ["weights.Lambda=2,3e-6"])
    abs_problem = apply_overrides(base, ["weights.Lambda=0,0", "weights.R=2,3e-6"])
    du, absolute = make_controller("lmpc-du"), make_controller("lmpc-thetaref")
    du.reset(du_problem)
    absolute.reset(abs_problem)
    for k, x in enumerate([np.array(base.x0), np.array([0.02, 0.01, 0.6]), np.array([0.03, 0.02, 0.7])]):
        a = du.step(0.01 * k, x, base.reference)
        b = absolute.step(0.01 * k, x, base.reference)
        np.testing.assert_allclose([a.v, a.omega], [b.v, b.omega], rtol=1e-7, atol=1e-10)


def _steady_errors(problem, name, **params):
    trajectory, _ = run(dataclasses.replace(problem, controller=params), name)
    errors = tracking_errors(trajectory)
    last = trajectory.t >= trajectory.t[-1] - 2.0
    return float(np.mean(np.abs(errors["theta"][last]))), float(np.mean(errors["lateral"][last]))


def test_mismatch_steady_errors_and_the_offset_free_variant():
    problem = apply_overrides(load_problem("x_axis"), ["mismatch.omega_bias=0.2"])
    thetaref = _steady_errors(problem, "lmpc-thetaref")
    du = _steady_errors(problem, "lmpc-du")
    b3 = _steady_errors(problem, "lmpc-du", correction="model_error")
    offset_free = _steady_errors(problem, "lmpc-offset-free")
    # A proportional law leaves about one sample of bias, h·b = 2e-3 rad.
    assert thetaref[0] == pytest.approx(0.01 * 0.2, rel=0.05)
    # The thesis's Δu "integrator" does not remove it (its model has no bias).
    assert du[0] > 1e-4
    # App. B.3 shrinks it by orders of magnitude; the disturbance estimate removes it.
    assert b3[0] < du[0] / 100
    assert offset_free[0] < 1e-4 < thetaref[0]
    # The lateral offset is structural (B(θ_ref) cannot move y) for every variant.
    for result in (thetaref, du, b3, offset_free):
        assert abs(result[1]) > 5e-3


def test_disturbance_estimate_converges_to_the_bias():
    problem = apply_overrides(load_problem("x_axis"), ["mismatch.omega_bias=0.2", "steps=300"])
    _, controller = run(problem, "lmpc-offset-free")
    np.testing.assert_allclose(controller.disturbance, [0.0, 0.2], atol=1e-6)


@pytest.mark.parametrize("case", list(thesis.INITIAL_STATES))
def test_thetameas_reaches_the_5_mm_ball_from_each_thesis_pose(case):
    problem = dataclasses.replace(load_problem("point_to_point"), x0=thesis.INITIAL_STATES[case])
    trajectory, _ = run(problem, "lmpc-thetameas")
    distance = np.hypot(trajectory.x - 0.45, trajectory.y - 0.45)
    inside = np.flatnonzero(distance < 0.005)
    assert inside.size, f"never reached the ball (closest {distance.min():.4f} m)"
    first = inside[0]
    # Once inside, the motors are stopped and the robot stays there.
    assert np.all(trajectory.status[first:] == "stopped")
    assert np.all(trajectory.v[first:] == 0) and np.all(trajectory.omega[first:] == 0)
    assert distance[-1] < 0.005


def test_thetameas_drives_backwards_to_a_target_behind():
    problem = dataclasses.replace(load_problem("point_to_point"), x0=(0.7, 0.7, math.pi / 4))
    trajectory, _ = run(problem, "lmpc-thetameas")
    moving = trajectory.status == "ok"
    assert np.all(trajectory.v[moving] <= 1e-12) and np.min(trajectory.v) < -0.01
    assert np.hypot(trajectory.x[-1] - 0.45, trajectory.y[-1] - 0.45) < 0.005


def test_thesis_6_1_heavier_q_converges_faster_on_the_sine():
    errors = {}
    for case in ("A", "C"):
        q = ",".join(f"{v:.17g}" for v in thesis.q_case(case, 6))
        trajectory, _ = run(apply_overrides(load_problem("sine"), ["weights.Q=" + q, "steps=20"]), "lmpc-thetaref")
        e = tracking_errors(trajectory)
        along = np.cos(trajectory.theta_ref) * e["x"] + np.sin(trajectory.theta_ref) * e["y"]
        errors[case] = (e["position"][1], abs(along[1]))
    assert errors["C"][0] < errors["A"][0]
    assert errors["C"][1] < errors["A"][1] / 100
