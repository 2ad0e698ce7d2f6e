import math

import numpy as np
import pytest

from nmpc_khepera.errors import ProblemError
from nmpc_khepera.trajectory_generator import OnlineLinearTrajectory

GEN = OnlineLinearTrajectory()
TARGET = np.array([0.45, 0.45])


def test_stop_inside_the_5_mm_ball():
    assert GEN.plan(np.array([0.446, 0.45, 1.0]), TARGET, 0.12, 6).stop
    assert not GEN.plan(np.array([0.444, 0.45, 1.0]), TARGET, 0.12, 6).stop


def test_turns_on_the_spot_in_0_01_rad_steps_when_misaligned():
    pose = np.array([0.0, 0.45, 0.5])  # target straight ahead along +x: error −0.5 rad
    plan = GEN.plan(pose, TARGET, 0.12, 6)
    assert plan.turning and not plan.reverse
    np.testing.assert_allclose(plan.poses[:, :2], np.tile(pose[:2], (6, 1)))
    np.testing.assert_allclose(plan.poses[:, 2], 0.5 - 0.01 * np.arange(1, 7))


def test_equidistant_points_at_reference_speed_once_aligned():
    pose = np.array([0.0, 0.45, 0.1])  # within 0.15 rad of the bearing 0
    plan = GEN.plan(pose, TARGET, 0.12, 5)
    assert not plan.turning
    steps = np.diff(np.vstack([pose[:2], plan.poses[:, :2]]), axis=0)
    np.testing.assert_allclose(np.hypot(*steps.T), 0.05 * 0.12)
    np.testing.assert_allclose(plan.poses[:, 1], 0.45)
    np.testing.assert_allclose(plan.poses[:, 2], 0.0, atol=1e-15)


def test_points_never_pass_the_target():
    plan = GEN.plan(np.array([0.44, 0.45, 0.0]), TARGET, 0.12, 10)
    np.testing.assert_allclose(plan.poses[-1, :2], TARGET)


def test_reverses_when_the_target_is_behind():
    pose = np.array([0.6, 0.45, 0.05])  # target behind (bearing π)
    plan = GEN.plan(pose, TARGET, 0.12, 4)
    assert plan.reverse and not plan.turning
    # Heading kept near the robot's own (bearing + π), points move towards the target.
    np.testing.assert_allclose(plan.poses[:, 2], 0.0, atol=1e-12)
    assert np.all(np.diff(plan.poses[:, 0]) < 0)


def test_heading_targets_are_continuous_with_the_robot():
    pose = np.array([0.0, 0.0, 2 * math.pi + math.atan2(0.45, 0.45)])
    plan = GEN.plan(pose, TARGET, 0.12, 3)
    np.testing.assert_allclose(plan.poses[:, 2], pose[2])


def test_parameters_are_validated():
    with pytest.raises(ProblemError, match="controller.stop_radius"):
        OnlineLinearTrajectory(stop_radius=0)
