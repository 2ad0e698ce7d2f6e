"""Writing run artefacts: an output directory that appears whole or not at all."""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterator, Sequence

from .errors import ProblemError
from .metrics import compute_metrics
from .plotting import plot_all
from .problem import Problem
from .trajectory import Trajectory


def check_output(target: Path) -> None:
    """Fail early, in one line, when ``target`` cannot become an output directory."""
    target = Path(target)
    if target.exists() and not target.is_dir():
        raise ProblemError(f"--out: {target} exists and is not a directory")
    ancestor = target.parent.resolve()
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir() or not os.access(ancestor, os.W_OK | os.X_OK):
        raise ProblemError(f"--out: cannot create {target}: {ancestor} is not a writable directory")


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_directory(target: Path) -> Iterator[Path]:
    """Yield a scratch directory that replaces ``target`` only if the block succeeds.

    On an exception (or Ctrl-C) the scratch directory is removed, and so are
    parent directories this call created, so nothing half-written remains.
    """
    target = Path(target)
    created = []
    parent = target.parent.resolve()
    for folder in reversed([parent, *parent.parents]):
        if not folder.exists():
            created.append(folder)
    try:
        parent.mkdir(parents=True, exist_ok=True)
        scratch = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=parent))
    except OSError as error:
        raise ProblemError(f"--out: cannot create {target}: {error.strerror}") from None
    os.chmod(scratch, 0o777 & ~_umask())  # mkdtemp makes it private; results are for everyone
    try:
        yield scratch
    except BaseException:
        shutil.rmtree(scratch, ignore_errors=True)
        for folder in reversed(created):
            with contextlib.suppress(OSError):
                folder.rmdir()
        raise
    if target.exists():
        shutil.rmtree(target)
    os.replace(scratch, target)


def run_metrics(problem: Problem, controller: str, trajectory: Trajectory) -> dict:
    """The metrics object of a run of ``problem`` with ``controller``."""
    return compute_metrics(trajectory, problem.name, controller, problem.plant.value, problem.dt,
                           problem.limits.wheel_speed)


def write_run(directory: Path, trajectory: Trajectory, metrics: dict, title: str) -> None:
    """``trajectory.csv``, ``metrics.json`` and the figures of one run."""
    directory = Path(directory)
    trajectory.write_csv(directory / "trajectory.csv")
    (directory / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    plot_all([(metrics["controller"], trajectory)], directory, title, wheel_limit=metrics["wheel_speed_limit_m_s"])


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
            if isinstance(value, str):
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
