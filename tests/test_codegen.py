import json
import subprocess

import numpy as np
import pytest

from nmpc_khepera import codegen
from nmpc_khepera.controllers import configure, make_controller
from nmpc_khepera.loop import run
from nmpc_khepera.problem import load_problem

SMALL = ["horizon.Np=5", "horizon.Nc=4", "steps=200"]


def small(name="nmpc-rti", extra=()):
    return configure(load_problem("sine"), name, [*SMALL, *extra])


def test_cache_location_follows_design(monkeypatch, tmp_path):
    monkeypatch.setenv("NMPC_KHEPERA_CACHE", str(tmp_path / "a"))
    assert codegen.cache_root() == tmp_path / "a"
    monkeypatch.delenv("NMPC_KHEPERA_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert codegen.cache_root() == tmp_path / "xdg" / "nmpc_khepera"


def test_key_depends_on_problem_and_settings():
    params = make_controller("nmpc-rti").params
    a = codegen.artefact_key("nmpc-rti", small(), params)
    assert a == codegen.artefact_key("nmpc-rti", small(), params)
    assert a != codegen.artefact_key("nmpc-rti", small(extra=["weights.Q=1,1,1"]), params)
    assert a != codegen.artefact_key("nmpc-rti", small(), make_controller("nmpc-rti", {"substeps": 2}).params)


@pytest.mark.parametrize("name", ["nmpc-rti", "nmpc-dyn"])
def test_compiled_rti_equals_in_process_rti_and_is_cached(name):
    problem = small(name)
    python, _ = run(problem, name)
    compiled_problem = configure(load_problem("sine"), name, [*SMALL, "controller.compiled=true"])
    compiled, _ = run(compiled_problem, name)
    np.testing.assert_allclose(compiled.pose, python.pose, atol=1e-10)
    np.testing.assert_allclose(np.column_stack([compiled.v, compiled.omega]),
                               np.column_stack([python.v, python.omega]), atol=1e-9)
    folder = codegen.cache_root() / codegen.artefact_key("nmpc-rti", problem, make_controller(name).params)
    library = folder / "libnmpc_rti.so"
    stamp = library.stat().st_mtime_ns
    run(compiled_problem, name)  # a second run loads, it does not recompile
    assert library.stat().st_mtime_ns == stamp


def test_corrupted_cache_entry_is_rebuilt_not_loaded():
    problem = small(extra=["weights.Lambda=0.2,0.01"])
    params = make_controller("nmpc-rti").params
    codegen.load_rti(problem, params)
    folder = codegen.cache_root() / codegen.artefact_key("nmpc-rti", problem, params)
    library = folder / "libnmpc_rti.so"
    library.write_bytes(b"not a shared library")
    prepare, feedback, _ = codegen.load_rti(problem, params)  # would crash if the garbage were loaded
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["sha256"] == codegen._sha256(library)
    (folder / "manifest.json").unlink()  # a missing manifest: rebuilt as well
    codegen.load_rti(problem, params)
    assert (folder / "manifest.json").is_file()


def test_generated_sqp_solver_agrees_with_ipopt():
    problem = configure(load_problem("sine"), "nmpc", ["horizon.Np=6", "horizon.Nc=5"])
    controller = make_controller("nmpc")
    controller.reset(problem)
    x = np.array([0.05, 0.03, 0.6])
    command = controller.step(0.0, x, problem.reference)
    solver = codegen.load_sqp(problem, controller.params)
    poses, inputs = controller.preview(0.0, problem.reference)
    fresh = make_controller("nmpc")
    fresh.reset(problem)
    X0, U0 = fresh.initial_guess(0.0, x, poses, inputs)
    lbg, ubg = fresh.ocp.bounds
    result = solver(x0=fresh.ocp.layout.join(X0, U0), p=fresh.ocp.parameters(x, poses, inputs, problem.u0),
                    lbg=lbg, ubg=ubg)
    _, U = fresh.ocp.layout.split(np.asarray(result["x"]).ravel())
    np.testing.assert_allclose(U[0], [command.v, command.omega], atol=1e-6)


def test_no_compiler_is_a_clear_error(monkeypatch):
    monkeypatch.delenv("CC", raising=False)
    monkeypatch.setenv("PATH", "/nonexistent")
    with pytest.raises(codegen.CodegenError, match="no C compiler found .*cc, gcc, clang"):
        codegen.find_compiler()


def test_codegen_command_builds_a_running_c_main(tmp_path, capsys):
    from nmpc_khepera.cli import main

    assert main(["codegen", "sine", "--controller", "nmpc-rti", *sum((["--set", a] for a in SMALL), []),
                 "--out", str(tmp_path / "rti")]) == 0
    folder = tmp_path / "rti"
    assert {"nmpc_rti.c", "nmpc_rti.h", "libnmpc_rti.so", "main.c", "rti_main", "README.md"} <= {
        p.name for p in folder.iterdir()}
    result = subprocess.run([str(folder / "rti_main")], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "feedback" in result.stdout and "preparation" in result.stdout
    final = [float(v) for v in result.stdout.split("final pose:")[1].split()[:3]]
    reference = [float(v) for v in result.stdout.split("final reference:")[1].split()[:3]]
    assert np.hypot(final[0] - reference[0], final[1] - reference[1]) < 5e-3
    assert main(["codegen", "sine", "--controller", "nmpc-dyn", *sum((["--set", a] for a in SMALL), []),
                 "--out", str(tmp_path / "dyn")]) == 0
    result = subprocess.run([str(tmp_path / "dyn" / "rti_main")], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and result.stdout.startswith("nmpc-dyn closed loop"), result.stdout + result.stderr
    final = [float(v) for v in result.stdout.split("final pose:")[1].split()[:3]]
    reference = [float(v) for v in result.stdout.split("final reference:")[1].split()[:3]]
    assert np.hypot(final[0] - reference[0], final[1] - reference[1]) < 5e-3  # against its own exact motors
    assert main(["codegen", "sine", "--controller", "lmpc-qp", "--out", str(tmp_path / "qp")]) == 0
    assert (tmp_path / "qp" / "liblmpc_qp.so").is_file() and (tmp_path / "qp" / "osqp").is_dir()
    assert main(["codegen", "sine", "--controller", "lmpc-du", "--out", str(tmp_path / "bad")]) == 2
    assert not (tmp_path / "bad").exists()
