"""The declared interfaces: plants and controllers conform, capabilities are attributes, step = feedback + prepare."""

import numpy as np
import pytest

from nmpc_khepera import interfaces
from nmpc_khepera.controllers import CONTROLLERS, configure, make_controller
from nmpc_khepera.plant import IdealPlant, KheperaTwin
from nmpc_khepera.problem import load_problem


def test_plants_conform_and_declare_their_camera():
    ideal, twin = IdealPlant(), KheperaTwin()
    assert isinstance(ideal, interfaces.Plant) and isinstance(twin, interfaces.Plant)
    assert isinstance(twin, interfaces.MeasuringPlant) and not isinstance(ideal, interfaces.MeasuringPlant)
    assert (IdealPlant.measures, KheperaTwin.measures) == (False, True)
    assert twin.camera_sigmas == (twin.settings.camera_sigma_m, twin.settings.camera_sigma_rad)


@pytest.mark.parametrize("name", list(CONTROLLERS))
def test_every_controller_conforms(name):
    controller = make_controller(name)
    assert isinstance(controller, interfaces.Controller)
    assert controller.continuous is name.startswith("ebcuf")  # the EBCUF's observer runs in continuous time
    assert isinstance(controller, interfaces.Exporting) == (name in ("lmpc-qp", "nmpc", "nmpc-rti", "nmpc-dyn"))


def test_continuity_is_declared():
    assert make_controller("ebcuf-a", {"time_base": "sampled"}).continuous is False


def test_frame_sources_conform(tmp_path):
    import cv2

    from nmpc_khepera.estimation.camera import SyntheticCamera
    from nmpc_khepera.estimation.frames import CaptureFrames, SyntheticFrames
    from nmpc_khepera.sensing import RenderedFrames

    video = tmp_path / "v.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    for _ in range(3):
        writer.write(np.zeros((48, 64, 3), np.uint8))
    writer.release()
    camera = SyntheticCamera()
    sources = (SyntheticFrames(lambda: np.zeros(3), camera, 10.0), CaptureFrames(str(video)),
               RenderedFrames(camera, lambda: np.zeros(3), lambda: 0.0))
    for source in sources:
        assert isinstance(source, interfaces.FrameSource), type(source).__name__
        source.close()
    assert not isinstance(object(), interfaces.FrameSource)


def _poses(problem, steps):
    """A trajectory to feed both controllers: the reference, disturbed."""
    rng = np.random.default_rng(1)
    return [problem.reference.pose(k * problem.dt)[0] + rng.normal(0, 0.01, 3) for k in range(steps)]


@pytest.mark.parametrize("name", ["nmpc-rti", "nmpc-dyn", "lmpc-du", "ebcuf-b"])
def test_step_is_feedback_then_prepare(name):
    problem = configure(load_problem("sine"), name, ["horizon.Np=5", "horizon.Nc=4"])
    stepped, split = make_controller(name), make_controller(name)
    stepped.reset(problem)
    split.reset(problem)
    for k, x in enumerate(_poses(problem, 8)):
        t = k * problem.dt
        a = stepped.step(t, x, problem.reference)
        b = split.feedback(t, x, problem.reference)
        split.prepare(t + problem.dt)
        assert (a.v, a.omega, a.info.status) == (b.v, b.omega, b.info.status)


def test_rti_feedback_does_no_preparation():
    problem = configure(load_problem("sine"), "nmpc-rti", ["horizon.Np=5", "horizon.Nc=4"])
    controller = make_controller("nmpc-rti")
    controller.reset(problem)
    calls: list[str] = []
    linearise, prepare_next = controller._linearise, controller._prepare_next
    controller._linearise = lambda *args: calls.append("first") or linearise(*args)
    controller._prepare_next = lambda *args: calls.append("next") or prepare_next(*args)
    poses = _poses(problem, 4)
    controller.feedback(0.0, poses[0], problem.reference)
    assert calls == ["first"]  # the first sample has nothing prepared: it prepares around the measurement
    for k in range(1, 4):
        controller.prepare(k * problem.dt)
        assert calls == ["first"] + ["next"] * k  # one generated call: shift, preview, linearise
        command = controller.feedback(k * problem.dt, poses[k], problem.reference)
        assert len(calls) == k + 1 and command.info.status.value == "ok"  # the feedback only multiplies
    assert len(controller.preparation_times) == 4


def test_rti_prepares_nothing_after_a_fallback():
    """An implausible estimate never reaches the law: the next feedback prepares around its own measurement."""
    problem = configure(load_problem("sine"), "nmpc-rti", ["horizon.Np=5", "horizon.Nc=4"])
    controller = make_controller("nmpc-rti")
    controller.reset(problem)
    x = np.asarray(problem.x0, dtype=float)
    controller.step(0.0, x, problem.reference)
    prepared = len(controller.preparation_times)
    assert controller.feedback(problem.dt, np.array([np.nan, 0, 0]), problem.reference).info.status.value == "fallback"
    controller.prepare(2 * problem.dt)
    assert len(controller.preparation_times) == prepared
