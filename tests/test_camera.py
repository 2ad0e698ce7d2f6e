import numpy as np

from nmpc_khepera.estimation.camera import CameraModel, SyntheticCamera


def test_projection_is_the_pinhole_model_when_straight_and_undistorted():
    model = CameraModel(distortion=(0, 0, 0, 0, 0), tilt_deg=0.0)
    points = np.array([[0.30, 0.20, 0.0], [0.10, 0.40, 0.03]])
    f, cx, cy = model.focal, (model.width - 1) / 2, (model.height - 1) / 2
    depth = model.height_m - points[:, 2]
    expected = np.column_stack([cx + f * (points[:, 0] - 0.25) / depth, cy - f * (points[:, 1] - 0.25) / depth])
    np.testing.assert_allclose(model.project(points), expected, atol=1e-9)
    np.testing.assert_allclose(model.position, [0.25, 0.25, 1.0], atol=1e-12)


def test_frames_are_seeded_uint8_and_show_the_robot():
    a = SyntheticCamera(seed=3).render((0.25, 0.25, 0.0))
    b = SyntheticCamera(seed=3).render((0.25, 0.25, 0.0))
    assert a.dtype == np.uint8 and a.shape == (480, 640)
    np.testing.assert_array_equal(a, b)
    centre = CameraModel().project([[0.25, 0.25, 0.03]])[0]
    assert a[int(centre[1]), int(centre[0])] > 150  # white plate (between the dots)
    assert np.median(a) < 40  # black floor
    big = SyntheticCamera(model=CameraModel(width=1280, height=960)).render((0.25, 0.25, 1.0))
    assert big.shape == (960, 1280)
