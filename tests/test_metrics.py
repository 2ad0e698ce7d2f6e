import numpy as np
import pytest

from nmpc_khepera import jsonio
from nmpc_khepera.metrics import TIMING_KEYS, Outcome, compute_metrics, outcome, tracking_errors, wheel_sign_changes
from nmpc_khepera.model import SPEED_UNIT_M_S
from nmpc_khepera.trajectory import Trajectory
from nmpc_khepera.world import BODY_RADIUS_M, Arena


def make_trajectory(x, y, theta, theta_ref, solve=None):
    n = len(x)
    zeros = np.zeros(n)
    status = np.array(["ok"] * (n - 1) + ["stopped"], dtype=object)
    return Trajectory(
        t=np.arange(n) * 0.5, x=np.asarray(x, float), y=np.asarray(y, float), theta=np.asarray(theta, float),
        x_ref=zeros.copy(), y_ref=zeros.copy(), theta_ref=np.asarray(theta_ref, float),
        v=zeros.copy(), omega=zeros.copy(), v_left=zeros.copy(), v_right=zeros.copy(),
        solve_time_s=np.asarray(solve if solve is not None else zeros, float), status=status,
        iterations=np.zeros(n, int), v_ref=zeros.copy(), omega_ref=zeros.copy(),
        v_left_applied=zeros.copy(), v_right_applied=zeros.copy(),
    )  # fmt: skip


def test_metrics_against_hand_computed_values():
    # Reference at the origin; errors 3-4-5 triangles of known size.
    tr = make_trajectory(x=[3, 0, 0, 0, 0.3], y=[4, 1, 2, 0, 0.4], theta=[0, 0, 0, 0, 3.0],
                         theta_ref=[0, 0, 0, 0, -3.0],
                         solve=[1, 2, 3, 4, 0])
    m = compute_metrics(tr, "p", "c", "ideal", 0.5)
    position = np.array([5, 1, 2, 0, 0.5])
    assert m["rms_position_error_m"] == pytest.approx(np.sqrt(np.mean(position**2)))
    assert m["max_position_error_m"] == 5
    assert m["final_position_error_m"] == pytest.approx(0.5)
    assert m["final_heading_error_rad"] == pytest.approx(6.0 - 2 * np.pi)  # wrapped
    # Tail: t ≥ 1 s, i.e. rows 2, 3, 4.
    assert m["rms_position_error_tail_m"] == pytest.approx(np.sqrt((4 + 0 + 0.25) / 3))
    assert m["solve_time_median_s"] == 2.5 and m["solve_time_max_s"] == 4  # the final stop is excluded
    assert set(TIMING_KEYS) <= set(m)
    assert m["steps"] == 4 and m["status_counts"] == {"ok": 4, "stopped": 1}
    assert m["wheel_limit_exceeded_steps"] == 0


def test_wheel_limit_excess_is_counted():
    tr = make_trajectory(x=[0, 0, 0], y=[0, 0, 0], theta=[0, 0, 0], theta_ref=[0, 0, 0])
    tr.v_left[:] = [0.5, -1.2, 0.0]
    tr.v_right[:] = [1.0 + 1e-12, 0.3, 0.0]
    assert compute_metrics(tr, "p", "c", "ideal", 0.5, wheel_limit=1.0)["wheel_limit_exceeded_steps"] == 1


def test_lateral_error_sign_convention():
    # Heading +x: left of the path (y > 0) is positive.
    tr = make_trajectory(x=[0.1, 0], y=[0.2, -0.3], theta=[0, 0], theta_ref=[0, 0])
    np.testing.assert_allclose(tracking_errors(tr)["lateral"], [0.2, -0.3])
    # Heading +y: left of the path is −x.
    tr = make_trajectory(x=[0.1, -0.2], y=[0.5, 0], theta=[0, 0], theta_ref=[np.pi / 2] * 2)
    np.testing.assert_allclose(tracking_errors(tr)["lateral"], [-0.1, 0.2], atol=1e-15)


def test_behaviour_of_fixed_target_runs():
    from nmpc_khepera.metrics import behaviour

    t = np.linspace(0, 10, 101)
    still = make_trajectory(x=np.exp(-t), y=0 * t, theta=0 * t, theta_ref=0 * t)
    assert behaviour(still, np.hypot(still.x, still.y)) == "settles"
    wobble = make_trajectory(x=0.004 * np.sin(5 * t), y=0 * t, theta=0 * t, theta_ref=0 * t)
    assert behaviour(wobble, np.abs(wobble.x)) == "chatters"
    swing = make_trajectory(x=0.05 * np.sin(t), y=0 * t, theta=0 * t, theta_ref=0 * t)
    assert behaviour(swing, np.abs(swing.x)) == "oscillates"
    away = make_trajectory(x=0.01 + t, y=0 * t, theta=0 * t, theta_ref=0 * t)
    assert behaviour(away, np.abs(away.x)) == "diverges"


def test_settling_time_effort_and_chatter():
    from nmpc_khepera.metrics import settling_time

    t = np.arange(6) * 1.0
    assert settling_time(t, np.array([0.02, 0.01, 0.004, 0.006, 0.001, 0.0])) == 4.0
    assert settling_time(t, np.full(6, 0.001)) == 0.0
    assert settling_time(t, np.full(6, 0.1)) == float("inf")
    tr = make_trajectory(x=[0, 0, 0, 0, 0], y=[0] * 5, theta=[0] * 5, theta_ref=[0] * 5)
    tr.v[:] = [0.1, 0.1, 0.1, 0.1, 0.0]
    tr.omega[:] = [1.0, -1.0, 1.0, -1.0, 0.0]
    m = compute_metrics(tr, "p", "c", "ideal", 0.5)
    expected = 4 * 0.5 * (0.1**2 + (0.053 / 2) ** 2)
    assert m["control_effort"] == pytest.approx(expected)
    # ω flips sign every sample, but the applied wheels are zero: no wheel chatter
    assert m["wheel_sign_changes_last_2s"] == 0 and "omega_sign_changes_last_2s" not in m


def at_rest_trajectory(n, dt=0.01, omega=None, left=None, right=None):
    """A robot standing at the target; commanded ω and applied wheel speeds as given (default zero)."""
    tr = make_trajectory(x=np.zeros(n), y=np.zeros(n), theta=np.zeros(n), theta_ref=np.zeros(n))
    tr.t = np.arange(n) * dt
    if omega is not None:
        tr.omega[:] = omega
    if left is not None:
        tr.v_left_applied[:] = left
    if right is not None:
        tr.v_right_applied[:] = right
    return tr


def test_wheel_sign_changes_ignore_flicker_below_one_quantum():
    n = 301  # 3 s at 10 ms
    flicker = np.where(np.arange(n) % 2, 1.0, -1.0) * 0.1  # ω = ±0.1 rad/s: wheels ±2.65 mm/s, under 8 mm/s / 2
    wheels = flicker * 0.053 / 2
    tr = at_rest_trajectory(n, omega=flicker, left=-wheels, right=wheels)
    assert wheel_sign_changes(tr) == 0
    assert compute_metrics(tr, "p", "c", "ideal", 0.01)["wheel_sign_changes_last_2s"] == 0


def test_wheel_sign_changes_count_real_flips_skipping_zeros():
    q = SPEED_UNIT_M_S
    # t = 0 … 4 s, 1 s apart: the window t ≥ 2 s holds the last three rows.
    left = [5 * q, -5 * q, 2 * q, 0.0, -1.2 * q]  # in the window: +2, 0, −1 → one flip (the zero skipped)
    right = [-q, q, -3 * q, 2.6 * q, 0.4 * q]  # in the window: −3, +3, 0 → one flip (0.4 rounds to 0)
    tr = at_rest_trajectory(5, dt=1.0, left=left, right=right)
    assert wheel_sign_changes(tr) == 2
    assert wheel_sign_changes(tr, window_s=4.0) == 6  # the whole run: left +5,−5,+2,−1 (3); right −1,+1,−3,+3 (3)
    assert compute_metrics(tr, "p", "c", "ideal", 1.0)["wheel_sign_changes_last_2s"] == 2


def test_wheel_sign_changes_of_a_twin_run_with_tiny_alternating_omega():
    import dataclasses

    from nmpc_khepera.command import Command, SolveInfo, Status
    from nmpc_khepera.controllers.base import Controller
    from nmpc_khepera.loop import closed_loop
    from nmpc_khepera.plant import make_plant
    from nmpc_khepera.problem import PlantKind, load_problem

    class Flicker(Controller):
        name = "flicker"

        def __init__(self, omega):
            super().__init__()
            self.omega = omega

        def reset(self, problem):
            self.sign = 1.0

        def feedback(self, t, x_hat, reference):
            self.sign = -self.sign
            return Command(0.0, self.sign * self.omega, SolveInfo(Status.OK, 1, 0.0))

    problem = dataclasses.replace(load_problem("ebcuf_origin"), steps=300, plant=PlantKind.KHEPERA)
    quiet = closed_loop(problem, Flicker(0.05), make_plant(problem, 0))  # wheels ±1.3 mm/s: rounds to 0
    assert np.any(quiet.omega != 0) and wheel_sign_changes(quiet) == 0
    loud = closed_loop(problem, Flicker(1.0), make_plant(problem, 0))  # wheels ±26.5 mm/s: ±3 units
    units = np.rint(loud.v_left_applied[loud.t >= loud.t[-1] - 2.0] / SPEED_UNIT_M_S)
    nonzero = np.sign(units[units != 0])
    expected = 2 * int(np.sum(nonzero[1:] != nonzero[:-1]))  # the right wheel mirrors the left
    assert expected > 50 and wheel_sign_changes(loud) == expected


def point_run(position, left, dt=0.5):
    """A point-target run along x towards the origin; the applied wheel speeds (both) as given."""
    n = len(position)
    tr = make_trajectory(x=position, y=np.zeros(n), theta=np.zeros(n), theta_ref=np.zeros(n))
    tr.t = np.arange(n) * dt
    tr.v_left_applied[:] = left
    tr.v_right_applied[:] = left
    return tr


def test_point_target_metrics_by_hand():
    # t = 0, 0.5, …, 3 s. Within 5 mm from row 2 (t = 1 s), within 1 mm from row 3 (t = 1.5 s);
    # the wheels stop from row 3: at rest and within 5 mm from t = 1.5 s, 1.5 s ≥ 1 s before the end.
    tr = point_run([0.02, 0.01, 0.004, 0.0008, 0.0005, 0.0, 0.0], [0.01, 0.01, 0.01, 0, 0, 0, 0])
    tr.theta[-1], tr.theta_ref[:] = 0.5, 3.0
    m = compute_metrics(tr, "p", "c", "ideal", 0.5, reference_kind="point")
    assert m["outcome"] == "reached" and m["reached"] is True
    assert m["time_to_5mm_s"] == 1.0 and m["time_to_1mm_s"] == 1.5
    assert m["final_position_error_m"] == 0.0
    assert m["final_heading_error_rad"] == pytest.approx(0.5 - 3.0)
    assert m["path_length_m"] == pytest.approx(0.02)
    assert m["effort_m2_s"] == pytest.approx(3 * 0.5 * (0.01**2 + 0.01**2))
    # Inferred without the kind: a fixed reference is a point.
    assert compute_metrics(tr, "p", "c", "ideal", 0.5)["reached"] is True


def test_reached_needs_one_second_at_rest_within_5mm():
    position = [0.02, 0.004, 0.004, 0.004, 0.004, 0.004, 0.004]  # within 5 mm from t = 0.5 s
    exactly = point_run(position, [0.01, 0.01, 0.01, 0.01, 0, 0, 0])  # at rest from t = 2 s: 1 s before t_N = 3 s
    assert outcome(exactly, "point") is Outcome.REACHED
    short = point_run(position, [0.01, 0.01, 0.01, 0.01, 0.01, 0, 0])  # at rest from t = 2.5 s: 0.5 s
    m = compute_metrics(short, "p", "c", "ideal", 0.5, reference_kind="point")
    assert m["outcome"] == "tracking" and m["reached"] is False and m["time_to_5mm_s"] == 0.5
    creeping = point_run(position, [0.01, 0.01, 0.01, 0.007, 0.007, 0.007, 0])  # 7 mm/s: below one quantum
    assert outcome(creeping, "point") is Outcome.REACHED
    away = point_run([0.02, 0.004, 0.004, 0.004, 0.004, 0.006, 0.004], [0] * 7)  # out of the band at t = 2.5 s
    m = compute_metrics(away, "p", "c", "ideal", 0.5, reference_kind="point")
    assert m["reached"] is False and m["time_to_5mm_s"] == 3.0
    never = point_run([0.02] * 7, [0] * 7)
    m = compute_metrics(never, "p", "c", "ideal", 0.5, reference_kind="point")
    assert m["time_to_5mm_s"] is None and m["time_to_1mm_s"] is None and m["outcome"] == "tracking"
    text = jsonio.dumps(m)
    assert '"time_to_1mm_s": null' in text and "NaN" not in text and "Infinity" not in text


def test_trajectory_metrics_by_hand():
    tr = make_trajectory(x=[0.03, 0.0, 0.01, 0.0], y=[0.04, 0.0, 0.0, 0.0], theta=[0] * 4, theta_ref=[0] * 4)
    tr.x_ref[:] = tr.x_ref + np.array([0.0, 0.1, 0.2, 0.3])  # a moving reference along x
    tr.x[:] = tr.x + tr.x_ref
    tr.v_ref[:] = 0.2
    tr.v_left_applied[:] = [0.1, 0.2, 0.3, 0.0]
    tr.v_right_applied[:] = [0.1, 0.0, -0.1, 0.0]
    m = compute_metrics(tr, "p", "c", "ideal", 0.5, reference_kind="sine")
    assert m["outcome"] == "tracking"
    assert m["max_position_error_m"] == pytest.approx(0.05)
    assert m["rms_position_error_tail_m"] == pytest.approx(np.sqrt((0.01**2 + 0) / 2))  # t ≥ 0.75 s: rows 2, 3
    assert m["effort_m2_s"] == pytest.approx(0.5 * (0.02 + 0.04 + 0.1))
    assert m["path_length_m"] == pytest.approx(np.hypot(0.07, 0.04) + 0.11 + 0.09)
    assert m["reached"] is None and m["time_to_5mm_s"] is None and m["time_to_1mm_s"] is None


def test_outcome_collision_and_diverged_from_the_record():
    arena = Arena(-0.1, 0.1, -0.1, 0.1)
    edge = 0.1 - BODY_RADIUS_M
    held = point_run([0.0, 0.05, edge, edge, 0.0, 0.0, 0.0], [0] * 7)
    assert outcome(held, "point", arena) is Outcome.COLLISION
    assert outcome(held, "point") is Outcome.REACHED  # no arena: nothing to touch
    clear = point_run([0.0, 0.05, edge - 1e-6, 0.0, 0.0, 0.0, 0.0], [0] * 7)
    assert outcome(clear, "point", arena) is Outcome.REACHED
    held.status[3:] = "diverged"
    assert compute_metrics(held, "p", "c", "ideal", 0.5, reference_kind="point", arena=arena)["outcome"] == "diverged"
    assert {o.value for o in Outcome} == {"reached", "tracking", "diverged", "collision", "not_applicable"}


def test_min_clearance_is_the_smallest_body_gap_to_any_obstacle_and_contact_is_a_collision():
    from nmpc_khepera.metrics import min_clearance
    from nmpc_khepera.world import Obstacle

    posts = (Obstacle(0.1, 0.0, 0.02), Obstacle(-0.05, 0.05, 0.01))
    x, y = [0.0, 0.03, 0.05, np.nan, 0.02], [0.0, 0.01, 0.0, np.nan, 0.04]
    tr = make_trajectory(x, y, [0] * 5, [0] * 5)
    gaps = [min(np.hypot(a - p.x, b - p.y) - p.radius - BODY_RADIUS_M for p in posts)
            for a, b in zip(x, y) if np.isfinite(a)]
    assert min_clearance(tr, posts) == pytest.approx(min(gaps), abs=1e-15)
    assert min_clearance(tr, posts) == pytest.approx(0.1 - 0.05 - 0.02 - BODY_RADIUS_M, abs=1e-15)  # row 2
    assert min_clearance(tr, ()) is None
    m = compute_metrics(tr, "p", "c", "ideal", 0.5, obstacles=posts)
    assert m["min_clearance_m"] == min_clearance(tr, posts) > 0 and m["outcome"] == "tracking"
    assert compute_metrics(tr, "p", "c", "ideal", 0.5)["min_clearance_m"] is None  # the key is always there
    at_edge = make_trajectory([0.0, 0.1 - 0.02 - BODY_RADIUS_M], [0.0, 0.0], [0, 0], [0, 0])
    assert compute_metrics(at_edge, "p", "c", "ideal", 0.5, obstacles=posts)["outcome"] == "collision"
    assert outcome(at_edge, obstacles=posts) is Outcome.COLLISION
    short = make_trajectory([0.0, 0.1 - 0.02 - BODY_RADIUS_M - 1e-6], [0.0, 0.0], [0, 0], [0, 0])
    assert outcome(short, obstacles=posts) is Outcome.TRACKING
    json = jsonio.dumps(compute_metrics(tr, "p", "c", "ideal", 0.5))
    assert '"min_clearance_m": null' in json


def course_run(x, x_ref, moving, dt=0.5):
    """A run along x behind a moving reference at ``x_ref``; the wheels at 0.01 m/s where ``moving``, else at rest."""
    tr = point_run(x, [0.01 if m else 0.0 for m in moving], dt)
    tr.x_ref[:] = x_ref
    tr.v_ref[:] = np.r_[np.diff(x_ref) / dt, 0.0]
    return tr


def test_a_course_gets_the_point_metrics_at_its_last_waypoint_not_at_the_moving_reference():
    # The reference drives to (0.3, 0) by t = 1.5 s; the robot runs ahead, is within 5 mm of the end from
    # t = 1 s (of the reference only from t = 1.5 s), within 1 mm from 1.5 s, at rest from 1.5 s.
    x = [0.0, 0.2, 0.296, 0.2992, 0.2995, 0.2995, 0.2995, 0.2995, 0.2995, 0.2995]
    x_ref = [0.0, 0.1, 0.2, 0.3, 0.3, 0.3, 0.3, 0.3, 0.3, 0.3]
    tr = course_run(x, x_ref, [True] * 3 + [False] * 7)
    m = compute_metrics(tr, "p", "c", "ideal", 0.5, reference_kind="waypoints", end=(0.3, 0.0))
    assert m["time_to_5mm_s"] == 1.0 and m["time_to_1mm_s"] == 1.5
    assert m["reached"] is True and m["outcome"] == "reached" and m["time_to_finish_s"] == 1.5
    assert m["final_position_error_m"] == pytest.approx(0.0005)
    # The trajectory metrics stay on the moving reference.
    assert m["max_position_error_m"] == pytest.approx(0.1)
    assert m["rms_position_error_tail_m"] == pytest.approx(0.0005)  # t ≥ 2.25 s
    # At rest from 4 s only: 0.5 s before the end is not "for good".
    late = course_run(x, x_ref, [True] * 8 + [False] * 2)
    m = compute_metrics(late, "p", "c", "ideal", 0.5, reference_kind="waypoints", end=(0.3, 0.0))
    assert m["reached"] is False and m["time_to_finish_s"] is None and m["time_to_5mm_s"] == 1.0
    assert m["outcome"] == "tracking"
    # A trajectory has none of them; a course without its end point is a programming error.
    m = compute_metrics(tr, "p", "c", "ideal", 0.5, reference_kind="sine")
    assert m["reached"] is m["time_to_5mm_s"] is m["time_to_finish_s"] is None and m["outcome"] == "tracking"
    with pytest.raises(ValueError, match="end point"):
        compute_metrics(tr, "p", "c", "ideal", 0.5, reference_kind="waypoints")


def test_a_course_cut_short_is_scored_by_its_distance_to_the_end():
    # On the moving reference at every row, but the run stops 0.1 m before the last waypoint.
    tr = course_run([0.0, 0.1, 0.2], [0.0, 0.1, 0.2], [True, True, True])
    m = compute_metrics(tr, "p", "c", "ideal", 0.5, reference_kind="waypoints", end=(0.3, 0.04))
    assert m["rms_position_error_m"] == 0.0 and m["final_position_error_m"] == pytest.approx(np.hypot(0.1, 0.04))
    assert m["reached"] is False and m["time_to_5mm_s"] is None and m["time_to_finish_s"] is None


def test_run_metrics_gives_a_waypoints_problem_its_end_point():
    from nmpc_khepera.output import run_metrics
    from nmpc_khepera.problem import Problem
    from nmpc_khepera.references import Waypoints

    problem = Problem("course", Waypoints(points=((0.0, 0.0), (0.3, 0.0))), dt=0.5, steps=9)
    tr = course_run([0.0, 0.2, 0.296, *[0.2995] * 7], [0.0, 0.1, 0.2, *[0.3] * 7], [True] * 3 + [False] * 7)
    m = run_metrics(problem, "c", tr)
    assert m["time_to_5mm_s"] == 1.0 and m["time_to_finish_s"] == 1.5 and m["outcome"] == "reached"


def test_time_to_finish_of_a_point_target_and_max_slack():
    # Within 5 mm from t = 1 s, at rest from t = 1.5 s: finished at 1.5 s (as in the hand-computed point run).
    tr = point_run([0.02, 0.01, 0.004, 0.0008, 0.0005, 0.0, 0.0], [0.01, 0.01, 0.01, 0, 0, 0, 0])
    m = compute_metrics(tr, "p", "c", "ideal", 0.5, reference_kind="point")
    assert m["time_to_finish_s"] == 1.5 and m["time_to_5mm_s"] == 1.0
    assert m["max_slack_m"] is None and '"max_slack_m": null' in jsonio.dumps(m)  # no slack record
    tr.slack = np.array([0.0, 0.001, np.nan, 0.0003, 0.0, 0.0, 0.0])
    assert compute_metrics(tr, "p", "c", "ideal", 0.5)["max_slack_m"] == 0.001
    tr.slack[:] = 0.0
    assert compute_metrics(tr, "p", "c", "ideal", 0.5)["max_slack_m"] == 0.0
