"""Divergence is detected and stopped by the loop, never averaged (issue 17; docs/design.md §6.5)."""

import dataclasses
import logging

import numpy as np
import pytest

from nmpc_khepera.command import Command, SolveInfo, Status
from nmpc_khepera.controllers import make_controller
from nmpc_khepera.controllers.base import Controller
from nmpc_khepera.divergence import DIVERGED_FACTOR, DIVERGED_MARGIN_M, DivergenceWatch
from nmpc_khepera.loop import SimulatedSide, drive, sensing_for
from nmpc_khepera.metrics import Outcome
from nmpc_khepera.output import run_metrics
from nmpc_khepera.plant import IdealPlant, make_plant
from nmpc_khepera.problem import load_problem
from nmpc_khepera.references import make_reference
from nmpc_khepera.world import BODY_RADIUS_M, Arena


class MirroredTurnPlant(IdealPlant):
    """The ideal plant with the turn rate mirrored: it applies −ω. Any feedback on the heading runs away."""

    def apply(self, command, dt):
        return super().apply(Command(command.v, -command.omega, command.info), dt)


class Counting(Controller):
    """Wraps a controller and counts its feedback and prepare calls."""

    def __init__(self, inner):
        super().__init__()
        self.inner, self.name = inner, inner.name
        self.feedbacks = self.prepares = 0

    def reset(self, problem):
        self.inner.reset(problem)

    def feedback(self, t, x_hat, reference):
        self.feedbacks += 1
        return self.inner.feedback(t, x_hat, reference)

    def prepare(self, t_next):
        self.prepares += 1
        self.inner.prepare(t_next)


class Straight(Controller):
    """Test double: drives straight on at ``v``."""

    name = "straight"

    def __init__(self, v):
        super().__init__()
        self.v = v

    def reset(self, problem):
        pass

    def feedback(self, t, x_hat, reference):
        return Command(self.v, 0.0, SolveInfo(Status.OK, 1, 1e-6))


def drive_on(problem, controller, plant):
    return drive(problem, controller, SimulatedSide(plant, problem.dt), sensing_for(problem, plant))


def test_mirrored_turn_rate_is_stopped_and_the_rest_recorded_diverged(caplog):
    problem = dataclasses.replace(load_problem("sine"), steps=300)
    controller = Counting(make_controller("lmpc-thetaref", problem.controller))
    with caplog.at_level(logging.WARNING):
        trajectory, counts = drive_on(problem, controller, MirroredTurnPlant())
    assert counts.diverged_at_s is not None
    k0 = int(round(counts.diverged_at_s / problem.dt))
    assert 0 < k0 < problem.steps
    assert len(trajectory) == problem.steps + 1  # the run keeps its length
    assert list(trajectory.status[:k0]) == ["ok"] * k0
    assert list(trajectory.status[k0:]) == ["diverged"] * (problem.steps + 1 - k0)
    # the bound, by hand: 3 × the initial distance + 0.1 m; crossed at k0, not before
    distance = np.hypot(trajectory.x - trajectory.x_ref, trajectory.y - trajectory.y_ref)
    bound = 3 * distance[0] + 0.1
    assert DIVERGED_FACTOR == 3 and DIVERGED_MARGIN_M == 0.1
    assert distance[k0] > bound and np.all(distance[:k0] <= bound)
    # from k0 on the robot is stopped and stands still; the controller is no longer called
    assert np.all(trajectory.v[k0:] == 0) and np.all(trajectory.omega[k0:] == 0)
    assert np.all(trajectory.v_left_applied[k0:] == 0) and np.all(trajectory.v_right_applied[k0:] == 0)
    np.testing.assert_array_equal(trajectory.pose[k0:], np.repeat(trajectory.pose[k0:k0 + 1], 301 - k0, axis=0))
    assert controller.feedbacks == k0 and controller.prepares == k0
    assert sum("diverged" in r.getMessage() for r in caplog.records) == 1  # one warning line
    metrics = run_metrics(problem, "lmpc-thetaref", trajectory)
    assert metrics["outcome"] == Outcome.DIVERGED.value == "diverged"
    assert metrics["status_counts"] == {"ok": k0, "diverged": problem.steps + 1 - k0}
    # solve-time statistics cover only the samples the controller ran
    assert metrics["solve_time_max_s"] == pytest.approx(np.max(trajectory.solve_time_s[:k0]))


def test_normal_runs_are_never_flagged():
    problem = dataclasses.replace(load_problem("sine"), steps=300)
    trajectory, counts = drive_on(problem, make_controller("lmpc-thetaref", problem.controller), IdealPlant())
    assert counts.diverged_at_s is None
    assert "diverged" not in set(trajectory.status)
    assert run_metrics(problem, "lmpc-thetaref", trajectory)["outcome"] == "tracking"
    point = load_problem("ebcuf_origin")
    trajectory, counts = drive_on(point, make_controller("nmpc-rti", point.controller), IdealPlant())
    assert counts.diverged_at_s is None and "diverged" not in set(trajectory.status)
    metrics = run_metrics(point, "nmpc-rti", trajectory)
    assert metrics["outcome"] == "reached" and metrics["reached"] is True


def box_problem(plant="ideal", steps=150):
    """Start at the origin, target the origin, in a 0.2 m box: the body reaches the wall at x = 0.0725 m."""
    problem = load_problem("sine")
    return dataclasses.replace(problem, steps=steps, x0=(0.0, 0.0, 0.0), arena=Arena(-0.1, 0.1, -0.1, 0.1),
                               reference=make_reference("point", x=0.0, y=0.0, heading=0.0),
                               plant=type(problem.plant)(plant))


def test_leaving_the_arena_is_a_divergence(caplog):
    # The ideal plant knows no walls: driving on at 0.1 m/s (1 mm a sample) the body leaves the box
    # once x > 0.1 − 0.0275 = 0.0725 m, i.e. at k = 73, while the distance (0.073 m) is within 3·0 + 0.1 m.
    problem = box_problem()
    with caplog.at_level(logging.WARNING):
        trajectory, counts = drive_on(problem, Straight(0.1), IdealPlant())
    assert counts.diverged_at_s == pytest.approx(0.73)
    assert trajectory.status[72] == "ok" and set(trajectory.status[73:]) == {"diverged"}
    assert trajectory.x[73] > 0.1 - BODY_RADIUS_M > trajectory.x[72]
    assert "left the arena" in caplog.text
    assert run_metrics(problem, "straight", trajectory)["outcome"] == "diverged"  # diverged comes first


def test_the_twin_held_at_a_wall_is_a_collision_not_a_divergence():
    problem = box_problem("khepera", steps=150)
    trajectory, counts = drive_on(problem, Straight(0.1), make_plant(problem, 0))
    assert counts.diverged_at_s is None and "diverged" not in set(trajectory.status)
    assert np.max(trajectory.x) == pytest.approx(0.1 - BODY_RADIUS_M, abs=1e-12)  # held at the wall
    metrics = run_metrics(problem, "straight", trajectory)
    assert metrics["outcome"] == "collision" and metrics["reached"] is False


def test_watch_bound_latch_and_arena():
    problem = dataclasses.replace(load_problem("sine"), arena=None)
    watch = DivergenceWatch(problem)
    assert not watch.check(0.0, None, (0, 0, 0))  # nothing known yet: not checked, bound not fixed
    assert not watch.check(0.0, (np.nan, 0.0, 0.0), (0, 0, 0))
    assert watch.bound_m is None
    assert not watch.check(0.0, (0.03, 0.04, 0.0), (0, 0, 0))  # 0.05 m: bound 3·0.05 + 0.1 = 0.25 m
    assert watch.bound_m == pytest.approx(0.25)
    assert not watch.check(0.1, (1.25, 1.0, 0.0), (1.0, 1.0, 0.0))  # 0.25 m: on the bound, not beyond
    assert watch.check(0.2, (1.2501, 1.0, 0.0), (1.0, 1.0, 0.0))
    assert watch.diverged_at_s == pytest.approx(0.2)
    assert watch.check(0.3, (0.0, 0.0, 0.0), (0, 0, 0))  # it latches
    assert watch.diverged_at_s == pytest.approx(0.2)
    boxed = DivergenceWatch(box_problem())
    edge = 0.1 - BODY_RADIUS_M
    assert not boxed.check(0.0, (edge, 0.0, 0.0), (edge, 0.0, 0.0))  # touching the wall is inside
    assert not boxed.check(0.1, (0.0, -edge, 0.0), (0.0, 0.0, 0.0))
    assert boxed.check(0.2, (0.0, -edge - 1e-6, 0.0), (0.0, 0.0, 0.0))
    assert "left the arena" in boxed.reason
