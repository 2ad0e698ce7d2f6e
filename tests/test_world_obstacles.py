"""Obstacles in the world: a physical contact with the walls, what the IR sensors see, the twin stops at them."""

import math

import numpy as np
import pytest

from nmpc_khepera.command import Command
from nmpc_khepera.metrics import compute_metrics
from nmpc_khepera.model import Motors, WheelMotor
from nmpc_khepera.plant.khepera import KheperaTwin
from nmpc_khepera.problem import TwinSettings
from nmpc_khepera.trajectory import Trajectory
from nmpc_khepera.world import (
    PROXIMITY_ANGLES_RAD,
    Arena,
    Obstacle,
    contact,
    obstacle_clearance,
    proximity,
    sensor_distances,
)

R = 0.0275  # the Khepera's body radius, 55 mm / 2
BOX = Arena(-0.2, 0.2, -0.2, 0.2)
POST = Obstacle(0.1, 0.0, 0.02)


def test_a_body_inside_a_post_is_pushed_back_radially_to_its_edge():
    pose, touching = contact(None, np.array([0.08, 0.01, 0.7]), obstacles=(POST,))
    assert touching and pose[2] == 0.7  # the heading is left to the wheels
    reach = 0.02 + R
    direction = np.array([-0.02, 0.01]) / math.hypot(0.02, 0.01)  # from the post's centre to the body's
    np.testing.assert_allclose(pose[:2], np.array([0.1, 0.0]) + reach * direction, atol=1e-15)
    assert POST.clearance(*pose[:2]) == pytest.approx(0.0, abs=1e-15)


def test_a_body_clear_of_every_post_is_left_alone_and_one_at_its_edge_touches():
    clear = np.array([0.1 - 0.02 - R - 1e-6, 0.0, 0.0])
    pose, touching = contact(None, clear, obstacles=(POST, Obstacle(-0.1, 0.1, 0.03)))
    assert not touching and pose.tolist() == clear.tolist() and pose is not clear
    assert contact(None, np.array([0.1 - 0.02 - R, 0.0, 0.0]), obstacles=(POST,))[1]
    assert contact(BOX, clear, obstacles=())[1] is False  # walls far, no post: the arena alone


def test_a_post_near_a_wall_holds_the_body_in_the_corner_they_make():
    # The post's keep-out circle (radius r + R) crosses the wall's line x = 0.2 − R at y = ±0.0212: a body
    # driven into both ends at that corner, on both, through neither.
    post = Obstacle(0.13, 0.0, 0.02)
    line = 0.2 - R
    corner = math.sqrt((0.02 + R) ** 2 - (line - 0.13) ** 2)
    for start in ((0.18, 0.01), (0.175, 0.001), (0.171, 0.015), (0.2, 0.0001)):
        pose, touching = contact(BOX, np.array([*start, 0.0]), obstacles=(post,))
        assert touching
        assert pose[0] == pytest.approx(line, abs=1e-12) and pose[1] == pytest.approx(corner, abs=1e-12)
        assert BOX.contains(pose[0], pose[1], R - 1e-12) and post.clearance(*pose[:2]) > -1e-12
    # A pocket narrower than the body (1 cm between the post and the wall): the walls still hold it.
    pocket = Obstacle(0.2 - 0.01 - 0.02, 0.0, 0.02)
    for start in ((0.19, 0.01), (0.17, -0.03), (0.16, 0.0)):
        pose, _ = contact(BOX, np.array([*start, 0.0]), obstacles=(pocket,))
        assert BOX.contains(pose[0], pose[1], R - 1e-12) and pocket.clearance(*pose[:2]) > -1e-9


def test_two_posts_close_together_do_not_push_the_body_into_one_another():
    a, b = Obstacle(0.0, 0.03, 0.02), Obstacle(0.0, -0.03, 0.02)  # 2 cm apart: the body cannot pass
    pose, touching = contact(None, np.array([0.01, 0.001, 0.0]), obstacles=(a, b))
    assert touching and min(a.clearance(*pose[:2]), b.clearance(*pose[:2])) > -1e-9


def test_the_ray_to_a_post_is_the_hand_computed_circle_intersection():
    x = 0.1 - 0.02 - R - 0.02  # the body's front 2 cm from the post ahead
    distances = sensor_distances(None, (x, 0.0, 0.0), (POST,))
    for index in (2, 3):  # ±10°: the rim point p, the ray c, the smaller root of |p + t c − o| = r
        angle = PROXIMITY_ANGLES_RAD[index]
        c = np.array([math.cos(angle), math.sin(angle)])
        p = np.array([x, 0.0]) + R * c
        f = p - np.array([0.1, 0.0])
        b = float(f @ c)
        t = -b - math.sqrt(b * b - (f @ f - 0.02**2))
        assert distances[index] == pytest.approx(t, abs=1e-12)
    assert distances[2] == pytest.approx(distances[3], abs=1e-15) and 0.02 < distances[2] < 0.025
    assert math.isinf(distances[0]) and math.isinf(distances[6])  # sideways and behind: it misses
    # Behind the robot, the same post is not seen by the front sensors but by the back ones.
    behind = sensor_distances(None, (x, 0.0, math.pi), (POST,))
    assert math.isinf(behind[2]) and math.isinf(behind[3]) and behind[6] < 0.05 and behind[7] < 0.05


def test_the_nearest_of_walls_and_posts_counts_and_a_sensor_in_contact_reads_the_top():
    arena = Arena(-0.2, 0.15, -0.2, 0.2)
    x = 0.1 - 0.02 - R - 0.03
    walls_only = sensor_distances(arena, (x, 0.0, 0.0))
    both = sensor_distances(arena, (x, 0.0, 0.0), (POST,))
    posts_only = sensor_distances(None, (x, 0.0, 0.0), (POST,))
    assert both == tuple(min(w, p) for w, p in zip(walls_only, posts_only))
    assert both[2] == posts_only[2] < walls_only[2]  # the post stands between the robot and the wall
    touching = proximity(None, (0.1 - 0.02 - R, 0.0, 0.0), sigma=0.0, obstacles=(POST,))
    assert touching[2] == touching[3] > 900 and touching[0] == 5  # at ±10° the rays meet the post within 1 mm
    assert proximity(None, (0.1 - 0.02 - R, 0.0, 0.0), sigma=0.0) == (5,) * 8  # without it: nothing near


def test_front_readings_rise_towards_a_post():
    readings = [sum(proximity(None, (x, 0.0, 0.0), sigma=0.0, obstacles=(POST,))[2:4])
                for x in np.linspace(-0.1, 0.1 - 0.02 - R, 40)]
    assert readings[0] == 10 and readings[-1] > 1800
    assert np.all(np.diff(readings) >= 0) and len(set(readings)) > 10  # rising over the last 5 cm


def test_obstacle_clearance_is_the_smallest_gap_elementwise():
    other = Obstacle(-0.1, 0.0, 0.05)
    x, y = np.array([0.0, 0.1, -0.1]), np.array([0.0, 0.1, 0.0])
    expected = [min(POST.clearance(a, b), other.clearance(a, b)) for a, b in zip(x, y)]
    np.testing.assert_allclose(obstacle_clearance((POST, other), x, y), expected, atol=1e-15)
    assert np.all(np.isinf(obstacle_clearance((), x, y)))


def _trajectory(times, poses) -> Trajectory:
    poses = np.asarray(poses)
    n = len(poses)
    zeros = np.zeros(n)
    return Trajectory(
        t=np.asarray(times), x=poses[:, 0], y=poses[:, 1], theta=poses[:, 2], x_ref=0.05 * np.asarray(times),
        y_ref=zeros.copy(), theta_ref=zeros.copy(), v=zeros + 0.05, omega=zeros.copy(), v_left=zeros + 0.05,
        v_right=zeros + 0.05, solve_time_s=zeros.copy(), status=np.array(["ok"] * n, dtype=object),
        iterations=np.zeros(n, int), v_ref=zeros + 0.05, omega_ref=zeros.copy(), v_left_applied=zeros + 0.05,
        v_right_applied=zeros + 0.05,
    )  # fmt: skip


def test_a_twin_driven_into_a_post_stops_at_it_and_the_run_ends_in_collision():
    # A post on the x_axis reference's line; the robot drives straight along it, ignoring the post.
    post = Obstacle(0.15, 0.0, 0.02)
    exact = TwinSettings(motors=Motors(WheelMotor(time_constant_s=1e-3), WheelMotor(time_constant_s=1e-3)))
    twin = KheperaTwin(exact, seed=0, obstacles=(post,))
    times, poses = [0.0], [twin.reset((0.0, 0.0, 0.0))]
    for k in range(1, 61):  # 6 s at 0.05 m/s: 0.3 m of wheel travel, the post's edge at 0.1025 m
        poses.append(twin.apply(Command(0.05, 0.0), 0.1).state)
        times.append(0.1 * k)
    poses = np.array(poses)
    assert twin.touching
    assert poses[-1][0] == pytest.approx(0.15 - 0.02 - R, abs=1e-12) and poses[-1][1] == 0.0  # held at its edge
    assert np.all(poses[:, 0] <= 0.15 - 0.02 - R + 1e-12)  # never into it
    assert twin.encoders.mean() * 0.08e-3 > 0.25  # the wheels slipped on: the encoders kept counting
    # Scored with the post, the run is a collision; without it, tracking; the clearance is None then.
    metrics = compute_metrics(_trajectory(times, poses), "x_axis", "straight", "khepera", 0.1, obstacles=(post,))
    assert metrics["outcome"] == "collision" and abs(metrics["min_clearance_m"]) <= 1e-9
    free = compute_metrics(_trajectory(times, poses), "x_axis", "straight", "khepera", 0.1)
    assert free["outcome"] == "tracking" and free["min_clearance_m"] is None
    # Short of the post, the clearance is the gap at the closest pose: no collision.
    early = compute_metrics(_trajectory(times[:11], poses[:11]), "x_axis", "straight", "khepera", 0.1,
                            obstacles=(post,))
    assert early["outcome"] == "tracking"
    assert early["min_clearance_m"] == pytest.approx(0.15 - 0.02 - R - poses[10][0], abs=1e-12)
    assert early["min_clearance_m"] > 0.04


def test_the_twin_slides_along_a_post_it_meets_at_an_angle_and_reads_it():
    post = Obstacle(0.1, 0.0, 0.02)
    twin = KheperaTwin(seed=0, obstacles=(post,))
    twin.reset((0.0, 0.01, 0.0))  # aimed 1 cm off the post's centre
    seen, touched, highest = 0, 0, 0.0
    for _ in range(60):
        twin.apply(Command(0.05, 0.0), 0.1)
        assert post.clearance(*twin.state[:2]) > -1e-12
        touched += twin.touching
        seen = max(seen, *twin.proximity()[1:4])
        highest = max(highest, twin.state[1])
    assert touched >= 5 and seen > 900  # it pressed on the post for a while, the front sensors saw it
    # Pushed round its side to the top of its keep-out circle, then on past it.
    assert highest == pytest.approx(0.02 + R, abs=2e-4) and twin.state[0] > 0.15 and not twin.touching
