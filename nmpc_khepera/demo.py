"""The main job (``make demo``): every controller on every built-in problem, plus the thesis's key finding."""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

from . import thesis
from .controllers import CONTROLLERS
from .loop import run
from .output import atomic_directory, markdown_table, run_metrics, write_run
from .plotting import plot_all
from .problem import list_problems, load_problem


def _overlay(out: Path, problem_name: str, controller: str, variants: dict[str, dict], title: str,
             log_time: bool = False, steps: int | None = None) -> list:
    """Run ``problem_name`` once per variant (field replacements) and overlay the runs."""
    base = _shortened(load_problem(problem_name), steps)
    results = []
    for label, changes in variants.items():
        problem = dataclasses.replace(base, **changes)
        trajectory, _ = run(problem, controller)
        results.append((label, trajectory, run_metrics(problem, controller, trajectory)))
    with atomic_directory(out) as scratch:
        plot_all([(label, trajectory) for label, trajectory, _ in results], scratch, title, log_time)
        table = markdown_table([(label, metrics) for label, _, metrics in results])
        (scratch / "summary.md").write_text(f"# {title}\n\n{table}")
    return [(f"{problem_name} {label}", metrics) for label, _, metrics in results]


def _shortened(problem, steps: int | None):
    return problem if steps is None else dataclasses.replace(problem, steps=steps)


def run_demo(out: Path, steps: int | None = None) -> str:
    """Write every run into ``out`` and return (and print) the Markdown summary.

    ``steps`` shortens every run (a smoke test); ``None`` runs the problems as defined.
    """
    out = Path(out)
    rows = []
    problems = [_shortened(problem, steps) for problem in list_problems()]
    jobs = [(problem, name) for problem in problems for name in CONTROLLERS]
    started = time.perf_counter()
    for index, (problem, name) in enumerate(jobs, 1):
        trajectory, _ = run(problem, name)
        metrics = run_metrics(problem, name, trajectory)
        with atomic_directory(out / f"{problem.name}-{name}") as scratch:
            write_run(scratch, trajectory, metrics, f"{problem.name}: {name}")
        rows.append((f"{problem.name} / {name}", metrics))
        print(f"[{index}/{len(jobs)}] {problem.name} / {name}  ({time.perf_counter() - started:.1f} s)", file=sys.stderr)

    # Thesis Fig. 20–21 (Table 5): the θ_ref-based F freezes the lateral error on the x axis.
    initial_states = {f"x0 case {case}": {"x0": x0} for case, x0 in thesis.INITIAL_STATES.items()}
    rows += _overlay(out / "thesis_table5_x_axis", "x_axis", "lmpc-thetaref", initial_states,
                     "Table 5: x-axis reference, four initial states (lmpc-thetaref)", log_time=True, steps=steps)
    print("[table 5] x_axis, four initial states", file=sys.stderr)
    # Thesis §6.2 (Table 3): longer horizons track the sine better.
    horizons = {
        f"Np={Np}, Nc={Nc}": {"horizon": dataclasses.replace(load_problem("sine").horizon, Np=Np, Nc=Nc)}
        for Np, Nc in thesis.HORIZON_CASES.values()
    }
    rows += _overlay(out / "thesis_table3_sine", "sine", "lmpc-thetaref", horizons,
                     "Table 3: sine reference, horizon cases (lmpc-thetaref)", steps=steps)
    print("[table 3] sine, horizon cases", file=sys.stderr)

    summary = "# nmpc_khepera demo\n\nErrors in mm, solve times in µs (this machine).\n\n" + markdown_table(rows)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.md").write_text(summary)
    print(summary)
    print(f"wrote {out}/ in {time.perf_counter() - started:.1f} s", file=sys.stderr)
    return summary
