import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from nmpc_khepera import jsonio
from nmpc_khepera.cli import main
from nmpc_khepera.loop import run
from nmpc_khepera.metrics import TIMING_KEYS
from nmpc_khepera.output import MARKER, run_metrics
from nmpc_khepera.problem import apply_overrides, load_problem


def invoke(capsys, *argv):
    try:
        code = main(list(argv))
    except SystemExit as exc:  # argparse's own exits
        code = exc.code
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_problems_lists_names_with_descriptions(capsys, in_tmp):
    code, out, _ = invoke(capsys, "problems")
    assert code == 0
    lines = dict(line.split(None, 1) for line in out.splitlines())
    assert {"sine", "x_axis", "y_axis", "circle", "figure_eight"} <= set(lines)


def test_problems_show_prints_every_key(capsys):
    code, out, _ = invoke(capsys, "problems", "--show", "x_axis")
    assert code == 0
    assert "horizon.Np = 10" in out and "weights.Q = 1e+10,1e+10,10000" in out and "reference.speed = 0.05" in out


def test_simulate_writes_the_contract_files(capsys, in_tmp):
    code, out, err = invoke(capsys, "simulate", "x_axis", "--controller", "lmpc-thetaref", "--set", "steps=40")
    assert code == 0, err
    folder = in_tmp / "out" / "x_axis-lmpc-thetaref"
    assert sorted(p.name for p in folder.iterdir()) == [
        MARKER, "errors.png", "inputs.png", "metrics.json", "path.png", "trajectory.csv"]  # fmt: skip
    metrics = json.loads((folder / "metrics.json").read_text())
    for key in ("problem", "controller", "plant", "steps", "dt", "rms_position_error_m", "max_position_error_m",
                "final_position_error_m", "final_heading_error_rad", "final_lateral_error_m",
                "rms_position_error_tail_m", "solve_time_median_s", "solve_time_p99_s", "solve_time_max_s"):
        assert key in metrics
    assert metrics["steps"] == 40 and metrics["plant"] == "ideal"
    assert "| x_axis / lmpc-thetaref |" in out
    assert [p.name for p in in_tmp.iterdir()] == ["out"]  # no scratch left behind


def test_simulate_json_is_one_object_equal_to_the_api(capsys, in_tmp):
    code, out, _ = invoke(capsys, "simulate", "sine", "--controller", "lmpc-thetaref", "--json",
                          "--x0", "-0.04,0.06,3.93", "--set", "steps=60", "--out", "run1")
    assert code == 0
    metrics = json.loads(out)  # stdout holds exactly one JSON object
    problem = apply_overrides(load_problem("sine"), ["steps=60", "x0=-0.04,0.06,3.93"])
    trajectory, _ = run(problem, "lmpc-thetaref")
    expected = json.loads(jsonio.dumps(run_metrics(problem, "lmpc-thetaref", trajectory)))  # strict: inf is null
    for key, value in expected.items():
        if key not in TIMING_KEYS:
            assert metrics[key] == value, key


def test_x0_equals_form_and_negative_values(capsys, in_tmp):
    code, out, _ = invoke(capsys, "simulate", "sine", "--controller", "lmpc-thetaref", "--json",
                          "--x0=-0.04,0.06,3.93", "--set", "steps=3")
    assert code == 0
    rows = (in_tmp / "out" / "sine-lmpc-thetaref" / "trajectory.csv").read_text().splitlines()
    assert rows[1].split(",")[1:4] == ["-0.04", "0.06", "3.93"]


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["simulate", "nosuch", "--controller", "lmpc-thetaref"], "unknown name 'nosuch'; valid:"),
        (["simulate", "sine", "--controller", "magic"], "unknown name 'magic'; valid: lmpc-thetaref"),
        (["simulate", "sine", "--controller", "lmpc-thetaref", "--set", "horizon.Nx=3"], "unknown key 'horizon.Nx'"),
        (["simulate", "sine", "--controller", "lmpc-thetaref", "--set", "controller.gain=3"], "controller.gain"),
        (["simulate", "sine", "--controller", "lmpc-thetaref", "--set", "dt=abc"], "dt: expected a number"),
        (["simulate", "sine", "--controller", "lmpc-thetaref", "--set", "weights.Q=1,,2"], "weights.Q"),
        (["simulate", "sine", "--controller", "lmpc-thetaref", "--x0", "1,a,2"], "--x0: expected 3"),
        (["simulate", "sine", "--controller", "lmpc-thetaref", "--x0", "1,2"], "--x0: expected 3"),
        (["simulate", "sine", "--controller", "lmpc-thetaref", "--set", "horizon.Np=0"], "horizon.Np: must be"),
        (["simulate", "sine", "--controller", "lmpc-thetaref", "--set", "horizon.Nc=6"], "0 ≤ Nc ≤ Np − 1 = 5"),
        (["simulate", "sine", "--controller", "lmpc-thetaref", "--set", "horizon.Nc=-1"], "horizon.Nc"),
        (["simulate", "sine", "--controller", "lmpc-thetaref", "--set", "dt=0"], "dt: must be in [0.0001, 10] s"),
        (["simulate", "sine", "--controller", "lmpc-thetaref", "--set", "dt=-1"], "dt: must be in [0.0001, 10] s"),
        (["simulate", "sine", "--controller", "lmpc-thetaref", "--set", "steps=0"], "steps: must be an integer in [1, 1000000]"),
        (["simulate", "sine", "--controller", "lmpc-thetaref", "--plant", "moon"], "invalid choice: 'moon'"),
        (["simulate", "sine", "--controller", "lmpc-thetaref", "--seed", "x"], "--seed"),
        (["simulate", "sine"], "--controller"),
        (["compare", "sine", "--controllers", "lmpc-thetaref,magic"], "unknown name 'magic'"),
        (["problems", "--show", "nosuch"], "unknown name 'nosuch'"),
        (["frobnicate"], "invalid choice"),
    ],
)
def test_user_errors_are_one_line_exit_2_and_write_nothing(capsys, in_tmp, args, needle):
    code, out, err = invoke(capsys, *args, "--out", "result") if args[0] in ("simulate", "compare") else invoke(
        capsys, *args)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert needle in lines[0]
    assert "Traceback" not in err
    assert list(in_tmp.iterdir()) == []


def test_compare_writes_overlays_and_table(capsys, in_tmp):
    code, out, _ = invoke(capsys, "compare", "sine", "--controllers", "lmpc-thetaref", "--set", "steps=30",
                          "--out", "cmp/sine")
    assert code == 0
    folder = in_tmp / "cmp" / "sine"
    names = {p.name for p in folder.iterdir()}
    assert {"path.png", "errors.png", "inputs.png", "comparison.md", "trajectory-lmpc-thetaref.csv"} <= names
    assert "| lmpc-thetaref |" in (folder / "comparison.md").read_text()
    assert "| lmpc-thetaref |" in out


def test_module_and_console_script_entry_points(tmp_path):
    result = subprocess.run([sys.executable, "-m", "nmpc_khepera", "--help"], capture_output=True, text=True,
                            cwd=tmp_path)
    assert result.returncode == 0 and "simulate" in result.stdout
    script = Path(sys.executable).parent / "nmpc-khepera"
    result = subprocess.run([str(script), "problems"], capture_output=True, text=True, cwd=tmp_path)
    assert result.returncode == 0 and "x_axis" in result.stdout
    result = subprocess.run([str(script), "simulate", "nope", "--controller", "lmpc-thetaref"],
                            capture_output=True, text=True, cwd=tmp_path)
    assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1
    assert list(tmp_path.iterdir()) == []


def test_sweep_command_and_its_errors(capsys, in_tmp, tmp_path_factory):
    folder = tmp_path_factory.mktemp("experiments")
    (folder / "tiny.py").write_text(
        "from nmpc_khepera.sweep import Experiment, RunSpec\n"
        "EXPERIMENT = Experiment('tiny', 'two runs', (RunSpec('a', 'sine', 'lmpc-thetaref', ('steps=10',)),"
        " RunSpec('b', 'sine', 'lmpc-du', ('steps=10',))))\n"
    )
    code, out, err = invoke(capsys, "sweep", "tiny", "--experiments", str(folder), "--out", "sw")
    assert code == 0, err
    assert (in_tmp / "sw" / "results.csv").read_text().count("\n") == 3
    assert "| b |" in out
    for args, needle in [(["sweep", "nosuch"], "unknown name 'nosuch'; valid:"),
                         (["sweep", "tiny", "--experiments", str(folder), "--workers", "0"], "--workers: must be an integer in [1, 256]"),
                         (["sweep", "tiny", "--experiments", str(folder), "--dask", "nowhere"],
                          "--dask: expected 'local' or a scheduler address")]:
        code, _, err = invoke(capsys, *args, "--out", "other")
        assert code == 2 and len(err.strip().splitlines()) == 1 and needle in err
    assert sorted(p.name for p in in_tmp.iterdir()) == ["sw"]


def test_bench_command_small(capsys):
    code, out, err = invoke(capsys, "bench", "--horizons", "4", "--steps", "40", "--no-compile")
    assert code == 0, err
    rows = [line for line in out.splitlines() if line.startswith("| 4 |")]
    assert [row.split("|")[2].strip() for row in rows] == [
        "ipopt", "fatrop", "rti riccati (Python)", "rti condensed (Python)", "dyn rti riccati (Python)",
        "lmpc-thetaref", "lmpc-qp (Python)"]
    ekf = [line.split("|")[2].strip() for line in out.splitlines() if line.startswith("| — |")]
    assert ekf == ["ekf reference (numpy)", "ekf generated"]
    code, _, err = invoke(capsys, "bench", "--horizons", "x")
    assert code == 2 and "--horizons" in err


def test_vision_demo_and_calibrate_commands(capsys, in_tmp):
    import json as _json

    import cv2

    from nmpc_khepera.estimation.calibration import Calibration
    from nmpc_khepera.estimation.camera import CameraModel, SyntheticCamera

    code, out, err = invoke(capsys, "vision-demo", "--poses", "4", "--out", "vd")
    assert code == 0, err
    assert "| thesis | 4 | 0 |" in out and (in_tmp / "vd" / "blobs-0.png").is_file()
    assert (in_tmp / "vd" / "vision.md").read_text().count("|") > 20
    code, _, err = invoke(capsys, "vision-demo", "--resolution", "big", "--out", "vd2")
    assert code == 2 and "--resolution" in err and not (in_tmp / "vd2").exists()

    model = CameraModel()
    marks = [[x, y] for x in (0.05, 0.2, 0.35) for y in (0.12, 0.38)]
    cv2.imwrite("floor.png", SyntheticCamera(model=model, noise_sigma=1.0).render_points(marks))
    marked = model.project([[x, y, 0.0] for x, y in marks]) + 0.7  # a user's clicks, off by a fraction of a pixel
    (in_tmp / "points.json").write_text(_json.dumps({
        "pixels": marked.tolist(), "world": marks, "camera_matrix": model.camera_matrix.tolist(),
        "distortion": model.dist_coeffs.tolist()}))
    code, out, err = invoke(capsys, "calibrate", "--image", "floor.png", "--points", "points.json",
                            "--out", "calibration.json")
    assert code == 0, err and "RMS residual" in out
    calibration = Calibration.load(in_tmp / "calibration.json")
    probe = model.project([[0.3, 0.2, 0.0]])
    assert np.hypot(*(calibration.to_floor(probe)[0] - [0.3, 0.2])) < 1e-3
    code, _, err = invoke(capsys, "calibrate", "--image", "nope.png", "--points", "points.json", "--out", "c.json")
    assert code == 2 and "--image" in err


def test_excite_on_the_emulator_then_identify(capsys, in_tmp):
    code, out, err = invoke(capsys, "run", "point_to_point", "--excite", "chirp", "--excite-seconds", "2", "--emulate",
                            "--set", "twin.motors.right.gain=0.9", "--out", "ex")
    assert code == 0, err
    assert "nmpc-khepera identify ex/excitation.csv" in out
    code, out, err = invoke(capsys, "identify", "ex/excitation.csv")
    assert code == 0, err
    assert "| right |" in out and "[" in out  # the table, with its intervals
    folder = in_tmp / "out" / "identify-ex"
    assert {p.name for p in folder.iterdir()} == {MARKER, "motors.json", "fit.png", "fit.md"}
    from nmpc_khepera.model import Motors

    fitted = Motors.load(folder / "motors.json")  # real time over a pty: a little timing jitter
    assert fitted.right.gain == pytest.approx(0.9, rel=0.05) and fitted.left.gain == pytest.approx(1.0, rel=0.05)
    code, _, err = invoke(capsys, "simulate", "sine", "--controller", "lmpc-thetaref", "--plant", "khepera",
                          "--set", "steps=5", "--set", f"twin.motors={folder / 'motors.json'}", "--out", "sim")
    assert code == 0, err
    code, _, err = invoke(capsys, "identify", "ex/excitation.csv", "--out", "/proc/nmpc-khepera-test")
    assert code == 2 and len(err.strip().splitlines()) == 1 and "--out: cannot create" in err, err


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["identify", "missing.csv"], "LOG: cannot read missing.csv"),
        (["run", "point_to_point", "--excite", "steps", "--controller", "nmpc", "--emulate"], "leave out --controller"),
        (["run", "point_to_point", "--emulate"], "--controller: required (or --excite"),
        (["run", "point_to_point", "--excite", "chirp", "--excite-seconds", "0", "--emulate"], "--excite-seconds"),
        (["simulate", "sine", "--controller", "lmpc-thetaref", "--set", "twin.motors=none.json"],
         "motors file none.json: cannot read it"),
    ],
)
def test_identification_errors_are_one_line_exit_2(capsys, in_tmp, args, needle):
    code, _, err = invoke(capsys, *args)
    assert code == 2 and len(err.strip().splitlines()) == 1 and needle in err, err
    assert list(in_tmp.iterdir()) == []


def test_importing_the_cli_leaves_a_scripts_ctrl_c_alone():
    import subprocess
    import sys

    script = ("import signal\nmine = lambda *_: None\nsignal.signal(signal.SIGINT, mine)\n"
              "import nmpc_khepera.cli\nassert signal.getsignal(signal.SIGINT) is mine\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr


@pytest.mark.parametrize(("controller", "advice"), [
    ("lmpc-qp", "lmpc-qp: θ_ref is undefined at a point target (reference.kind=point); use lmpc-thetameas"),
    ("lmpc-thetaref", "lmpc-thetaref: θ_ref is undefined at a point target"),
    ("lmpc-du", "lmpc-du: θ_ref is undefined at a point target"),
    ("lmpc-offset-free", "lmpc-offset-free: θ_ref is undefined at a point target"),
    ("kanayama", "kanayama: a trajectory tracker does not stabilise a point target"),
    ("dfl", "dfl: a trajectory tracker does not stabilise a point target"),
])  # fmt: skip
def test_point_targets_refuse_the_theta_ref_mpcs_and_the_trackers_in_one_line(capsys, in_tmp, controller, advice):
    code, out, err = invoke(capsys, "simulate", "point_to_point", "--controller", controller)
    assert code == 2 and out == ""
    assert err.startswith(f"nmpc-khepera: error: {advice}") and err.count("\n") == 1
    assert not (in_tmp / "out").exists()  # refused before anything is written
    code, _, err = invoke(capsys, "run", "point_to_point", "--controller", controller, "--emulate")
    assert code == 2 and advice in err and err.count("\n") == 1


def test_the_measured_heading_mpc_runs_at_a_point_target(capsys, in_tmp):
    code, out, err = invoke(capsys, "simulate", "point_to_point", "--controller", "lmpc-thetameas", "--json",
                            "--set", "steps=20")
    assert code == 0, err
    assert json.loads(out)["controller"] == "lmpc-thetameas"
    # The θ_ref variants apply once their heading is measured: the refusal is a capability, not a name.
    code, _, err = invoke(capsys, "simulate", "point_to_point", "--controller", "lmpc-qp", "--set", "steps=5",
                          "--set", "controller.heading=measured")
    assert code == 0, err
