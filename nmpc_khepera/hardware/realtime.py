"""The real-time loop: camera → detector → EKF → controller → (two-rate) commands → serial, at a fixed rate.

Every way out stops the robot: the end of the run, an exception, Ctrl-C, and
a watchdog thread that sends ``D,0,0`` when no command went out for 2 Ts
(a stalled controller or a hung camera). Deadline misses are counted and
logged. With ``--emulate`` the log also holds the emulated robot's true pose.
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..command import Command, Status
from ..controllers.base import Controller
from ..errors import ProblemError
from ..estimation.calibration import Calibration, from_camera_model
from ..estimation.camera import SyntheticCamera
from ..estimation.detectors import Measurement, make_detector
from ..estimation.kalman import MotorPrediction, PoseEkf
from ..model import SPEED_UNIT_M_S, UnicycleModel
from ..problem import Problem
from .dithering import plan
from .wheel_pi import WheelPi

log = logging.getLogger(__name__)


class SyntheticSource:
    """Frames rendered from the emulated robot's true pose, read by a detector."""

    def __init__(self, emulator, detector: str = "blobs", seed: int = 0) -> None:
        self.emulator = emulator
        self.camera = SyntheticCamera(seed=seed)
        self.detector = make_detector(detector, from_camera_model(self.camera.model))

    def measure(self):
        """A pose, or None (with the reason logged)."""
        result = self.detector.detect(self.camera.render(self.emulator.true_pose()))
        if isinstance(result, Measurement):
            return result.pose
        log.info("camera: %s", result.reason)
        return None


class CaptureSource:
    """An OpenCV camera (index) or video file, read by a detector through a calibration."""

    def __init__(self, spec: str, calibration: Calibration, detector: str = "blobs") -> None:
        self.capture = cv2.VideoCapture(int(spec) if spec.isdigit() else spec)
        if not self.capture.isOpened():
            raise ProblemError(f"--camera: cannot open {spec!r} (a camera index or a video file)")
        self.detector = make_detector(detector, calibration)

    def measure(self):
        """A pose, or None for a failed grab or a frame without the robot."""
        ok, frame = self.capture.read()
        if not ok:
            log.warning("camera: no frame")
            return None
        result = self.detector.detect(frame)
        return result.pose if isinstance(result, Measurement) else None


class Watchdog(threading.Thread):
    """Stops the robot when no command was sent within ``limit`` seconds."""

    def __init__(self, link, limit: float) -> None:
        super().__init__(name="watchdog", daemon=True)
        self.link, self.limit = link, limit
        self.last = time.monotonic()
        self.trips = 0
        self._done = threading.Event()

    def fed(self) -> None:
        """A command went out."""
        self.last = time.monotonic()

    def run(self) -> None:
        tripped = False
        while not self._done.wait(self.limit / 4):
            late = time.monotonic() - self.last > self.limit
            if late and not tripped:
                self.trips += 1
                log.error("watchdog: no command for %.3f s; stopping the robot", self.limit)
                self.link.stop()
            tripped = late

    def finish(self) -> None:
        """End the thread."""
        self._done.set()
        self.join(timeout=1.0)


@dataclass
class RunLog:
    """What the real-time loop recorded, one row per sample."""

    rows: list[dict] = field(default_factory=list)
    deadline_misses: int = 0
    watchdog_trips: int = 0
    garbled_replies: int = 0


def _send(link, left: int, right: int, watchdog: "Watchdog") -> None:
    link.set_speed(left, right)
    watchdog.fed()
    if not watchdog.is_alive():  # armed once the robot has a command to keep to
        watchdog.start()


def _inner_pi_loop(link, wheel_pi: WheelPi, desired_units, until: float, watchdog: "Watchdog") -> None:
    """Per-wheel PI on the encoders every ``period_s`` until shortly before the sample ends."""
    period = wheel_pi.settings.period_s
    while True:
        now = time.monotonic()
        _send(link, *wheel_pi.step(desired_units, link.read_position(), now), watchdog)
        if now + 1.5 * period > until:
            return
        time.sleep(max(now + period - time.monotonic(), 0.0))


def run_realtime(problem: Problem, controller: Controller, link, source, emulator=None, dithering: bool = False,
                 progress: bool = True) -> RunLog:
    """Run ``problem.steps`` samples of ``problem.dt`` in real time; always stops the robot at the end."""
    ts = problem.dt
    model = UnicycleModel(problem.model.axle_length)
    ekf = PoseEkf(axle_length=problem.model.axle_length)
    # What the wheels did: the motors' lag, or the request when the wheel PI loops close them.
    motors = MotorPrediction(problem.model.motors, problem.model.axle_length, problem.wheel_pi.enabled)
    record = RunLog()
    watchdog = Watchdog(link, 2 * ts)
    wheel_pi = WheelPi(problem.wheel_pi) if problem.wheel_pi.enabled else None
    if wheel_pi is not None:
        wheel_pi.reset(link.read_position(), time.monotonic())
    controller.reset(problem)
    reference = problem.reference
    command = Command.stop()
    started = time.monotonic()
    try:
        for k in range(problem.steps):
            tick = started + k * ts
            t = k * ts
            z = source.measure()
            applied = model.within_wheel_limit(np.array([command.v, command.omega]), problem.limits.wheel_speed)
            motion = motors.motion(Command(float(applied[0]), float(applied[1])), ts if k else 0.0)
            estimate = ekf.update(t, z, motion)
            if estimate is None or estimate.stale:
                command = Command.stop()
                log.warning("t=%.2f s: no recent camera measurement; robot stopped", t)
            else:
                command = controller.step(t, estimate.pose, reference)
                if not command.is_finite:
                    command = Command.stop(Status.FALLBACK)
            left, right = model.wheel_speeds(command.v, command.omega)[0] / SPEED_UNIT_M_S
            if wheel_pi is not None:
                _inner_pi_loop(link, wheel_pi, (left, right), tick + ts, watchdog)
            else:
                # Dithering: up to 50 command slots per sample, never shorter than a 2 ms serial exchange.
                segments = plan(left, right, ts, max(ts / 50, 0.002) if dithering else None).segments
                for index, (l_units, r_units, duration) in enumerate(segments):
                    _send(link, l_units, r_units, watchdog)
                    if index < len(segments) - 1:
                        time.sleep(duration)
            row = {"t": t, "v": command.v, "omega": command.omega, "status": command.info.status.value,
                   "solve_time_s": command.info.solve_time_s,
                   "meas": z if z is not None else np.full(3, np.nan),
                   "est": estimate.pose if estimate is not None else np.full(3, np.nan),
                   "ref": reference.pose(t)[0]}
            if emulator is not None:
                row["true"] = emulator.true_pose()
            record.rows.append(row)
            late = time.monotonic() - (tick + ts)
            if late > 0:
                record.deadline_misses += 1
                log.warning("t=%.2f s: deadline missed by %.1f ms", t, late * 1e3)
            else:
                time.sleep(-late)
            if progress and sys.stderr.isatty():
                sys.stderr.write(f"\rt={t:6.2f} s  v={command.v:+.3f} m/s  ω={command.omega:+.2f} rad/s  "
                                 f"misses={record.deadline_misses}")
    finally:
        link.stop()
        if watchdog.is_alive():
            watchdog.finish()
        record.watchdog_trips = watchdog.trips
        record.garbled_replies = getattr(link, "garbled", 0)
        if progress and sys.stderr.isatty():
            sys.stderr.write("\n")
    return record


def write_log(record: RunLog, path) -> None:
    """The run's CSV: DESIGN.md's leading columns, then measurement, estimate (and the true pose)."""
    import csv

    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        has_true = bool(record.rows) and "true" in record.rows[0]
        writer.writerow(["t", "x", "y", "theta", "x_ref", "y_ref", "theta_ref", "v", "omega", "solve_time_s",
                         "status", "x_meas", "y_meas", "theta_meas", "x_est", "y_est", "theta_est"])
        for row in record.rows:
            pose = row["true"] if has_true else row["est"]
            writer.writerow([f"{row['t']:.4f}", *(f"{v:.6g}" for v in pose), *(f"{v:.6g}" for v in row["ref"]),
                             f"{row['v']:.6g}", f"{row['omega']:.6g}", f"{row['solve_time_s']:.6g}", row["status"],
                             *(f"{v:.6g}" for v in row["meas"]), *(f"{v:.6g}" for v in row["est"])])
