import numpy as np
import pytest

from nmpc_khepera.command import Command
from nmpc_khepera.controllers import configure
from nmpc_khepera.errors import ProblemError
from nmpc_khepera.loop import run
from nmpc_khepera.model import ENCODER_PULSE_M, SPEED_UNIT_M_S, Motors, WheelMotor
from nmpc_khepera.plant import KheperaTwin, make_plant
from nmpc_khepera.problem import TwinSettings, WheelPiSettings, apply_overrides, load_problem

IDEAL_MOTOR = WheelMotor(gain=1.0, time_constant_s=1e-6)
EXACT = TwinSettings(motors=Motors(IDEAL_MOTOR, IDEAL_MOTOR), camera_sigma_m=0.0, camera_sigma_rad=0.0)


def test_commands_are_quantised_to_integer_units():
    twin = KheperaTwin(EXACT)
    twin.reset((0.0, 0.0, 0.0))
    twin.apply(Command(4.8 * SPEED_UNIT_M_S, 0.0), 1.0)
    assert twin.commanded == (5, 5)
    assert twin.state[0] == pytest.approx(5 * SPEED_UNIT_M_S, rel=1e-4)  # 5 units for 1 s


def test_dithering_realises_the_fraction():
    twin = KheperaTwin(TwinSettings(**{**EXACT.__dict__, "dithering": True}))
    twin.reset((0.0, 0.0, 0.0))
    twin.apply(Command(4.8 * SPEED_UNIT_M_S, 0.0), 0.16)
    assert twin.state[0] / 0.16 == pytest.approx(4.8 * SPEED_UNIT_M_S, rel=0.01)



def recorded(twin):
    """Record every integer command the twin holds: (left, right, duration)."""
    sent = []
    run_units = twin.run_units

    def recording(left, right, duration):
        sent.append((left, right, duration))
        run_units(left, right, duration)

    twin.run_units = recording
    return sent


def mean_sent_m_s(sent):
    """The time-averaged integer commands, converted to m/s."""
    units = np.array([(left, right) for left, right, _ in sent], dtype=float)
    durations = np.array([d for _, _, d in sent])
    return durations @ units / durations.sum() * SPEED_UNIT_M_S


@pytest.mark.parametrize("settings, wheel_pi", [
    (EXACT, None),
    (TwinSettings(**{**EXACT.__dict__, "dithering": True}), None),
    (EXACT, WheelPiSettings(enabled=True)),
])
def test_apply_reports_the_mean_integer_commands_it_sent(settings, wheel_pi):
    twin = KheperaTwin(settings, wheel_pi=wheel_pi)
    twin.reset((0.0, 0.0, 0.0))
    sent = recorded(twin)
    for command in (Command(4.8 * SPEED_UNIT_M_S, 20.0 * SPEED_UNIT_M_S / 0.053), Command(3.0, -1.0)):
        sent.clear()
        applied = twin.apply(command, 0.12)
        np.testing.assert_allclose(applied.state, twin.state, atol=0)
        np.testing.assert_allclose(applied.wheels, mean_sent_m_s(sent), atol=1e-15)
        assert all(abs(left) <= 127 and abs(right) <= 127 for left, right, _ in sent)


def test_apply_reports_rounded_and_clipped_units():
    twin = KheperaTwin(EXACT)
    twin.reset((0.0, 0.0, 0.0))
    # Wheels asked 4.8 − 10 and 4.8 + 10 units: rounded to −5 and 15; 3 m/s (375 units) clips to 127.
    applied = twin.apply(Command(4.8 * SPEED_UNIT_M_S, 20 * SPEED_UNIT_M_S / 0.053), 0.1)
    np.testing.assert_allclose(applied.wheels, [-5 * SPEED_UNIT_M_S, 15 * SPEED_UNIT_M_S], atol=1e-15)
    np.testing.assert_allclose(twin.apply(Command(3.0, 0.0), 0.1).wheels, [1.016, 1.016], atol=1e-15)

def test_lag_dead_zone_gains_and_encoders():
    motors = Motors(WheelMotor(1.0, 0.05, 1.5, 2.5), WheelMotor(0.9, 0.05, 1.5, 2.5))
    twin = KheperaTwin(TwinSettings(motors=motors))
    twin.reset((0.0, 0.0, 0.0))
    twin.run_units(2, 2, 1.0)  # below the break-away threshold: the wheels do not turn
    assert np.allclose(twin.state, 0.0) and np.allclose(twin.wheels, 0.0) and np.allclose(twin.encoders, 0.0)
    twin.run_units(10, 10, 0.05)  # one time constant: 63 % of the target k·(10 − 1.5) units
    assert twin.wheels[0] == pytest.approx(8.5 * SPEED_UNIT_M_S * (1 - np.exp(-1)), rel=1e-9)
    twin.run_units(2, 2, 1.0)  # moving, a command above the dead zone keeps it moving at 0.5 units
    assert twin.wheels[0] == pytest.approx(0.5 * SPEED_UNIT_M_S, rel=1e-6)
    twin.run_units(1, 1, 1.0)  # inside the dead zone it stops, and stays stopped
    assert np.allclose(twin.wheels, 0.0)
    twin.run_units(10, 10, 1.0)
    assert twin.wheels[1] == pytest.approx(0.9 * twin.wheels[0], rel=1e-6)  # right-wheel gain
    assert twin.state[2] < 0  # the weaker right wheel turns it clockwise
    travel = twin.encoders * ENCODER_PULSE_M
    assert travel[0] > travel[1] > 0


def test_camera_noise_latency_and_drops_are_seeded():
    settings = TwinSettings(camera_sigma_m=0.002, camera_drop_rate=0.3, camera_latency_s=0.1)
    a, b = KheperaTwin(settings, seed=4), KheperaTwin(settings, seed=4)
    for twin in (a, b):
        twin.reset((0.0, 0.0, 0.0))
        twin.run_units(20, 20, 1.0)
    samples_a = [a.measure() for _ in range(200)]
    samples_b = [b.measure() for _ in range(200)]
    drops = sum(s is None for s in samples_a)
    assert 40 < drops < 80 and drops == sum(s is None for s in samples_b)
    seen = np.array([s for s in samples_a if s is not None])
    # Latency: the camera sees where the robot was 0.1 s ago (0.9 s of travel at 20 units).
    assert np.mean(seen[:, 0]) < a.state[0] - 0.01
    assert np.std(seen[:, 1]) == pytest.approx(0.002, rel=0.2)


def test_settings_are_validated_and_settable():
    problem = apply_overrides(load_problem("sine"), ["plant=khepera", "twin.dithering=true",
                                                     "twin.motors.right.time_constant_s=0.02"])
    assert isinstance(make_plant(problem, seed=1), KheperaTwin)
    assert problem.twin.dithering and problem.twin.motors.right.time_constant_s == 0.02
    assert problem.twin.motors.left == WheelMotor()  # the other fields keep their defaults
    with pytest.raises(ProblemError, match="twin.camera_drop_rate"):
        apply_overrides(load_problem("sine"), ["twin.camera_drop_rate=1.5"])
    with pytest.raises(ProblemError, match=r"motors.left.gain: must be in \(0, 2\]"):
        apply_overrides(load_problem("sine"), ["twin.motors.left.gain=3"])


def test_encoders_are_whole_pulses_with_seeded_noise():
    settings = TwinSettings(motors=EXACT.motors, encoder_sigma_pulses=2.0)
    twin = KheperaTwin(settings, seed=1)
    twin.reset((0.0, 0.0, 0.0))
    twin.run_units(10, -10, 1.0)  # 80 mm of travel = 1000 pulses each way
    readings = np.array([twin.read_encoders() for _ in range(400)])
    assert readings.dtype.kind == "i"
    assert np.mean(readings[:, 0]) == pytest.approx(1000 - 0.5, abs=0.3)  # floor: half a pulse low on average
    assert np.std(readings[:, 1]) == pytest.approx(2.0, rel=0.15)


def test_closed_loop_on_the_twin_goes_through_the_ekf():
    problem = configure(load_problem("point_to_point"), "lmpc-thetameas", ["plant=khepera"])
    trajectory, _ = run(problem, "lmpc-thetameas")
    assert trajectory.measured is not None and trajectory.estimated is not None
    assert np.hypot(trajectory.x[-1] - 0.45, trajectory.y[-1] - 0.45) < 0.01
    with pytest.raises(ProblemError, match="continuous-time controller needs the ideal plant"):
        run(configure(load_problem("ebcuf_origin"), "ebcuf-c", ["plant=khepera"]), "ebcuf-c")


def test_twin_experiment_reports_which_ebcuf_poles_settle():
    from nmpc_khepera.sweep import EXPERIMENTS, run_experiment

    experiment = EXPERIMENTS.load("twin_experiments")
    runs = tuple(r for r in experiment.runs if r.group in ("ebcuf_twin_kp15", "ebcuf_twin_kp20", "ebcuf_twin_kp5")
                 and r.label.endswith(("-1", "-5")))
    results = run_experiment(type(experiment)(experiment.name, experiment.description, runs), progress=False)
    behaviour = {r.spec.label: r.metrics["behaviour"] for r in results}
    flips = {r.spec.label: r.metrics["wheel_sign_changes_last_2s"] for r in results}
    assert behaviour["Kp 5, poles -1"] in ("settles", "chatters")  # Kp·Ts = 0.8
    # Kp·Ts ≥ 2: the sampled heading loop is unstable, the robot never comes to rest near the goal.
    for label in ("Kp 15, poles -1", "Kp 20, poles -1"):
        assert behaviour[label] in ("chatters", "oscillates") and flips[label] > 2 * flips["Kp 5, poles -1"]
    assert all(behaviour[f"Kp {kp}, poles -5"] == "diverges" for kp in (5, 15, 20))


# --------------------------------------------------------------------------
# Arena walls (nmpc_khepera.world)
# --------------------------------------------------------------------------

BODY_R = 0.0275  # 55 mm / 2


def test_twin_driven_into_a_wall_ends_stopped_at_it():
    from nmpc_khepera.world import Arena

    twin = KheperaTwin(EXACT, arena=Arena(-0.2, 0.2, -0.2, 0.2))
    twin.reset((0.0, 0.0, 0.0))
    poses = []
    for _ in range(500):  # 5 s at 0.1 m/s: 0.5 m of wheel travel, the wall 0.1725 m away
        poses.append(twin.apply(Command(0.1, 0.0), 0.01).state)
    assert twin.state[0] == pytest.approx(0.2 - BODY_R, abs=1e-9)
    assert twin.state[1] == pytest.approx(0.0, abs=1e-12) and twin.state[2] == pytest.approx(0.0, abs=1e-12)
    assert twin.touching
    assert np.array_equal(poses[-1], poses[-100])  # held at the wall for the last second
    # The wheels slip: they keep their speed and the encoders keep counting past the wall.
    assert twin.wheels == pytest.approx([twin.commanded[0] * SPEED_UNIT_M_S] * 2, rel=1e-6)
    travelled = twin.commanded[0] * SPEED_UNIT_M_S * 5.0 / ENCODER_PULSE_M
    assert twin.read_encoders()[0] == pytest.approx(travelled, rel=0.01)
    assert travelled > 2 * (0.2 - BODY_R) / ENCODER_PULSE_M


def test_twin_proximity_rises_as_it_nears_a_wall():
    from nmpc_khepera.world import Arena

    twin = KheperaTwin(EXACT, arena=Arena(-0.2, 0.2, -0.2, 0.2))
    twin.reset((0.0, 0.0, 0.0))
    front = [twin.proximity()[2]]
    for _ in range(250):
        twin.apply(Command(0.1, 0.0), 0.01)
        front.append(twin.proximity()[2])
    assert front[0] == 5 and front[-1] > 950
    assert all(b >= a for a, b in zip(front, front[1:]))
    assert len(set(front)) > 20  # it rises through many values, not in one jump
    assert twin.proximity(np.random.default_rng(0)) != twin.proximity(np.random.default_rng(1))  # noise drawn


def test_twin_without_an_arena_reads_nothing_near_and_never_touches():
    twin = KheperaTwin(EXACT)
    twin.reset((0.0, 0.0, 0.0))
    twin.apply(Command(0.1, 0.0), 5.0)
    assert twin.state[0] > 0.4  # straight through where a wall would be
    assert twin.proximity() == (5,) * 8 and not twin.touching and twin.arena is None


def test_make_plant_gives_the_twin_the_problems_arena():
    from nmpc_khepera.world import Arena

    problem = apply_overrides(load_problem("sine"), ["plant=khepera", "arena=-0.2,0.2,-0.2,0.2"])
    assert make_plant(problem, seed=0).arena == Arena(-0.2, 0.2, -0.2, 0.2)
    assert make_plant(apply_overrides(problem, ["arena=none"]), seed=0).arena is None
