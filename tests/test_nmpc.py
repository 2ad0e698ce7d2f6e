import dataclasses

import casadi as ca
import numpy as np
import pytest

from nmpc_khepera.controllers import configure, make_controller
from nmpc_khepera.loop import run
from nmpc_khepera.metrics import tracking_errors
from nmpc_khepera.problem import load_problem


def lateral_after(name, problem_name="x_axis", extra=()):
    problem = configure(load_problem(problem_name), name, extra)
    trajectory, _ = run(problem, name)
    return tracking_errors(trajectory), trajectory


@pytest.mark.parametrize("name", ["nmpc", "nmpc-rti"])
def test_nonlinear_mpc_removes_the_lateral_offset_the_linear_mpc_keeps(name):
    errors, trajectory = lateral_after(name)
    last = trajectory.t >= trajectory.t[-1] - 1.0
    assert np.max(np.abs(errors["lateral"][last])) < 1e-4
    linear, _ = lateral_after("lmpc-thetaref")
    assert abs(linear["lateral"][-1]) > 5e-3


def test_default_grid_is_a_two_second_lookahead():
    problem = configure(load_problem("x_axis"), "nmpc")
    assert (problem.horizon.Np, problem.horizon.dt) == (20, 0.1)
    slow = configure(load_problem("point_to_point"), "nmpc")  # Ts = 120 ms: the step follows the loop
    assert slow.horizon.dt == 0.12 and slow.horizon.Np * slow.horizon.dt >= 2.0
    user = configure(load_problem("x_axis"), "nmpc", ["horizon.Np=7"])  # the user wins, Nc follows
    assert (user.horizon.Np, user.horizon.Nc) == (7, 6)


def test_solvers_agree_on_the_first_input():
    problem = configure(load_problem("sine"), "nmpc", ["horizon.Np=8", "horizon.Nc=7"])
    x = np.array([0.05, 0.03, 0.6])
    inputs = {}
    for solver in ("ipopt", "sqp-qrqp", "sqp-osqp"):
        controller = make_controller("nmpc", {"solver": solver})
        controller.reset(problem)
        command = controller.step(0.0, x, problem.reference)
        assert command.info.status.value == "ok"
        inputs[solver] = np.array([command.v, command.omega])
    np.testing.assert_allclose(inputs["sqp-qrqp"], inputs["ipopt"], atol=1e-6)
    np.testing.assert_allclose(inputs["sqp-osqp"], inputs["ipopt"], atol=1e-5)


def _cost(controller, x):
    """The OCP's cost at the controller's plan, with the parameters it solved for at t = 0 from x."""
    ocp = controller.ocp
    poses, inputs = controller.preview(0.0, controller.problem.reference)
    J = ca.Function("J", [ocp.w, ocp.p], [ocp.cost])
    w = ocp.layout.join(controller.plan.X, controller.plan.U)
    return float(J(w, ocp.parameters(x, poses, inputs, controller.problem.u0)))


def test_fatrop_and_ipopt_agree_from_random_states():
    """Cold solves from 20 poses about the reference (heading error < π/2): same first input wherever same cost.

    Measured (CasADi 3.8.2): 6 of these 20 land in different local minima, fatrop's the costlier each time, all
    with a heading error above 1.4 rad (which way to turn); below 1.2 rad the two always agree.
    """
    problem = configure(load_problem("sine"), "nmpc", ["horizon.Np=10"])
    rng = np.random.default_rng(16)
    start = problem.reference.sample(0.0).pose[0]
    agree, different = 0, []
    for _ in range(20):
        x = start + np.array([*rng.uniform(-0.1, 0.1, 2), rng.uniform(-0.99, 0.99) * np.pi / 2])
        first, cost = {}, {}
        for solver in ("ipopt", "fatrop"):
            controller = make_controller("nmpc", {"solver": solver})
            controller.reset(problem)
            command = controller.step(0.0, x, problem.reference)
            assert command.info.status.value == "ok", (solver, x)
            first[solver] = controller.plan.U[0]
            cost[solver] = _cost(controller, x)
        if abs(cost["fatrop"] - cost["ipopt"]) <= 1e-8 * abs(cost["ipopt"]):
            np.testing.assert_allclose(first["fatrop"], first["ipopt"], atol=1e-6)
            agree += 1
        else:
            different.append(abs(x[2] - start[2]))
    print(f"fatrop vs ipopt from 20 random states: {agree} agree, {len(different)} in different local minima "
          f"(heading errors {np.round(different, 2).tolist()} rad)")
    assert agree >= 12 and all(error > 1.2 for error in different)


def test_fatrop_follows_ipopt_in_closed_loop():
    inputs = {}
    for solver in ("ipopt", "fatrop"):
        problem = configure(load_problem("sine"), "nmpc", [f"controller.solver={solver}", "steps=40"])
        trajectory, _ = run(problem, "nmpc")
        assert np.all(trajectory.status[:-1] == "ok")
        inputs[solver] = np.column_stack([trajectory.v, trajectory.omega])
    np.testing.assert_allclose(inputs["fatrop"], inputs["ipopt"], atol=1e-5)


def test_fatrop_refuses_move_blocking_and_compiling_in_one_line():
    from nmpc_khepera.errors import ProblemError

    blocked = configure(load_problem("sine"), "nmpc", ["horizon.Np=10", "horizon.Nc=4"])
    with pytest.raises(ProblemError, match=r"controller.solver: fatrop needs horizon.Nc = horizon.Np − 1 .*"
                                           r"got Nc=4 Np=10; valid: horizon.Nc=9 or controller.solver=ipopt") as info:
        make_controller("nmpc", {"solver": "fatrop"}).reset(blocked)
    assert "\n" not in str(info.value)
    problem = configure(load_problem("sine"), "nmpc", ["horizon.Np=10"])
    with pytest.raises(ProblemError, match="controller.compiled: .* not controller.solver=fatrop; "
                                           "valid: controller.solver=sqp-qrqp") as info:
        make_controller("nmpc", {"solver": "fatrop", "compiled": True}).reset(problem)
    assert "\n" not in str(info.value)


def test_ipopt_through_the_fast_call_equals_a_plain_nlpsol_call():
    """Two steps (a cold start, then the warm start): the plan is what nlpsol gives with dictionary arguments."""
    from nmpc_khepera.controllers.nmpc import NlpSolver, _solver_options

    problem = configure(load_problem("sine"), "nmpc", ["horizon.Np=10"])
    controller = make_controller("nmpc")
    controller.reset(problem)
    ocp = controller.ocp
    plugin, options = _solver_options(NlpSolver.IPOPT, {})
    plain = ca.nlpsol("plain", plugin, {"x": ocp.w, "p": ocp.p, "f": ocp.cost, "g": ocp.constraints}, options)
    lbg, ubg = ocp.bounds
    x, u_prev, lam_g = np.array([0.05, 0.03, 0.6]), np.asarray(problem.u0, float), np.zeros(len(lbg))
    for t in (0.0, 0.03):
        poses = problem.reference.sample(t + 0.1 * np.arange(11)).pose
        sample = problem.reference.sample(t + 0.1 * np.arange(10))
        inputs = np.column_stack([sample.v, sample.omega])
        X0, U0 = controller.initial_guess(t, x, poses, inputs)
        result = plain(x0=ocp.layout.join(X0, U0), p=ocp.parameters(x, poses, inputs, u_prev), lbg=lbg, ubg=ubg,
                       lam_g0=lam_g)
        assert plain.stats()["success"]
        command = controller.step(t, x, problem.reference)
        X, U = ocp.layout.split(np.asarray(result["x"]).ravel())
        np.testing.assert_allclose(controller.plan.X, X, atol=1e-10)
        np.testing.assert_allclose(controller.plan.U, U, atol=1e-10)
        assert command.info.iterations == plain.stats()["iter_count"]
        u_prev, lam_g = U[0], np.asarray(result["lam_g"]).ravel()


@pytest.mark.parametrize("model", ["kinematic", "dynamic"])
def test_fatrop_and_ipopt_agree_on_both_models(model):
    problem = configure(load_problem("figure_eight"), "nmpc", ["horizon.Np=8"])
    x = np.array([0.02, -0.03, 0.9])
    first = {}
    for solver in ("ipopt", "fatrop"):
        controller = make_controller("nmpc", {"solver": solver, "model": model})
        controller.reset(problem)
        assert controller.step(0.0, x, problem.reference).info.status.value == "ok"
        first[solver] = controller.plan.U[0]
    np.testing.assert_allclose(first["fatrop"], first["ipopt"], atol=1e-6)


def test_rti_tracks_the_sine_within_5_percent_of_nmpc():
    rms = {}
    for name in ("nmpc", "nmpc-rti"):
        errors, _ = lateral_after(name, "sine")
        rms[name] = np.sqrt(np.mean(errors["position"] ** 2))
    assert rms["nmpc-rti"] <= 1.05 * rms["nmpc"]


@pytest.mark.parametrize("name", ["nmpc", "nmpc-rti"])
@pytest.mark.parametrize("x0", ["x0=-0.04,0.06,3.93", "x0=0.3,-0.2,-2"])
def test_wheel_bounds_hold_from_demanding_initial_poses(name, x0):
    problem = configure(load_problem("sine"), name, ["limits.wheel_speed=0.1", x0, "steps=400"])
    trajectory, _ = run(problem, name)
    wheels = np.maximum(np.abs(trajectory.v_left), np.abs(trajectory.v_right))
    assert wheels.max() <= 0.1 * (1 + 1e-12)
    assert wheels.max() > 0.099  # the bound was active
    assert np.all(trajectory.status[:-1] == "ok")


def test_iteration_limit_without_a_plan_stops_the_robot():
    problem = configure(load_problem("sine"), "nmpc", ["solver.ipopt.max_iter=0", "steps=20"])
    trajectory, _ = run(problem, "nmpc")
    assert set(trajectory.status[:-1]) == {"fallback"}
    assert np.all(trajectory.v == 0) and np.all(trajectory.omega == 0)


def test_iteration_limit_with_a_plan_applies_the_shifted_plan():
    problem = configure(load_problem("sine"), "nmpc")
    controller = make_controller("nmpc")
    controller.reset(problem)
    x = np.array(problem.x0)
    controller.step(0.0, x, problem.reference)
    limited = make_controller("nmpc")
    limited.reset(configure(load_problem("sine"), "nmpc", ["solver.ipopt.max_iter=0"]))
    controller._solver, controller._call = limited._solver, limited._call  # inject the failing solver
    for k, t in enumerate((0.01, 0.05, 0.12, 0.25)):
        command = controller.step(t, x, problem.reference)
        assert command.info.status.value == "max_iter"
        expected = controller.plan.U[int(np.floor(t / 0.1 + 1e-9))]
        np.testing.assert_allclose([command.v, command.omega], expected)


@pytest.mark.parametrize("bad", [np.nan, 1e300])
@pytest.mark.parametrize("name", ["nmpc", "nmpc-rti"])
def test_a_bad_measurement_uses_the_plan_then_stops(name, bad):
    problem = configure(load_problem("sine"), name)
    controller = make_controller(name)
    controller.reset(problem)
    x = np.array(problem.x0)
    assert controller.step(0.0, x, problem.reference).info.status.value == "ok"
    planned = controller.plan.input_at(0.01)
    command = controller.step(0.01, np.array([0.0, bad, 0.0]), problem.reference)
    assert command.info.status.value == "fallback"
    np.testing.assert_allclose([command.v, command.omega], planned)
    # Past the end of the plan there is nothing left to apply: stop.
    late = controller.step(100.0, np.array([np.nan, 0.0, 0.0]), problem.reference)
    assert (late.v, late.omega) == (0.0, 0.0)
    fresh = make_controller(name)
    fresh.reset(problem)
    none = fresh.step(0.0, np.array([np.nan, 0.0, 0.0]), problem.reference)
    assert (none.v, none.omega) == (0.0, 0.0)


def test_unknown_solver_option_is_one_clear_error():
    from nmpc_khepera.errors import ProblemError

    problem = configure(load_problem("sine"), "nmpc", ["solver.warp=3"])
    with pytest.raises(ProblemError, match="solver: ipopt rejected"):
        make_controller("nmpc").reset(problem)
    problem = dataclasses.replace(problem, solver={})
    with pytest.raises(Exception, match="controller.solver"):
        make_controller("nmpc", {"solver": "magic"})


# ---- nmpc-dyn: the RTI on the dynamic model ------------------------------------------------------------------

LAG_100MS = [f"{who}.motors.{side}.time_constant_s=0.1" for who in ("twin", "model") for side in ("left", "right")]


def test_dynamic_ocp_model_matches_the_exact_motor_step():
    """Without dry friction the smooth model is the exact one: F of the OCP against truth_step."""
    from nmpc_khepera.controllers.ocp import Integrator, ModelKind, OcpModel
    from nmpc_khepera.model import SPEED_UNIT_M_S, DynamicModel

    problem = configure(load_problem("figure_eight"), "nmpc-dyn", ["dt=0.12", *LAG_100MS])
    model = OcpModel.build(problem, ModelKind.DYNAMIC, Integrator.RK4, 1)
    z, c = np.array([0.1, -0.05, 0.7, 0.05, 0.08]), np.array([0.12, -0.04])
    exact = DynamicModel(problem.model.motors, problem.model.axle_length)
    zz = z.copy()
    for _ in range(120):  # 0.12 s in 1 ms exact steps
        zz = np.asarray(exact.truth_step(zz, c / SPEED_UNIT_M_S, 0.001)[0], float).ravel()
    predicted = np.asarray(model.dynamics(z, c), float).ravel()
    np.testing.assert_allclose(predicted[3:], zz[3:], atol=1e-12)  # the lag is solved exactly
    np.testing.assert_allclose(predicted[:3], zz[:3], atol=1e-5)  # 20 ms arcs against 1 ms ones


def test_dynamic_input_reference_holds_the_reference_speeds_against_the_dead_zone():
    from nmpc_khepera.controllers.ocp import Integrator, ModelKind, OcpModel

    sticky = [f"model.motors.{side}.dead_zone_units=2" for side in ("left", "right")]
    problem = configure(load_problem("figure_eight"), "nmpc-dyn", sticky)
    model = OcpModel.build(problem, ModelKind.DYNAMIC, Integrator.RK4, 1)
    v, omega = 0.06, 0.8
    wheels = np.array([v - omega * problem.model.axle_length / 2, v + omega * problem.model.axle_length / 2])
    c = np.asarray(model.input_reference(np.array([v, omega])), float).ravel()
    z = np.array([0.0, 0.0, 0.0, *wheels])
    after = np.asarray(model.dynamics(z, c), float).ravel()
    np.testing.assert_allclose(after[3:], wheels, rtol=1e-6)  # the wheels stay at the reference speeds
    assert np.all(np.abs(c) > np.abs(wheels))  # the commands include the dead zone


@pytest.mark.parametrize("ts", ["0.12", "0.02"])
def test_nmpc_dyn_tracks_the_figure_eight_better_than_nmpc_rti_with_a_100_ms_lag(ts):
    rms, peak = {}, {}
    for name in ("nmpc-rti", "nmpc-dyn"):
        problem = configure(load_problem("figure_eight"), name,
                            ["plant=khepera", f"dt={ts}", f"steps={int(round(15 / float(ts)))}",
                             "reference.period=15", "x0=0,0,0.7853981633974483", *LAG_100MS])
        trajectory, _ = run(problem, name, seed=0)
        errors = np.hypot(trajectory.x - trajectory.x_ref, trajectory.y - trajectory.y_ref)
        rms[name] = np.sqrt(np.mean(errors**2))
        peak[name] = max(np.abs(trajectory.v_left).max(), np.abs(trajectory.v_right).max())
        assert np.all(trajectory.status[:-1] == "ok")
    assert rms["nmpc-dyn"] < 0.8 * rms["nmpc-rti"]
    assert all(p <= problem.limits.wheel_speed * (1 + 1e-12) for p in peak.values())  # |u| ≤ 127 units


def test_nmpc_dyn_respects_the_motor_bound_when_it_is_active():
    problem = configure(load_problem("sine"), "nmpc-dyn", ["plant=khepera", "dt=0.05", "limits.wheel_speed=0.12",
                                                           "x0=-0.04,0.06,3.93", "steps=200"])
    trajectory, _ = run(problem, "nmpc-dyn")
    wheels = np.maximum(np.abs(trajectory.v_left), np.abs(trajectory.v_right))
    assert wheels.max() <= 0.12 * (1 + 1e-12) and wheels.max() > 0.119
