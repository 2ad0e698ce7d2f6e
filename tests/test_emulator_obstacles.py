"""The emulated Khepera (its own process, its real protocol path) stops at a post and its ``N`` sees it."""

import time

import numpy as np
import pytest

from nmpc_khepera.hardware.emulator_process import EmulatorProcess
from nmpc_khepera.hardware.link import SerialLink
from nmpc_khepera.model import AXLE_LENGTH_M, Motors, WheelMotor
from nmpc_khepera.problem import TwinSettings
from nmpc_khepera.world import BODY_RADIUS_M, Obstacle

EXACT = TwinSettings(motors=Motors(WheelMotor(time_constant_s=1e-4), WheelMotor(time_constant_s=1e-4)))
POST = Obstacle(0.15, 0.0, 0.02)  # on the robot's line, ahead of it


def test_proximity_rises_as_the_robot_nears_a_post_and_the_post_stops_it():
    with EmulatorProcess(EXACT, AXLE_LENGTH_M, (0.0, 0.0, 0.0), seed=3, baudrate=115200,
                         obstacles=(POST,)) as process:
        link = SerialLink(process.port, baudrate=115200, timeout=0.5)
        try:
            far = sum(link.read_proximity()[2:4])
            link.set_speed(20, 20)  # 0.16 m/s towards the post
            fronts, give_up = [], time.monotonic() + 5.0
            while not process.touching() and time.monotonic() < give_up:
                fronts.append(sum(link.read_proximity()[2:4]))
                time.sleep(0.01)
            assert process.touching(), "never reached the post"
            at_post = sum(link.read_proximity()[2:4])
            time.sleep(0.1)  # still pushing: held at its edge
            assert link.stop()
            pose = process.true_pose()
        finally:
            link.close()
    assert pose[0] == pytest.approx(POST.x - POST.radius - BODY_RADIUS_M, abs=1e-6) and abs(pose[1]) < 1e-6
    assert far < 40 and at_post > 1600 and max(fronts[-3:]) > far + 200
    rising = np.diff([f for f in fronts if f > 60])  # within range: rising but for the noise
    assert len(rising) >= 3 and np.all(rising > -15)
