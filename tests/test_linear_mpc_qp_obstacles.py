"""``lmpc-qp`` with obstacles: half-planes around the predicted path, soft, as QP data (issue 18)."""

import numpy as np
import pytest

from nmpc_khepera import codegen
from nmpc_khepera.controllers import make_controller
from nmpc_khepera.errors import ProblemError
from nmpc_khepera.loop import run
from nmpc_khepera.metrics import tracking_errors
from nmpc_khepera.problem import apply_overrides, load_problem

SINE = load_problem("sine")
MARGIN = 0.005  # m, controller.obstacle_margin's default


def post(t, side=1.0, offset=0.01, radius=0.02):
    """``obstacles=…`` of a post of ``radius`` m, ``offset`` m beside the sine at time ``t`` (left if side > 0)."""
    x, y, theta = SINE.reference.pose(np.array([t]))[0]
    cx, cy = x - side * offset * np.sin(theta), y + side * offset * np.cos(theta)
    return f"obstacles={cx:.6f},{cy:.6f},{radius}"


def closed_loop(controller, problem, steps):
    """Feedback, prepare and an exact unicycle step; per sample (v, ω, slack) and whether a half-plane was active."""
    x, rows, active = np.asarray(problem.x0, float), [], []
    controller.reset(problem)
    for k in range(steps):
        t = k * problem.dt
        command = controller.feedback(t, x, problem.reference)
        rows.append((command.v, command.omega, command.info.slack_m))
        active.append(bool(np.any(controller._lower[controller._planes_rows] > -1e29)))
        controller.prepare(t + problem.dt)
        v, omega = command.v, command.omega
        x = x + problem.dt * np.array([v * np.cos(x[2] + omega * problem.dt / 2),
                                       v * np.sin(x[2] + omega * problem.dt / 2), omega])
    return np.array(rows), np.array(active)


NEAR = apply_overrides(SINE, [post(2.5, -1.0), "steps=160"])  # reached, and blocking, from t ≈ 1.3 s


def test_compiled_and_python_agree_with_an_obstacle():
    python, active = closed_loop(make_controller("lmpc-qp"), NEAR, 160)
    compiled, _ = closed_loop(make_controller("lmpc-qp", {"compiled": True}), NEAR, 160)
    assert active.sum() > 100  # the half-planes were in the QP for most samples
    np.testing.assert_allclose(compiled, python, rtol=0, atol=1e-8)


def test_moving_an_obstacle_keeps_the_compiled_solver(monkeypatch, tmp_path):
    moved = apply_overrides(NEAR, [post(5.0, 1.0)])
    first, second = (make_controller("lmpc-qp").export(p) for p in (NEAR, moved))
    assert first.key == second.key
    # The generated workspace is set up on data no obstacle changes: the same code for both.
    a, b = first.sources(tmp_path / "a"), second.sources(tmp_path / "b")
    assert [p.read_bytes() for p in a.c_files] == [p.read_bytes() for p in b.c_files]
    builds = []
    original = codegen.compile_c
    monkeypatch.setattr(codegen, "compile_c", lambda *args, **kw: builds.append(args[1]) or original(*args, **kw))
    for problem in (NEAR, moved, NEAR):
        make_controller("lmpc-qp", {"compiled": True}).reset(problem)
    assert len(builds) <= 2  # the probe object and the library, at most once (the module may have built it)
    assert sum(1 for b in builds if str(b).endswith(".so")) <= 1
    # An obstacle more is another structure: another entry.
    assert make_controller("lmpc-qp").export(apply_overrides(NEAR, [post(2.5, -1.0) + ";0.5,0.5,0.02"])).key \
        != first.key


def test_more_obstacles_than_the_slots_are_refused_in_one_line():
    problem = apply_overrides(SINE, [post(5.0) + ";0.5,0.5,0.02", "steps=2"])
    with pytest.raises(ProblemError, match=r"^controller\.max_obstacles: the problem has 2 obstacles") as caught:
        make_controller("lmpc-qp", {"max_obstacles": 1}).reset(problem)
    assert "\n" not in str(caught.value)
    make_controller("lmpc-qp", {"max_obstacles": 3}).reset(problem)  # spare slots are fine


def test_far_obstacles_use_no_slack_and_give_the_input_without_them():
    """Rows out of the horizon's reach are loose: the QP is the one without obstacles, and no slack is reported."""
    steps = 300
    far = apply_overrides(SINE, ["obstacles=0.2,0.3,0.02;0.3,-0.3,0.03", f"steps={steps}"])
    with_rows, active = closed_loop(make_controller("lmpc-qp"), far, steps)
    without, _ = closed_loop(make_controller("lmpc-qp"), apply_overrides(far, ["obstacles=none"]), steps)
    assert not active.any() and np.all(with_rows[:, 2] == 0.0)
    # Not to 1e-8 (the issue's aim): OSQP stops at a tolerance relative to ‖q‖, which the slacks' price
    # enlarges, so the two QPs' solutions differ by ~1e-7 in v (and by up to 2e-3 rad/s in ω, the weakly weighted
    # direction, Λ_ω = 1e-6) and the closed loops drift apart by as much.
    np.testing.assert_allclose(with_rows[:, 0], without[:, 0], rtol=0, atol=1e-6)
    np.testing.assert_allclose(with_rows[:, 1], without[:, 1], rtol=0, atol=5e-3)


def test_a_post_beside_the_sine_is_never_touched_but_stops_the_robot():
    """The documented failure of the half-planes: a post 1 cm off the path (its keep-out covers the path) stops
    the robot at the margin; it never touches it, and never gets past it (the model has no lateral motion)."""
    problem = apply_overrides(SINE, [post(5.0)])
    trajectory, _ = run(problem, "lmpc-qp")
    (obstacle,) = problem.obstacles
    clearance = np.array([obstacle.clearance(x, y) for x, y in trajectory.pose[:, :2]])
    assert clearance.min() >= MARGIN - 1e-6  # ≥ 0, and the margin kept
    assert np.all(np.asarray(trajectory.slack) < 1e-6)
    stuck = trajectory.t > 5.0
    assert np.ptp(trajectory.x[stuck]) < 1e-4 and np.ptp(trajectory.y[stuck]) < 1e-4  # held in front of it
    assert tracking_errors(trajectory)["position"][-1] > 0.2  # and left behind by the reference
