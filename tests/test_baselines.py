import numpy as np
import pytest

from nmpc_khepera.controllers import configure, make_controller
from nmpc_khepera.errors import ProblemError
from nmpc_khepera.loop import run
from nmpc_khepera.metrics import tracking_errors
from nmpc_khepera.problem import load_problem


@pytest.mark.parametrize("name", ["kanayama", "dfl"])
@pytest.mark.parametrize("problem_name", ["circle", "figure_eight"])
def test_baselines_track_with_sub_millimetre_tail_error(name, problem_name):
    trajectory, _ = run(configure(load_problem(problem_name), name), name)
    position = tracking_errors(trajectory)["position"]
    tail = trajectory.t >= trajectory.t[-1] / 2
    assert np.sqrt(np.mean(position[tail] ** 2)) < 1e-3


def test_kanayama_law_by_hand():
    problem = load_problem("circle")
    controller = make_controller("kanayama", {"kx": 2.0, "ky": 50.0, "ktheta": 5.0})
    controller.reset(problem)
    s = problem.reference.sample(1.0)
    x = np.array([s.x[0] - 0.01, s.y[0] + 0.02, s.theta[0] + 0.1])
    command = controller.step(1.0, x, problem.reference)
    dx, dy = s.x[0] - x[0], s.y[0] - x[1]
    ex = np.cos(x[2]) * dx + np.sin(x[2]) * dy
    ey = -np.sin(x[2]) * dx + np.cos(x[2]) * dy
    assert command.v == pytest.approx(s.v[0] * np.cos(-0.1) + 2.0 * ex)
    assert command.omega == pytest.approx(s.omega[0] + s.v[0] * (50.0 * ey + 5.0 * np.sin(-0.1)))


def test_dfl_keeps_a_minimum_speed_and_validates():
    trajectory, _ = run(configure(load_problem("point_to_point"), "dfl", ["steps=100"]), "dfl")
    assert np.all(np.isfinite(trajectory.omega)) and np.min(trajectory.v[:-1]) >= 0.005
    with pytest.raises(ProblemError, match="controller.wn"):
        make_controller("dfl", {"wn": -1.0})
