"""Obstacles in the synthetic camera: drawn in dark grey under the robot, never taken for it by a detector."""

import math

import numpy as np
import pytest

from nmpc_khepera.estimation.calibration import from_camera_model
from nmpc_khepera.estimation.camera import OBSTACLE_LEVEL, CameraModel, Marking, RobotLook, SyntheticCamera
from nmpc_khepera.estimation.detectors import DETECTORS, DetectorKind, Measurement, make_detector
from nmpc_khepera.model import wrap_angle
from nmpc_khepera.world import BODY_RADIUS_M, Obstacle

LOOKS = {DetectorKind.THESIS: Marking.DOTS, DetectorKind.BLOBS: Marking.DOTS, DetectorKind.ARUCO: Marking.ARUCO}


def test_every_registered_detector_has_a_look_here():
    assert set(LOOKS) == set(DETECTORS)


@pytest.mark.parametrize("radius", [0.02, 0.1])
@pytest.mark.parametrize("kind", list(DetectorKind), ids=lambda k: k.value)
def test_a_post_touching_the_robot_is_not_taken_for_it(kind, radius):
    look = RobotLook(marking=LOOKS[kind])
    errors, headings = [], []
    for index, theta in enumerate(np.linspace(-np.pi, np.pi, 8, endpoint=False)):
        pose = (0.25, 0.25, theta)
        side = theta + 1.0 + index  # the post on every side of the robot, touching its body
        post = Obstacle(0.25 + (BODY_RADIUS_M + radius) * math.cos(side),
                        0.25 + (BODY_RADIUS_M + radius) * math.sin(side), radius)
        camera = SyntheticCamera(robot=look, seed=index, obstacles=(post,))
        detector = make_detector(kind, from_camera_model(camera.model))
        frame = camera.render(pose)
        near = tuple(camera.model.project([[pose[0], pose[1], look.plate_height]])[0])
        for found in (detector.detect(frame), detector.detect(frame, near=near)):  # whole frame, tracking window
            assert isinstance(found, Measurement), found
            errors.append(math.hypot(found.x - pose[0], found.y - pose[1]))
            headings.append(abs(float(wrap_angle(found.theta - theta))))
    # The detectors' usual accuracy (tests/test_detectors.py): median ≤ 0.5 mm and 1°.
    assert np.median(errors) <= 0.5e-3 and max(errors) < 1e-3
    assert np.degrees(np.median(headings)) <= 1.0 and max(headings) < np.pi / 2


def test_the_post_is_visible_in_its_grey_under_the_robot():
    model = CameraModel()
    post = Obstacle(0.25 + BODY_RADIUS_M + 0.03, 0.25, 0.03)  # touching the robot on its right
    plain = SyntheticCamera(noise_sigma=0.0, seed=1).render((0.25, 0.25, 0.0))
    frame = SyntheticCamera(noise_sigma=0.0, seed=1, obstacles=(post,)).render((0.25, 0.25, 0.0))
    u, v = model.project([[post.x, post.y, 0.0]])[0]
    yy, xx = np.mgrid[0:model.height, 0:model.width]
    pixels_per_m = 800.0 / 1.0  # focal length over the camera's height: the floor's scale
    core = (xx - u) ** 2 + (yy - v) ** 2 <= (0.7 * post.radius * pixels_per_m) ** 2
    # Inside the post its grey (lit as the floor is), far from white; the floor around it is unchanged.
    assert np.all(np.abs(frame[core].astype(int) - OBSTACLE_LEVEL) <= 0.3 * OBSTACLE_LEVEL)
    assert np.median(plain[core]) < 25 and frame[core].max() < 100
    far = (xx - u) ** 2 + (yy - v) ** 2 >= (2.5 * post.radius * pixels_per_m) ** 2
    ru, rv = model.project([[0.25, 0.25, 0.03]])[0]
    robot = (xx - ru) ** 2 + (yy - rv) ** 2 <= (2 * BODY_RADIUS_M * pixels_per_m) ** 2  # the robot and its blur
    np.testing.assert_array_equal(frame[far & ~robot], plain[far & ~robot])
    # The robot is drawn over the post: its plate is as white where it touches as without the post.
    u, v = np.round(model.project([[0.25 + 0.8 * BODY_RADIUS_M, 0.25, 0.03]])[0]).astype(int)
    assert frame[v, u] == plain[v, u] > 150
