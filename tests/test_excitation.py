import re

import numpy as np
import pytest

from nmpc_khepera.errors import ProblemError
from nmpc_khepera.hardware.emulator import KheperaEmulator
from nmpc_khepera.hardware.excitation import ExcitationLog, excite_link, excite_twin, make_schedule
from nmpc_khepera.hardware.link import SerialLink
from nmpc_khepera.model import Motors, WheelMotor
from nmpc_khepera.plant.khepera import KheperaTwin
from nmpc_khepera.problem import TwinSettings


def test_steps_schedule_spins_in_place_through_every_level():
    schedule = make_schedule("steps", sample_s=0.01, duration_s=20.0)
    assert schedule.duration_s == pytest.approx(20.0)
    left, right = schedule.commands.T
    assert np.array_equal(left, -right)  # spins in place: stays on the table
    assert set(range(1, 7)) <= set(np.abs(left)) and {10, 25, 50} <= set(left) and {-10, -25, -50} <= set(left)
    assert left.dtype.kind == "i" and left[-1] == 0


def test_chirp_schedule_and_bad_sample_time():
    schedule = make_schedule("chirp", sample_s=0.02, duration_s=10.0)
    assert len(schedule.commands) == 500 and np.max(np.abs(schedule.commands)) == 40
    with pytest.raises(ProblemError, match=r"--ts \(the excitation.s sample time\): must be in \[0.001, 0.1\] s"):
        make_schedule("steps", sample_s=0.5)


def test_log_round_trip_and_errors(tmp_path):
    twin = KheperaTwin(TwinSettings(), seed=0)
    log = excite_twin(twin, make_schedule("chirp", duration_s=1.0))
    log.write_csv(tmp_path / "log.csv")
    again = ExcitationLog.read_csv(tmp_path / "log.csv")
    assert np.allclose(again.t, log.t) and np.array_equal(again.encoders, log.encoders)
    (tmp_path / "bad.csv").write_text("t,x\n1,2\n")
    with pytest.raises(ProblemError, match="expected the columns t_s,t_command_s,command_left"):
        ExcitationLog.read_csv(tmp_path / "bad.csv")
    with pytest.raises(ProblemError, match="cannot read"):
        ExcitationLog.read_csv(tmp_path / "none.csv")


@pytest.mark.parametrize(
    ("corrupt", "needle"),
    [
        (lambda log: log.commands.__setitem__(slice(None), 0), "command_left is never non-zero"),
        (lambda log: log.commands.__imul__(1000), "commands must be in [−127, 127] units"),
        (lambda log: log.encoders.__setitem__((5, 0), np.nan), "every value must be finite"),
        (lambda log: log.commands.__setitem__((5, 0), 2.5), "command_left and command_right must be integers"),
        (lambda log: log.t_command.__setitem__(5, log.t[7]), "t_command_s must lie between"),
    ],
)
def test_corrupted_logs_are_refused_with_the_column_named(tmp_path, corrupt, needle):
    twin = KheperaTwin(TwinSettings(), seed=0)
    log = excite_twin(twin, make_schedule("chirp", duration_s=1.0))
    corrupt(log)
    with pytest.raises(ProblemError, match=re.escape(needle)):
        log.check()


def test_excitation_over_the_emulated_serial_link_follows_the_twin():
    motors = Motors(WheelMotor(1.0, 0.03), WheelMotor(0.9, 0.03))
    schedule = make_schedule("chirp", sample_s=0.01, duration_s=2.0)
    with KheperaEmulator(KheperaTwin(TwinSettings(motors=motors))) as emulator:
        link = SerialLink(emulator.port, timeout=0.2)
        try:
            log = excite_link(link, schedule, progress=False)
        finally:
            link.close()
        assert emulator.commanded == (0, 0)  # left stopped
    assert len(log.t) == len(schedule.commands) + 1 and np.all(np.diff(log.t) > 0)
    # Travel of each wheel follows its gain: |right| ≈ 0.9 |left| in total (spinning in place).
    travel = np.abs(np.diff(log.encoders, axis=0)).sum(axis=0)
    assert travel[1] / travel[0] == pytest.approx(0.9, rel=0.05)
