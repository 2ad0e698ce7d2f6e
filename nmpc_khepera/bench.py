"""The fast path, side by side in one run: ``nmpc-khepera bench`` and ``benchmarks/nmpc.py``.

For each horizon Np (prediction step 0.1 s, the sine problem, 10 ms loop,
``horizon.Nc = Np − 1``) every solver runs the same closed loop, and the
loop times each call (docs/design.md §6.4): the *step* is ``feedback`` +
``prepare`` as the loop measures them around the controller, Python
included. Rows:

* ``ipopt`` and ``fatrop``: ``nmpc`` solved to convergence (IPOPT is the
  reference of the ``IPOPT ÷ this`` column);
* ``sqp-qrqp (C lib)``: ``nmpc`` with the generated sqpmethod + qrqp;
* ``rti riccati`` and ``rti condensed``: ``nmpc-rti`` with each
  factorisation (``controller.structure``), in CasADi's virtual machine
  (``Python``), as the compiled library called from Python (``C lib``), and
  as the generated C ``main`` running the closed loop alone (``C main``);
  ``C main, bound active`` starts off the reference with slow wheels, so the
  bounded QP runs;
* ``dyn rti riccati``: the same for ``nmpc-dyn`` (five states);
* ``lmpc-thetaref`` (the closed form), ``lmpc-qp (Python)`` and
  ``lmpc-qp (C)`` (OSQP's generated code): the linear MPC at the same Np;
* ``ekf reference (numpy)`` and ``ekf generated``: one predict + update of the pose
  EKF (:func:`nmpc_khepera.estimation.kalman.time_steps`);
* at Np = :data:`OBSTACLE_NP` only, keep-out rows (docs/design.md §3.10): the Riccati
  RTI and ``lmpc-qp`` with two posts far from the path (``2 far posts``: rows
  present, never active) and with a post on it (``post active``).

``÷ C main`` is the step's ratio to the C main of the same controller. The
condensed RTI is not run above Np = 50 (its work and code grow with Np³), nor
the generated sqpmethod (its code grows with the NLP).
"""

from __future__ import annotations

import json
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from .controllers import configure, make_controller
from .interfaces import Exporting
from .loop import closed_loop
from .metrics import tracking_errors
from .plant import make_plant
from .problem import Problem, load_problem

#: Largest Np at which the condensed RTI and the generated sqpmethod are run.
LARGEST_DENSE_NP = 50
#: Settings that make the first steps hit the wheel bound: a start off the reference, slow wheels.
BOUND_ACTIVE = {"x0": (0.0, -0.05, 0.5), "limits.wheel_speed": 0.08}
#: The horizon at which the keep-out rows are timed.
OBSTACLE_NP = 20
#: Two posts the sine never comes near, and one on its path (at its peak, t = 2.5 s, 5 mm off it).
FAR_POSTS = {"obstacles": ((0.5, -0.4, 0.02), (-0.3, 0.3, 0.03))}
POST_ON_PATH = {"obstacles": ((0.125, 0.0846, 0.02),)}
#: (label suffix, settings) of the keep-out rows.
OBSTACLE_CASES = ((", 2 far posts", FAR_POSTS), (", post active", POST_ON_PATH))


@dataclass(frozen=True)
class BenchRow:
    """One solver at one horizon; times in µs (None: not measured for this row)."""

    Np: int | None
    solver: str
    step_median_us: float
    step_p99_us: float
    feedback_median_us: float | None = None
    prepare_median_us: float | None = None
    ratio_to_ipopt: float | None = None  # IPOPT's step median / this step median
    ratio_to_c_main: float | None = None  # this step median / the C main's of the same controller
    rms_mm: float | None = None


def _stats(samples) -> tuple[float, float]:
    samples = np.asarray(samples) * 1e6
    return float(np.median(samples)), float(np.percentile(samples, 99))


@dataclass(frozen=True)
class _Measured:
    step: np.ndarray  # s
    feedback: np.ndarray | None
    prepare: np.ndarray | None
    rms_mm: float | None


def _closed_loop(problem: Problem, name: str, params: dict, warmup: int) -> _Measured:
    controller = make_controller(name, params)
    trajectory = closed_loop(problem, controller, make_plant(problem))
    assert trajectory.timing is not None  # the loop always times its calls
    feedback = trajectory.timing["feedback_time_s"][warmup:-1]
    prepare = np.nan_to_num(trajectory.timing["prepare_time_s"][warmup:-1])
    rms = float(np.sqrt(np.mean(tracking_errors(trajectory)["position"] ** 2)) * 1e3)
    return _Measured(feedback + prepare, feedback, prepare, rms)


def _c_main(problem: Problem, name: str, params: dict) -> dict[str, Any]:
    """The generated C ``main``'s JSON report (docs/design.md §7)."""
    from . import codegen

    controller = make_controller(name, params)
    assert isinstance(controller, Exporting)
    with tempfile.TemporaryDirectory() as folder:
        codegen.write_package(controller.export(problem), Path(folder))
        result = subprocess.run([str(Path(folder) / "rti_main")], capture_output=True, text=True, timeout=600)
    return json.loads(result.stdout)


def _c_main_row(Np: int, label: str, report: dict[str, Any], rms_mm: float | None) -> BenchRow:
    return BenchRow(Np, label, report["total_median_s"] * 1e6, report["total_p99_s"] * 1e6,
                    report["feedback_median_s"] * 1e6, report["prepare_median_s"] * 1e6, rms_mm=rms_mm)


_Run = tuple[str, str, dict[str, Any], dict[str, Any]]


def _runs(Np: int, compiled: bool) -> list[_Run]:
    """(label, controller, controller params, problem settings) of the closed-loop rows at horizon Np."""
    return [run for run in _all_runs(Np) if compiled or not run[2].get("compiled")]


def _all_runs(Np: int) -> list[_Run]:
    return [(label, name, params, {}) for label, name, params in _plain_runs(Np)] + [
        (f"{label}{suffix}", name, params, extra)
        for suffix, extra in (OBSTACLE_CASES if Np == OBSTACLE_NP else ())
        for label, name, params in (("rti riccati (C lib)", "nmpc-rti", {"compiled": True}),
                                    ("lmpc-qp (C)", "lmpc-qp", {"compiled": True}))]


def _plain_runs(Np: int) -> list[tuple[str, str, dict[str, Any]]]:
    dense = Np <= LARGEST_DENSE_NP
    runs: list[tuple[str, str, dict[str, Any]]] = [("ipopt", "nmpc", {}), ("fatrop", "nmpc", {"solver": "fatrop"})]
    if dense:
        runs.append(("sqp-qrqp (C lib)", "nmpc", {"solver": "sqp-qrqp", "compiled": True}))
    runs += [("rti riccati (Python)", "nmpc-rti", {}), ("rti riccati (C lib)", "nmpc-rti", {"compiled": True})]
    if dense:
        runs += [("rti condensed (Python)", "nmpc-rti", {"structure": "condensed"}),
                 ("rti condensed (C lib)", "nmpc-rti", {"structure": "condensed", "compiled": True})]
    runs += [("dyn rti riccati (Python)", "nmpc-dyn", {}), ("dyn rti riccati (C lib)", "nmpc-dyn", {"compiled": True})]
    if dense:
        runs += [("lmpc-thetaref", "lmpc-thetaref", {}), ("lmpc-qp (Python)", "lmpc-qp", {}),
                 ("lmpc-qp (C)", "lmpc-qp", {"compiled": True})]
    return runs


def run_bench(horizons: Sequence[int] = (10, 20, 50, 100), steps: int = 300, warmup: int = 20,
              c_main: bool = True, progress: Callable[[str], None] = print, ekf_steps: int = 5000,
              compiled: bool = True) -> list[BenchRow]:
    """Time every solver at every horizon, then the EKF (see the module docstring).

    ``compiled=False`` skips every row that needs a C compiler (the C libraries and the C mains).
    """
    rows: list[BenchRow] = []
    for Np in horizons:
        settings = {"horizon.Np": Np, "horizon.Nc": Np - 1, "steps": steps}
        measured: dict[str, _Measured] = {}
        for label, name, params, extra in _runs(Np, compiled):
            started = time.perf_counter()
            # Each controller family's own horizon and weights, then the bench's horizon.
            problem = configure(load_problem("sine"), name, {**settings, **extra})
            measured[label] = _closed_loop(problem, name, params, warmup)
            progress(f"Np={Np} {label}: {time.perf_counter() - started:.1f} s (including any code generation)")
        c_mains: dict[str, BenchRow] = {}
        if c_main and compiled:
            for prefix, name, params in [("rti riccati", "nmpc-rti", {}),
                                         ("rti condensed", "nmpc-rti", {"structure": "condensed"}),
                                         ("dyn rti riccati", "nmpc-dyn", {})]:
                if "condensed" in prefix and Np > LARGEST_DENSE_NP:
                    continue
                cases: tuple[tuple[str, dict[str, Any]], ...] = (("", {}), (", bound active", BOUND_ACTIVE))
                if prefix == "rti riccati" and Np == OBSTACLE_NP:
                    cases += OBSTACLE_CASES
                for suffix, extra in cases:
                    if extra and "dyn" in prefix:
                        continue
                    problem = configure(load_problem("sine"), name, {**settings, **extra, "steps": max(steps, 1000)})
                    label = f"{prefix} (C main{suffix})"
                    report = _c_main(problem, name, params)
                    lib = measured.get(f"{prefix} (C lib){suffix}")
                    c_mains[label] = _c_main_row(Np, label, report, lib.rms_mm if lib and extra is not BOUND_ACTIVE
                                                 else None)
                    progress(f"Np={Np} {label}: done ({report['bounded_qp_steps']} bounded QP steps)")
        ipopt = float(np.median(measured["ipopt"].step))
        for label, m in measured.items():
            median, p99 = _stats(m.step)
            main = c_mains.get(label.replace("(Python)", "(C main)").replace("(C lib)", "(C main)"))
            rows.append(BenchRow(
                Np, label, median, p99,
                float(np.median(m.feedback)) * 1e6 if m.feedback is not None else None,
                float(np.median(m.prepare)) * 1e6 if m.prepare is not None else None,
                ipopt * 1e6 / median, median / main.step_median_us if main else None, m.rms_mm))
        for row in c_mains.values():
            rows.append(BenchRow(row.Np, row.solver, row.step_median_us, row.step_p99_us, row.feedback_median_us,
                                 row.prepare_median_us, ipopt * 1e6 / row.step_median_us, 1.0, row.rms_mm))
    rows += _ekf_rows(ekf_steps)
    progress("EKF: done")
    return rows


def _ekf_rows(steps: int) -> list[BenchRow]:
    from .estimation.kalman import time_steps

    labels = {"python": "ekf reference (numpy)", "generated": "ekf generated"}
    return [BenchRow(None, labels[name], *_stats(times[100:])) for name, times in time_steps(steps).items()]


def table(rows: Sequence[BenchRow]) -> str:
    """The Markdown table of :func:`run_bench`."""
    def number(value: float | None, digits: int = 1) -> str:
        return "—" if value is None else f"{value:.{digits}f}"

    lines = ["| Np | solver | step median [µs] | step p99 [µs] | feedback [µs] | prepare [µs] | IPOPT ÷ this | "
             "÷ C main | RMS error [mm] |",
             "|---:|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r.Np if r.Np is not None else '—'} | {r.solver} | {r.step_median_us:.1f} | "
                     f"{r.step_p99_us:.1f} | {number(r.feedback_median_us)} | {number(r.prepare_median_us)} | "
                     f"{number(r.ratio_to_ipopt)} | {number(r.ratio_to_c_main, 2)} | {number(r.rms_mm, 4)} |")
    return "\n".join(lines)
