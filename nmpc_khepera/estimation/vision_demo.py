"""``nmpc-khepera vision-demo``: every detector on rendered frames, annotated PNGs and an error table."""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import cv2
import numpy as np

from ..model import wrap_angle
from .calibration import Calibration, from_camera_model
from .camera import CameraModel, Marking, RobotLook, SyntheticCamera
from .detectors import DetectorKind, Measurement, make_detector

#: The marking each detector needs on the robot.
_MARKING = {DetectorKind.THESIS: Marking.DOTS, DetectorKind.BLOBS: Marking.DOTS, DetectorKind.ARUCO: Marking.ARUCO}


def demo_poses(count: int, seed: int, model: CameraModel) -> list[tuple[float, float, float]]:
    """Poses spread over the view and over all headings."""
    rng = np.random.default_rng(seed)
    half_w = 0.35 * model.width / model.focal * model.height_m
    half_h = 0.35 * model.height / model.focal * model.height_m
    return [(model.centre[0] + rng.uniform(-half_w, half_w), model.centre[1] + rng.uniform(-half_h, half_h),
             float(wrap_angle(theta))) for theta in np.linspace(-math.pi, math.pi, count, endpoint=False)]


def annotate(frame: np.ndarray, result, calibration: Calibration, truth) -> np.ndarray:
    """A colour copy of ``frame`` with the detection (green) and the true pose (red)."""
    image = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
    scale = calibration.pixels_per_metre(result.pixel if isinstance(result, Measurement) else (320, 240))
    if isinstance(result, Measurement):
        cx, cy = result.pixel
        tip = (cx + 0.03 * scale * math.cos(result.theta), cy - 0.03 * scale * math.sin(result.theta))
        cv2.drawMarker(image, (int(round(cx)), int(round(cy))), (0, 200, 0), cv2.MARKER_CROSS, 12, 1)
        cv2.arrowedLine(image, (int(round(cx)), int(round(cy))), (int(round(tip[0])), int(round(tip[1]))),
                        (0, 200, 0), 1, tipLength=0.3)
        text = f"x={result.x * 1e3:.1f} mm  y={result.y * 1e3:.1f} mm  th={math.degrees(result.theta):.1f} deg"
    else:
        text = f"no measurement: {result.reason}"
    cv2.putText(image, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 255, 255), 1, cv2.LINE_AA)
    cv2.putText(image, f"truth: x={truth[0] * 1e3:.1f} mm  y={truth[1] * 1e3:.1f} mm  "
                       f"th={math.degrees(truth[2]):.1f} deg", (8, 40), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                (80, 80, 255), 1, cv2.LINE_AA)
    return image


def run_vision_demo(out: Path, count: int = 12, seed: int = 0, width: int = 640, height: int = 480,
                    noise: float = 5.0) -> str:
    """Render ``count`` poses per detector into ``out``; return the Markdown table (also written)."""
    out = Path(out)
    model = CameraModel(width=width, height=height)
    calibration = from_camera_model(model)
    poses = demo_poses(count, seed, model)
    rows = ["| detector | frames | no measurement | median pos. [mm] | max pos. [mm] | median heading [deg] | "
            "max heading [deg] | median time [ms] |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for kind in DetectorKind:
        camera = SyntheticCamera(model=model, robot=dataclasses.replace(RobotLook(), marking=_MARKING[kind]),
                                 noise_sigma=noise, seed=seed)
        detector = make_detector(kind, calibration)
        position, heading, times, failures = [], [], [], 0
        for index, pose in enumerate(poses):
            frame = camera.render(pose)
            started = time.perf_counter()
            result = detector.detect(frame)
            times.append(time.perf_counter() - started)
            if isinstance(result, Measurement):
                position.append(math.hypot(result.x - pose[0], result.y - pose[1]))
                heading.append(abs(float(wrap_angle(result.theta - pose[2]))))
            else:
                failures += 1
            if index < 4:
                cv2.imwrite(str(out / f"{kind.value}-{index}.png"), annotate(frame, result, calibration, pose))
        p, h = np.array(position or [np.nan]) * 1e3, np.degrees(heading or [np.nan])
        rows.append(f"| {kind.value} | {len(poses)} | {failures} | {np.median(p):.3f} | {np.max(p):.3f} | "
                    f"{np.median(h):.3f} | {np.max(h):.3f} | {np.median(times) * 1e3:.2f} |")
    table = "\n".join(rows) + "\n"
    (out / "vision.md").write_text(f"# Detectors on {count} synthetic {width}×{height} frames (noise σ = {noise})\n\n"
                                   + table)
    return table
