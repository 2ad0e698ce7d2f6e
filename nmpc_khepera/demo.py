"""The main job (``make demo``): every controller on every built-in problem, then the thesis's experiments.

Writes into ``out/``:

* ``all_controllers/``: one group per problem with every registered controller
  overlaid (figures, per-run trajectory CSVs, ``results.csv``); a controller
  that refuses the problem (a θ_ref MPC or a tracker at a point target) is a
  ``not_applicable`` row there, not a run;
* ``sweep-thesis_mpc/``: thesis Tables 2–6 (Fig. 14–23);
* ``sweep-mpc_mismatch/``: the linear MPC family under a plant–model mismatch;
* ``sweep-thesis_ebcuf/``: the EBCUF tables and the sampled boundary;
* ``vision/``: every detector on rendered camera frames (annotated PNGs, error table);
* ``report/`` and ``report.md``: the headline, a reduced linear-vs-nonlinear comparison;
* ``obstacles/``: the real-time iterations on the waypoint course (the
  obstacles experiment's ``REDUCED`` grid) with its ``report.md``;
* ``summary.md``: every table, also printed.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from . import jsonio
from .controllers import CONTROLLERS
from .output import atomic_directory, check_output, check_output_file, refuse_protected
from .problem import list_problems
from .sweep import EXPERIMENTS, Experiment, RunSpec, run_experiment, write_results

#: The built-in experiments the demo runs after the controller grid.
DEMO_EXPERIMENTS = ("thesis_mpc", "mpc_mismatch", "thesis_ebcuf", "twin_experiments", "wheel_pi_low_speed")


def controller_grid() -> Experiment:
    """Every registered controller on every built-in problem, grouped by problem.

    Pairs the registry refuses stay in the grid: the sweep writes them as ``not_applicable`` rows.
    """
    runs = tuple(
        RunSpec(name, problem.name, name, group=problem.name) for problem in list_problems() for name in CONTROLLERS
    )
    return Experiment("all_controllers", "every controller on every built-in problem", runs)


def _reduced(name: str, steps: int | None) -> Experiment:
    """The built-in experiment file ``name``'s REDUCED grid (shortened further for smoke tests)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, EXPERIMENTS.files()[name])
    assert spec is not None and spec.loader is not None, "the experiment is a .py file"
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    reduced = module.REDUCED
    return reduced.with_changes({"steps": steps}) if steps is not None else reduced


#: The demo's own files at the top of ``out``, and the line that marks them as the demo's.
_FILES = ("report.md", "summary.md")
_SIGNATURE = "\n<!-- written by nmpc-khepera demo -->\n"


def _written_by_demo(path: Path) -> bool:
    try:
        return path.read_text(errors="replace").endswith(_SIGNATURE)
    except OSError:
        return False


def _folder(experiment: Experiment) -> str:
    return "all_controllers" if experiment.name == "all_controllers" else f"sweep-{experiment.name}"


def _group_results(results):
    from .report import _by_group

    return _by_group(results)


def run_demo(out: Path, steps: int | None = None, workers: int = 2) -> str:
    """Run the grid and the thesis experiments into ``out``; return (and print) the summary.

    ``steps`` shortens every run (a smoke test); ``None`` runs the problems as defined.
    """
    out = Path(out)
    started = time.perf_counter()
    experiments = [controller_grid(), *(EXPERIMENTS.load(name) for name in DEMO_EXPERIMENTS)]
    folders = [_folder(experiment) for experiment in experiments] + ["vision", "report", "obstacles"]
    # Each part replaces only an earlier demo's part; other files in ``out`` are left alone. Checked before
    # anything runs, so a refusal costs nothing.
    refuse_protected(out)
    for folder in folders:
        check_output(out / folder)
    for name in _FILES:
        check_output_file(out / name, "--out", _written_by_demo)
    summaries = []
    for experiment, folder in zip(experiments, folders):
        if steps is not None:
            experiment = experiment.with_changes({"steps": steps})
        results = run_experiment(experiment, workers)
        with atomic_directory(out / folder) as scratch:
            summaries.append(write_results(experiment, results, scratch))
    from .estimation.vision_demo import run_vision_demo
    from .report import conclusions, write_report

    with atomic_directory(out / "vision") as scratch:
        vision = run_vision_demo(scratch, count=12)
    summaries.append("## vision: detectors on synthetic 640×480 frames\n\n" + vision)
    # The headline: a reduced linear-vs-nonlinear comparison with its report.
    reduced = _reduced("linear_vs_nonlinear", steps)
    results = run_experiment(reduced, workers)
    with atomic_directory(out / "report") as scratch:
        report = write_report(reduced, results, scratch, scratch / "report.md")
    summaries.insert(0, "## Headline: linear vs nonlinear vs flatness (reduced grid)\n\n"
                     + conclusions(_group_results(results)))
    # Keep-out constraints on the waypoint course: results, figures and a report of their own.
    course = _reduced("obstacles", steps)
    results = run_experiment(course, workers)
    with atomic_directory(out / "obstacles") as scratch:
        summaries.append(write_results(course, results, scratch))
        write_report(course, results, scratch / "report", scratch / "report.md")
    summary = "# nmpc_khepera demo\n\n" + "\n".join(summaries)
    jsonio.write_text_atomic(out / "report.md", report.replace("](", "](report/") + _SIGNATURE)
    jsonio.write_text_atomic(out / "summary.md", summary + _SIGNATURE)
    print(summary)
    print(f"report: {out / 'report.md'}")
    print(f"wrote {out}/ in {time.perf_counter() - started:.1f} s", file=sys.stderr)
    return summary
