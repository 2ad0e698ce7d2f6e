import dataclasses
import math
import pickle
import textwrap

import pytest

from nmpc_khepera.errors import ProblemError, UnknownNameError
from nmpc_khepera.problem import (
    Horizon,
    PlantKind,
    Problem,
    Weights,
    apply_overrides,
    list_problems,
    load_problem,
)
from nmpc_khepera.references import Sine
from nmpc_khepera.settings_text import describe, parse_value, parse_vector

BUILTIN = {"sine", "x_axis", "y_axis", "circle", "figure_eight"}


def test_builtin_problems_found_from_any_directory(in_tmp):
    names = {p.name for p in list_problems()}
    assert BUILTIN <= names
    assert all(p.description for p in list_problems())


def test_load_by_name_sets_name_from_file_stem():
    problem = load_problem("x_axis")
    assert problem.name == "x_axis"
    assert problem.horizon == Horizon(10, 9)
    assert problem.dt == 0.01 and problem.steps == 1000


def test_unknown_problem_lists_valid_names():
    with pytest.raises(UnknownNameError, match="unknown name 'nope'; valid: .*sine"):
        load_problem("nope")


def test_user_folder_and_path(tmp_path):
    (tmp_path / "mine.py").write_text(textwrap.dedent("""
        from nmpc_khepera.problem import Problem
        from nmpc_khepera.references import Circle
        PROBLEM = Problem(name="ignored", description="my circle", reference=Circle(radius=0.1), steps=10)
    """))
    assert load_problem("mine", [tmp_path]).reference.radius == 0.1
    assert load_problem(str(tmp_path / "mine.py")).name == "mine"
    assert "mine" in {p.name for p in list_problems([tmp_path])}


def test_broken_problem_file_is_one_clear_error(tmp_path):
    (tmp_path / "bad.py").write_text("PROBLEM = 3\n")
    with pytest.raises(ProblemError, match="must define PROBLEM"):
        load_problem(str(tmp_path / "bad.py"))
    (tmp_path / "worse.py").write_text("import nonexistent_module_xyz\n")
    with pytest.raises(ProblemError, match="ModuleNotFoundError"):
        load_problem(str(tmp_path / "worse.py"))


def test_overrides_of_every_documented_key():
    base = load_problem("sine")
    changed = apply_overrides(base, [
        "dt=0.02", "steps=50", "horizon.Np=3", "horizon.Nc=2", "horizon.dt=0.05",
        "weights.Q=1,2,3", "weights.Lambda=4,5", "weights.R=0.1,0.2", "limits.wheel_speed=0.5",
        "reference.speed=0.1", "controller.alpha=3", "solver.max_iter=10", "x0=-0.04,0.06,3.93",
        "plant=ideal", "model.axle_length=0.06",
    ])  # fmt: skip
    assert (changed.dt, changed.steps) == (0.02, 50)
    assert changed.horizon == Horizon(3, 2, 0.05)
    assert changed.weights == Weights((1, 2, 3), (4, 5), (0.1, 0.2))
    assert changed.limits.wheel_speed == 0.5
    assert changed.reference == Sine(speed=0.1)
    assert changed.controller == {"alpha": 3} and changed.solver == {"max_iter": 10}
    assert changed.x0 == (-0.04, 0.06, 3.93)
    assert changed.plant is PlantKind.IDEAL and changed.model.axle_length == 0.06
    assert base.horizon == Horizon(6, 5)  # the original is untouched


def test_per_step_q_needs_three_times_np():
    base = load_problem("sine")  # Np = 6
    assert len(apply_overrides(base, ["weights.Q=" + ",".join(["1"] * 18)]).weights.Q) == 18
    with pytest.raises(ProblemError, match=r"weights\.Q: expected 3 or 3·Np = 18 numbers, got 4"):
        apply_overrides(base, ["weights.Q=1,2,3,4"])


@pytest.mark.parametrize(
    ("assignment", "pattern"),
    [
        ("horizon.Np=0", r"horizon\.Np: must be an integer in \[1, 200\], got 0"),
        ("horizon.Np=100000", r"horizon\.Np: must be an integer in \[1, 200\], got 100000"),
        ("horizon.Nc=6", r"horizon\.Nc: .*0 ≤ Nc ≤ Np − 1 = 5, got 6"),
        ("horizon.Nc=-1", r"horizon\.Nc"),
        ("horizon.Np=2.5", r"horizon\.Np: expected an integer"),
        ("horizon.dt=inf", r"horizon\.dt: must be in \[0.0001, 10\] s"),
        ("dt=0", r"dt: must be in \[0.0001, 10\] s, got 0"),
        ("dt=-0.01", r"dt: must be in \[0.0001, 10\] s"),
        ("dt=1e300", r"dt: must be in \[0.0001, 10\] s, got 1e\+300"),
        ("dt=nan", r"dt: must be in \[0.0001, 10\] s, got nan"),
        ("dt=fast", r"dt: expected a number, got 'fast'"),
        ("steps=0", r"steps: must be an integer in \[1, 1000000\]"),
        ("steps=10000000", r"steps: must be an integer in \[1, 1000000\]"),
        ("weights.Q=1,x,3", r"weights\.Q: expected a number or comma-separated numbers"),
        ("weights.Lambda=-1,1", r"weights\.Lambda: each value must be in \[0, 1e\+15\], got -1,1"),
        ("weights.Q=1,inf,1", r"weights\.Q: each value must be in \[0, 1e\+15\]"),
        ("limits.wheel_speed=0", r"limits\.wheel_speed: must be in \(0, 10\] m/s"),
        ("mismatch.v_gain=1e308", r"mismatch\.v_gain: must be in \(0, 10\], got 1e\+308"),
        ("mismatch.omega_bias=-inf", r"mismatch\.omega_bias: must be in \[-10, 10\] rad/s"),
        ("twin.camera_latency_s=inf", r"twin\.camera_latency_s: must be in \[0, 1\] s, got inf"),
        ("twin.encoder_sigma_pulses=inf", r"twin\.encoder_sigma_pulses: must be in \[0, 100\] pulses"),
        ("twin.substep_s=inf", r"twin\.substep_s: must be in \[1e-05, 0.1\] s"),
        ("twin.command_time_s=1e300", r"twin\.command_time_s: must be in \(0, 1\] s"),
        ("twin.camera_drop_rate=1", r"twin\.camera_drop_rate: must be in \[0, 1\)"),
        ("model.axle_length=5", r"model\.axle_length: must be in \[0.01, 1\] m"),
        ("x0=1e4,0,0", r"x0: x and y must be in \[−100, 100\] m"),
        ("u0=1e300,0", r"u0: v must be in \[−10, 10\] m/s"),
        ("x0=1,2", r"x0: expected 3 numbers"),
        ("plant=moon", r"plant: unknown value 'moon'; valid: ideal"),
        ("reference.period=0", r"reference\.period: must be in \(0, 10000\] s, got 0"),
        ("reference.speed=1e300", r"reference\.speed: must be in \[0, 1.016\] m/s"),
        ("reference.amplitude=-1", r"reference\.amplitude: must be in \[0, 100\] m"),
        ("noequals", r"expected KEY=VALUE"),
    ],
)
def test_bad_values_name_the_field(assignment, pattern):
    with pytest.raises(ProblemError, match=pattern):
        apply_overrides(load_problem("sine"), [assignment])


@pytest.mark.parametrize("key", ["horizon.Nq=1", "foo=1", "reference.radius=1", "weights=1", "name=x"])
def test_unknown_keys_list_the_valid_ones(key):
    with pytest.raises(UnknownNameError, match="--set"):
        apply_overrides(load_problem("sine"), [key])


def test_horizon_overrides_are_applied_together():
    # Np=2 alone would violate Nc=5; together with Nc=1 it is valid.
    problem = apply_overrides(load_problem("sine"), ["horizon.Np=2", "horizon.Nc=1"])
    assert problem.horizon == Horizon(2, 1)


def test_parse_helpers():
    assert parse_value("3") == 3 and parse_value("2.5") == 2.5
    assert parse_value("-1,2e-3") == (-1.0, 0.002)
    assert parse_value("ipopt") == "ipopt"
    assert parse_vector("-0.04,0.06,3.93", "--x0", 3) == (-0.04, 0.06, 3.93)
    with pytest.raises(ProblemError, match="--x0: expected 3 comma-separated numbers"):
        parse_vector("1,2", "--x0", 3)


def test_describe_lists_every_key_with_value():
    problem = apply_overrides(load_problem("x_axis"), ["controller.k=2"])
    keys = dict(describe(problem))
    for key in ("dt", "steps", "x0", "horizon.Np", "horizon.Nc", "horizon.dt", "weights.Q", "weights.Lambda",
                "weights.R", "limits.wheel_speed", "reference.kind", "reference.speed", "reference.heading",
                "controller.k", "plant"):
        assert key in keys
    assert keys["horizon.Np"] == "10" and keys["reference.kind"] == "line"
    assert keys["weights.Q"] == "1e+10,1e+10,10000"


def test_problem_validates_and_pickles():
    problem = Problem(name="p", reference=Sine(), horizon=Horizon(4, 3), weights=Weights(Q=(1.0,) * 12))
    assert pickle.loads(pickle.dumps(problem)) == problem
    assert problem.prediction_dt == problem.dt
    assert problem.duration == pytest.approx(problem.steps * problem.dt)
    with pytest.raises(ProblemError, match="x0: every value must be finite"):
        dataclasses.replace(problem, x0=(0, math.nan, 0))


def test_a_run_longer_than_a_day_is_refused():
    with pytest.raises(ProblemError, match=r"steps: steps·dt must be ≤ 86400 s \(a day\), got 100000 × 1 s"):
        apply_overrides(load_problem("sine"), ["dt=1", "steps=100000"])


def _numeric_leaves(obj, prefix=""):
    """(key, owner, field name) of every numeric dataclass field reachable from ``obj``."""
    import dataclasses

    for item in dataclasses.fields(obj):
        value = getattr(obj, item.name)
        if dataclasses.is_dataclass(value):
            yield from _numeric_leaves(value, f"{prefix}{item.name}.")
        elif item.type in ("float", "int", "float | None", "Vector") or isinstance(value, (float, int)) \
                and not isinstance(value, bool):
            yield f"{prefix}{item.name}", obj, item.name


@pytest.mark.parametrize("name", ["sine", "point_to_point", "ebcuf_experiment"])
def test_every_numeric_setting_declares_a_range_that_show_prints(name, capsys):
    from nmpc_khepera.bounds import field_range
    from nmpc_khepera.cli import main

    problem = load_problem(name)
    main(["problems", "--show", name])
    shown = dict(line.split(" = ", 1) for line in capsys.readouterr().out.splitlines() if " = " in line
                 and not line.startswith("#"))
    checked_elsewhere = {"x0", "u0"}  # vectors with per-component ranges, checked in Problem
    for key, owner, field_name in _numeric_leaves(problem):
        if key in checked_elsewhere:
            continue
        valid = field_range(owner, field_name)
        assert valid is not None, f"{key} has no declared range"
        assert f"# {valid}" in shown[key], key
        # The declared range is what validation enforces: just outside it is refused.
        outside = valid.high * 2 + 1 if valid.high > 0 else valid.high + 1
        with pytest.raises(ProblemError, match=key.replace(".", r"\.")):
            apply_overrides(problem, [f"{key}={outside}"])


# --------------------------------------------------------------------------
# The arena (nmpc_khepera.world)
# --------------------------------------------------------------------------

def test_arena_is_a_problem_field_none_by_default():
    from nmpc_khepera.problem import Arena
    from nmpc_khepera.world import Arena as WorldArena

    assert Arena is WorldArena
    assert Problem(name="p", reference=Sine()).arena is None
    box = Arena(-0.2, 0.2, -0.2, 0.2)
    assert Problem(name="p", reference=Sine(), x0=(0.2 - 0.0275, 0.0, 0.0), arena=box).arena == box


def test_start_pose_outside_the_arena_is_one_line():
    from nmpc_khepera.problem import Arena

    box = Arena(-0.2, 0.2, -0.2, 0.2)
    message = r"^x0: the start pose \(0\.3, 0\) is outside the arena \[-0\.2, 0\.2\] × \[-0\.2, 0\.2\] m"
    with pytest.raises(ProblemError, match=message) as error:
        Problem(name="p", reference=Sine(), x0=(0.3, 0.0, 0.0), arena=box)
    assert "\n" not in str(error.value)
    with pytest.raises(ProblemError, match=r"x0: the start pose \(0, 0\.19\) is outside"):  # the body pokes out
        Problem(name="p", reference=Sine(), x0=(0.0, 0.19, 0.0), arena=box)
    with pytest.raises(ProblemError, match="x0: the start pose"):  # a change of the arena is checked too
        apply_overrides(load_problem("sine"), ["arena=0.1,0.5,-1,1"])


def test_empty_arena_is_one_line():
    from nmpc_khepera.problem import Arena

    with pytest.raises(ProblemError, match=r"^arena: the box must have x_min < x_max .*got \[0\.1, 0\.1\]"):
        Arena(0.1, 0.1, -0.2, 0.2)
    with pytest.raises(ProblemError, match=r"^arena: the box must"):
        apply_overrides(load_problem("sine"), ["arena=-1,1,0.3,-0.3"])


def test_set_arena_round_trip():
    from nmpc_khepera.problem import Arena, with_settings
    from nmpc_khepera.settings_text import parse_assignments, render

    problem = load_problem("sine")
    boxed = apply_overrides(problem, ["arena=-0.2,0.2,-0.3,0.3"])
    assert boxed.arena == Arena(-0.2, 0.2, -0.3, 0.3)
    rows = dict(describe(boxed))
    assert (rows["arena.x_min"], rows["arena.x_max"], rows["arena.y_min"], rows["arena.y_max"]) == \
        ("-0.2", "0.2", "-0.3", "0.3")
    assert dict(describe(problem))["arena"] == "none"
    assert apply_overrides(boxed, ["arena.x_max=0.25"]).arena == Arena(-0.2, 0.25, -0.3, 0.3)
    assert apply_overrides(boxed, ["arena=none"]).arena is None
    assert with_settings(problem, {"arena": (-1, 1, -1, 1)}).arena == Arena(-1.0, 1.0, -1.0, 1.0)
    text = render(parse_assignments(problem, ["arena=-0.2,0.2,-0.3,0.3"]))
    assert text == "arena=-0.2,0.2,-0.3,0.3"
    assert apply_overrides(problem, text.split(";")) == boxed
    with pytest.raises(UnknownNameError, match="'arena' has no sub-keys"):
        apply_overrides(problem, ["arena.x_max=0.3"])  # no arena to change a wall of


@pytest.mark.parametrize("text, message", [
    ("1,2,3", "arena: expected 4 comma-separated numbers X_MIN,X_MAX,Y_MIN,Y_MAX"),
    ("a,b,c,d", "arena: expected 4 comma-separated numbers"),
    ("box", "arena: expected 4"),
    ("-1e9,1,-1,1", r"arena\.x_min: must be in \[-100, 100\] m"),
])
def test_bad_arena_text_is_one_line(text, message):
    with pytest.raises(ProblemError, match=message):
        apply_overrides(load_problem("sine"), [f"arena={text}"])


def test_arena_from_a_problem_file_and_shown(tmp_path, capsys):
    from nmpc_khepera.cli import main

    (tmp_path / "walled.py").write_text(textwrap.dedent("""
        from nmpc_khepera.problem import Arena, Problem
        from nmpc_khepera.references import Sine
        PROBLEM = Problem(name="walled", reference=Sine(), arena=Arena(-0.3, 0.3, -0.25, 0.25), steps=10)
    """))
    assert load_problem(str(tmp_path / "walled.py")).arena.y_max == 0.25
    assert main(["problems", "--show", str(tmp_path / "walled.py")]) == 0
    out = capsys.readouterr().out
    assert "arena.x_min = -0.3  # in [-100, 100] m" in out and "arena.y_max = 0.25" in out
    assert main(["problems", "--show", "sine"]) == 0
    assert "arena = none  # X_MIN,X_MAX,Y_MIN,Y_MAX" in capsys.readouterr().out


# --------------------------------------------------------------------------
# Obstacles (nmpc_khepera.world.Obstacle)
# --------------------------------------------------------------------------

def test_obstacles_are_a_problem_field_none_by_default():
    from nmpc_khepera.problem import Obstacle

    assert Problem(name="p", reference=Sine()).obstacles == ()
    posts = (Obstacle(0.3, 0.05, 0.02), Obstacle(0.6, -0.05, 0.015))
    assert Problem(name="p", reference=Sine(), obstacles=posts).obstacles == posts
    # Three numbers per obstacle are accepted as typed values too.
    assert Problem(name="p", reference=Sine(), obstacles=((0.3, 0.05, 0.02),)).obstacles == posts[:1]


@pytest.mark.parametrize("assignment, message", [
    ("obstacles=0.3,0.05", r"^obstacles\[0\]: expected 3 comma-separated numbers X,Y,R"),
    ("obstacles=0.3,0.05,0", r"^obstacles\.radius: must be in \(0, 100\] m, got 0"),
    ("obstacles=0.3,0.05,-0.01", r"^obstacles\.radius: must be in \(0, 100\] m"),
    ("obstacles=0.3,0.05,0.02;a,b,c", r"^obstacles\[1\]: expected 3 comma-separated numbers"),
    ("obstacles=200,0,0.02", r"^obstacles\.x: must be in \[-100, 100\] m"),
    ("obstacles=0.07,0.04,0.01", r"^x0: the start pose \(0\.06, 0\.04\) is inside obstacles\[0\]"),
])
def test_bad_obstacles_are_one_line(assignment, message):
    with pytest.raises(ProblemError, match=message):
        apply_overrides(load_problem("sine"), [assignment])


def test_an_obstacle_outside_the_arena_is_one_line():
    with pytest.raises(ProblemError, match=r"^obstacles\[0\]: \(0\.7, 0\) m, radius 0\.01 m is not inside the arena"):
        apply_overrides(load_problem("sine"), ["arena=-0.1,0.5,-0.3,0.3", "obstacles=0.7,0,0.01"])


def test_set_obstacles_round_trip():
    from nmpc_khepera.problem import Obstacle
    from nmpc_khepera.settings_text import parse_assignments, render

    problem = apply_overrides(load_problem("sine"), ["obstacles=0.3,0.05,0.02;0.6,-0.05,0.015"])
    assert problem.obstacles == (Obstacle(0.3, 0.05, 0.02), Obstacle(0.6, -0.05, 0.015))
    assert dict(describe(problem))["obstacles"] == "0.3,0.05,0.02;0.6,-0.05,0.015"
    assert dict(describe(load_problem("sine")))["obstacles"] == ""
    # The results.csv form parses back to the same obstacles.
    text = render({"obstacles": problem.obstacles})
    assert parse_assignments(problem, text.split(";")) == {"obstacles": problem.obstacles}
    assert apply_overrides(problem, ["obstacles=none"]).obstacles == ()
