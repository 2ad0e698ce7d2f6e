"""The sensing chain, one object for simulated and real time: measurements → EKF (+ motor prediction) → x̂.

:class:`Sensing` is what both loops read the pose from (docs/design.md §3):

* a :class:`Measurements` stream gives time-stamped pose measurements: the
  twin's camera model (:class:`TwinCamera`), or frames from a camera device
  read by a detector (:class:`DetectedFrames`; the device is a synthetic
  renderer, an OpenCV camera or a video file, :mod:`~nmpc_khepera.estimation.frames`);
* the EKF takes its measurement noise from that stream, and fuses each
  measurement at its capture time, predicting over the latency with the
  wheel speeds actually sent (:class:`~nmpc_khepera.estimation.kalman.MotorPrediction`
  turns them into what the lagging wheels did);
* without a camera (the ideal plant) the controller sees the true pose.

Every time is on the loop's clock: simulated seconds, or ``time.monotonic``
in real time; the loop gives ``now`` and the streams stamp on the same clock.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Callable, Protocol

import cv2
import numpy as np

from .command import Command
from .estimation.calibration import Calibration, from_camera_model
from .estimation.camera import CameraModel, SyntheticCamera, camera_for
from .estimation.detectors import Detector, DetectorKind, Measurement, make_detector
from .estimation.frames import Frame, PassiveFrames, SyntheticFrames
from .estimation.kalman import Estimate, KalmanSettings, MotorPrediction, PoseEkf
from .interfaces import FrameSource, MeasuringPlant
from .model import Motors, UnicycleModel
from .problem import Problem

log = logging.getLogger(__name__)

#: The measurement noise assumed for a detector on camera frames, (m, rad): the synthetic camera's
#: detectors measure to about a millimetre and a degree (tests/test_detectors.py); a real set-up
#: should give its own (``DetectedFrames(sigmas=…)``).
DETECTOR_SIGMAS = (0.5e-3, 0.02)


#: A synthetic camera's default rate: two frames per sample (a frame is then at most half a sample old
#: when taken), and at most 200 frames/s.
FRAMES_PER_SAMPLE, MAX_DEFAULT_FPS = 2.0, 200.0


def default_fps(dt: float) -> float:
    """The synthetic camera's default frame rate for the sample time ``dt``, frames/s."""
    return min(FRAMES_PER_SAMPLE / dt, MAX_DEFAULT_FPS)


@dataclass(frozen=True)
class Observation:
    """One measurement taken by the loop.

    Attributes
    ----------
    pose : numpy.ndarray or None
        (x, y, θ), or None for a frame without the robot (or a dropped one).
    captured_at : float
        When the frame was captured, on the loop's clock, s.
    taken_at : float
        When the loop took it from its source, on the loop's clock, s.
    detect_time_s : float
        Wall time the detector took, s (0 without one).
    """

    pose: np.ndarray | None
    captured_at: float
    taken_at: float
    detect_time_s: float = 0.0


class Measurements(Protocol):
    """A stream of time-stamped pose measurements."""

    @property
    def sigmas(self) -> tuple[float, float]:
        """The measurements' noise, (position m, heading rad): the EKF's measurement noise."""
        ...

    @property
    def dropped(self) -> int:
        """Frames lost so far: dropped by the camera, or overwritten before the loop took them."""
        ...

    def take(self, now: float) -> Observation | None:
        """The newest measurement at ``now``; None when no new frame arrived since the last one."""
        ...

    def in_view(self, pose: np.ndarray) -> bool:
        """Whether the camera sees a robot at ``pose``."""
        ...


class TwinCamera:
    """The twin's camera model (noise, latency, drops): its measurement is stamped ``camera_latency_s`` ago."""

    def __init__(self, plant: MeasuringPlant) -> None:
        self.plant = plant
        self.dropped = 0

    @property
    def sigmas(self) -> tuple[float, float]:
        """The twin's camera noise."""
        return self.plant.camera_sigmas

    def take(self, now: float) -> Observation:
        """The twin's measurement of its pose one latency ago (None when the frame is dropped)."""
        pose = self.plant.measure()
        if pose is None:
            self.dropped += 1
        return Observation(pose, now - self.plant.camera_latency_s, now)

    def in_view(self, pose: np.ndarray) -> bool:
        """The twin's camera sees everywhere."""
        return True


class FieldOfView:
    """Whether a floor point is in the image: the calibration's homography, inverted, and the frame size."""

    def __init__(self, calibration: Calibration, width: int, height: int) -> None:
        self._to_pixels = np.linalg.inv(calibration.homography)
        self.width, self.height = width, height

    @classmethod
    def of(cls, model: CameraModel) -> "FieldOfView":
        """The view of a synthetic camera."""
        return cls(from_camera_model(model), model.width, model.height)

    def __call__(self, pose: np.ndarray) -> bool:
        """True when (x, y) of ``pose`` projects inside the frame."""
        point = np.asarray(pose[:2], dtype=np.float64).reshape(1, 1, 2)
        u, v = cv2.perspectiveTransform(point, self._to_pixels).ravel()
        return bool(0 <= u < self.width and 0 <= v < self.height)


class DetectedFrames:
    """Frames from a camera device, read by a detector in the loop (the newest frame only).

    Parameters
    ----------
    device : FrameSource
        Synthetic, OpenCV camera or video file; stamps on ``time.monotonic`` (or its clock).
    detector : Detector
    view : callable, optional
        ``view(pose) -> bool``, whether the camera sees a pose (:class:`FieldOfView`); everywhere by default.
    sigmas : (float, float)
        The detector's noise, (m, rad).
    """

    def __init__(self, device: FrameSource, detector: Detector, view: Callable[[np.ndarray], bool] | None = None,
                 sigmas: tuple[float, float] = DETECTOR_SIGMAS) -> None:
        self.device, self.detector, self.sigmas = device, detector, sigmas
        self._view = view
        self._near: tuple[float, float] | None = None  # the pixel of the last detection: where to look first

    @property
    def dropped(self) -> int:
        """Frames the device overwrote before the loop took them."""
        return self.device.dropped

    def take(self, now: float) -> Observation | None:
        """Detect the robot in the newest frame (None when no new frame arrived)."""
        frame: Frame | None = self.device.latest()
        if frame is None:
            return None
        started = time.perf_counter()
        result = self.detector.detect(frame.image, self._near)
        elapsed = time.perf_counter() - started
        if isinstance(result, Measurement):
            self._near = result.pixel
            return Observation(result.pose, frame.captured_at, now, elapsed)
        self._near = None
        log.info("camera: %s", result.reason)
        return Observation(None, frame.captured_at, now, elapsed)

    def in_view(self, pose: np.ndarray) -> bool:
        """The view's answer (True without one)."""
        return True if self._view is None else self._view(pose)


class RenderedFrames(PassiveFrames):
    """A synthetic camera in simulated time: each :meth:`latest` renders the pose now (a synchronous device)."""

    def __init__(self, camera: SyntheticCamera, pose_at: Callable[[], np.ndarray], clock: Callable[[], float]) -> None:
        super().__init__()
        self.camera, self.pose_at, self.clock = camera, pose_at, clock
        self.fps = float("inf")

    def latest(self) -> Frame:
        """A frame of the pose at the clock's present."""
        self.delivered += 1
        return Frame(self.camera.render(self.pose_at()), self.clock(), self.delivered - 1)


@dataclass(frozen=True)
class Sensed:
    """What the sensing gave the loop at one sample.

    ``estimate`` is None (or stale) when the controller must not act: no
    measurement yet, or none recent. NaN fields: nothing measured.
    """

    estimate: Estimate | None
    measured: np.ndarray
    frame_age_s: float
    detect_time_s: float
    estimate_time_s: float
    taken_at: float  # time.monotonic when the measurement was taken from its source (latency's start)

    @property
    def usable(self) -> bool:
        """Whether the controller may act on the estimate."""
        return self.estimate is not None and not self.estimate.stale


_NAN3 = np.full(3, np.nan)


class Sensing:
    """Measurements → EKF with motor prediction → the pose estimate; or the truth without a camera.

    Parameters
    ----------
    measurements : Measurements or None
        None: the controller sees the true pose (the ideal plant).
    axle_length : float
    motors : Motors
        The model's motors: what the wheels do with the speeds sent (the EKF's prediction).
    wheel_pi : bool
        The wheel PI loops close the wheels on the request: the motion is the request.
    settings : KalmanSettings, optional
        The EKF's settings; the measurement noise is replaced by the stream's.

    Attributes
    ----------
    out_of_view : int
        Samples in which the camera could not see the robot (warned when it leaves the view).
    """

    def __init__(self, measurements: Measurements | None, axle_length: float, motors: Motors,
                 wheel_pi: bool = False, settings: KalmanSettings | None = None) -> None:
        self.measurements = measurements
        self.model = UnicycleModel(axle_length)
        self._motors_settings, self._wheel_pi = motors, wheel_pi
        self._settings = settings or KalmanSettings()
        self.out_of_view = 0
        self.reset()

    def reset(self) -> None:
        """Forget the past: a new filter, wheels at rest."""
        self.motors = MotorPrediction(self._motors_settings, self.model.axle_length, self._wheel_pi)
        self.ekf: PoseEkf | None = None
        if self.measurements is not None:
            position_sigma, heading_sigma = self.measurements.sigmas
            # A noiseless camera still gets a small σ, so the covariance stays well conditioned.
            settings = KalmanSettings(**{**self._settings.__dict__, "position_sigma": max(position_sigma, 1e-5),
                                         "heading_sigma": max(heading_sigma, 1e-4)})
            self.ekf = PoseEkf(settings, self.model.axle_length)
        self._motion = Command.stop()
        self._seen = True

    def sense(self, now: float, truth: np.ndarray | None = None) -> Sensed:
        """The pose the controller sees at ``now``: the EKF's, or ``truth`` without a camera."""
        taken = time.monotonic()
        if self.measurements is None or self.ekf is None:
            pose = np.asarray(truth, dtype=float)
            return Sensed(Estimate(pose.copy(), np.zeros((3, 3)), False, False, False), _NAN3, np.nan, 0.0, 0.0, taken)
        observation = self.measurements.take(now)
        started = time.perf_counter()
        if observation is None or observation.pose is None:
            estimate = self.ekf.update(now, None, self._motion)
        else:
            estimate = self.ekf.update(now, observation.pose, self._motion, captured_at=observation.captured_at)
        elapsed = time.perf_counter() - started
        self._motion = Command.stop()  # fused: the next prediction starts from the next sample's wheels
        self._check_view(truth if truth is not None else (estimate.pose if estimate is not None else None), now)
        if observation is None:
            return Sensed(estimate, _NAN3, np.nan, 0.0, elapsed, taken)
        measured = _NAN3 if observation.pose is None else np.asarray(observation.pose, dtype=float)
        return Sensed(estimate, measured, now - observation.captured_at, observation.detect_time_s, elapsed, taken)

    def sent(self, wheels_m_s: np.ndarray, dt: float) -> None:
        """The wheel speeds actually sent over the last ``dt`` s (mean (V_l, V_r), m/s): the next prediction's input."""
        left, right = float(wheels_m_s[0]), float(wheels_m_s[1])
        command = Command((left + right) / 2, (right - left) / self.model.axle_length)
        self._motion = self.motors.motion(command, dt)

    def _check_view(self, pose: np.ndarray | None, now: float) -> None:
        if pose is None or self.measurements is None:
            return
        seen = self.measurements.in_view(pose)
        if not seen:
            self.out_of_view += 1
            if self._seen:
                log.warning("t=%.2f s: the robot is leaving the camera's view at (%.3f, %.3f) m", now, pose[0],
                            pose[1])
        self._seen = seen


def camera_sensing(problem: Problem, device: FrameSource, model: CameraModel,
                   detector: DetectorKind | str = DetectorKind.THESIS) -> Sensing:
    """The sensing of frames from ``device``, a synthetic camera ``model`` (calibration, view), read by ``detector``."""
    frames = DetectedFrames(device, make_detector(detector, from_camera_model(model)), FieldOfView.of(model))
    return Sensing(frames, problem.model.axle_length, problem.model.motors, problem.wheel_pi.enabled)


def synthetic_sensing(problem: Problem, pose_at: Callable[[], np.ndarray], clock: Callable[[], float] | None = None,
                      detector: DetectorKind | str = DetectorKind.THESIS, seed: int = 0,
                      fps: float | None = None) -> tuple[Sensing, FrameSource]:
    """The sensing of a synthetic camera placed to see ``problem`` (:func:`~nmpc_khepera.estimation.camera.camera_for`).

    Frames render ``pose_at()`` and a detector reads them. Without ``clock``
    the camera is a device on the wall clock, a thread delivering ``fps``
    frames/s (default :func:`default_fps`; start it); with ``clock`` (simulated time) each
    sample renders the pose at once. Returns the sensing and its frame device.
    """
    model = camera_for(problem)
    camera = SyntheticCamera(model=model, seed=seed, obstacles=problem.obstacles)
    device: FrameSource = RenderedFrames(camera, pose_at, clock) if clock is not None else \
        SyntheticFrames(pose_at, camera, fps or default_fps(problem.dt))
    return camera_sensing(problem, device, model, detector), device


__all__ = ["DETECTOR_SIGMAS", "DetectedFrames", "FieldOfView", "Measurements", "Observation", "RenderedFrames",
           "Sensed", "Sensing", "TwinCamera", "camera_sensing", "default_fps", "synthetic_sensing"]
