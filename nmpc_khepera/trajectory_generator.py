"""The thesis's on-line linear trajectory generation (§8), used with measured-θ MPC.

Inputs: the final point, the reference speed, the sample time and the
current pose. At every sample:

1. Inside the stop ball (5 mm) around the target: stop the motors.
2. The reference heading points at the target. If the robot would have to
   turn by more than π/2, the reference heading is turned by π and the robot
   drives backwards instead.
3. While the heading error exceeds the tolerance (0.15 rad) the reference
   position is held at the current position and the reference heading turns
   towards the target heading in steps of 0.01 rad per sample.
4. Once aligned, the reference is a sequence of equidistant points towards
   the target, one sample's travel at the reference speed apart, never past
   the target, all at the target heading.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import ProblemError
from .model import wrap_angle


@dataclass(frozen=True)
class GeneratedPreview:
    """Reference poses for the samples k+1 … k+count, and the generator's decisions."""

    poses: np.ndarray
    stop: bool
    reverse: bool
    turning: bool


@dataclass(frozen=True)
class OnlineLinearTrajectory:
    """Parameters of the §8 generator (SI units).

    Parameters
    ----------
    speed : float
        Reference speed along the straight line, m/s.
    heading_tolerance : float
        Heading error above which the robot turns on the spot first, rad.
    turn_step : float
        Turn of the reference heading per sample while turning, rad.
    stop_radius : float
        Radius of the ball around the target inside which the motors stop, m.
    """

    speed: float = 0.05
    heading_tolerance: float = 0.15
    turn_step: float = 0.01
    stop_radius: float = 0.005

    def __post_init__(self) -> None:
        for name in ("speed", "heading_tolerance", "turn_step", "stop_radius"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ProblemError(f"controller.{name}: must be > 0, got {value}")

    def plan(self, pose: np.ndarray, target: np.ndarray, dt: float, count: int) -> GeneratedPreview:
        """Reference poses for the next ``count`` samples of ``dt`` seconds."""
        offset = np.asarray(target[:2], dtype=float) - pose[:2]
        distance = float(np.hypot(*offset))
        if distance < self.stop_radius:
            return GeneratedPreview(np.tile(pose, (count, 1)), stop=True, reverse=False, turning=False)
        bearing = math.atan2(offset[1], offset[0])
        error = float(wrap_angle(bearing - pose[2]))
        reverse = abs(error) > math.pi / 2
        if reverse:
            error = float(wrap_angle(error + math.pi))
        heading_target = pose[2] + error  # continuous with the robot's heading
        steps = np.arange(1, count + 1)
        poses = np.empty((count, 3))
        if abs(error) > self.heading_tolerance:
            poses[:, :2] = pose[:2]
            poses[:, 2] = pose[2] + np.sign(error) * np.minimum(steps * self.turn_step, abs(error))
            return GeneratedPreview(poses, stop=False, reverse=reverse, turning=True)
        travel = np.minimum(steps * self.speed * dt, distance)
        poses[:, :2] = pose[:2] + np.outer(travel, offset / distance)
        poses[:, 2] = heading_target
        return GeneratedPreview(poses, stop=False, reverse=reverse, turning=False)
