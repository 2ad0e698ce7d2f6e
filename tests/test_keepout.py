"""Soft keep-out constraints of the nonlinear MPCs (``controllers/keepout.py``), checked against independent sums.

* the rows against plain distances, their slack map and their world parameters;
* the RTI's bounded step with keep-out rows against a sparse QP over all of (δw, s), solved by IPOPT;
* the structured and condensed RTI, IPOPT and fatrop, compiled and Python, against each other with an
  obstacle active;
* in closed loop: an obstacle on the sine is cleared and the path rejoined; far obstacles cost no slack.
"""

import math

import casadi as ca
import numpy as np
import pytest

from nmpc_khepera import codegen
from nmpc_khepera.controllers import checked_controller, configure, make_controller
from nmpc_khepera.controllers.keepout import ABSENT_AT_M, KeepOut
from nmpc_khepera.controllers.ocp import Integrator, ModelKind, TrackingOcp
from nmpc_khepera.controllers.riccati import structured_functions
from nmpc_khepera.controllers.rti import condensed_functions
from nmpc_khepera.errors import ProblemError
from nmpc_khepera.loop import closed_loop
from nmpc_khepera.plant import make_plant
from nmpc_khepera.problem import Obstacle, load_problem, with_settings
from nmpc_khepera.world import BODY_RADIUS_M, Arena

#: A post on the sine's path where it peaks (t = 2.5 s), 5 mm off it.
POST = Obstacle(0.125, 0.0846, 0.02)


def _clearance(trajectory, obstacle):
    return np.hypot(trajectory.x - obstacle.x, trajectory.y - obstacle.y) - obstacle.radius - BODY_RADIUS_M


# --------------------------------------------------------------------------
# The rows
# --------------------------------------------------------------------------

def test_rows_are_scaled_distances_and_walls_and_absent_slots_never_act():
    problem = with_settings(load_problem("sine"), {"obstacles": ((0.3, 0.1, 0.02),),
                                                   "arena": Arena(-0.2, 0.9, -0.4, 0.4)})
    keepout = KeepOut.for_problem(problem, 3, 0.005, 1.0, 1.0, 0.02)
    assert (keepout.slots, keepout.walls, keepout.slack_rows) == (3, True, 7)
    world = keepout.world_values(problem)
    rho = 0.02 + BODY_RADIUS_M + 0.005
    np.testing.assert_allclose(world[:3], (0.3, 0.1, rho))
    np.testing.assert_allclose(world[3:9], (ABSENT_AT_M, ABSENT_AT_M, 1.0) * 2)
    np.testing.assert_allclose(world[9:], (-0.2 + rho - 0.02, 0.9 - rho + 0.02, -0.4 + rho - 0.02, 0.4 - rho + 0.02))
    position = ca.SX.sym("q", 2)
    rows = ca.Function("h", [position], [keepout.constraint([position] * keepout.points, ca.DM(world))])
    rng = np.random.default_rng(0)
    for q in rng.uniform(-0.1, 0.5, size=(20, 2)):
        h = np.asarray(rows(q)).ravel()
        d = math.hypot(q[0] - 0.3, q[1] - 0.1)
        np.testing.assert_allclose(h[: keepout.points], (d**2 - rho**2) / (2 * rho), rtol=1e-12)
        assert np.all(h[keepout.points : 3 * keepout.points] > 1e5)  # the absent slots
        assert np.sign(h[0]) == np.sign(d - rho)  # the same set as d ≥ ρ
        walls = h[3 * keepout.points :]
        np.testing.assert_allclose(walls, (q[0] - world[9], world[10] - q[0], q[1] - world[11], world[12] - q[1]))
    # Each obstacle's instants share its slack; each wall has its own.
    E = keepout.expansion
    assert E.shape == (keepout.rows, 7) and np.all(E.sum(axis=1) == 1)
    assert list(E.sum(axis=0)) == [keepout.points] * 3 + [1] * 4


def test_instants_keep_the_robot_within_the_spacing_between_checks():
    problem = load_problem("sine")  # wheel limit 1.016 m/s
    for h, spacing in ((0.1, 0.02), (0.12, 0.02), (0.01, 0.02), (0.1, 0.5)):
        timed = with_settings(problem, {"horizon.dt": h, "obstacles": (POST,)})
        keepout = KeepOut.for_problem(timed, None, 0.005, 1.0, 1.0, spacing)
        assert timed.limits.wheel_speed * h / keepout.points <= spacing + 1e-12
        assert keepout.points == 1 or timed.limits.wheel_speed * h / (keepout.points - 1) > spacing
        assert keepout.instants(h)[-1] == pytest.approx(h)


def test_more_obstacles_than_slots_is_one_line():
    problem = with_settings(load_problem("sine"), {"obstacles": ((0.3, 0.1, 0.02), (0.5, 0.1, 0.02))})
    with pytest.raises(ProblemError, match=r"^controller\.max_obstacles: the problem has 2 obstacles, more than "
                                           r"controller\.max_obstacles = 1; valid: an integer ≥ 2$"):
        checked_controller(configure(problem, "nmpc-rti", ["controller.max_obstacles=1"]), "nmpc-rti")


# --------------------------------------------------------------------------
# The RTI's bounded step against a sparse QP
# --------------------------------------------------------------------------

def _keepout_case(Np, Nc, kind, seed=0):
    """A random guess near the origin, a post next to it and walls close by: keep-out rows active."""
    problem = configure(load_problem("sine"), "nmpc-rti", [f"horizon.Np={Np}", f"horizon.Nc={Nc}",
                                                            "weights.R=0.1,0.1"])
    problem = with_settings(problem, {"obstacles": ((0.03, 0.02, 0.01),), "x0": (-0.05, -0.05, 0.0),
                                      "arena": Arena(-0.1, 0.4, -0.09, 0.3)})
    keepout = KeepOut.for_problem(problem, 2, 0.0, 10.0, 100.0, 0.02)  # modest prices: a well-scaled QP
    ocp = TrackingOcp.build(problem, Integrator.RK4, 1, 10.0, kind, keepout=keepout)
    rng = np.random.default_rng(seed)
    layout = ocp.layout
    w_bar = rng.normal(size=layout.n_w) * 0.03
    p = rng.normal(size=ocp.n_p) * 0.03
    p[ocp.world_index] = keepout.world_values(problem)
    x_hat = w_bar[layout.state_index(0)] + rng.normal(size=ocp.nx) * 0.01
    return problem, ocp, w_bar, p, x_hat


def _sparse_qp_step(ocp, w_bar, p, x_hat):
    """The soft-constrained Gauss–Newton step over all of (δw, s), linearised from the NLP's own rows, by IPOPT."""
    layout, keepout, Np = ocp.layout, ocp.keepout, ocp.layout.Np
    rows = ca.vertcat(*[ocp.keepout_rows(ocp.w[layout.state_index(j)], ocp.w[layout.input_index(j)],
                                         ocp.p[ocp.world_index]) for j in range(Np)])

    def linear(expr, at, params):
        f = ca.Function("f", [ocp.w, ocp.p], [expr, ca.jacobian(expr, ocp.w)])
        value, jac = f(at, params)
        return np.asarray(value).ravel(), np.asarray(jac)

    p_hat = p.copy()
    p_hat[: ocp.nx] = x_hat
    r, J = linear(ocp.residual, w_bar, p)
    c, C = linear(ocp.equalities, w_bar, p_hat)
    h, Hh = linear(rows, w_bar, p)
    wheels, Wj = linear(ocp.wheels, w_bar, p)
    n, n_s = len(w_bar), Np * keepout.slack_rows
    dw, s = ca.SX.sym("dw", n), ca.SX.sym("s", n_s)
    E = np.kron(np.eye(Np), keepout.expansion)
    cost = 0.5 * ca.sumsqr(r + ca.mtimes(J, dw)) + keepout.slack_l1 / 2 * ca.sum1(s) + keepout.slack_l2 / 2 * ca.sumsqr(s)
    g = ca.vertcat(c + ca.mtimes(C, dw), wheels + ca.mtimes(Wj, dw), h + ca.mtimes(Hh, dw) + ca.mtimes(E, s))
    limit = ocp.wheel_limit
    lbg = np.concatenate([np.zeros(len(c)), -limit * np.ones(len(wheels)), np.zeros(len(h))])
    ubg = np.concatenate([np.zeros(len(c)), limit * np.ones(len(wheels)), np.full(len(h), np.inf)])
    solver = ca.nlpsol("qp", "ipopt", {"x": ca.vertcat(dw, s), "f": cost, "g": g},
                       {"ipopt.print_level": 0, "print_time": False, "ipopt.tol": 1e-12, "ipopt.sb": "yes"})
    solution = solver(x0=0, lbg=lbg, ubg=ubg, lbx=np.r_[-np.inf * np.ones(n), np.zeros(n_s)], ubx=np.inf)
    assert solver.stats()["success"]
    x = np.asarray(solution["x"]).ravel()
    return w_bar + x[:n], x[n:], h + Hh @ x[:n] + E @ x[n:]


@pytest.mark.parametrize("Np, Nc, kind", [(8, 7, ModelKind.KINEMATIC), (10, 3, ModelKind.KINEMATIC),
                                          (6, 5, ModelKind.DYNAMIC)])
def test_the_bounded_step_with_keepout_rows_is_the_sparse_qp_step(Np, Nc, kind):
    problem, ocp, w_bar, p, x_hat = _keepout_case(Np, Nc, kind)
    expected, slack, rows = _sparse_qp_step(ocp, w_bar, p, x_hat)
    assert slack.max() > 1e-4 and np.sum(rows < 1e-7) >= 2  # rows are active and slacks are used
    for functions in (structured_functions(problem, ocp, 10.0, 50), condensed_functions(ocp, 50)):
        data = functions[0](w_bar, p)
        _, violated = functions[1](data, w_bar, x_hat)
        assert bool(violated)
        w, ok, used = functions[2](data, w_bar, x_hat)
        assert bool(ok)
        np.testing.assert_allclose(np.asarray(w).ravel(), expected, atol=1e-6)
        assert float(used) == pytest.approx(slack.max(), abs=1e-7)


# --------------------------------------------------------------------------
# In closed loop
# --------------------------------------------------------------------------

def _sine(controller, extra=(), steps=1000, obstacles=(POST,)):
    problem = configure(load_problem("sine"), controller, [f"steps={steps}", *extra])
    return with_settings(problem, {"obstacles": obstacles})


@pytest.mark.parametrize("structure", ["riccati", "condensed"])
def test_nmpc_rti_clears_a_post_on_the_sine_and_rejoins_the_path(structure):
    problem = _sine("nmpc-rti")
    trajectory = closed_loop(problem, make_controller("nmpc-rti", {"structure": structure}), make_plant(problem))
    clearance = _clearance(trajectory, POST)
    assert clearance.min() >= 0.002  # the body never touches it (margin 5 mm)
    assert np.max(trajectory.slack) < 1e-6
    error = np.hypot(trajectory.x - trajectory.x_ref, trajectory.y - trajectory.y_ref)
    tail = trajectory.t > 6.0
    assert np.sqrt(np.mean(error[tail] ** 2)) <= 0.002
    # Without the post the path passes through it: the constraint acted.
    free = closed_loop(_sine("nmpc-rti", obstacles=()), make_controller("nmpc-rti"), make_plant(problem))
    assert _clearance(free, POST).min() < -0.02


def test_nmpc_rti_structured_and_condensed_agree_with_the_post_active():
    problem = _sine("nmpc-rti", steps=400)
    riccati = closed_loop(problem, make_controller("nmpc-rti", {"structure": "riccati"}), make_plant(problem))
    condensed = closed_loop(problem, make_controller("nmpc-rti", {"structure": "condensed"}), make_plant(problem))
    assert np.sum(_clearance(riccati, POST) < 0.006) > 10  # at the margin for a while: rows active
    np.testing.assert_allclose(np.column_stack([riccati.v, riccati.omega]),
                               np.column_stack([condensed.v, condensed.omega]), atol=1e-8)


def test_far_obstacles_and_walls_cost_no_slack_and_change_nothing():
    far = (Obstacle(0.5, -0.4, 0.02), Obstacle(-0.3, 0.3, 0.03))
    arena = {"arena": Arena(-1.0, 2.0, -1.0, 1.0)}
    problem = with_settings(_sine("nmpc-rti", steps=300, obstacles=far), arena)
    plain = _sine("nmpc-rti", steps=300, obstacles=())
    with_rows = closed_loop(problem, make_controller("nmpc-rti"), make_plant(problem))
    without = closed_loop(plain, make_controller("nmpc-rti"), make_plant(plain))
    assert np.all(with_rows.slack == 0.0)
    np.testing.assert_allclose(with_rows.pose, without.pose, atol=1e-12)


def test_nmpc_ipopt_and_fatrop_clear_the_post_and_agree():
    # A coarser loop (50 ms) keeps IPOPT's closed loop short; the post sits on the path at t = 2.5 s.
    extra = ["dt=0.05", "horizon.Np=15", "horizon.Nc=14", "horizon.dt=0.1"]
    problem = _sine("nmpc", extra, steps=100)
    ipopt = closed_loop(problem, make_controller("nmpc"), make_plant(problem))
    assert _clearance(ipopt, POST).min() >= 0.002
    assert np.all(ipopt.status[:-1] == "ok")
    fatrop = closed_loop(problem, make_controller("nmpc", {"solver": "fatrop"}), make_plant(problem))
    assert _clearance(fatrop, POST).min() >= 0.002
    assert np.all(fatrop.status[:-1] == "ok")
    # At fatrop's 1e-6 the weakly weighted ω (Λω = 1e-6) is loose, so the inputs differ, and the paths by up to
    # 9.4 mm in the saturated start (measured); they come together again by the end (0.09 mm).
    gap = np.hypot(*(fatrop.pose[:, :2] - ipopt.pose[:, :2]).T)
    assert gap.max() < 0.015 and gap[-1] < 5e-4


def test_compiled_and_python_rti_agree_and_a_moved_obstacle_needs_no_recompile():
    extra = ["horizon.Np=20", "horizon.Nc=19", "controller.max_obstacles=2"]
    problem = _sine("nmpc-rti", extra, steps=300)
    python = closed_loop(problem, make_controller("nmpc-rti", {"max_obstacles": 2}), make_plant(problem))
    compiled_controller = make_controller("nmpc-rti", {"max_obstacles": 2, "compiled": True})
    compiled = closed_loop(problem, compiled_controller, make_plant(problem))
    assert np.sum(_clearance(python, POST) < 0.006) > 10  # the post is active
    np.testing.assert_allclose(np.column_stack([compiled.v, compiled.omega]),
                               np.column_stack([python.v, python.omega]), atol=1e-8)
    # Moved, and a second post added: the same cache entry, not rebuilt, and a different path.
    moved = with_settings(problem, {"obstacles": (Obstacle(0.13, 0.07, 0.02), Obstacle(0.3, -0.06, 0.015))})
    key = compiled_controller.export(problem).key
    assert compiled_controller.export(moved).key == key
    entries = sorted(p.name for p in codegen.cache_root().iterdir())
    again = closed_loop(moved, make_controller("nmpc-rti", {"max_obstacles": 2, "compiled": True}), make_plant(moved))
    assert sorted(p.name for p in codegen.cache_root().iterdir()) == entries
    assert np.abs(again.y - compiled.y).max() > 0.005
    assert _clearance(again, moved.obstacles[0]).min() >= 0.002
