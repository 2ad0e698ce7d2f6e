"""The Python API (nmpc_khepera.simulate) against the CLI: the same problem gives the same metrics."""

import json
import subprocess
import sys
import textwrap

import pytest

import nmpc_khepera
from nmpc_khepera import (
    Horizon,
    NmpcKheperaError,
    PlantKind,
    Point,
    Problem,
    ProblemError,
    Result,
    Sine,
    Weights,
    jsonio,
    simulate,
)
from nmpc_khepera.cli import main
from nmpc_khepera.output import MARKER

PROBLEM_SOURCE = textwrap.dedent("""
    from nmpc_khepera import Horizon, Point, Problem, Weights

    PROBLEM = Problem(
        name="api_point",
        reference=Point(x=0.3, y=0.2),
        x0=(0.0, 0.0, 0.0),
        dt=0.12,
        steps=40,
        horizon=Horizon(Np=6, Nc=5),
        weights=Weights(Q=(1e4, 1e4, 1.0), Lambda=(1.0, 0.01)),
    )
""")


def api_problem() -> Problem:
    namespace: dict = {}
    exec(PROBLEM_SOURCE, namespace)
    return namespace["PROBLEM"]


def untimed(metrics: dict) -> dict:
    """Every metric but the wall-clock ones (``*_time_*``), which differ from run to run."""
    return {key: value for key, value in metrics.items() if "_time_" not in key}


def cli_metrics(capsys, tmp_path, controller: str, *options: str) -> dict:
    problem_file = tmp_path / "api_point.py"
    problem_file.write_text(PROBLEM_SOURCE)
    code = main(["simulate", str(problem_file), "--controller", controller, "--json",
                 "--out", str(tmp_path / f"cli-{controller}"), *options])
    assert code == 0
    return json.loads(capsys.readouterr().out)


@pytest.mark.parametrize(("controller", "plant", "seed", "settings", "options"), [
    ("lmpc-thetameas", None, 0, {}, ()),
    ("lmpc-thetameas", None, 0, {"horizon.Np": 4, "horizon.Nc": 3},
     ("--set", "horizon.Np=4", "--set", "horizon.Nc=3")),
    ("nmpc-rti", "khepera", 3, {}, ("--plant", "khepera", "--seed", "3")),
])  # fmt: skip
def test_api_metrics_equal_the_cli_json(capsys, tmp_path, controller, plant, seed, settings, options):
    result = simulate(api_problem(), controller, plant=plant, seed=seed, settings=settings)
    expected = cli_metrics(capsys, tmp_path, controller, *options)
    # Through the CLI's strict JSON (a non-finite number is null there).
    assert untimed(json.loads(jsonio.dumps(result.metrics))) == untimed(expected)
    assert result.metrics["seed"] == seed and result.controller == controller
    assert len(result.trajectory) == result.problem.steps + 1


def test_a_point_target_refuses_the_theta_ref_mpc_naming_the_one_to_use():
    from nmpc_khepera.controllers import NotApplicableError

    with pytest.raises(NotApplicableError, match=r"^lmpc-thetaref: θ_ref is undefined at a point target .*"
                                                 r"use lmpc-thetameas") as caught:
        simulate(api_problem(), "lmpc-thetaref")
    assert isinstance(caught.value, ProblemError) and "\n" not in str(caught.value)
    with pytest.raises(ProblemError, match="kanayama: a trajectory tracker"):
        simulate(api_problem(), "kanayama")
    assert simulate(api_problem(), "lmpc-thetaref", settings={"controller.generator": True, "steps": 5}).metrics


def test_the_result_holds_the_problem_as_the_controller_ran_it():
    problem = Problem(name="api_sine", reference=Sine(), steps=20)
    result = simulate(problem, "nmpc-rti")
    assert isinstance(result, Result)
    assert result.problem.horizon.Np == 20 and result.problem.horizon.dt == 0.1  # the NMPC's own 2 s look-ahead
    assert problem.horizon.Np == 6  # the caller's problem is not changed
    assert simulate(problem, "lmpc-thetaref", plant=PlantKind.KHEPERA).problem.plant is PlantKind.KHEPERA


def test_save_writes_the_run_files_under_the_output_rules(tmp_path):
    result = simulate(Problem(name="api_sine", reference=Sine(), steps=20), "lmpc-thetaref")
    folder = result.save(tmp_path / "run")
    for name in ("trajectory.csv", "metrics.json", "path.png", "errors.png", "inputs.png", MARKER):
        assert (folder / name).is_file(), name
    assert json.loads((folder / "metrics.json").read_text())["controller"] == "lmpc-thetaref"
    result.save(folder)  # an earlier output of this tool is replaced
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    with pytest.raises(ProblemError, match="folder"):
        result.save(mine)
    assert [p.name for p in mine.iterdir()] == ["notes.txt"]


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"controller": "nmpc-fast"}, "controller: unknown name 'nmpc-fast'; valid: lmpc-thetaref"),
    ({"plant": "robot"}, "plant: unknown plant 'robot'; valid: ideal, khepera"),
    ({"seed": -1}, r"seed: must be an integer in \[0, 4294967295\], got -1"),
    ({"seed": 1.5}, "seed: must be an integer"),
    ({"settings": {"horizon.Np": 0}}, "horizon.Np"),
])  # fmt: skip
def test_bad_arguments_are_one_line_errors(kwargs, message):
    arguments = {"controller": "lmpc-thetaref", **kwargs}
    with pytest.raises(NmpcKheperaError, match=message) as caught:
        simulate(Problem(name="api_sine", reference=Sine(), steps=5), arguments.pop("controller"), **arguments)
    assert "\n" not in str(caught.value)


def test_the_public_names_are_importable_and_the_import_is_light():
    assert set(nmpc_khepera.__all__) <= set(dir(nmpc_khepera))
    for name in nmpc_khepera.__all__:
        assert getattr(nmpc_khepera, name) is not None
    assert nmpc_khepera.Horizon is Horizon and nmpc_khepera.Weights is Weights and nmpc_khepera.Point is Point
    with pytest.raises(AttributeError, match="no attribute 'simulation'"):
        nmpc_khepera.simulation  # noqa: B018
    # The heavy modules load on first use only.
    loaded = subprocess.run([sys.executable, "-c", "import sys, nmpc_khepera; print('casadi' in sys.modules)"],
                            capture_output=True, text=True, check=True).stdout.strip()
    assert loaded == "False"
