"""``Waypoints``: a C² course through points by arc length, from rest to rest, in every layer that samples it."""

import math
import pickle

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import quad
from scipy.interpolate import CubicSpline

from nmpc_khepera import codegen
from nmpc_khepera.controllers import configure, make_controller
from nmpc_khepera.errors import ProblemError
from nmpc_khepera.loop import closed_loop
from nmpc_khepera.model import MAX_WHEEL_SPEED_M_S
from nmpc_khepera.plant import make_plant
from nmpc_khepera.problem import apply_overrides, load_problem
from nmpc_khepera.references import ARC_LENGTH_TOLERANCE, MAX_WAYPOINTS, Waypoints, make_reference
from nmpc_khepera.settings_text import describe, parse_assignments, render

#: A course that turns both ways, at a speed and acceleration the ramps take 1.6 s to reach.
COURSE = ((0.0, 0.0), (0.15, 0.1), (0.3, 0.0), (0.45, 0.1))
FAST = {"speed": 0.1, "acceleration": 0.1}


@pytest.fixture(scope="module")
def course():
    return Waypoints(COURSE, **FAST)


def _spline(points):
    """An independent natural spline in the chord-length parameter, as the reference is documented to use."""
    xy = np.asarray(points, dtype=float)
    knots = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    return knots, CubicSpline(knots, xy, bc_type="natural")


def _path_function(reference):
    """``s -> (x, y, dx/ds, dy/ds)`` of the reference's path, by CasADi's differentiation."""
    s = ca.SX.sym("s")
    (x, y), *_ = reference.path.evaluate(s)
    return ca.Function("path", [s], [ca.vertcat(x, y, ca.jacobian(x, s), ca.jacobian(y, s))])


def _progress(reference, times):
    """(s, ṡ, s̈) of the time law at ``times``."""
    t = ca.SX.sym("t")
    s = reference.profile.progress(t)
    ds = ca.jacobian(s, t)
    law = ca.Function("law", [t], [ca.vertcat(s, ds, ca.jacobian(ds, t))])
    return np.asarray(law(np.reshape(times, (1, -1))))


def test_the_path_passes_through_each_waypoint_and_the_course_ends_at_rest_on_the_last(course):
    knots, spline = _spline(COURSE)
    # The arc length at each waypoint, against an adaptive quadrature of the independent spline's speed.
    lengths = np.concatenate([[0.0], np.cumsum([
        quad(lambda u: np.linalg.norm(spline(u, 1)), a, b, epsabs=1e-14, epsrel=1e-14)[0]
        for a, b in zip(knots[:-1], knots[1:])])])
    np.testing.assert_allclose(course.path.knot_lengths, lengths, rtol=0, atol=1e-9 * lengths[-1])
    at_knots = np.asarray(_path_function(course)(course.path.knot_lengths.reshape(1, -1)))[:2].T
    np.testing.assert_allclose(at_knots, COURSE, atol=1e-9)
    after = course.sample([course.duration, course.duration + 0.5, course.duration + 100.0])
    np.testing.assert_allclose(np.column_stack([after.x, after.y]), [course.end] * 3, atol=1e-9)
    assert course.end == COURSE[-1]
    np.testing.assert_array_equal(np.concatenate([after.v, after.omega, after.dx, after.dy]), 0.0)
    assert course.sample(course.duration - 0.5).v[0] > 0.01  # still on its way just before


def test_the_derivatives_and_the_unicycle_match_finite_differences(course):
    ramp = course.profile.ramp
    # Times in both ramps and the cruise, off the ramps' ends, where the jerk (not the acceleration) jumps.
    times = np.concatenate([np.linspace(0.01, ramp - 0.01, 15), np.linspace(ramp + 0.01, course.duration - ramp - 0.01,
                                                                             30),
                            np.linspace(course.duration - ramp + 0.01, course.duration - 0.01, 15)])
    h = 1e-4
    ref, ahead, behind = course.sample(times), course.sample(times + h), course.sample(times - h)
    dx, dy = (ahead.x - behind.x) / (2 * h), (ahead.y - behind.y) / (2 * h)
    ddx, ddy = (ahead.x - 2 * ref.x + behind.x) / h**2, (ahead.y - 2 * ref.y + behind.y) / h**2
    for exact, differenced in [(ref.dx, dx), (ref.dy, dy), (ref.ddx, ddx), (ref.ddy, ddy), (ref.v, np.hypot(dx, dy)),
                               (ref.theta, np.arctan2(dy, dx)), (ref.omega, (ahead.theta - behind.theta) / (2 * h))]:
        np.testing.assert_allclose(exact, differenced, rtol=0, atol=1e-6)
    assert np.ptp(ref.omega) > 1.0  # the course turns both ways: ω is no trivial zero


def test_the_time_law_keeps_the_speed_and_the_acceleration_and_s_is_the_arc_length(course):
    times = np.linspace(-1.0, course.duration + 1.0, 20001)
    s, ds, dds = _progress(course, times)
    assert np.all(np.diff(s) >= 0) and s[0] == 0.0 and s[-1] == pytest.approx(course.path.length, abs=1e-15)
    assert ds.max() <= FAST["speed"] + 1e-12 and ds.max() == pytest.approx(FAST["speed"])  # it cruises
    assert np.abs(dds).max() <= FAST["acceleration"] + 1e-9 and np.abs(dds).max() == pytest.approx(FAST["acceleration"])
    assert np.abs(np.diff(dds)).max() < 1e-3  # s̈ is continuous (a sinusoidal ramp), so ω is
    # |dr/ds| = 1 to the documented accuracy, on a grid other than the construction's check points.
    grid = np.linspace(0.0, course.path.length, 7919)
    rate = np.hypot(*np.asarray(_path_function(course)(grid.reshape(1, -1)))[2:])
    assert np.abs(rate - 1).max() < ARC_LENGTH_TOLERANCE
    # v = |dr/ds|·ṡ: the reference's speed is the time law's.
    np.testing.assert_allclose(course.sample(times).v, ds, rtol=ARC_LENGTH_TOLERANCE, atol=1e-15)


def test_a_course_too_short_for_its_speed_lowers_the_peak_speed():
    short = Waypoints(((0.0, 0.0), (0.01, 0.0)), speed=0.2, acceleration=0.05)
    _, ds, dds = _progress(short, np.linspace(0.0, short.duration, 5001))
    # Two sinusoidal ramps of peak·Tₐ/2 each, with Tₐ = π·peak/(2a), cover the length.
    peak = math.sqrt(2 * 0.05 * 0.01 / math.pi)
    assert ds.max() == pytest.approx(peak, rel=1e-6) and np.abs(dds).max() <= 0.05 + 1e-9
    assert short.duration == pytest.approx(math.pi * peak / 0.05, rel=1e-12)
    np.testing.assert_allclose(short.sample(short.duration).x, 0.01, atol=1e-12)


def test_heading_and_turn_rate_come_from_the_tangent_at_rest(course):
    _, spline = _spline(COURSE)
    first, last = spline(0.0, 1), spline(spline.x[-1], 1)
    start, end = course.sample([0.0]), course.sample([course.duration, course.duration + 10.0])
    assert start.v[0] == 0.0 and start.theta[0] == pytest.approx(math.atan2(first[1], first[0]), abs=1e-9)
    np.testing.assert_allclose(end.theta, math.atan2(last[1], last[0]), atol=1e-9)
    assert np.isfinite(start.omega).all() and np.isfinite(end.omega).all()
    assert start.omega[0] == 0.0 and np.all(end.omega == 0.0)


def test_csv_files_round_trip_and_bad_rows_name_the_file_and_line(tmp_path):
    path = tmp_path / "course.csv"
    path.write_text("x,y\n" + "".join(f"{x!r},{y!r}\n" for x, y in COURSE) + "\n")
    assert Waypoints.from_csv(path, **FAST) == Waypoints(COURSE, **FAST)
    path.write_text("0,0\n0.2,0.1\n")  # no header
    assert Waypoints.from_csv(path).points == ((0.0, 0.0), (0.2, 0.1))
    for text, message in [("x,y\n0,0\n0.1,zero\n", "course.csv, line 3: expected x,y in m, got '0.1,zero'"),
                          ("0,0\n0.1,0.2,0.3\n", "course.csv, line 2: expected x,y in m"),
                          ("0,0\nnan,1\n", "course.csv, line 2: x and y must be finite"),
                          ("0,0\n500,1\n", "course.csv, line 2: x and y must be in [−100, 100] m"),
                          ("x,y\n", "course.csv: no x,y rows")]:
        path.write_text(text)
        with pytest.raises(ProblemError, match=message.replace("[", r"\[")) as error:
            Waypoints.from_csv(path)
        assert "\n" not in str(error.value)
    with pytest.raises(ProblemError, match="reference.points: cannot read .*missing.csv"):
        Waypoints.from_csv(tmp_path / "missing.csv")


def test_waypoints_are_set_from_the_command_line_and_shown(tmp_path):
    sine = load_problem("sine")
    problem = apply_overrides(sine, ["reference.kind=waypoints", "reference.points=0,0;0.2,0.1;0.4,0"])
    assert problem.reference == Waypoints(((0.0, 0.0), (0.2, 0.1), (0.4, 0.0)))
    assert ("reference.points", "0,0;0.2,0.1;0.4,0") in describe(problem)
    assert apply_overrides(problem, ["reference.speed=0.08"]).reference.points == problem.reference.points
    # @FILE reads a CSV file; the overrides column of results.csv renders the points back to the same reference.
    (tmp_path / "c.csv").write_text("x,y\n0,0\n0.3,0.2\n")
    from_file = apply_overrides(sine, ["reference.kind=waypoints", f"reference.points=@{tmp_path / 'c.csv'}"])
    assert from_file.reference.points == ((0.0, 0.0), (0.3, 0.2))
    rendered = render(parse_assignments(sine, ["reference.kind=waypoints", "reference.points=0,0;0.1,1e-3"]))
    assert apply_overrides(sine, rendered.split(";")).reference.points == ((0.0, 0.0), (0.1, 1e-3))
    assert make_reference("waypoints") == Waypoints()  # a new kind starts from its defaults
    with pytest.raises(ProblemError, match=r"reference.points\[1\]: expected 2 comma-separated numbers X,Y"):
        apply_overrides(sine, ["reference.kind=waypoints", "reference.points=0,0;1,2,3"])


@pytest.mark.parametrize("params, message", [
    ({"points": ((0.0, 0.0),)}, "reference.points: expected 2 to 200 points, got 1"),
    ({"points": tuple((0.001 * i, 0.0) for i in range(MAX_WAYPOINTS + 1))}, "expected 2 to 200 points, got 201"),
    ({"points": ((0.0, 0.0), (0.1, 0.0), (0.1, 0.0))}, r"reference.points\[2\]: repeats point 1 \(0.1, 0\)"),
    ({"points": ((0.0, 0.0), (math.inf, 0.0))}, r"reference.points\[1\]: x and y must be finite"),
    ({"points": ((0.0, 0.0), (0.0, -101.0))}, r"reference.points\[1\]: x and y must be in \[−100, 100\] m"),
    ({"points": (0.0, 1.0, 2.0)}, "reference.points: expected \\(x, y\\) pairs in m"),
    ({"points": ((0.0, 0.0), (0.2, 0.0), (0.0, 0.0))}, "turns back between points 0 and 1 .a cusp."),
    ({"speed": 0.0}, r"reference.speed: must be in \(0, "),
    ({"speed": MAX_WHEEL_SPEED_M_S * 1.01}, "reference.speed: must be in"),
    ({"acceleration": 11.0}, r"reference.acceleration: must be in \(0, 10\] m/s²"),
    ({"acceleration": math.nan}, "reference.acceleration: must be a finite number"),
])  # fmt: skip
def test_invalid_courses_are_refused_with_one_line(params, message):
    with pytest.raises(ProblemError, match=message) as error:
        Waypoints(**params)
    assert "\n" not in str(error.value)


def test_a_course_pickles_to_an_equal_reference_with_the_same_samples(course):
    times = np.linspace(0.0, course.duration, 50)
    expected = course.sample(times)  # the cached CasADi function does not travel
    copy = pickle.loads(pickle.dumps(course))
    assert copy == course and "function" not in copy.__dict__
    for field in ("x", "y", "theta", "v", "omega", "ddx", "ddy"):
        np.testing.assert_array_equal(getattr(copy.sample(times), field), getattr(expected, field))
    assert Waypoints(np.asarray(COURSE), **FAST) == course  # arrays become hashable pairs


def _course_problem(name, extra=()):
    """The course as a problem for ``name``, starting on its first point and heading, running 2 s past its end."""
    reference = Waypoints(COURSE, **FAST)
    heading = float(reference.sample(0.0).theta[0])
    base = load_problem("sine")
    points = ";".join(f"{x!r},{y!r}" for x, y in COURSE)
    return configure(base, name, ["reference.kind=waypoints", f"reference.points={points}",
                                  *(f"reference.{k}={v}" for k, v in FAST.items()), f"x0=0,0,{heading!r}",
                                  f"steps={math.ceil((reference.duration + 2.0) / base.dt)}", *extra])


def _errors(problem, trajectory):
    poses = problem.reference.pose(trajectory.t)
    error = np.hypot(trajectory.x - poses[:, 0], trajectory.y - poses[:, 1])
    return error, math.dist((trajectory.x[-1], trajectory.y[-1]), problem.reference.end)


@pytest.mark.parametrize("name, tracking, final", [("nmpc-rti", 1e-3, 1e-4), ("ebcuf-track", 1e-7, 1e-7)])
def test_controllers_follow_the_course_and_stop_on_its_last_point(name, tracking, final):
    """nmpc-rti tracks within 0.6 mm and stops within 0.03 mm; EBCUF's flat feedforward is exact from the start."""
    problem = _course_problem(name)
    trajectory = closed_loop(problem, make_controller(name), make_plant(problem))
    error, to_end = _errors(problem, trajectory)
    assert error.max() < tracking and to_end < min(final, 5e-3)
    assert abs(trajectory.v[-2]) < 1e-3  # at rest, not passing through


def test_the_generated_rti_samples_the_course_as_the_python_rti_does():
    extra = ["horizon.Np=8", "horizon.Nc=7", "steps=150"]
    python = _course_problem("nmpc-rti", extra)
    compiled = _course_problem("nmpc-rti", [*extra, "controller.compiled=true"])
    fast = closed_loop(compiled, make_controller("nmpc-rti", {"compiled": True}), make_plant(compiled))
    slow = closed_loop(python, make_controller("nmpc-rti"), make_plant(python))
    assert (codegen.cache_root() / make_controller("nmpc-rti").export(python).key / "libnmpc_rti.so").exists()
    np.testing.assert_allclose(np.column_stack([fast.v, fast.omega]), np.column_stack([slow.v, slow.omega]), atol=1e-10)
