import time

import pytest

from nmpc_khepera.hardware.emulator import Faults, KheperaEmulator
from nmpc_khepera.hardware.link import LinkError, SerialLink
from nmpc_khepera.model import SPEED_UNIT_M_S, Motors, WheelMotor
from nmpc_khepera.plant import KheperaTwin
from nmpc_khepera.problem import TwinSettings

EXACT = TwinSettings(motors=Motors(WheelMotor(time_constant_s=1e-4), WheelMotor(time_constant_s=1e-4)))


def test_driver_talks_to_the_emulator_through_pyserial():
    with KheperaEmulator(KheperaTwin(EXACT)) as emulator:
        link = SerialLink(emulator.port, timeout=0.2)
        assert link.version() == (5, 2)
        link.set_position(0, 0)
        link.set_speed(10, 10)
        assert link.read_speed() == (10, 10)
        time.sleep(0.3)
        assert link.stop() and emulator.commanded == (0, 0)  # stopped first: encoders and pose then agree
        left, right = link.read_position()
        assert left > 0 and abs(left - right) <= 1
        assert emulator.true_pose()[0] == pytest.approx(left * 0.08e-3, abs=2e-4)
        assert link.garbled == 0 and link.timeouts == 0
        link.close()
        assert emulator.true_pose()[0] > 10 * SPEED_UNIT_M_S * 0.25


def test_garbled_and_dropped_replies_are_retried_and_counted():
    # Generous timeout and retries: under load a slow reply must not look like a lost one too often.
    with KheperaEmulator(faults=Faults(garble_rate=0.3, drop_rate=0.2), seed=1) as emulator:
        link = SerialLink(emulator.port, timeout=0.2, retries=20)
        for _ in range(40):
            assert link.read_speed() == (0, 0)
        assert link.garbled > 0 and link.timeouts > 0
        link.close()


def test_unknown_command_gets_an_error_reply():
    with KheperaEmulator() as emulator:
        link = SerialLink(emulator.port, timeout=0.1, retries=0)
        link._serial.write(b"Z,1\r")
        assert link._serial.read_until(b"\n", 80).startswith(b"z")
        link.close()


def test_a_disconnected_robot_is_a_clear_error():
    with KheperaEmulator(faults=Faults(disconnect_after_s=0.1)) as emulator:
        link = SerialLink(emulator.port, timeout=0.05, retries=1)
        link.set_speed(1, 1)
        time.sleep(0.3)
        with pytest.raises(LinkError, match="serial"):
            for _ in range(5):
                link.read_speed()
        assert not link.stop()  # reported, never raised
        link.close()
    with pytest.raises(LinkError, match="cannot open /nonexistent"):
        SerialLink("/nonexistent/tty")
    with pytest.raises(LinkError, match="--baud"):
        SerialLink("/dev/null", baudrate=300)


def test_a_write_timeout_is_retried_like_a_missing_reply():
    import serial

    with KheperaEmulator(KheperaTwin(EXACT)) as emulator:
        link = SerialLink(emulator.port, timeout=0.2)
        real_write, calls = link._serial.write, []

        def flaky_write(data):
            calls.append(data)
            if len(calls) == 1:
                raise serial.SerialTimeoutException("Write timeout")
            return real_write(data)

        link._serial.write = flaky_write
        assert link.version() == (5, 2)
        assert link.timeouts == 1 and len(calls) == 2
        link.close()
