from functools import partial

import numpy as np
import pytest

from nmpc_khepera.command import Command
from nmpc_khepera.estimation.kalman import KalmanSettings, LinearKf, PoseEkf, ekf_functions, heading_continuity
from nmpc_khepera.model import wrap_angle
from nmpc_khepera.plant import IdealPlant


def drive(seed=3, steps=600, dt=0.05):
    """A turning drive across ±π with noisy, dropped and outlying measurements."""
    rng = np.random.default_rng(seed)
    plant = IdealPlant()
    state = plant.reset((0.0, 0.0, 2.5))
    truth, measured, commands, outliers = [], [], [], []
    for k in range(steps):
        command = Command(0.05, 0.4 * np.sin(0.01 * k) + 0.3)
        truth.append(state.copy())
        z = state + rng.normal(0, [0.5e-3, 0.5e-3, 0.02])
        z[2] = wrap_angle(z[2])  # a detector reports headings in (−π, π]
        is_outlier = rng.random() < 0.05
        if is_outlier:
            angle = rng.uniform(0, 2 * np.pi)
            z[:2] += 0.05 * np.array([np.cos(angle), np.sin(angle)])
        dropped = rng.random() < 0.20
        measured.append(None if dropped else z)
        outliers.append(is_outlier and not dropped)
        commands.append(command)
        state = plant.apply(command, dt).state
    return np.array(truth), measured, commands, np.array(outliers), dt


def run_filter(filter_, truth, measured, commands, dt):
    filter_.reset(truth[0])
    estimates, predictions = [], []
    for k, (z, command) in enumerate(zip(measured, commands)):
        previous_command = commands[k - 1] if k else None
        before, covariance = filter_.pose.copy(), filter_.P.copy()
        filter_.predict(previous_command, dt)
        predictions.append(filter_.pose.copy())
        filter_.pose, filter_.P = before, covariance  # undo: update() predicts itself
        estimate = filter_.update(k * dt, z, previous_command)
        estimates.append(estimate)
    return estimates, np.array(predictions)


def test_ekf_beats_the_raw_measurement_and_gates_outliers():
    truth, measured, commands, outliers, dt = drive()
    ekf = PoseEkf()
    estimates, predictions = run_filter(ekf, truth, measured, commands, dt)
    poses = np.array([e.pose for e in estimates])
    available = np.array([z is not None for z in measured])
    raw = np.array([z for z in measured if z is not None])
    raw_error = np.hypot(*(raw[:, :2] - truth[available, :2]).T)
    ekf_error = np.hypot(*(poses[:, :2] - truth[:, :2]).T)
    assert np.sqrt(np.mean(ekf_error**2)) < np.sqrt(np.mean(raw_error**2))
    # No outlier moves the estimate by more than 2 mm from its prediction.
    moved = np.hypot(*(poses[outliers, :2] - predictions[outliers, :2]).T)
    assert outliers.sum() > 10 and moved.max() < 2e-3
    assert sum(e.rejected for e in estimates) >= outliers.sum() * 0.9
    # The heading estimate stays continuous across ±π (the drive turns several times).
    assert np.ptp(poses[:, 2]) > 2 * np.pi
    assert heading_continuity(poses[:, 2]) < 0.2


def test_prediction_only_steps_and_the_stale_flag():
    ekf = PoseEkf(KalmanSettings(stale_after=0.3))
    ekf.update(0.0, np.array([0.0, 0.0, 0.0]))
    estimate = ekf.update(0.1, None, Command(0.1, 0.0))
    np.testing.assert_allclose(estimate.pose, [0.01, 0.0, 0.0], atol=1e-12)  # exact unicycle prediction
    assert not estimate.stale and not estimate.accepted
    grown = ekf.update(0.5, None, Command(0.1, 0.0))
    assert grown.stale and np.trace(grown.covariance) > np.trace(estimate.covariance)
    fresh = ekf.update(0.55, np.array([0.055, 0.0, 0.0]), Command(0.1, 0.0))
    assert fresh.accepted and not fresh.stale


def test_no_estimate_before_the_first_measurement_and_nan_is_a_missing_frame():
    ekf = PoseEkf()
    assert ekf.update(0.0, None) is None
    ekf.update(0.1, np.array([1.0, 2.0, 3.0]))
    estimate = ekf.update(0.2, np.array([np.nan, 2.0, 3.0]), Command(0.0, 0.0))
    assert not estimate.accepted and np.all(np.isfinite(estimate.pose))


def test_linear_kf_option_smooths_too():
    truth, measured, commands, outliers, dt = drive(seed=5)
    estimates, _ = run_filter(LinearKf(KalmanSettings(gate=0.0)), truth, measured, commands, dt)
    assert all(np.all(np.isfinite(e.pose)) for e in estimates)
    estimate = LinearKf().update(0.0, np.array([0.1, 0.2, 0.3]))
    np.testing.assert_allclose(estimate.pose, [0.1, 0.2, 0.3])


@pytest.mark.parametrize("theta", [np.pi - 0.01, -np.pi + 0.01])
def test_residual_is_wrapped(theta):
    ekf = PoseEkf()
    ekf.update(0.0, np.array([0.0, 0.0, theta]))
    estimate = ekf.update(0.01, np.array([0.0, 0.0, -theta]))  # 0.02 rad away, across the branch cut
    assert abs(wrap_angle(estimate.pose[2] - theta)) < 0.03


def test_motor_prediction_is_the_lagging_wheels_mean_motion():
    from nmpc_khepera.estimation.kalman import MotorPrediction
    from nmpc_khepera.model import Motors, WheelMotor

    lag = 0.1
    prediction = MotorPrediction(Motors(WheelMotor(time_constant_s=lag), WheelMotor(time_constant_s=lag)))
    first = prediction.motion(Command(0.1, 0.0), 0.12)
    # From rest, the mean speed over h of a first-order lag: v (1 − τ/h (1 − e^{−h/τ})).
    assert first.v == pytest.approx(0.1 * (1 - lag / 0.12 * (1 - np.exp(-1.2))), rel=1e-9)
    assert first.omega == pytest.approx(0.0, abs=1e-12)
    later = [prediction.motion(Command(0.1, 0.0), 0.12).v for _ in range(20)][-1]
    assert later == pytest.approx(0.1, rel=1e-6)  # settled: the command itself


def test_with_wheel_pi_loops_the_predicted_motion_is_the_request():
    from nmpc_khepera.estimation.kalman import MotorPrediction
    from nmpc_khepera.model import Motors, WheelMotor

    prediction = MotorPrediction(Motors(WheelMotor(time_constant_s=0.1), WheelMotor(time_constant_s=0.1)),
                                 wheel_pi=True)
    motion = prediction.motion(Command(0.1, 0.5), 0.12)
    assert (motion.v, motion.omega) == (0.1, 0.5)


@pytest.mark.parametrize(("theta", "v"), [(0.7, 0.05), (-2.0, 0.2), (0.0, 0.0)])
def test_ekf_converges_to_the_steady_state_kalman_gain_of_control_dlqe(theta, v):
    # Driving straight (ω = 0) at a fixed heading, the EKF's linearisation A, B does not change along the way:
    # its covariance recursion is the linear Kalman filter's, and must settle on python-control's DLQE solution.
    import control

    settings, dt = KalmanSettings(gate=0.0), 0.12
    ekf = PoseEkf(settings)
    A = np.array([[1.0, 0.0, -v * np.sin(theta) * dt], [0.0, 1.0, v * np.cos(theta) * dt], [0.0, 0.0, 1.0]])
    # ∂/∂ω of the exact arc at ω = 0: the position bends by v dt²/2 to the left.
    B = np.array([[np.cos(theta) * dt, -v * np.sin(theta) * dt**2 / 2],
                  [np.sin(theta) * dt, v * np.cos(theta) * dt**2 / 2], [0.0, dt]])
    Q = (B @ np.diag([settings.speed_sigma**2, settings.turn_sigma**2]) @ B.T
         + np.diag([settings.drift_sigma**2, settings.drift_sigma**2, 0.0]) * dt)
    R = settings.R
    L, P_prior, _ = control.dlqe(A, np.eye(3), np.eye(3), Q, R)
    gain = np.linalg.solve(A, L)  # dlqe's L = A K is the predictor's gain; the filter's own is K = P⁻ (P⁻ + R)⁻¹
    command = Command(v, 0.0)
    pose = np.array([0.1, -0.2, theta])
    ekf.reset(pose, np.eye(3) * 1e-2)
    for k in range(1, 400):
        pose = pose + np.array([v * np.cos(theta), v * np.sin(theta), 0.0]) * dt  # the exact straight-line motion
        estimate = ekf.update(k * dt, pose, command)
    assert estimate.accepted
    P_posterior = estimate.covariance
    # The optimal gain in terms of the posterior covariance: K = P⁺ R⁻¹ (C = I).
    np.testing.assert_allclose(P_posterior @ np.linalg.inv(R), gain, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(P_posterior, P_prior - P_prior @ np.linalg.solve(P_prior + R, P_prior),
                               rtol=1e-8, atol=1e-16)


# Fusion at the capture time (docs/design.md §13.5): ``update(t, z, motion, captured_at=…)``.

def arc(pose, v, omega, h):
    """The exact unicycle step in closed form (independent of the model's CasADi arcs)."""
    x, y, theta = pose
    if abs(omega) < 1e-12:
        return np.array([x + v * h * np.cos(theta), y + v * h * np.sin(theta), theta])
    return np.array([x + v / omega * (np.sin(theta + omega * h) - np.sin(theta)),
                     y - v / omega * (np.cos(theta + omega * h) - np.cos(theta)), theta + omega * h])


def test_a_60_ms_old_measurement_fused_at_its_capture_time_beats_fusing_it_as_now():
    dt, lag, steps, sigma = 0.01, 0.06, 400, 1e-5
    delay = round(lag / dt)
    settings = KalmanSettings(position_sigma=sigma, heading_sigma=1e-4, speed_sigma=1e-4, turn_sigma=1e-3,
                              drift_sigma=1e-5)
    rng = np.random.default_rng(7)
    truth = [np.array([0.1, 0.2, 0.3])]
    command = Command(0.1, 1.0)  # a turning arc: 0.1 m/s on a 0.1 m radius
    for _ in range(steps):
        truth.append(arc(truth[-1], command.v, command.omega, dt))
    at_capture, as_now = PoseEkf(settings), PoseEkf(settings)
    errors = {"capture": [], "now": []}
    for k in range(delay, steps + 1):
        t = k * dt
        seen = truth[k - delay] + rng.normal(0, [sigma, sigma, 1e-4])
        motion = command if k > delay else None
        late = at_capture.update(t, seen, motion, captured_at=t - lag)
        naive = as_now.update(t, seen, motion)
        if k > delay + 100:  # settled
            errors["capture"].append(np.hypot(*(late.pose[:2] - truth[k][:2])))
            errors["now"].append(np.hypot(*(naive.pose[:2] - truth[k][:2])))
    capture, now = (np.sqrt(np.mean(np.square(errors[key]))) for key in ("capture", "now"))
    assert now > 3e-3  # the stale measurement lags 6 mm along the arc
    assert capture < now / 3 and capture < 1e-3
    assert at_capture.too_old == 0


ReferenceEkf = partial(PoseEkf, generated=False)


@pytest.mark.parametrize("make", [PoseEkf, ReferenceEkf, LinearKf], ids=["generated", "reference", "linear"])
def test_fusing_late_equals_replaying_the_measurements_in_time_order(make):
    # Times on a binary grid, so that t − lag is an update time exactly. A filter fed each
    # measurement late (lag = 4 samples) must give, at every t, what a filter that saw every
    # measurement at its own time (predicting only over the last 4 samples) gives.
    dt, delay, steps = 1 / 64, 4, 60
    rng = np.random.default_rng(11)
    commands = [Command(rng.uniform(0.0, 0.2), rng.uniform(-2, 2)) for _ in range(steps + 1)]
    truth = [np.array([0.0, 0.1, -0.5])]
    for k in range(1, steps + 1):
        truth.append(arc(truth[-1], commands[k].v, commands[k].omega, dt))
    seen = [p + rng.normal(0, [5e-4, 5e-4, 0.02]) for p in truth]

    late = make()
    for k in range(steps + 1):
        motion = commands[k] if k else None
        if k == 0:
            estimate = late.update(0.0, seen[0], None)
        elif k <= delay:
            estimate = late.update(k * dt, None, motion)  # nothing yet: the first late frame is on its way
        else:
            estimate = late.update(k * dt, seen[k - delay], motion, captured_at=(k - delay) * dt)
        replay, fused = make(), None
        for j in range(k + 1):
            expected = replay.update(j * dt, seen[j] if j <= max(k - delay, 0) else None, commands[j] if j else None)
            if j == (k - delay if k > delay else 0):
                fused = expected  # the replay's update with this step's measurement
        np.testing.assert_allclose(estimate.pose, expected.pose, rtol=0, atol=1e-12)
        np.testing.assert_allclose(estimate.covariance, expected.covariance, rtol=1e-9, atol=1e-18)
        if k == 0 or k > delay:
            assert (estimate.accepted, estimate.rejected) == (fused.accepted, fused.rejected)
        else:
            assert not estimate.accepted and not estimate.rejected
        assert estimate.stale == expected.stale
    assert late.too_old == 0


def old_update(filter_, t, measurement, command=None):
    """The update as it was before fusion at capture time, kept as an oracle (docs/design.md §3.5)."""
    z = None if measurement is None else np.asarray(measurement, dtype=float)
    if z is not None and not np.all(np.isfinite(z)):
        z = None
    if filter_.pose is None:
        if z is None:
            return None
        filter_.pose, filter_._t = z.copy(), t
        filter_.P = filter_.settings.R.copy()
        filter_._t_measured = t
        return (filter_.pose.copy(), filter_.P.copy(), False, True, False)
    dt = max(t - (filter_._t if filter_._t is not None else t), 0.0)
    filter_.predict(command, dt)
    filter_._t = t
    accepted = rejected = False
    if z is not None:
        innovation = z - filter_.pose
        innovation[2] = wrap_angle(innovation[2])
        S_inv = np.linalg.inv(filter_.P + filter_.settings.R)
        distance = float(innovation @ S_inv @ innovation)
        if filter_.settings.gate and distance > filter_.settings.gate:
            rejected = True
            filter_._rejections += 1
            if filter_._rejections >= filter_.settings.reacquire_after:
                filter_.pose, filter_.P = z.copy(), filter_.settings.R.copy()
                filter_._rejections, rejected, accepted = 0, False, True
                filter_._t_measured = t
        else:
            filter_._rejections = 0
            K = filter_.P @ S_inv
            filter_.pose = filter_.pose + K @ innovation
            filter_.P = (np.eye(3) - K) @ filter_.P
            filter_.P = (filter_.P + filter_.P.T) / 2
            accepted = True
            filter_._t_measured = t
    stale = filter_._t_measured is None or t - filter_._t_measured > filter_.settings.stale_after
    return (filter_.pose.copy(), filter_.P.copy(), stale, accepted, rejected)


def _noisy_drive(steps: int, nan_frames: bool, seed: int = 2):
    """(t, z, command) of a random drive: uneven sampling, missing frames, outliers and (optionally) NaN frames."""
    rng = np.random.default_rng(seed)
    pose, t = np.zeros(3), 0.0
    for k in range(steps):
        t += rng.uniform(0.005, 0.02)
        command = Command(rng.uniform(-0.1, 0.2), rng.uniform(-2, 2)) if k else None
        if command is not None:
            pose = arc(pose, command.v, command.omega, 0.01)
        draw = rng.random()
        z = None if draw < 0.1 else pose + rng.normal(0, [5e-4, 5e-4, 0.02]) + (0.05 if draw < 0.15 else 0.0)
        if nan_frames and draw > 0.98:
            z = np.array([np.nan, 0.0, 0.0])
        yield t, z, command


@pytest.mark.parametrize("make", [ReferenceEkf, LinearKf], ids=["reference", "linear"])
def test_captured_now_or_none_is_bit_identical_to_the_update_without_capture_times(make):
    # The oracle's correction is numpy's: bit for bit it is the reference filter's (the generated one: below).
    settings = KalmanSettings(reacquire_after=3, stale_after=0.05)
    oracle, unstamped, stamped = make(settings), make(settings), make(settings)
    for t, z, command in _noisy_drive(1500, nan_frames=True):
        expected = old_update(oracle, t, z, command)
        for filter_, captured_at in ((unstamped, None), (stamped, t)):
            estimate = filter_.update(t, z, command, captured_at=captured_at)
            if expected is None:
                assert estimate is None
                continue
            assert np.array_equal(estimate.pose, expected[0]) and np.array_equal(estimate.covariance, expected[1])
            assert (estimate.stale, estimate.accepted, estimate.rejected) == expected[2:]
    assert unstamped.too_old == stamped.too_old == 0


def test_measurements_out_of_order_or_older_than_the_history_are_dropped_and_counted():
    dt, command = 0.01, Command(0.1, 0.5)

    def truth(t):
        return arc(np.zeros(3), command.v, command.omega, t)

    ekf = PoseEkf()
    ekf.update(0.0, truth(0.0))
    for k in range(1, 50):
        ekf.update(k * dt, None, command)
    t = 50 * dt
    fused = ekf.update(t, truth(t - 0.03), command, captured_at=t - 0.03)  # late, within the history: fused
    assert fused.accepted and ekf.too_old == 0
    # Older than the measurement just fused: dropped, the step is a prediction only.
    before = ekf.pose.copy(), ekf.P.copy()
    dropped = ekf.update(t + dt, truth(t - 0.05), command, captured_at=t - 0.05)
    assert not dropped.accepted and not dropped.rejected and ekf.too_old == 1
    check = PoseEkf()
    check.reset(*before)
    check._t = t
    expected = check.update(t + dt, None, command)
    np.testing.assert_array_equal(dropped.pose, expected.pose)
    np.testing.assert_array_equal(dropped.covariance, expected.covariance)
    # Older than the history (1 s by default): dropped too.
    for k in range(2, 200):
        ekf.update(t + k * dt, None, command)
    now = t + 200 * dt
    ancient = ekf.update(now, truth(now - 1.5), command, captured_at=now - 1.5)
    assert not ancient.accepted and not ancient.rejected and ekf.too_old == 2
    # Within the history and after the last fused one: fused, and staleness counts from its capture.
    recent = ekf.update(now + dt, truth(now - 0.6), command, captured_at=now - 0.6)
    assert recent.accepted and ekf.too_old == 2 and recent.stale  # 0.61 s old > stale_after = 0.5 s
    assert not ekf.update(now + 2 * dt, truth(now - 0.1), command, captured_at=now - 0.1).stale
    assert abs(ekf.pose[0] - truth(now + 2 * dt)[0]) < 1e-3


def test_the_history_is_bounded():
    ekf = PoseEkf(KalmanSettings(history_s=0.2))
    ekf.update(0.0, np.zeros(3))
    for k in range(1, 1000):
        ekf.update(k * 1e-3, None, Command(0.1, 0.0))
    assert len(ekf._history) <= 201 and ekf._history[0].t >= 0.999 - 0.2 - 1e-3
    assert not ekf.update(1.0, np.zeros(3), Command(0.1, 0.0), captured_at=0.7).accepted and ekf.too_old == 1


def test_the_first_measurement_late_starts_at_its_capture_time():
    ekf = PoseEkf()
    estimate = ekf.update(1.0, np.array([0.0, 0.0, 0.0]), Command(0.1, 0.0), captured_at=0.94)
    np.testing.assert_allclose(estimate.pose, [0.006, 0.0, 0.0], atol=1e-12)  # predicted over the 60 ms
    assert estimate.accepted and not estimate.stale


# The generated EKF (one CasADi function per step) against the numpy reference (``generated=False``).

def random_drive(seed, steps, settings):
    """Update a generated and a reference EKF alike through a random drive; yield z, its lag and both estimates.

    Random commands and update intervals; the heading turns through several ±π wraps (measurements
    wrapped to (−π, π]); 10 % missing frames, 2 % NaN frames, 6 % outliers 5 cm off (some in runs, to
    reacquire), and 30 % of the frames late by up to 8 samples (some older than the last fused one).
    """
    rng = np.random.default_rng(seed)
    generated, reference = PoseEkf(settings), PoseEkf(settings, generated=False)
    poses, times, t = [np.array([0.2, -0.1, 3.0])], [0.0], 0.0
    outlier_run = 0
    for k in range(steps):
        h = rng.uniform(0.005, 0.02)
        command = Command(rng.uniform(-0.1, 0.2), rng.uniform(-3, 4)) if k else None
        if command is not None:
            poses.append(arc(poses[-1], command.v, command.omega, h))
            t += h
            times.append(t)
        lag = int(rng.integers(1, 9)) if rng.random() < 0.3 and len(poses) > 9 else 0
        z = poses[-1 - lag] + rng.normal(0, [5e-4, 5e-4, 0.02])
        z[2] = wrap_angle(z[2])
        if outlier_run or rng.random() < 0.02:
            outlier_run = outlier_run - 1 if outlier_run else int(rng.integers(1, 7))
            z[:2] += 0.05
        draw = rng.random()
        z = None if draw < 0.1 else np.array([np.nan, 0.0, 0.0]) if draw < 0.12 else z
        captured_at = times[-1 - lag] if lag else None
        yield (z, lag, generated.update(t, z, command, captured_at=captured_at),
               reference.update(t, z, command, captured_at=captured_at), generated, reference)


def test_generated_ekf_agrees_with_the_reference_over_a_long_random_drive():
    settings = KalmanSettings(reacquire_after=3, stale_after=0.05, history_s=0.1)
    counts = dict.fromkeys(("estimates", "accepted", "rejected", "predict_only", "reacquired", "wrapped", "late"), 0)
    headings = []
    for z, lag, mine, theirs, generated, reference in random_drive(4, 4000, settings):
        if theirs is None:
            assert mine is None
            continue
        np.testing.assert_allclose(mine.pose, theirs.pose, rtol=0, atol=1e-12)
        scale = np.abs(theirs.covariance).max()
        np.testing.assert_allclose(mine.covariance, theirs.covariance, rtol=0, atol=1e-12 * scale)
        assert (mine.accepted, mine.rejected, mine.stale) == (theirs.accepted, theirs.rejected, theirs.stale)
        assert generated._rejections == reference._rejections and generated.too_old == reference.too_old
        counts["estimates"] += 1
        counts["accepted"] += theirs.accepted
        counts["late"] += bool(lag and theirs.accepted)
        counts["rejected"] += theirs.rejected
        counts["predict_only"] += not theirs.accepted and not theirs.rejected
        counts["reacquired"] += theirs.accepted and np.array_equal(theirs.covariance, settings.R)
        # A measured heading more than π from the (continuous) estimate: its innovation was wrapped.
        counts["wrapped"] += bool(theirs.accepted and z is not None and abs(z[2] - theirs.pose[2]) > np.pi)
        headings.append(theirs.pose[2])
    # The drive did exercise every path: gating, reacquisition, missing frames, late fusion, drops, wraps.
    assert counts["estimates"] > 3900 and counts["accepted"] > 2000 and counts["wrapped"] > 50
    assert counts["late"] > 150
    assert counts["rejected"] > 100 and counts["reacquired"] > 10 and counts["predict_only"] > 300
    assert reference.too_old > 20 and np.ptp(headings) > 2 * np.pi
    # And the two did run different code: the generated functions, and the numpy update.
    assert generated._generated is not None and reference._generated is None


def test_the_generated_gating_decision_is_the_reference_one_at_the_threshold():
    # Innovations of Mahalanobis distance within ±1e-6 of the gate, each side: the generated
    # step must gate (and count rejections, and reacquire) exactly where the numpy update does.
    settings = KalmanSettings(reacquire_after=3)
    rng = np.random.default_rng(9)
    sides = {True: 0, False: 0}
    generated, reference = PoseEkf(settings), PoseEkf(settings, generated=False)
    for _ in range(300):
        pose = rng.normal(0, [0.3, 0.3, 3.0])
        root = rng.normal(0, 1e-2, (3, 3)) * np.array([0.1, 0.1, 1.0])[:, None]  # correlated, heading widest
        covariance = root @ root.T + np.diag([1e-8, 1e-8, 1e-6])
        rejections = int(rng.integers(0, 3))
        for filter_ in (generated, reference):
            filter_.reset(pose, covariance)
            filter_._rejections = rejections
        S = covariance + settings.R
        direction = rng.normal(size=3)
        direction /= np.sqrt(direction @ np.linalg.solve(S, direction))  # Mahalanobis length 1
        distance = settings.gate * (1 + rng.choice([-1, 1]) * rng.uniform(1e-9, 1e-6))
        z = pose + np.sqrt(distance) * direction
        z[2] = wrap_angle(z[2])
        flags = [f._predict_correct(None, 0.0, z.copy(), 1.0) for f in (generated, reference)]
        assert flags[0] == flags[1]
        assert generated._rejections == reference._rejections
        np.testing.assert_allclose(generated.pose, reference.pose, rtol=0, atol=1e-12)
        sides[distance > settings.gate] += 1
    assert min(sides.values()) > 100


def test_the_generated_functions_follow_the_settings():
    # Built once per settings (cached); replacing the filter's settings takes effect at the next step.
    assert ekf_functions(KalmanSettings()) is ekf_functions(KalmanSettings())
    ekf = PoseEkf()
    ekf.update(0.0, np.zeros(3))
    assert ekf.update(0.01, np.array([0.05, 0.0, 0.0])).rejected  # 5 cm against a 0.5 mm sigma: gated
    ekf.settings = KalmanSettings(gate=0.0)
    assert ekf.update(0.02, np.array([0.05, 0.0, 0.0])).accepted  # no gate any more
    ekf.predict(Command(0.1, 0.0), -1.0)  # no time: no change
    before = ekf.pose.copy(), ekf.P.copy()
    ekf.predict(Command(0.1, 0.0), 0.0)
    assert np.array_equal(ekf.pose, before[0]) and np.array_equal(ekf.P, before[1])


def test_the_generated_update_is_bit_identical_with_capture_time_now_or_none():
    settings = KalmanSettings(reacquire_after=3, stale_after=0.05)
    unstamped, stamped = PoseEkf(settings), PoseEkf(settings)
    for t, z, command in _noisy_drive(500, nan_frames=False):
        first, second = unstamped.update(t, z, command), stamped.update(t, z, command, captured_at=t)
        assert np.array_equal(first.pose, second.pose) and np.array_equal(first.covariance, second.covariance)
        assert (first.stale, first.accepted, first.rejected) == (second.stale, second.accepted, second.rejected)


def test_the_generated_heading_wrap_is_wrap_angle_bit_for_bit():
    import casadi as ca

    from nmpc_khepera.estimation.kalman import _wrap_sx

    angle = ca.SX.sym("a")
    wrap = ca.Function("wrap", [angle], [_wrap_sx(angle)])
    angles = np.concatenate([[0.0, np.pi, -np.pi, 3 * np.pi, -3 * np.pi, 2 * np.pi, -2 * np.pi, np.nextafter(np.pi, 4)],
                             np.random.default_rng(1).uniform(-20, 20, 200)])
    np.testing.assert_array_equal(np.asarray(wrap(angles.reshape(1, -1))).ravel(), wrap_angle(angles))
