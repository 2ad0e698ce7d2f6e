"""SIGINT and SIGTERM end a run even when they arrive inside a solver (issue 13, "One signal policy")."""

import ctypes
import os
import select
import signal
import subprocess
import sys
import threading
import time
import types

import casadi as ca
import numpy as np
import osqp
import pytest

from nmpc_khepera.controllers import make_controller
from nmpc_khepera.controllers.nmpc import NlpSolver, _solver_options
from nmpc_khepera.interrupts import CASADI_OSQP_LIBRARY, is_interrupt, osqp_interrupt_flag, solve
from nmpc_khepera.problem import load_problem


class SlowZero(ca.Callback):
    """0, after a 10 ms sleep: every evaluation of an objective holding it is slow (derivatives by differences)."""

    def __init__(self):
        ca.Callback.__init__(self)
        self.construct("slow_zero", {"enable_fd": True})

    def get_n_in(self):
        return 1

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(2)

    def eval(self, arg):
        time.sleep(0.01)
        return [0]


@pytest.mark.parametrize("kind", list(NlpSolver), ids=[k.value for k in NlpSolver])
def test_an_interrupt_inside_a_solver_is_raised(kind):
    """Rosenbrock with a slow objective takes seconds; SIGINT after 0.3 s must come out as KeyboardInterrupt.

    Unguarded, IPOPT returns normally with ``NonIpopt_Exception_Thrown`` and sqpmethod raises a RuntimeError.
    """
    slow = SlowZero()
    x = ca.MX.sym("x", 2)
    nlp = {"x": x, "f": (1 - x[0]) ** 2 + 100 * (x[1] - x[0] ** 2) ** 2 + slow(x)}
    plugin, options = _solver_options(kind, {})
    # A quasi-Newton Hessian, so the slow objective is not differentiated twice (fatrop has no such option;
    # this NLP has no stages for it to detect).
    hessian = {"ipopt": {"ipopt.hessian_approximation": "limited-memory"},
               "fatrop": {"structure_detection": "none"}}.get(plugin, {"hessian_approximation": "limited-memory"})
    solver = ca.nlpsol("slow", plugin, nlp, {**options, **hessian})
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)  # as the CLI sets it
    timer = threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGINT))
    try:
        timer.start()
        with pytest.raises(KeyboardInterrupt, match="slow: interrupted"):
            solve(solver, {"x0": [-1.2, 1.0]})
    finally:
        timer.cancel()
        signal.signal(signal.SIGINT, previous)


def test_a_solve_without_interrupt_returns_arrays_and_stats():
    x = ca.MX.sym("x", 2)
    plugin, options = _solver_options(NlpSolver.IPOPT, {})
    solver = ca.nlpsol("bowl", plugin, {"x": x, "f": ca.sumsqr(x - 1)}, options)
    result, stats = solve(solver, {"x0": [0.0, 0.0]})
    np.testing.assert_allclose(result["x"], [1.0, 1.0], atol=1e-8)
    assert result["x"].shape == (2,) and stats["success"]


def test_which_errors_are_interrupts():
    osqp_interrupted = RuntimeError('.../osqp_interface.cpp:349: Assertion "ret==0" failed:\nProblem in osqp_solve')
    assert is_interrupt(osqp_interrupted)
    assert is_interrupt(RuntimeError("Error in Function::call for 'nmpc' [Sqpmethod]:\nKeyboardInterrupt"))
    pending = SystemError("<function DM.__array__> returned a result with an exception set")
    pending.__cause__ = KeyboardInterrupt()
    assert is_interrupt(pending)
    assert not is_interrupt(RuntimeError(".../ipopt_interface.cpp:343: Invalid options were detected by Ipopt."))


@pytest.mark.parametrize("library", [osqp.ext_builtin.__file__, CASADI_OSQP_LIBRARY], ids=["osqp", "casadi"])
def test_osqp_interrupt_flag_reads_osqp_own_handler(library):
    """OSQP's handler, installed as in a solve, takes a SIGINT: Python never sees it, the flag does."""
    native = ctypes.CDLL(str(library))
    flag = osqp_interrupt_flag(library)
    native.osqp_start_interrupt_listener()  # what osqp_solve does first (it also clears the flag)
    assert not flag()
    try:
        signal.raise_signal(signal.SIGINT)
    finally:
        native.osqp_end_interrupt_listener()  # Python's handler back
    assert flag()
    native.osqp_start_interrupt_listener()
    native.osqp_end_interrupt_listener()
    assert not flag()
    assert not osqp_interrupt_flag("/nonexistent/libosqp.so")()


@pytest.mark.parametrize("how", ["status", "flag"])
def test_osqp_taking_the_signal_raises_keyboard_interrupt(how):
    """OSQP's own SIGINT handler hides the signal from Python: its status, or its flag, must end the run."""
    problem = load_problem("sine")
    controller = make_controller("lmpc-qp")
    controller.reset(problem)
    if how == "status":
        info = types.SimpleNamespace(status_val=osqp.SolverStatus.OSQP_SIGINT, status="interrupted", iter=3)
        controller._solver.solve = lambda raise_error=False: types.SimpleNamespace(info=info, x=None)
    else:  # SIGINT while polishing: the solve succeeds, only the flag knows
        controller._interrupted = lambda: True
    with pytest.raises(KeyboardInterrupt, match="OSQP interrupted"):
        controller.step(0.0, np.array(problem.x0), problem.reference)


def _read_until(stream, needle: str, timeout_s: float) -> str:
    """What ``stream`` printed until ``needle`` appeared (or the timeout, or its end)."""
    text, deadline = "", time.monotonic() + timeout_s
    while needle not in text and time.monotonic() < deadline:
        if select.select([stream], [], [], 1.0)[0]:
            line = stream.readline()
            if not line:
                break
            text += line
    return text


@pytest.mark.parametrize("number", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_during_nmpc_solves_ends_the_cli_with_130(tmp_path, number):
    out = tmp_path / "o"
    process = subprocess.Popen(
        [sys.executable, "-m", "nmpc_khepera", "simulate", "sine", "--controller", "nmpc", "--set", "steps=100000",
         "--out", str(out)], cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # The progress line of a long run proves the loop is solving (IPOPT takes nearly all of its time);
        # the signal comes a little later, at no particular point of a step.
        seen = _read_until(process.stderr, "/100000", 120)
        assert "/100000" in seen, seen
        time.sleep(0.5)
        process.send_signal(number)
        _, rest = process.communicate(timeout=10)  # generous: the promise is "promptly", not a figure
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert process.returncode == 130, seen + rest
    assert "nmpc-khepera: interrupted" in rest
    assert not out.exists() and list(tmp_path.iterdir()) == []  # no output, no scratch sibling
