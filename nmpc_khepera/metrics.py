"""Scores of a trajectory: the keys of ``metrics.json`` (docs/design.md §6.5)."""

from __future__ import annotations

import enum
from collections.abc import Sequence

import numpy as np

from .command import Status
from .model import AXLE_LENGTH_M, SPEED_UNIT_M_S, wrap_angle
from .references import Point, Waypoints
from .trajectory import Trajectory
from .world import BODY_RADIUS_M, Arena, Obstacle, obstacle_clearance

#: Timing metrics, left out when runs are compared for equality: the solve times depend on the machine.
#: Every ``*_time_*`` key counts as timing, also the (simulated) settling time.
TIMING_KEYS = ("solve_time_median_s", "solve_time_p99_s", "solve_time_max_s", "settling_time_s",
               "feedback_time_median_s", "feedback_time_p99_s", "prepare_time_median_s", "prepare_time_p99_s")


def wheel_sign_changes(trajectory: Trajectory, window_s: float = 2.0) -> int:
    """Sign changes of the applied integer wheel commands over the last ``window_s`` s, both wheels summed.

    Each wheel's applied speed (``v_left_applied``, ``v_right_applied``, m/s)
    is rounded to units of :data:`~nmpc_khepera.model.SPEED_UNIT_M_S` (8 mm/s);
    zeros are dropped, and a change counts where two consecutive non-zero
    values differ in sign. A robot at rest whose commanded ω flickers below one
    quantum therefore counts none; a wheel going +1, 0, −1 counts one.

    Parameters
    ----------
    trajectory : Trajectory
    window_s : float
        The window at the end of the run, s: the samples with t ≥ t_N − ``window_s``.

    Returns
    -------
    int
        The number of sign changes, left wheel plus right wheel.
    """
    window = trajectory.t >= trajectory.t[-1] - window_s
    total = 0
    for applied in (trajectory.v_left_applied, trajectory.v_right_applied):
        units = np.rint(np.asarray(applied, dtype=float)[window] / SPEED_UNIT_M_S)
        signs = np.sign(units[np.isfinite(units) & (units != 0)])
        total += int(np.sum(signs[1:] != signs[:-1]))
    return total


def tracking_errors(trajectory: Trajectory) -> dict[str, np.ndarray]:
    """Per-sample errors: x, y (m), wrapped heading (rad), distance (m) and signed lateral error (m).

    The lateral error is the cross-track error in the reference frame,
    −sin θ_ref (x − x_ref) + cos θ_ref (y − y_ref).
    """
    ex = trajectory.x - trajectory.x_ref
    ey = trajectory.y - trajectory.y_ref
    heading = trajectory.theta_ref
    return {
        "x": ex,
        "y": ey,
        "theta": wrap_angle(trajectory.theta - trajectory.theta_ref),
        "position": np.hypot(ex, ey),
        "lateral": -np.sin(heading) * ex + np.cos(heading) * ey,
    }


#: A point-stabilisation run "settles" within this distance of the target, moving less than it in the last quarter.
SETTLED_WITHIN_M = 0.01


def behaviour(trajectory: Trajectory, position: np.ndarray) -> str:
    """How a fixed-target run ends; ``tracking`` for a moving reference.

    ``settles``: the last quarter stays within :data:`SETTLED_WITHIN_M` and moves less than that;
    ``chatters``: it stays within it but keeps moving (the thesis's noise near the goal, §9.3);
    ``diverges``: it ends farther than twice its start (and over 0.1 m) away; ``oscillates`` otherwise.
    """
    if not np.all(np.isfinite(position)):
        return "diverges"
    if np.any(np.abs(trajectory.v_ref) > 0):
        return "tracking"
    last = trajectory.t >= 0.75 * trajectory.t[-1]
    motion = float(np.sum(np.hypot(np.diff(trajectory.x[last]), np.diff(trajectory.y[last]))))
    if np.max(position[last]) < SETTLED_WITHIN_M:
        return "settles" if motion < SETTLED_WITHIN_M else "chatters"
    if position[-1] > max(2 * position[0], 0.1):
        return "diverges"
    return "oscillates"


#: A run has settled once the position error stays below this, m.
SETTLING_BAND_M = 0.005


def settling_time(t: np.ndarray, position: np.ndarray, band: float = SETTLING_BAND_M) -> float:
    """The first time after which the position error stays below ``band`` (inf if it never does)."""
    outside = np.flatnonzero(~(position < band))
    if outside.size == 0:
        return 0.0
    last = outside[-1]
    return float(t[last + 1]) if last + 1 < len(t) else float("inf")


class Outcome(enum.Enum):
    """How a run ended, in one word: ``metrics.json``'s ``outcome`` (its value is written).

    ``DIVERGED``: the loop found it diverged and stopped it (a status ``diverged``,
    :mod:`nmpc_khepera.divergence`). ``COLLISION``: the body touched a wall of the
    arena or an obstacle. ``REACHED``: a point target reached and held (:func:`reached`).
    ``TRACKING``: bounded, not at a point target, or following a trajectory.
    ``NOT_APPLICABLE``: written by sweeps for a controller/problem pair that does not
    apply (no run); :func:`outcome` never returns it.
    """

    REACHED = "reached"
    TRACKING = "tracking"
    DIVERGED = "diverged"
    COLLISION = "collision"
    NOT_APPLICABLE = "not_applicable"


#: A point target is reached within this distance, m (and ``time_to_5mm_s`` uses it) …
REACHED_WITHIN_M = 0.005
#: … with the robot at rest for at least this long before the end of the run, s.
REACHED_AT_REST_S = 1.0
#: The tighter band of ``time_to_1mm_s``, m.
FINE_BAND_M = 0.001
#: A body this close to a wall or an obstacle (or past it) touches it, m (as :func:`nmpc_khepera.world.contact`).
CONTACT_TOLERANCE_M = 1e-9


def is_point_target(trajectory: Trajectory, reference_kind: str | None = None) -> bool:
    """Whether the run's reference is a point target.

    ``reference_kind`` (``Problem.reference.kind``) decides when given; without
    it, a reference that never moves (x_ref, y_ref constant, v_ref = ω_ref = 0)
    is taken for a point.
    """
    if reference_kind is not None:
        return reference_kind == Point.kind
    return bool(np.ptp(trajectory.x_ref) == 0 and np.ptp(trajectory.y_ref) == 0
                and not np.any(trajectory.v_ref) and not np.any(trajectory.omega_ref))


def at_rest(trajectory: Trajectory) -> np.ndarray:
    """Per row, whether the applied wheel speeds are both below one speed quantum (8 mm/s) in magnitude."""
    return ((np.abs(trajectory.v_left_applied) < SPEED_UNIT_M_S)
            & (np.abs(trajectory.v_right_applied) < SPEED_UNIT_M_S))


def finish_row(trajectory: Trajectory, position: np.ndarray | None = None) -> int | None:
    """The row from which the run stays within :data:`REACHED_WITHIN_M` of its target, at rest, to the end.

    The first row k such that from it to the end every position error is below
    :data:`REACHED_WITHIN_M` and every applied wheel speed below one quantum
    (:func:`at_rest`); None when the last row is not such a row.

    Parameters
    ----------
    trajectory : Trajectory
    position : ndarray, optional
        The distances to the target, m (by default the position errors of :func:`tracking_errors`).
    """
    if position is None:
        position = tracking_errors(trajectory)["position"]
    good = (position < REACHED_WITHIN_M) & at_rest(trajectory)
    bad = np.flatnonzero(~good)
    first = int(bad[-1]) + 1 if bad.size else 0
    return first if first < len(trajectory) else None


def time_to_finish(trajectory: Trajectory, position: np.ndarray | None = None) -> float | None:
    """When the run got to its target for good: t_k at the :func:`finish_row` k, s, if t_N − t_k ≥ 1 s; else None.

    The second at rest (:data:`REACHED_AT_REST_S`) tells a run that finished from one that is passing through.

    Parameters
    ----------
    trajectory : Trajectory
    position : ndarray, optional
        The distances to the target, m (by default the position errors of :func:`tracking_errors`).
    """
    first = finish_row(trajectory, position)
    if first is None or trajectory.t[-1] - trajectory.t[first] < REACHED_AT_REST_S - 1e-9:
        return None
    return float(trajectory.t[first])


def reached(trajectory: Trajectory, position: np.ndarray | None = None) -> bool:
    """Whether the run reached its (point) target and stayed there, at rest, for the last second.

    True when it has a :func:`time_to_finish`: a :func:`finish_row` k with t_N − t_k ≥ :data:`REACHED_AT_REST_S`.

    Parameters
    ----------
    trajectory : Trajectory
    position : ndarray, optional
        The distances to the target, m (by default the position errors of :func:`tracking_errors`).

    Returns
    -------
    bool
    """
    return time_to_finish(trajectory, position) is not None


def end_distance(trajectory: Trajectory, end: tuple[float, float]) -> np.ndarray:
    """Per row, the distance from the robot to the point ``end`` (x, y), m: a course's last waypoint."""
    return np.hypot(trajectory.x - end[0], trajectory.y - end[1])


def target_distance(trajectory: Trajectory, reference_kind: str | None = None,
                    end: tuple[float, float] | None = None) -> np.ndarray | None:
    """Per row, the distance to the point the run must end at rest on, m; None for a trajectory without one.

    A point target's is the position error (:func:`tracking_errors`); a course
    through waypoints (``end`` given: ``Waypoints.end``) is measured to its last
    waypoint, not to the moving reference (:func:`end_distance`).

    Raises
    ------
    ValueError
        ``reference_kind`` is ``waypoints`` but no ``end`` is given.
    """
    if end is not None:
        return end_distance(trajectory, end)
    if reference_kind == Waypoints.kind:
        raise ValueError("the metrics of a course through waypoints need its end point (Waypoints.end)")
    if is_point_target(trajectory, reference_kind):
        return tracking_errors(trajectory)["position"]
    return None


def max_slack(trajectory: Trajectory) -> float | None:
    """The largest per-step keep-out slack the controller used, m; None without a slack record (NaN rows skipped)."""
    if trajectory.slack is None:
        return None
    slack = np.asarray(trajectory.slack, dtype=float)
    slack = slack[np.isfinite(slack)]
    return float(np.max(slack)) if slack.size else None


def touched_wall(trajectory: Trajectory, arena: Arena | None, radius: float = BODY_RADIUS_M) -> bool:
    """Whether the body (a disc of ``radius``, m) touched or crossed a wall of ``arena`` at any recorded pose.

    Computed from the poses, as :func:`nmpc_khepera.world.contact` would find them:
    the centre within :data:`CONTACT_TOLERANCE_M` of one body radius from a wall, or
    beyond. Always False without an arena; rows with an unknown (NaN) pose do not count.
    """
    if arena is None:
        return False
    x, y = trajectory.x, trajectory.y
    with np.errstate(invalid="ignore"):
        touching = ((x - (arena.x_min + radius) <= CONTACT_TOLERANCE_M)
                    | ((arena.x_max - radius) - x <= CONTACT_TOLERANCE_M)
                    | (y - (arena.y_min + radius) <= CONTACT_TOLERANCE_M)
                    | ((arena.y_max - radius) - y <= CONTACT_TOLERANCE_M))
    return bool(np.any(touching))


def min_clearance(trajectory: Trajectory, obstacles: Sequence[Obstacle],
                  radius: float = BODY_RADIUS_M) -> float | None:
    """The smallest gap between the body (a disc of ``radius``, m) and any obstacle over the recorded poses, m.

    :func:`nmpc_khepera.world.obstacle_clearance` at every row: negative where the body overlaps an
    obstacle. None without obstacles, or when no row has a known pose (NaN rows do not count).
    """
    if not obstacles:
        return None
    gaps = obstacle_clearance(obstacles, trajectory.x, trajectory.y, radius)
    gaps = gaps[np.isfinite(gaps)]
    return float(np.min(gaps)) if gaps.size else None


def outcome(trajectory: Trajectory, reference_kind: str | None = None, arena: Arena | None = None,
            obstacles: Sequence[Obstacle] = (), end: tuple[float, float] | None = None) -> Outcome:
    """The run's :class:`Outcome`, the first that holds of: diverged, collision, reached, tracking.

    Parameters
    ----------
    trajectory : Trajectory
    reference_kind : str, optional
        ``Problem.reference.kind``; see :func:`is_point_target` without it.
    arena : Arena, optional
        ``Problem.arena``; None (an open table): no wall to touch.
    obstacles : sequence of Obstacle
        ``Problem.obstacles``.
    end : (float, float), optional
        The last waypoint of a course (``Waypoints.end``), m: the point it ends at rest on.

    Returns
    -------
    Outcome
        ``DIVERGED`` if any row has status ``diverged``; ``COLLISION`` if the body
        touched a wall (:func:`touched_wall`) or an obstacle (a :func:`min_clearance`
        ≤ :data:`CONTACT_TOLERANCE_M`); for a point target or a course ``REACHED``
        if :func:`reached` (at the point, at the last waypoint: :func:`target_distance`),
        else ``TRACKING``; ``TRACKING`` for a trajectory.
    """
    if np.any(trajectory.status.astype(str) == Status.DIVERGED.value):
        return Outcome.DIVERGED
    clearance = min_clearance(trajectory, obstacles)
    if touched_wall(trajectory, arena) or (clearance is not None and clearance <= CONTACT_TOLERANCE_M):
        return Outcome.COLLISION
    target = target_distance(trajectory, reference_kind, end)
    if target is not None and reached(trajectory, target):
        return Outcome.REACHED
    return Outcome.TRACKING


def path_length(trajectory: Trajectory) -> float:
    """The length of the path driven, m: the sum of |Δ(x, y)| between consecutive rows."""
    return float(np.sum(np.hypot(np.diff(trajectory.x), np.diff(trajectory.y))))


def wheel_effort(trajectory: Trajectory) -> float:
    """∫ (V_l² + V_r²) dt of the applied wheel speeds, m²/s (row k's speeds held from t_k to t_(k+1))."""
    squares = trajectory.v_left_applied[:-1] ** 2 + trajectory.v_right_applied[:-1] ** 2
    return float(np.sum(squares * np.diff(trajectory.t)))


def _time_in_band(t: np.ndarray, position: np.ndarray, band: float) -> float | None:
    """:func:`settling_time` with None for "never"."""
    time = settling_time(t, position, band)
    return time if np.isfinite(time) else None


def compute_metrics(trajectory: Trajectory, problem: str, controller: str, plant: str, dt: float,
                    wheel_limit: float = float("inf"), pose_source: str = "truth",
                    reference_kind: str | None = None, arena: Arena | None = None,
                    obstacles: Sequence[Obstacle] = (), end: tuple[float, float] | None = None) -> dict:
    """The ``metrics.json`` object of a run (docs/design.md §6.5).

    Parameters
    ----------
    trajectory : Trajectory
    problem, controller, plant : str
        Names, written as they are.
    dt : float
        The sample time, s.
    wheel_limit : float
        ``wheel_limit_exceeded_steps`` counts commands with a wheel faster than
        this (beyond a relative 1e-9), m/s.
    pose_source : str
        What the errors are measured from: ``truth`` (a simulation, an emulated
        robot) or ``estimate`` (a real robot, where only the camera's estimate is known).
    reference_kind : str, optional
        ``Problem.reference.kind``: ``point`` gets the point-target metrics
        (:func:`is_point_target` decides without it).
    arena : Arena, optional
        ``Problem.arena``, for ``outcome``'s ``collision``.
    obstacles : sequence of Obstacle
        ``Problem.obstacles``, for ``outcome``'s ``collision`` and ``min_clearance_m``.
    end : (float, float), optional
        A course's last waypoint (``Waypoints.end``, m; needed for reference kind
        ``waypoints``): its point metrics are measured to it (:func:`target_distance`).

    Returns
    -------
    dict
        "Tail" is the second half of the run (t ≥ t_N / 2). Solve-time
        statistics cover the samples where the controller ran (not ``stopped``
        or ``diverged``). ``outcome`` is an :class:`Outcome` value
        (:func:`outcome`). ``control_effort`` is ∫ v² + (L ω / 2)² dt of the
        commands, ``effort_m2_s`` ∫ V_l² + V_r² dt of the applied wheel speeds
        (:func:`wheel_effort`), both m²/s. ``wheel_sign_changes_last_2s``
        (:func:`wheel_sign_changes`) measures chatter near the end,
        ``path_length_m`` (:func:`path_length`) the distance driven,
        ``min_clearance_m`` (:func:`min_clearance`) the smallest gap between the
        body and an obstacle (None without obstacles), ``max_slack_m``
        (:func:`max_slack`) the largest keep-out slack used (None without a
        slack record). For a point target, and for a course through waypoints
        at its last waypoint (:func:`target_distance`, not the moving
        reference): ``reached`` (:func:`reached`), ``time_to_5mm_s`` and
        ``time_to_1mm_s``, the time after which the distance stays below 5 mm,
        1 mm (None if it never does), ``time_to_finish_s``
        (:func:`time_to_finish`: from when it stays within 5 mm at rest; None
        unless reached); these four are None for a trajectory, and a course's
        ``final_position_error_m`` is its final distance to the last waypoint.
        Every other error is to the (moving) reference. The loop's phase
        times, where recorded, give ``feedback_time_*`` and ``prepare_time_*``
        (median, p99, over the samples the controller ran).
    """
    errors = tracking_errors(trajectory)
    position = errors["position"]
    tail = trajectory.t >= trajectory.t[-1] / 2
    status = trajectory.status.astype(str)
    solved = (status != Status.STOPPED.value) & (status != Status.DIVERGED.value)
    solve_times = trajectory.solve_time_s[solved] if solved.any() else np.zeros(1)
    statuses, counts = np.unique(status, return_counts=True)
    phases: dict[str, float | None] = {}
    for phase in ("feedback", "prepare"):
        values = np.zeros(0) if trajectory.timing is None else trajectory.timing[f"{phase}_time_s"][:-1][solved[:-1]]
        values = values[np.isfinite(values)]
        # null where the loop did not time the phase (a trajectory read from elsewhere)
        phases[f"{phase}_time_median_s"] = float(np.median(values)) if values.size else None
        phases[f"{phase}_time_p99_s"] = float(np.percentile(values, 99)) if values.size else None
    target = target_distance(trajectory, reference_kind, end)  # None for a trajectory: no point metrics
    return {
        "problem": problem,
        "controller": controller,
        "plant": plant,
        "steps": len(trajectory) - 1,
        "dt": dt,
        "outcome": outcome(trajectory, reference_kind, arena, obstacles, end).value,
        "rms_position_error_m": float(np.sqrt(np.mean(position**2))),
        "max_position_error_m": float(np.max(position)),
        "final_position_error_m": float((position if target is None else target)[-1]),
        "final_heading_error_rad": float(errors["theta"][-1]),
        "final_lateral_error_m": float(errors["lateral"][-1]),
        "rms_position_error_tail_m": float(np.sqrt(np.mean(position[tail] ** 2))),
        "reached": None if target is None else reached(trajectory, target),
        "time_to_5mm_s": None if target is None else _time_in_band(trajectory.t, target, REACHED_WITHIN_M),
        "time_to_1mm_s": None if target is None else _time_in_band(trajectory.t, target, FINE_BAND_M),
        "time_to_finish_s": None if target is None else time_to_finish(trajectory, target),
        "path_length_m": path_length(trajectory),
        "min_clearance_m": min_clearance(trajectory, obstacles),
        "max_slack_m": max_slack(trajectory),
        "solve_time_median_s": float(np.median(solve_times)),
        "solve_time_p99_s": float(np.percentile(solve_times, 99)),
        "solve_time_max_s": float(np.max(solve_times)),
        "status_counts": {str(s): int(c) for s, c in zip(statuses, counts)},
        "behaviour": behaviour(trajectory, position),
        "settling_time_s": settling_time(trajectory.t, position),
        "control_effort": float(np.sum((trajectory.v[:-1] ** 2 + (AXLE_LENGTH_M / 2 * trajectory.omega[:-1]) ** 2)
                                       * np.diff(trajectory.t))),
        "effort_m2_s": wheel_effort(trajectory),
        "wheel_sign_changes_last_2s": wheel_sign_changes(trajectory),
        "wheel_speed_limit_m_s": float(wheel_limit),
        "wheel_limit_exceeded_steps": int(np.sum(
            np.maximum(np.abs(trajectory.v_left), np.abs(trajectory.v_right)) > wheel_limit * (1 + 1e-9))),
        "pose_source": pose_source,
        **phases,
    }
