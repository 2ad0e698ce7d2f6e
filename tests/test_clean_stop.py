"""Issue 17 item 4: the nonlinear MPCs stop cleanly at a point target on the 120 ms twin.

On the default twin (integer wheels of 8 mm/s, 30 ms lag, camera σ = 1 mm, EKF)
the final position error has a median ≤ 1 mm and a maximum ≤ 2 mm over three
start poses × seeds 0–2, and the applied integer wheel commands change sign at
most 4 times in the last 2 s of every run. The means: the aim residual
(``controller.point_heading=aim``) and the terminal hold with hysteresis
(``controller.hold_enter``, ``controller.hold_resume``, :mod:`nmpc_khepera.controllers.terminal`).
"""

import dataclasses

import numpy as np
import pytest

import nmpc_khepera
from nmpc_khepera.controllers import configure, make_controller
from nmpc_khepera.controllers.terminal import HoldState, next_state, position_noise
from nmpc_khepera.errors import ProblemError
from nmpc_khepera.metrics import wheel_sign_changes
from nmpc_khepera.problem import PlantKind, load_problem

#: Start poses 0.2–0.4 m from the target (0.45, 0.45) m, used nowhere else in the tests.
STARTS = ((0.15, 0.25, 0.5), (0.72, 0.30, 2.6), (0.40, 0.80, -1.2))
SEEDS = (0, 1, 2)


def final_errors_and_flips(name: str) -> tuple[np.ndarray, list[int]]:
    problem = load_problem("point_to_point")
    errors, flips = [], []
    for x0 in STARTS:
        for seed in SEEDS:
            result = nmpc_khepera.simulate(problem, name, plant="khepera", seed=seed,
                                           settings={"dt": 0.12, "steps": 150, "x0": x0})
            errors.append(result.metrics["final_position_error_m"])
            flips.append(wheel_sign_changes(result.trajectory, window_s=2.0))
    return np.array(errors), flips


@pytest.mark.parametrize("name", ["nmpc-rti", "nmpc-dyn", "nmpc"])
def test_the_nonlinear_mpcs_stop_within_the_camera_noise_without_chatter(name):
    errors, flips = final_errors_and_flips(name)
    assert np.median(errors) <= 1e-3, errors
    assert errors.max() <= 2e-3, errors
    assert max(flips) <= 4, flips


def test_the_hold_enters_on_one_estimate_and_resumes_on_the_mean():
    target = (0.0, 0.0)
    state = next_state(HoldState(), np.array([2e-3, 0.0]), target, 1e-3, 1e-3)
    assert not state.holding  # outside the entry radius: the MPC runs
    state = next_state(state, np.array([0.9e-3, 0.0]), target, 1e-3, 1e-3)
    assert state.holding and state.samples == 1
    # A single wandering estimate beyond the resume radius does not wake it: the mean stays inside.
    state = next_state(state, np.array([1.05e-3, 0.0]), target, 1e-3, 1e-3)
    assert state.holding and state.mean == pytest.approx((0.975e-3, 0.0))
    for _ in range(3):  # the robot was pushed: the mean leaves, the MPC resumes
        state = next_state(state, np.array([3e-3, 0.0]), target, 1e-3, 1e-3)
    assert not state.holding and state == HoldState()


def test_the_terminal_mode_is_scaled_by_the_camera_noise_and_absent_on_the_ideal_plant():
    problem = configure(load_problem("point_to_point"), "nmpc-rti", {"dt": 0.12, "steps": 60})
    assert position_noise(problem) == 0.0  # the ideal plant: the controller sees the truth
    twin = dataclasses.replace(problem, plant=PlantKind.KHEPERA)
    assert position_noise(twin) == twin.twin.camera_sigma_m == 1e-3
    controller = make_controller("nmpc-rti")
    controller.reset(problem)
    for k in range(60):  # on the ideal plant the MPC runs every sample, down to micrometres
        command = controller.step(0.12 * k, np.array([0.45 + 1e-4, 0.45, 0.3]), problem.reference)
        assert command.info.iterations == 1
    controller.reset(twin)
    held = controller.step(0.0, np.array([0.45 + 1e-4, 0.45, 0.3]), twin.reference)
    assert (held.v, held.omega, held.info.iterations) == (0.0, 0.0, 0)


def test_trajectories_keep_their_heading_residual_and_the_aim_has_its_own_cache_entry():
    sine = configure(load_problem("sine"), "nmpc-rti", {"horizon.Np": 6})
    point = dataclasses.replace(sine, reference=load_problem("point_to_point").reference)
    rti = make_controller("nmpc-rti", {"compiled": True})
    assert rti.export(sine).kind == "nmpc-rti" and rti.export(point).kind == "nmpc-rti-aim"
    assert rti.export(sine).key != rti.export(point).key
    given = make_controller("nmpc-rti", {"compiled": True, "point_heading": "target"})
    assert given.export(point).kind == "nmpc-rti"


def test_the_hold_radii_are_checked():
    with pytest.raises(ProblemError, match="controller.hold_resume"):
        make_controller("nmpc-rti", {"hold_enter": 1.0, "hold_resume": 0.5})
    with pytest.raises(ProblemError, match="controller.hold_enter"):
        make_controller("nmpc-rti", {"hold_enter": 5.0, "hold_resume": 5.0})
    assert make_controller("nmpc-rti", {"hold_enter": 0.0, "hold_resume": 0.0}).params.hold_enter == 0.0


def test_the_arrival_heading_is_free_unless_the_problem_gives_one():
    from nmpc_khepera.controllers.nmpc import build_ocp

    free = configure(load_problem("point_to_point"), "nmpc-rti", {})
    given = configure(load_problem("point_to_point"), "nmpc-rti", {"reference.heading": 1.0})
    assert free.reference.heading is None and build_ocp(free, make_controller("nmpc-rti").params).weights.aim
    assert not build_ocp(given, make_controller("nmpc-rti").params).weights.aim
    assert build_ocp(given, make_controller("nmpc-rti", {"point_heading": "aim"}).params).weights.aim
    # On the ideal plant the given heading is reached; the free one is reported either way.
    ended = nmpc_khepera.simulate(load_problem("point_to_point"), "nmpc-rti", plant="ideal",
                                  settings={"reference.heading": 1.0, "steps": 1500})
    assert ended.metrics["final_position_error_m"] < 0.005
    assert abs(ended.metrics["final_heading_error_rad"]) < 0.05
    free_run = nmpc_khepera.simulate(load_problem("point_to_point"), "nmpc-rti", plant="ideal",
                                     settings={"steps": 1500})
    assert free_run.metrics["final_position_error_m"] < 0.005
    assert free_run.metrics["final_heading_error_rad"] is not None
