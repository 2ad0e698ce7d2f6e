"""Writing run artefacts: an output directory that appears whole or not at all."""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import Callable, Iterator, Sequence

from . import __version__, jsonio
from .errors import ProblemError
from .metrics import compute_metrics
from .plotting import plot_all
from .problem import Problem
from .references import Waypoints
from .trajectory import Trajectory
from .world import Arena, Obstacle

#: Written into every output folder we create; only a folder that carries it may be replaced.
MARKER = ".nmpc-khepera-output"


def _protected(target: Path) -> str | None:
    """Why ``target`` may never be an output folder, or None.

    The root, the home folder, the current folder and any of its parents:
    replacing one of them would take the user's files with it.
    """
    resolved = target.resolve()
    here = Path.cwd().resolve()
    if resolved == Path(resolved.anchor):
        return "is the file-system root"
    if resolved == Path.home().resolve():
        return "is the home folder"
    if resolved == here:
        return "is the current folder"
    if resolved in here.parents:
        return "contains the current folder"
    return None


def is_our_output(folder: Path) -> bool:
    """True when ``folder`` is a folder this tool wrote (it carries :data:`MARKER`), or an empty folder."""
    folder = Path(folder)
    if not folder.is_dir() or folder.is_symlink():
        return False
    return (folder / MARKER).is_file() or not any(folder.iterdir())


def refuse_protected(target: Path, option: str = "--out") -> None:
    """One line when ``target`` is ``/``, ``~``, the current folder or one of its parents."""
    target = Path(target).expanduser()
    reason = _protected(target)
    if reason is not None:
        raise ProblemError(f"{option}: {target} {reason}; give a new folder for the results, e.g. {option} out/run")


def check_output(target: Path, option: str = "--out") -> None:
    """Fail early, in one line, when ``target`` cannot become (or be replaced by) an output folder.

    An existing ``target`` is replaced only when it is an earlier output of this
    tool (it carries :data:`MARKER`) or empty; never ``.``, ``..``, ``~``, ``/``
    or a folder that holds the current one.
    """
    target = Path(target).expanduser()
    refuse_protected(target, option)
    if target.is_symlink() or (target.exists() and not target.is_dir()):
        raise ProblemError(f"{option}: {target} exists and is not a folder; give a new folder for the results")
    if target.exists() and not is_our_output(target):
        raise ProblemError(f"{option}: {target} is a folder this tool did not write (no {MARKER} in it); "
                           "give a new or empty folder, or remove it yourself")
    ancestor = target.parent.resolve()
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir() or not os.access(ancestor, os.W_OK | os.X_OK):
        raise ProblemError(f"{option}: cannot create {target}: {ancestor} is not a writable folder")


def check_output_file(target: Path, option: str, is_ours: Callable[[Path], bool]) -> None:
    """Fail early, in one line, when the file ``target`` cannot be written.

    An existing file is overwritten only when ``is_ours(target)`` says it is an
    earlier output of the same kind (never, say, the input file given by mistake).
    """
    target = Path(target).expanduser()
    if target.is_dir():
        raise ProblemError(f"{option}: {target} is a folder; give the path of the file to write")
    if target.exists() and not is_ours(target):
        raise ProblemError(f"{option}: {target} exists and is not a file this command wrote; give a new file name")
    ancestor = target.parent.resolve()
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir() or not os.access(ancestor, os.W_OK | os.X_OK):
        raise ProblemError(f"{option}: cannot create {target}: {ancestor} is not a writable folder")


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_directory(target: Path, option: str = "--out") -> Iterator[Path]:
    """Yield a scratch folder that replaces ``target`` only if the block succeeds.

    The scratch folder is a hidden sibling of ``target``; on success it is
    renamed into place. An existing ``target`` is replaced only when
    :func:`check_output` allows it (checked again here, just before).
    On an exception (or Ctrl-C) the scratch folder is removed, and so are
    parent folders this call created, so nothing half-written remains.
    """
    target = Path(target).expanduser()
    check_output(target, option)
    created = []
    parent = target.parent.resolve()
    for folder in reversed([parent, *parent.parents]):
        if not folder.exists():
            created.append(folder)
    try:
        parent.mkdir(parents=True, exist_ok=True)
        scratch = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".tmp", dir=parent))
    except OSError as error:
        raise ProblemError(f"{option}: cannot create {target}: {error.strerror}") from None
    try:
        os.chmod(scratch, 0o777 & ~_umask())  # mkdtemp makes it private; results are for everyone
        jsonio.write(scratch / MARKER, {"tool": "nmpc-khepera", "version": __version__})
        yield scratch
        _replace(scratch, target, option)
    except BaseException:
        shutil.rmtree(scratch, ignore_errors=True)
        for folder in reversed(created):
            with contextlib.suppress(OSError):
                folder.rmdir()
        raise


def _replace(scratch: Path, target: Path, option: str) -> None:
    """Rename ``scratch`` to ``target``; an earlier output there is moved aside first, then removed."""
    check_output(target, option)  # the block may have run for hours: look again
    if not target.exists():
        os.rename(scratch, target)
        return
    old = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".old", dir=target.parent))
    os.rename(target, old / target.name)
    try:
        os.rename(scratch, target)
    except BaseException:
        os.rename(old / target.name, target)  # put the earlier output back
        old.rmdir()
        raise
    shutil.rmtree(old, ignore_errors=True)


def run_metrics(problem: Problem, controller: str, trajectory: Trajectory, plant: str | None = None,
                pose_source: str = "truth") -> dict:
    """The metrics object of a run of ``problem`` with ``controller`` (on ``plant``, default the problem's).

    The problem's reference kind and arena give the per-task metrics and ``outcome`` (§6.5); a course's
    last waypoint, its point metrics.
    """
    return compute_metrics(trajectory, problem.name, controller, plant or problem.plant.value, problem.dt,
                           problem.limits.wheel_speed, pose_source, reference_kind=problem.reference.kind,
                           arena=problem.arena, obstacles=problem.obstacles,
                           end=problem.reference.end if isinstance(problem.reference, Waypoints) else None)


def write_run(directory: Path, trajectory: Trajectory, metrics: dict, title: str, arena: Arena | None = None,
              obstacles: Sequence[Obstacle] = ()) -> None:
    """``trajectory.csv``, ``metrics.json`` and the figures of one run (the path over ``arena`` and ``obstacles``)."""
    directory = Path(directory)
    trajectory.write_csv(directory / "trajectory.csv")
    jsonio.write(directory / "metrics.json", metrics)
    plot_all([(metrics["controller"], trajectory)], directory, title, wheel_limit=metrics["wheel_speed_limit_m_s"],
             arena=arena, obstacles=obstacles)


SUMMARY_COLUMNS = (
    ("run", None),
    ("RMS pos. [mm]", "rms_position_error_m"),
    ("max pos. [mm]", "max_position_error_m"),
    ("final pos. [mm]", "final_position_error_m"),
    ("final lateral [mm]", "final_lateral_error_m"),
    ("RMS tail [mm]", "rms_position_error_tail_m"),
    ("final θ [rad]", "final_heading_error_rad"),
    ("solve median [µs]", "solve_time_median_s"),
    ("solve p99 [µs]", "solve_time_p99_s"),
    ("behaviour", "behaviour"),
)


def markdown_table(rows: Sequence[tuple[str, dict]]) -> str:
    """A Markdown table of metrics, one row per (label, metrics) pair; errors in mm, times in µs."""
    header = "| " + " | ".join(name for name, _ in SUMMARY_COLUMNS) + " |"
    rule = "|" + "|".join("---" if key is None else "---:" for _, key in SUMMARY_COLUMNS) + "|"
    lines = [header, rule]
    for label, metrics in rows:
        cells = [label]
        for _, key in SUMMARY_COLUMNS[1:]:
            value = metrics.get(key, "—")
            if value is None:  # not finite (strict JSON)
                cells.append("∞")
            elif isinstance(value, str):
                cells.append(value)
            elif key.endswith("_m"):
                mm = value * 1e3
                cells.append(f"{mm:.3g}" if abs(mm) >= 1e5 or not math.isfinite(mm) else f"{mm:.3f}")
            elif key.endswith("_s"):
                cells.append(f"{value * 1e6:.0f}")
            else:
                cells.append(f"{value:.4f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
