import casadi as ca
import numpy as np
import pytest

from nmpc_khepera.controllers import make_controller
from nmpc_khepera.errors import ProblemError
from nmpc_khepera.loop import run
from nmpc_khepera.metrics import tracking_errors
from nmpc_khepera.model import UnicycleModel
from nmpc_khepera.problem import apply_overrides, load_problem

TIGHT: list[str] = []  # default OSQP settings: the pre-scaling lets polishing reach the exact solution
# Pose errors from the reference, (m, m, rad): near enough that the dead-beat-like closed form stays
# within the largest settable wheel limit, so that the QP's bounds are inactive.
OFFSETS = [np.array([0.006, 0.004, 0.2]), np.array([0.001, 0.0, 0.07]), np.array([0.0, -0.002, -0.03])]
INACTIVE = "limits.wheel_speed=10"  # m/s, the top of the setting's range


def poses(problem):
    """(t, x̂) with t = 0.01·k s and x̂ the reference pose at t plus the k-th offset."""
    return [(0.01 * k, problem.reference.pose(0.01 * k)[0] + offset) for k, offset in enumerate(OFFSETS)]


@pytest.mark.parametrize("heading", ["reference", "measured"])
@pytest.mark.parametrize("problem_name", ["sine", "circle"])
def test_inactive_bounds_give_the_closed_form_input(problem_name, heading):
    problem = apply_overrides(load_problem(problem_name), [INACTIVE, *TIGHT])
    qp = make_controller("lmpc-qp", {"heading": heading})
    closed = make_controller("lmpc-thetaref", {"heading": heading})
    qp.reset(problem)
    closed.reset(problem)
    for t, x in poses(problem):
        a, b = qp.step(t, x, problem.reference), closed.step(t, x, problem.reference)
        assert a.info.status.value == "ok"
        np.testing.assert_allclose([a.v, a.omega], [b.v, b.omega], rtol=1e-6, atol=1e-6)


def test_increment_weight_matches_closed_form():
    problem = apply_overrides(load_problem("sine"), [INACTIVE, "weights.R=3,1e-5", *TIGHT])
    qp, closed = make_controller("lmpc-qp"), make_controller("lmpc-thetaref")
    qp.reset(problem)
    closed.reset(problem)
    for t, x in poses(problem):
        a, b = qp.step(t, x, problem.reference), closed.step(t, x, problem.reference)
        np.testing.assert_allclose([a.v, a.omega], [b.v, b.omega], rtol=1e-6, atol=1e-6)


def test_tight_wheel_limit_is_never_exceeded_and_the_loop_converges():
    limit = 0.1
    problem = apply_overrides(load_problem("sine"), [f"limits.wheel_speed={limit}"])
    trajectory, _ = run(problem, "lmpc-qp")
    wheels = np.abs(np.column_stack([trajectory.v_left, trajectory.v_right]))
    assert wheels.max() <= limit * (1 + 1e-6)
    assert wheels.max() > 0.99 * limit  # the bound was active
    errors = tracking_errors(trajectory)
    assert np.all(np.isfinite(trajectory.pose))
    assert np.sqrt(np.mean(errors["position"][trajectory.t > 5] ** 2)) < 0.02
    assert abs(errors["theta"][-1]) < 0.01


def test_increment_bounds_are_respected():
    problem = apply_overrides(load_problem("sine"), ["controller.du_max_v=0.005", "controller.du_max_omega=0.5"])
    trajectory, _ = run(problem, "lmpc-qp")
    applied = np.column_stack([trajectory.v, trajectory.omega])[:-1]
    steps = np.abs(np.diff(np.vstack([[0.0, 0.0], applied]), axis=0))
    assert steps[:, 0].max() <= 0.005 * (1 + 1e-5) and steps[:, 1].max() <= 0.5 * (1 + 1e-5)


def test_infeasible_qp_stops_the_robot():
    # u(k−1) = 2 m/s, far above the 0.1 m/s wheel limit, with Δu ≤ 1 mm/s: no feasible input.
    problem = apply_overrides(load_problem("sine"), ["u0=2,0", "limits.wheel_speed=0.1",
                                                     "controller.du_max_v=0.001", "steps=3"])
    trajectory, _ = run(problem, "lmpc-qp")
    assert trajectory.status[0] == "fallback"
    assert trajectory.v[0] == 0 and trajectory.omega[0] == 0


def test_bad_settings_are_reported():
    with pytest.raises(ProblemError, match="OSQP rejected"):
        run(apply_overrides(load_problem("sine"), ["solver.warp_speed=9", "steps=2"]), "lmpc-qp")
    with pytest.raises(ProblemError, match="controller.form"):
        make_controller("lmpc-qp", {"form": "increment"})
    with pytest.raises(ProblemError, match="controller.du_max_v"):
        make_controller("lmpc-qp", {"du_max_v": -1.0})


# --- prepare-time refactorisation and the compiled solver (issue 16) -------------------------------------

BOUNDED = ["limits.wheel_speed=0.1", "steps=120"]  # the wheel bound is active for the first samples


def _unwrapped_targets(reference, t, h, Np, theta):
    """r(k+1) … r(k+Np), each heading moved by the wrapped difference from the last, from θ; and θ_ref(k+j)."""
    poses = np.array([reference.pose(t + h * j)[0] for j in range(Np + 1)])
    targets, previous_ref, previous = poses[1:].copy(), theta, theta
    for j in range(Np):
        previous = previous + np.angle(np.exp(1j * (poses[j + 1, 2] - previous_ref)))
        previous_ref = poses[j + 1, 2]
        targets[j, 2] = previous
    return targets, poses[:-1, 2]


def _independent_input(problem, t, x, u_prev):
    """u(k) of the bounded J1 (θ_ref, no correction) from numpy condensing and CasADi's active-set qrqp."""
    from nmpc_khepera.controllers.linear_mpc import difference_matrix, hold_matrix

    Np, Nc, h = problem.horizon.Np, problem.horizon.Nc, problem.prediction_dt
    targets, theta_ref = _unwrapped_targets(problem.reference, t, h, Np, x[2])
    # Euler unicycle at u = 0: A = I, B(θ) = h [[cos θ, 0], [sin θ, 0], [0, 1]] (thesis eq. 8).
    F_lower = np.zeros((3 * Np, 2 * Np))
    for j in range(Np):
        for i in range(j + 1):
            c, s = np.cos(theta_ref[i]), np.sin(theta_ref[i])
            F_lower[3 * j : 3 * j + 3, 2 * i : 2 * i + 2] = h * np.array([[c, 0], [s, 0], [0, 1]])
    F = F_lower @ hold_matrix(Np, Nc)
    Q = np.resize(np.asarray(problem.weights.Q, float), 3 * Np)
    Lambda = np.resize(np.asarray(problem.weights.Lambda, float), 2 * (Nc + 1))
    R = np.resize(np.asarray(problem.weights.R, float), 2 * (Nc + 1))
    D = difference_matrix(Nc)
    c_vec = np.concatenate([u_prev, np.zeros(2 * Nc)])
    H = F.T @ (Q[:, None] * F) + np.diag(Lambda) + D.T @ (R[:, None] * D)
    g = F.T @ (Q * (targets.ravel() - np.tile(x, Np))) + D.T @ (R * c_vec)
    S = 1 / np.sqrt(np.diag(H))  # the same QP in scaled variables, for qrqp's conditioning
    W = np.kron(np.eye(Nc + 1), UnicycleModel(problem.model.axle_length).wheel_matrix) * S
    qp = ca.conic("check", "qrqp", {"h": ca.Sparsity.dense(*H.shape), "a": ca.Sparsity.dense(*W.shape)},
                  {"print_iter": False, "print_header": False, "print_info": False})
    limit = problem.limits.wheel_speed
    solution = qp(h=S[:, None] * H * S, g=-S * g, a=W, lba=-limit, uba=limit)
    return np.asarray(solution["x"]).ravel()[:2] * S[:2]


def _closed_loop(controller, problem, steps):
    """Feedback, prepare, and an exact unicycle step; the commands (v, ω)."""
    x, commands = np.asarray(problem.x0, float), []
    controller.reset(problem)
    for k in range(steps):
        t = k * problem.dt
        command = controller.feedback(t, x, problem.reference)
        assert command.info.status.value == "ok"
        commands.append((command.v, command.omega))
        controller.prepare(t + problem.dt)
        v, omega = command.v, command.omega
        x = x + problem.dt * np.array([v * np.cos(x[2] + omega * problem.dt / 2),
                                       v * np.sin(x[2] + omega * problem.dt / 2), omega])
    return np.array(commands)


def test_prepared_qp_gives_the_independent_bounded_solution_in_closed_loop():
    problem = apply_overrides(load_problem("sine"), BOUNDED)
    controller = make_controller("lmpc-qp")
    commands = _closed_loop(controller, problem, 80)
    # The matrices were written in prepare: the feedback refactorised only on the first sample.
    assert controller.feedback_refactorisations == 1 and len(controller.preparation_times) == 80
    x, u_prev, expected = np.asarray(problem.x0, float), np.asarray(problem.u0, float), []
    for k, (v, omega) in enumerate(commands):
        t = k * problem.dt
        expected.append(_independent_input(problem, t, x, u_prev))
        u_prev = np.array([v, omega])
        x = x + problem.dt * np.array([v * np.cos(x[2] + omega * problem.dt / 2),
                                       v * np.sin(x[2] + omega * problem.dt / 2), omega])
    expected = np.array(expected)
    wheels = np.abs(commands @ UnicycleModel(problem.model.axle_length).wheel_matrix.T)
    assert (wheels.max(axis=1) > 0.1 * (1 - 1e-6)).sum() >= 3  # the bound was active for a while
    assert (wheels.max(axis=1) < 0.099).sum() >= 20  # and inactive for a while
    np.testing.assert_allclose(commands, expected, rtol=1e-6, atol=1e-6)


def test_measured_heading_refactorises_in_the_feedback_and_matches_the_closed_form():
    problem = apply_overrides(load_problem("sine"), [INACTIVE])
    qp = make_controller("lmpc-qp", {"heading": "measured"})
    closed = make_controller("lmpc-thetaref", {"heading": "measured"})
    a, b = _closed_loop(qp, problem, 30), _closed_loop(closed, problem, 30)
    assert qp.preparation_times == [] and qp.feedback_refactorisations == 30  # θ(k) differs every sample
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)


@pytest.fixture(scope="module")
def compiled_problem(tmp_path_factory):
    """The bounded problem, with its compiled solver built once into the tests' private cache."""
    with pytest.MonkeyPatch.context() as patch:  # the same folder as conftest's per-test cache
        patch.setenv("NMPC_KHEPERA_CACHE", str(tmp_path_factory.getbasetemp() / "cache"))
        problem = apply_overrides(load_problem("sine"), BOUNDED)
        make_controller("lmpc-qp", {"compiled": True}).reset(problem)
    return problem


def test_compiled_qp_equals_the_python_qp_in_closed_loop(compiled_problem):
    python = _closed_loop(make_controller("lmpc-qp"), compiled_problem, 120)
    compiled_controller = make_controller("lmpc-qp", {"compiled": True})
    compiled = _closed_loop(compiled_controller, compiled_problem, 120)
    assert compiled_controller.feedback_refactorisations == 1
    np.testing.assert_allclose(compiled, python, rtol=1e-6, atol=1e-6)


def test_two_compiled_controllers_keep_their_own_workspace(compiled_problem):
    """Each loads its own copy of the library: interleaved runs give the runs alone."""
    alone = _closed_loop(make_controller("lmpc-qp", {"compiled": True}), compiled_problem, 40)
    first, second = (make_controller("lmpc-qp", {"compiled": True}) for _ in range(2))
    first.reset(compiled_problem)
    second.reset(compiled_problem)
    reference, x = compiled_problem.reference, np.asarray(compiled_problem.x0, float)
    for k in range(40):
        t = k * compiled_problem.dt
        a = first.feedback(t, x, reference)
        second.feedback(t, x + [0.02, -0.01, 0.3], reference)  # another state, another warm start
        np.testing.assert_allclose([a.v, a.omega], alone[k], rtol=1e-9, atol=1e-12)
        first.prepare(t + compiled_problem.dt)
        second.prepare(t + compiled_problem.dt)
        x = x + compiled_problem.dt * np.array([a.v * np.cos(x[2] + a.omega * compiled_problem.dt / 2),
                                                a.v * np.sin(x[2] + a.omega * compiled_problem.dt / 2), a.omega])


def test_a_corrupted_compiled_solver_is_rebuilt(compiled_problem, caplog):
    from nmpc_khepera import codegen

    entry = codegen.cache_root() / make_controller("lmpc-qp").export(compiled_problem).key
    library = entry / "liblmpc_qp.so"
    library.write_bytes(library.read_bytes()[:1000])  # truncated: its hash no longer matches the manifest
    controller = make_controller("lmpc-qp", {"compiled": True})
    commands = _closed_loop(controller, compiled_problem, 20)
    assert any("rebuilding" in r.getMessage() for r in caplog.records), caplog.text
    assert library.stat().st_size > 1000
    np.testing.assert_allclose(commands, _closed_loop(make_controller("lmpc-qp"), compiled_problem, 20),
                               rtol=1e-6, atol=1e-6)
