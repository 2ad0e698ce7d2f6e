import dataclasses
import time

import numpy as np
import pytest

from nmpc_khepera.command import Command
from nmpc_khepera.controllers import configure, make_controller
from nmpc_khepera.hardware.emulator import Faults, KheperaEmulator
from nmpc_khepera.hardware.link import LinkError, SerialLink
from nmpc_khepera.hardware.realtime import SyntheticSource, run_realtime, write_log
from nmpc_khepera.plant import KheperaTwin
from nmpc_khepera.problem import load_problem


def problem(steps=45):
    return configure(load_problem("point_to_point"), "lmpc-thetameas",
                     ["plant=khepera", "x0=0.40,0.41,0.78", f"steps={steps}"])


def test_run_on_the_emulator_reaches_the_target_and_stops(tmp_path):
    p = problem()
    with KheperaEmulator(KheperaTwin(p.twin, seed=1)) as emulator:
        emulator.twin.reset(p.x0)
        link = SerialLink(emulator.port)
        started = time.monotonic()
        record = run_realtime(p, make_controller("lmpc-thetameas"), link, SyntheticSource(emulator), emulator,
                              progress=False)
        assert time.monotonic() - started >= 5.0
        final = emulator.true_pose()
        assert np.hypot(final[0] - 0.45, final[1] - 0.45) < 0.005
        assert emulator.commanded == (0, 0)
        link.close()
    # A trip needs a stall of 2 Ts: on a loaded machine a missed deadline may cause one, nothing else may.
    assert len(record.rows) == 45 and record.watchdog_trips <= record.deadline_misses
    write_log(record, tmp_path / "trajectory.csv")
    header = (tmp_path / "trajectory.csv").read_text().splitlines()[0]
    assert header.startswith("t,x,y,theta,x_ref") and header.endswith("x_est,y_est,theta_est")


class Stalling:
    """A controller that hangs for 0.5 s on its third step."""

    name = "stalling"

    def reset(self, problem):
        self.k = 0

    def step(self, t, x_hat, reference):
        self.k += 1
        if self.k == 3:
            time.sleep(0.5)
        return Command(0.05, 0.0)


def test_watchdog_stops_the_robot_when_the_controller_stalls():
    p = problem(steps=6)
    with KheperaEmulator(KheperaTwin(p.twin)) as emulator:
        emulator.twin.reset(p.x0)
        link = SerialLink(emulator.port)
        commanded_during_stall = []
        controller = Stalling()
        original = controller.step

        def step(t, x, ref):
            if controller.k == 2:  # the next call stalls: watch the robot meanwhile
                import threading

                threading.Timer(0.4, lambda: commanded_during_stall.append(emulator.commanded)).start()
            return original(t, x, ref)

        controller.step = step
        record = run_realtime(p, controller, link, SyntheticSource(emulator), emulator, progress=False)
        link.close()
    assert record.watchdog_trips >= 1
    assert commanded_during_stall == [(0, 0)]
    assert record.deadline_misses >= 1


def test_a_closed_pty_stops_the_loop_with_a_clear_error():
    p = problem(steps=40)
    with KheperaEmulator(KheperaTwin(p.twin), faults=Faults(disconnect_after_s=0.5)) as emulator:
        emulator.twin.reset(p.x0)
        link = SerialLink(emulator.port, timeout=0.05, retries=1)
        with pytest.raises(LinkError, match="serial"):
            run_realtime(p, make_controller("lmpc-thetameas"), link, SyntheticSource(emulator), emulator,
                         progress=False)
        link.close()


def test_run_command_needs_a_robot_and_a_sensible_camera(capsys, tmp_path, monkeypatch):
    from nmpc_khepera.cli import main

    monkeypatch.chdir(tmp_path)
    assert main(["run", "point_to_point", "--controller", "lmpc-thetameas", "--port", "/dev/null"]) == 2
    assert "--camera synthetic" in capsys.readouterr().err
    with pytest.raises(SystemExit) as stop:
        main(["run", "point_to_point", "--controller", "lmpc-thetameas"])
    assert stop.value.code == 2
    assert list(tmp_path.iterdir()) == []


class Creeping:
    """A controller that asks for 1.5 speed units on both wheels, always."""

    name = "creeping"

    def reset(self, problem):
        pass

    def step(self, t, x_hat, reference):
        from nmpc_khepera.model import SPEED_UNIT_M_S

        return Command(1.5 * SPEED_UNIT_M_S, 0.0)


def test_wheel_pi_inner_loop_on_the_emulator_beats_stiction():
    """Real time, over the pty: the PI loop reads the encoders every 10 ms and realises a speed below break-away."""
    from nmpc_khepera.model import ENCODER_PULSE_M, SPEED_UNIT_M_S, Motors, WheelMotor
    from nmpc_khepera.problem import apply_overrides

    # Open loop, even with the dead zone added, 1.5 units needs a command below the break-away threshold.
    sticky = Motors(WheelMotor(1.0, 0.03, 1.0, 3.0), WheelMotor(0.98, 0.04, 1.5, 3.5))
    speeds = {}
    for enabled in (False, True):
        p = apply_overrides(problem(steps=25), [f"wheel_pi.enabled={str(enabled).lower()}"])
        p = dataclasses.replace(p, twin=dataclasses.replace(p.twin, motors=sticky))
        with KheperaEmulator(KheperaTwin(p.twin, seed=1)) as emulator:
            emulator.twin.reset(p.x0)
            link = SerialLink(emulator.port)
            started = time.monotonic()
            record = run_realtime(p, Creeping(), link, SyntheticSource(emulator), emulator, progress=False)
            elapsed = time.monotonic() - started
            travel = emulator.twin.encoders * ENCODER_PULSE_M
            link.close()
        speeds[enabled] = travel / elapsed / SPEED_UNIT_M_S
        assert record.watchdog_trips <= record.deadline_misses
    assert np.all(speeds[False] == 0.0)  # stalled
    # Within 15 % over 3 s, the first break-away included.
    assert speeds[True] == pytest.approx([1.5, 1.5], rel=0.15)
