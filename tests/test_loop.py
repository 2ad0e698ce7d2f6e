import dataclasses

import numpy as np
import pytest

from nmpc_khepera.command import Command, SolveInfo, Status
from nmpc_khepera.controllers.base import Controller
from nmpc_khepera.loop import run, simulate
from nmpc_khepera.model import Discretisation, UnicycleModel
from nmpc_khepera.plant import IdealPlant
from nmpc_khepera.problem import load_problem


class Scripted(Controller):
    """Test double: returns the commands it is given, in order."""

    name = "scripted"
    summary = "test double"

    def __init__(self, commands):
        super().__init__()
        self.commands = commands

    def reset(self, problem):
        self.k = 0

    def step(self, t, x_hat, reference):
        v, w = self.commands[self.k]
        self.k += 1
        return Command(v, w, SolveInfo(Status.OK, 2, 1e-5))


def short_problem(steps=5):
    return dataclasses.replace(load_problem("sine"), steps=steps, x0=(0.0, 0.0, 0.3))


def test_rows_and_final_state_follow_the_plant():
    problem = short_problem()
    commands = [(0.05, 0.1 * k) for k in range(5)]
    trajectory = simulate(problem, Scripted(commands), IdealPlant())
    assert len(trajectory) == 6
    np.testing.assert_allclose(trajectory.t, 0.01 * np.arange(6))
    step = UnicycleModel().step(Discretisation.ARCS)
    x = np.array(problem.x0)
    for k, u in enumerate(commands):
        np.testing.assert_allclose(trajectory.pose[k], x, atol=1e-15)
        x = np.asarray(step(x, u, 0.01)).ravel()
    np.testing.assert_allclose(trajectory.pose[-1], x, atol=1e-15)
    assert list(trajectory.status) == ["ok"] * 5 + ["stopped"]
    assert trajectory.v[-1] == 0 and trajectory.omega[-1] == 0
    np.testing.assert_allclose(trajectory.iterations[:5], 2)
    np.testing.assert_allclose(trajectory.reference_pose, problem.reference.pose(trajectory.t))


def test_non_finite_command_is_never_applied(caplog):
    problem = short_problem(3)
    trajectory = simulate(problem, Scripted([(0.05, 0.0), (np.nan, 0.0), (0.05, 0.0)]), IdealPlant())
    assert trajectory.status[1] == "fallback"
    assert trajectory.v[1] == 0 and trajectory.omega[1] == 0
    np.testing.assert_allclose(trajectory.pose[2], trajectory.pose[1])  # the robot stood still
    assert "non-finite" in caplog.text


def test_wheel_speed_columns_follow_eq_9():
    trajectory, _ = run(short_problem(20), "lmpc-thetaref")
    v = (trajectory.v_left + trajectory.v_right) / 2
    w = (trajectory.v_right - trajectory.v_left) / 0.053
    np.testing.assert_allclose(v, trajectory.v, atol=1e-12)
    np.testing.assert_allclose(w, trajectory.omega, atol=1e-9)


def test_progress_callback_counts_samples():
    seen = []
    simulate(short_problem(4), Scripted([(0, 0)] * 4), IdealPlant(), progress=lambda k, n: seen.append((k, n)))
    assert seen == [(1, 4), (2, 4), (3, 4), (4, 4)]


def test_runs_are_deterministic():
    a, _ = run(short_problem(50), "lmpc-thetaref")
    b, _ = run(short_problem(50), "lmpc-thetaref")
    np.testing.assert_array_equal(a.pose, b.pose)
    with pytest.raises(Exception, match="valid: lmpc-thetaref"):
        run(short_problem(2), "nmpc-magic")
