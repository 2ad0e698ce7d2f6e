"""Grids of closed-loop runs in parallel processes: ``nmpc-khepera sweep EXPERIMENT``.

An experiment is a Python file in the repository's ``experiments/`` folder
(or a path) defining ``EXPERIMENT = Experiment(...)``: a list of runs, each a
(problem, controller, typed changes) triple with a label and a group.
The sweep validates every run first, runs them (in worker processes when
``workers > 1``), and writes

* ``results.csv``: one row of metrics per run, in the experiment's order;
* ``<group>/path.png``, ``errors.png``, ``inputs.png``: the group's runs overlaid,
  and ``<group>/<label>.csv``: each run's ``trajectory.csv``;
* ``summary.md``: a table of RMS and final errors per group (also printed).

A run whose controller does not apply to its problem (a θ_ref MPC or a
tracker at a point target: the registry's ``refuses``) is not run: it is a
row with ``outcome = "not_applicable"`` and the reason, without a trajectory.

Results do not depend on the number of workers: every run is deterministic
and rows are written in the experiment's order.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import csv
import dataclasses
import hashlib
import json
import logging
import multiprocessing
import re
import shutil
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, Sequence

from . import jsonio
from .catalog import Catalog
from .controllers import NotApplicableError, checked_controller, configure
from .errors import NmpcKheperaError, ProblemError
from .loop import run
from .metrics import Outcome
from .output import atomic_directory, check_output, markdown_table, run_metrics
from .plotting import plot_all
from .problem import Problem, load_problem
from .settings_text import render
from .trajectory import Trajectory
from .world import Arena, Obstacle

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RunSpec:
    """One run of an experiment.

    Parameters
    ----------
    label : str
        Legend entry and table row.
    problem : str
        Problem name (or path).
    controller : str
        Registered controller name.
    changes : mapping, or tuple of str
        Typed changes of the problem by dotted path, as
        :func:`nmpc_khepera.problem.with_settings` takes them
        (``{"x0": (0.06, 0.04, 0.78), "dt": 0.12}``); or ``KEY=VALUE`` texts,
        as for ``--set``, parsed when the run is built.
    group : str
        Runs of one group are overlaid in one set of figures.
    seed : int
        Seed of the plant's randomness (the twin's camera noise and drops).
    """

    label: str
    problem: str
    controller: str
    changes: Mapping[str, Any] | tuple[str, ...] = field(default_factory=dict)
    group: str = "all"
    seed: int = 0

    def build(self, extra_dirs: Iterable[Path] = ()) -> Problem:
        """The problem as the controller runs it: its defaults, then the changes (validated)."""
        return configure(load_problem(self.problem, extra_dirs), self.controller, self.changes)

    @property
    def overrides(self) -> str:
        """The changes as people read them (``KEY=VALUE;…``): the ``overrides`` column of ``results.csv``."""
        return render(self.changes) if isinstance(self.changes, Mapping) else ";".join(self.changes)


@dataclass(frozen=True)
class Experiment:
    """A named grid of runs; ``log_time_groups`` get a logarithmic time axis in their figures."""

    name: str
    description: str
    runs: tuple[RunSpec, ...]
    log_time_groups: tuple[str, ...] = field(default_factory=tuple)

    def with_changes(self, extra: Mapping[str, Any]) -> "Experiment":
        """The same experiment with typed ``extra`` changes over every run's (e.g. ``{"steps": 50}``)."""
        runs = []
        for spec in self.runs:
            if not isinstance(spec.changes, Mapping):
                raise TypeError(f"run {spec.label!r}: typed changes only apply over typed changes, got texts")
            runs.append(dataclasses.replace(spec, changes={**spec.changes, **extra}))
        return dataclasses.replace(self, runs=tuple(runs))

    @property
    def groups(self) -> list[str]:
        """Group names in order of first appearance."""
        return list(dict.fromkeys(spec.group for spec in self.runs))


#: The repository's ``experiments/`` folder, shipped as ``nmpc_khepera.builtin_experiments``.
EXPERIMENTS = Catalog("nmpc_khepera.builtin_experiments", "EXPERIMENT", Experiment, "experiment", "--experiments")


@dataclass(frozen=True)
class RunResult:
    """What one run produced.

    ``trajectory`` is None for a run that was not applicable (``metrics["outcome"] == "not_applicable"``);
    ``reference_kind`` is the problem's reference kind (``point``, ``sine``, …), for the report's task types;
    ``arena`` and ``obstacles`` its world, drawn under the paths.
    """

    spec: RunSpec
    metrics: dict
    trajectory: Trajectory | None
    reference_kind: str | None = None
    arena: Arena | None = None
    obstacles: tuple[Obstacle, ...] = ()


#: ``metrics["outcome"]`` of a run that was not run because its controller refuses the problem.
NOT_APPLICABLE = Outcome.NOT_APPLICABLE.value


def not_applicable_metrics(problem: Problem, controller: str, reason: str, seed: int) -> dict:
    """The row of a refused (problem, controller) pair: who, where, ``outcome`` and the refusal reason."""
    return {"problem": problem.name, "controller": controller, "plant": problem.plant.value, "dt": problem.dt,
            "outcome": NOT_APPLICABLE, "reason": reason, "seed": seed}


def is_not_applicable(result: RunResult) -> bool:
    """True for a row that was not run (its controller refuses the problem)."""
    return result.trajectory is None or result.metrics.get("outcome") == NOT_APPLICABLE


def _ignore_interrupts() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@contextlib.contextmanager
def _per_step_warnings_muted() -> Iterator[None]:
    """Mute the package's per-step warnings (stops, fallbacks) for one run of a sweep.

    Across thousands of runs they would bury the progress bar; every such step is
    counted in the run's ``status_counts`` in ``results.csv`` instead. Errors still show.
    """
    logger = logging.getLogger("nmpc_khepera")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def _execute(spec: RunSpec, extra_dirs: tuple[Path, ...]) -> tuple[dict, Trajectory]:
    problem = spec.build(extra_dirs)
    with _per_step_warnings_muted():
        trajectory, _ = run(problem, spec.controller, spec.seed)
    metrics = run_metrics(problem, spec.controller, trajectory)
    metrics["seed"] = spec.seed
    # As the resume store will read it back (non-finite numbers as None): fresh and resumed runs agree.
    return json.loads(jsonio.dumps(metrics)), trajectory


class ProgressBar:
    """A one-line text progress bar on a stream (stderr by default)."""

    def __init__(self, total: int, title: str, stream=None, width: int = 30) -> None:
        self.total, self.title, self.width = total, title, width
        self.stream = stream if stream is not None else sys.stderr
        self.started = time.perf_counter()
        # On a terminal the bar redraws in place; in a log it prints a line per tenth of the work.
        self.interactive = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._last_tenth = -1

    def update(self, done: int) -> None:
        """Redraw with ``done`` of ``total`` finished."""
        filled = int(self.width * done / max(self.total, 1))
        elapsed = time.perf_counter() - self.started
        line = f"{self.title} [{'#' * filled}{'.' * (self.width - filled)}] {done}/{self.total}  {elapsed:.1f} s"
        if self.interactive:
            self.stream.write("\r" + line + ("\n" if done >= self.total else ""))
        else:
            tenth = 10 * done // max(self.total, 1)
            if tenth == self._last_tenth:
                return
            self._last_tenth = tenth
            self.stream.write(line + "\n")
        self.stream.flush()


def validate(experiment: Experiment, extra_dirs: Iterable[Path] = ()) -> list[tuple[Problem, str | None]]:
    """Check every run's problem, overrides and controller before anything runs.

    Returns
    -------
    list of (Problem, str or None)
        Per run, its problem as the controller runs it and, for a pair the
        controller refuses (:class:`~nmpc_khepera.controllers.NotApplicableError`),
        the reason; such a run is written as a ``not_applicable`` row, not run.
        Any other error raises.
    """
    if not experiment.runs:
        raise ProblemError(f"experiment {experiment.name}: has no runs")
    labels = [(spec.group, spec.label) for spec in experiment.runs]
    if len(set(labels)) != len(labels):
        raise ProblemError(f"experiment {experiment.name}: run labels must be unique within a group")
    checked: list[tuple[Problem, str | None]] = []
    for spec in experiment.runs:
        problem = spec.build(extra_dirs)
        try:
            checked_controller(problem, spec.controller)
        except NotApplicableError as refusal:
            checked.append((problem, str(refusal)))
        else:
            checked.append((problem, None))
    return checked


#: The manifest's "store" field: this folder is a sweep's resume store, written by us.
_STORE_KIND = "nmpc-khepera sweep resume store"


class ResumeStore:
    """Finished runs of an unfinished sweep, one file pair per run, so an interrupted sweep resumes.

    The folder is keyed by a hash of the experiment's runs: a changed experiment starts afresh.
    Only a folder whose manifest says it is a resume store is ever cleared; a run whose files
    are damaged (cut short, edited, foreign) is discarded with a warning and run again.
    """

    def __init__(self, folder: Path, experiment: Experiment) -> None:
        self.folder = Path(folder)
        key = hashlib.sha256(repr(experiment.runs).encode()).hexdigest()[:16]
        manifest = self.folder / "manifest.json"
        if self.folder.is_symlink() or (self.folder.exists() and not self.folder.is_dir()):
            raise ProblemError(f"--out: {self.folder} (the sweep's resume store) exists and is not a folder; "
                               "remove it yourself")
        recorded = self._manifest(manifest)
        if self.folder.exists() and recorded is None and any(self.folder.iterdir()):
            raise ProblemError(f"--out: {self.folder} (the sweep's resume store) holds files this tool did not "
                               "write; remove it yourself")
        if recorded is None or recorded.get("key") != key:
            if recorded is not None:
                log.warning("%s holds another experiment's finished runs: starting afresh", self.folder)
            shutil.rmtree(self.folder, ignore_errors=True)
            self.folder.mkdir(parents=True, exist_ok=True)
            jsonio.write(manifest, {"store": _STORE_KIND, "key": key, "experiment": experiment.name})

    @staticmethod
    def _manifest(path: Path) -> dict | None:
        """The store's manifest, or None when ``path`` is not one of ours."""
        try:
            recorded = json.loads(path.read_text())
        except (OSError, ValueError):
            return None
        return recorded if isinstance(recorded, dict) and recorded.get("store") == _STORE_KIND else None

    def load(self) -> dict[int, tuple[dict, Trajectory]]:
        """The runs finished so far, by index; damaged entries are removed (their runs are redone)."""
        finished = {}
        for path in sorted(self.folder.glob("run-*.json")):
            csv_path = path.with_suffix(".csv")
            try:
                index = int(path.stem.split("-")[1])
                metrics = json.loads(path.read_text())
                if not isinstance(metrics, dict) or not isinstance(metrics.get("steps"), int):
                    raise ValueError("not a metrics object")
                trajectory = Trajectory.read_csv(csv_path)
                if len(trajectory) != metrics["steps"] + 1:
                    raise ValueError(f"{len(trajectory)} rows for {metrics['steps']} steps")
            except (OSError, ValueError, KeyError, IndexError, TypeError) as exc:
                log.warning("resume store: discarding damaged entry %s (%s); that run is redone", path.name, exc)
                path.unlink(missing_ok=True)
                csv_path.unlink(missing_ok=True)
                continue
            finished[index] = (metrics, trajectory)
        return finished

    def save(self, index: int, metrics: dict, trajectory: Trajectory) -> None:
        """Record one finished run (the JSON last: it marks the pair complete)."""
        trajectory.write_csv(self.folder / f"run-{index:05d}.csv")
        jsonio.write(self.folder / f"run-{index:05d}.json", metrics)

    @property
    def empty(self) -> bool:
        """True while no run has finished."""
        return not any(self.folder.glob("run-*.json"))

    def discard(self) -> None:
        """Remove the store once the sweep's results are written."""
        if self._manifest(self.folder / "manifest.json") is not None:
            shutil.rmtree(self.folder, ignore_errors=True)


def _completed_in_pool(specs, pending, dirs, workers) -> Iterator[tuple[int, tuple[dict, Trajectory]]]:
    """Run ``pending`` in ``workers`` spawned processes; yield (index, outcome) as each finishes."""
    # "spawn": fresh interpreters, the same behaviour on every platform. Workers ignore Ctrl-C:
    # the parent cancels the pending runs and ends the workers itself.
    context = multiprocessing.get_context("spawn")
    pool = concurrent.futures.ProcessPoolExecutor(max_workers=workers, mp_context=context,
                                                  initializer=_ignore_interrupts)
    try:
        futures = {pool.submit(_execute, specs[index], dirs): index for index in pending}
        for future in concurrent.futures.as_completed(futures):
            yield futures[future], future.result()
    except BaseException:
        for process in list(getattr(pool, "_processes", {}).values()):
            process.terminate()
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()


def _completed_on_dask(specs, pending, dirs, workers, address) -> Iterator[tuple[int, tuple[dict, Trajectory]]]:
    """Run ``pending`` on a Dask cluster (``address``, or ``"local"``); yield (index, outcome) as each finishes."""
    from .cluster import completed, dask_client

    with dask_client(address, workers) as client:
        yield from completed(client, _execute, [(specs[index], dirs) for index in pending], pending)


def run_experiment(
    experiment: Experiment, workers: int = 1, extra_dirs: Sequence[Path] = (), progress: bool = True,
    store: ResumeStore | None = None, dask: str | None = None,
) -> list[RunResult]:
    """Run every run of ``experiment``; results in the experiment's order.

    Parameters
    ----------
    workers : int
        Worker processes (of the local pool, or of ``dask="local"``); 1 without Dask runs in this process.
    store : ResumeStore, optional
        Where finished runs are kept as they finish, and taken from when resuming.
    dask : str, optional
        Run on a Dask cluster: a scheduler address, or ``"local"`` (see :mod:`nmpc_khepera.cluster`).
    """
    if workers < 1:
        raise ProblemError(f"--workers: must be ≥ 1, got {workers}")
    checked = validate(experiment, extra_dirs)
    specs = experiment.runs
    bar = ProgressBar(len(specs), f"sweep {experiment.name}") if progress else None
    dirs = tuple(Path(d) for d in extra_dirs)
    outcomes: list[tuple[dict, Trajectory | None] | None] = [None] * len(specs)
    if store is not None:
        for index, outcome in store.load().items():
            if index < len(specs):
                outcomes[index] = outcome
    # Refused pairs are rows, not runs: nothing to compute, so nothing to keep in the resume store.
    for index, (problem, reason) in enumerate(checked):
        if reason is not None:
            outcomes[index] = (not_applicable_metrics(problem, specs[index].controller, reason, specs[index].seed),
                               None)
    pending = [index for index, outcome in enumerate(outcomes) if outcome is None]
    finished = len(specs) - len(pending)
    if bar and finished:
        bar.update(finished)
    if dask is not None:
        results = _completed_on_dask(specs, pending, dirs, workers, dask)
    elif workers == 1:
        results = ((index, _execute(specs[index], dirs)) for index in pending)
    else:
        results = _completed_in_pool(specs, pending, dirs, workers)
    for index, outcome in results:
        outcomes[index] = outcome
        if store is not None:
            store.save(index, *outcome)
        finished += 1
        if bar:
            bar.update(finished)
    done = [outcome for outcome in outcomes if outcome is not None]
    assert len(done) == len(specs), "every run finished or the sweep raised"
    return [RunResult(spec, *outcome, problem.reference.kind, problem.arena, problem.obstacles)
            for spec, outcome, (problem, _) in
            zip(specs, done, checked)]


#: A label "NAME sSEED": one of several seeds of a controller.
_SEEDED = re.compile(r"^(?P<name>.+) s\d+$")


def first_seed_only(runs: Sequence[tuple[str, Trajectory]]) -> list[tuple[str, Trajectory]]:
    """Of runs labelled "NAME sSEED", the first of each NAME (other labels all kept): one line per controller.

    Ten seeds of nine controllers would be ninety lines in one figure; the tables show every seed.
    """
    seen: set[str] = set()
    kept = []
    for label, trajectory in runs:
        match = _SEEDED.match(label)
        if match is not None:
            if match["name"] in seen:
                continue
            seen.add(match["name"])
        kept.append((label, trajectory))
    return kept


def _slug(label: str) -> str:
    """A file name from a run label."""
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in label).strip("_") or "run"


def write_results(experiment: Experiment, results: Sequence[RunResult], directory: Path) -> str:
    """Write ``results.csv``, the group figures and ``summary.md``; return the summary."""
    directory = Path(directory)
    # The columns of the runs that ran first, then any key only some rows have (a refusal's reason).
    ordered = sorted(results, key=is_not_applicable)
    metric_keys = [key for key in dict.fromkeys(k for r in ordered for k in r.metrics)
                   if key not in ("problem", "controller", "seed")]
    with open(directory / "results.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["group", "label", "problem", "controller", "overrides", "seed", *metric_keys])
        for result in results:
            spec = result.spec
            values = [json.dumps(v) if isinstance(v, dict) else v
                      for v in (result.metrics.get(k, "") for k in metric_keys)]
            writer.writerow([spec.group, spec.label, spec.problem, spec.controller, spec.overrides,
                             spec.seed, *values])
    sections = [f"# {experiment.name}: {experiment.description}\n", "Errors in mm, solve times in µs.\n"]
    for group in experiment.groups:
        members = [r for r in results if r.spec.group == group]
        ran = [r for r in members if not is_not_applicable(r)]
        folder = directory / _slug(group)  # groups may read "scenario / plant"
        folder.mkdir()
        for result in ran:
            assert result.trajectory is not None
            result.trajectory.write_csv(folder / f"{_slug(result.spec.label)}.csv")
        if ran:
            plot_all(first_seed_only([(r.spec.label, r.trajectory) for r in ran if r.trajectory is not None]),
                     folder, f"{experiment.name}: {group}", log_time=group in experiment.log_time_groups,
                     wheel_limit=min(r.metrics["wheel_speed_limit_m_s"] for r in ran), arena=ran[0].arena,
                     obstacles=ran[0].obstacles)
        section = f"## {group}\n\n" + markdown_table([(r.spec.label, r.metrics) for r in ran])
        refused = [r for r in members if is_not_applicable(r)]
        if refused:
            section += "\nNot applicable, not run:\n\n" + "".join(
                f"- {r.spec.label}: {r.metrics.get('reason', '')}\n" for r in refused)
        sections.append(section)
    summary = "\n".join(sections)
    (directory / "summary.md").write_text(summary)
    return summary


def sweep(experiment: Experiment, out: Path, workers: int = 1, extra_dirs: Sequence[Path] = (),
          progress: bool = True, dask: str | None = None, report: bool = False) -> list[RunResult]:
    """Run ``experiment`` and write its results into ``out`` (whole, or not at all).

    Finished runs are kept in ``.<out>.partial`` next to ``out`` until the end, so running the same
    sweep again after an interruption resumes where it stopped (with any backend).

    Parameters
    ----------
    dask : str, optional
        A Dask scheduler address, or ``"local"``; None uses the process pool.
    report : bool
        Also write the comparison report (:mod:`nmpc_khepera.report`): ``out/report.md``.
    """
    out = Path(out)
    if workers < 1:
        raise ProblemError(f"--workers: must be ≥ 1, got {workers}")
    if dask is not None:
        from .cluster import check_address

        check_address(dask)
    validate(experiment, extra_dirs)  # before anything is written
    check_output(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    store = ResumeStore(out.parent / f".{out.name}.partial", experiment)
    try:
        results = run_experiment(experiment, workers, extra_dirs, progress, store, dask)
    except BaseException:
        if store.empty:  # nothing to resume: leave nothing behind
            store.discard()
        raise
    with atomic_directory(out) as scratch:
        summary = write_results(experiment, results, scratch)
        if report:
            from .report import write_report

            write_report(experiment, results, scratch / "report", scratch / "report.md")
    store.discard()
    print(summary)
    return results


def main(experiment: Experiment, argv: Sequence[str] | None = None) -> int:
    """``python experiments/NAME.py [--workers N] [--out DIR] [--dask ADDRESS|local] [--report]``."""
    import argparse

    parser = argparse.ArgumentParser(description=f"{experiment.name}: {experiment.description}")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--out", type=Path, default=Path("out") / f"sweep-{experiment.name}")
    parser.add_argument("--dask", metavar="ADDRESS|local")
    parser.add_argument("--report", action="store_true")
    args = parser.parse_args(argv)
    try:
        sweep(experiment, args.out, args.workers, dask=args.dask, report=args.report)
    except NmpcKheperaError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    print(f"wrote {args.out}/", file=sys.stderr)
    return 0
