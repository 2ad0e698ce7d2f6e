"""The obstacle problems (the waypoint course, the sine with a post) and the obstacles experiment."""

import itertools

import numpy as np
import pytest

from nmpc_khepera.api import simulate
from nmpc_khepera.controllers import CONSTRAINED
from nmpc_khepera.problem import load_problem
from nmpc_khepera.sweep import EXPERIMENTS, validate
from nmpc_khepera.world import BODY_RADIUS_M


def reference_path(problem, count=4001):
    """The reference's positions over the whole run, densely sampled."""
    return problem.reference.sample(np.linspace(0.0, problem.duration, count))


def test_the_waypoint_course_is_a_course_in_an_arena_with_two_posts_on_its_path():
    problem = load_problem("waypoint_course")
    course = problem.reference
    assert course.kind == "waypoints" and 5 <= len(course.points) <= 7 and course.speed == 0.05
    xs, ys = zip(*course.points)
    assert np.ptp(xs) == pytest.approx(0.6) and np.ptp(ys) == pytest.approx(0.4)
    # It starts on the first point along the first tangent, and has time to stop on the last one.
    sample = reference_path(problem)
    assert problem.x0 == pytest.approx((*course.points[0], sample.theta[0]))
    assert problem.duration >= course.duration + 2.0 and sample.v[-1] == 0.0
    # At least 6 cm between the path and every wall.
    arena = problem.arena
    walls = np.min([sample.x - arena.x_min, arena.x_max - sample.x, sample.y - arena.y_min, arena.y_max - sample.y])
    assert walls >= 0.06
    # Two posts of 15 to 20 mm that the path drives into: without the keep-out constraints the body would hit both.
    assert len(problem.obstacles) == 2
    for post in problem.obstacles:
        assert 0.015 <= post.radius <= 0.02
        gap = np.hypot(sample.x - post.x, sample.y - post.y) - post.radius - BODY_RADIUS_M
        assert gap.min() < -0.03, post  # the path passes well within the body radius of the post
        assert arena.clearance(post.x, post.y) > post.radius + 2 * BODY_RADIUS_M + 0.01  # room to go round


def test_the_sine_with_a_post_is_the_thesis_sine_with_a_post_on_its_path_at_5_s():
    problem, thesis = load_problem("sine_obstacle"), load_problem("sine")
    assert problem.reference == thesis.reference and problem.x0 == thesis.x0
    (post,) = problem.obstacles
    assert post.radius == 0.015
    at_5s = problem.reference.sample(5.0)
    sample = reference_path(problem)
    distance = np.hypot(sample.x - post.x, sample.y - post.y)
    assert distance.min() <= 0.005 and abs(sample.t[np.argmin(distance)] - 5.0) < 0.2
    assert np.hypot(at_5s.x[0] - post.x, at_5s.y[0] - post.y) <= 0.005
    # Half the run is left after the post to rejoin the path.
    assert problem.duration >= 2 * (5.0 + 2.0)


def test_the_obstacles_experiment_covers_its_declared_grid():
    import importlib.util

    spec = importlib.util.spec_from_file_location("obstacles", EXPERIMENTS.files()["obstacles"])
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert set(module.CONTROLLERS) == set(CONSTRAINED)
    runs = module.EXPERIMENT.runs
    expected = {(c, p, pose, plant, s) for c, p, (pose, _), (plant, _, _), s in itertools.product(
        module.CONTROLLERS, module.PROBLEMS, module.START_POSES, module.PLANTS, module.SEEDS)
        if plant != "ideal" or s == module.SEEDS[0]}  # the ideal plant is deterministic: one seed
    got = {(r.controller, r.problem, r.group.split(", ")[1].split(" / ")[0], r.group.split(" / ")[1], r.seed)
           for r in runs}
    assert got == expected and len(runs) == len(expected) == 4 * 2 * 3 * (1 + 3)
    # Every start is clear of every post (by more than the keep-out margin) and inside the arena.
    problems = {name: load_problem(name) for name in module.PROBLEMS}
    for run in runs:
        problem = problems[run.problem]
        x, y, _ = run.changes["x0"]
        assert all(post.clearance(x, y) > 0.01 for post in problem.obstacles), run
        assert problem.arena is None or problem.arena.contains(x, y, BODY_RADIUS_M)
    twin = [r for r in runs if r.changes["dt"] == 0.12]
    assert twin and all(r.changes["steps"] * 0.12 == pytest.approx(problems[r.problem].duration, abs=0.06)
                        for r in twin)
    # The demo's grid is a part of it, and every run of it applies (no controller refuses the obstacles).
    reduced = module.REDUCED.runs
    assert {(r.label, r.group) for r in reduced} <= {(r.label, r.group) for r in runs}
    assert all(reason is None for _, reason in validate(module.REDUCED))


def test_nmpc_rti_keeps_clear_of_the_first_post_of_the_course():
    # 7 s: past the first post (the path meets it at about 5.8 s).
    result = simulate(load_problem("waypoint_course"), "nmpc-rti", settings={"steps": 70})
    metrics = result.metrics
    assert metrics["min_clearance_m"] >= 0.0 and metrics["outcome"] != "collision"
    assert metrics["max_slack_m"] is not None
    x, y = result.trajectory.x, result.trajectory.y
    post = load_problem("waypoint_course").obstacles[0]
    assert np.hypot(x - post.x, y - post.y).min() >= post.radius + BODY_RADIUS_M  # it went round, not through
    assert x[-1] > post.x + post.radius  # and is past it


def test_the_nonlinear_mpcs_damp_turns_among_obstacles_only():
    from nmpc_khepera.controllers import OBSTACLE_INPUT_RATE_WEIGHT, POINT_INPUT_RATE_WEIGHT, configure

    course = load_problem("waypoint_course")
    assert configure(course, "nmpc-rti").weights.R == OBSTACLE_INPUT_RATE_WEIGHT
    assert OBSTACLE_INPUT_RATE_WEIGHT[1] > 0.0
    assert configure(course, "nmpc-rti", ["obstacles=none"]).weights.R == (0.0, 0.0)
    assert configure(course, "nmpc-dyn", ["weights.R=2,3"]).weights.R == (2.0, 3.0)  # the user's setting wins
    assert configure(load_problem("point_to_point"), "nmpc").weights.R == POINT_INPUT_RATE_WEIGHT
    assert configure(load_problem("sine"), "nmpc").weights.R == (0.0, 0.0)


@pytest.mark.parametrize("seed", [0, 1])
def test_nmpc_rti_goes_round_the_first_post_on_the_120_ms_twin(seed):
    # At the actuator's 1 m/s per wheel and without the rate weight on ω it spun in place by the post (|ω| up to
    # 38 rad/s), touched it and diverged by 6.6 s; 7.2 s is past the post (the path meets it at about 5.8 s).
    problem = load_problem("waypoint_course")
    post = problem.obstacles[0]
    result = simulate(problem, "nmpc-rti", plant="khepera", seed=seed, settings={"dt": 0.12, "steps": 60})
    metrics, trajectory = result.metrics, result.trajectory
    assert metrics["outcome"] == "tracking" and metrics["min_clearance_m"] >= 0.002
    assert np.abs(trajectory.omega).max() <= 2 * problem.limits.wheel_speed / problem.model.axle_length + 1e-9
    assert trajectory.x[-1] > post.x + post.radius  # past the post


def test_the_nmpc_grid_adapts_to_settings_given_as_text_as_to_typed_ones():
    from nmpc_khepera.controllers import configure

    typed = configure(load_problem("waypoint_course"), "nmpc-rti", {"dt": 0.12, "horizon.Np": 12})
    text = configure(load_problem("waypoint_course"), "nmpc-rti", {"dt": "0.12", "horizon.Np": "12"})
    assert text == typed and typed.horizon.dt == pytest.approx(0.12) and typed.horizon.Np == 12
