"""The comparison report: outcomes counted, tables of mean ± std over seeds, figures, conclusions from the runs.

Every number in ``report.md`` is computed here from the runs' metrics: the
report has no hand-typed figures. Runs are grouped by their sweep group
(scenario / plant); a controller's label is "NAME sSEED".

Each group is a task of one type, judged by its own numbers:

* point targets (reference kind ``point``): reached or not, time to 5 mm and
  1 mm, final position and heading errors, wheel sign changes in the last
  2 s (chatter), effort;
* trajectories: tail RMS and maximum position errors, effort.

A group whose problem has obstacles also gets the smallest clearance between
the body and an obstacle, the largest keep-out slack used, and the time to
finish (at rest on the target or the last waypoint), and the conclusions name
each controller's closest approach and its collisions.

A group's table counts the runs of each outcome (reached, tracking,
diverged, collision, not applicable) instead of folding a diverged run into
a mean: a mean ± std is over the runs that did not diverge (refused pairs
were never run), and "(n=…)" says how many runs are behind it. A metric key
a run lacks counts as missing (None), like a time to 1 mm that never came.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .metrics import Outcome  # noqa: E402
from .plotting import COLOURS, STYLES, family, plot_all  # noqa: E402

#: Run outcomes, in the tables' order (``metrics["outcome"]``).
REACHED, TRACKING, DIVERGED, COLLISION, NOT_APPLICABLE = OUTCOMES = tuple(
    kind.value for kind in (Outcome.REACHED, Outcome.TRACKING, Outcome.DIVERGED, Outcome.COLLISION,
                            Outcome.NOT_APPLICABLE))
#: Task types: a group's reference is a point target or a trajectory.
POINT, TRAJECTORY = TASKS = ("point", "trajectory")
TASK_TITLES = {POINT: "Point targets", TRAJECTORY: "Trajectories"}

_SOLVE_COLUMNS = (("solve median [µs]", "solve_time_median_s", 1e6, "{:.0f}"),
                  ("solve p99 [µs]", "solve_time_p99_s", 1e6, "{:.0f}"))
#: Per task type: (column title, metric key, scale, format).
COLUMNS = {
    POINT: (
        ("time to 5 mm [s]", "time_to_5mm_s", 1.0, "{:.2f}"),
        ("time to 1 mm [s]", "time_to_1mm_s", 1.0, "{:.2f}"),
        ("final pos. [mm]", "final_position_error_m", 1e3, "{:.2f}"),
        ("abs. final θ [rad]", "final_heading_error_rad", 1.0, "{:.3f}"),
        ("wheel sign changes, last 2 s", "wheel_sign_changes_last_2s", 1.0, "{:.1f}"),
        ("effort [m²/s]", "effort_m2_s", 1.0, "{:.4f}"),
        *_SOLVE_COLUMNS,
    ),
    TRAJECTORY: (
        ("RMS tail [mm]", "rms_position_error_tail_m", 1e3, "{:.2f}"),
        ("max pos. [mm]", "max_position_error_m", 1e3, "{:.2f}"),
        ("effort [m²/s]", "effort_m2_s", 1.0, "{:.4f}"),
        *_SOLVE_COLUMNS,
    ),
}
#: The extra columns of a group whose problem has obstacles (same layout as :data:`COLUMNS`).
OBSTACLE_COLUMNS = (
    ("min clearance [mm]", "min_clearance_m", 1e3, "{:.2f}"),
    ("max slack [mm]", "max_slack_m", 1e3, "{:.2f}"),
    ("time to finish [s]", "time_to_finish_s", 1.0, "{:.2f}"),
)
#: The metric a task type's conclusions rank by (lower is better), and its unit's scale and name.
PRIMARY = {POINT: ("final_position_error_m", 1e3, "final position error", "mm"),
           TRAJECTORY: ("rms_position_error_tail_m", 1e3, "tail RMS error", "mm")}
#: Below this (m) two errors count as equal in the linear-vs-nonlinear comparison: both are at the noise.
ERROR_FLOOR_M = 1e-3
#: The linear MPC "holds its own" within this factor of the best nonlinear MPC (errors floored at ERROR_FLOOR_M).
HOLDS_OWN_FACTOR = 1.5
#: Controller pairs whose ratio of the primary metric the conclusions report, per task type.
RATIO_PAIRS = {POINT: (("lmpc-thetameas", "nmpc-rti"), ("nmpc-rti", "nmpc-dyn")),
               TRAJECTORY: (("lmpc-thetaref", "nmpc-rti"), ("nmpc-rti", "nmpc-dyn"))}
#: The controller families compared in "where the linear MPC holds its own".
LINEAR, NONLINEAR = "linear MPC", "nonlinear MPC"


def _controller(label: str) -> str:
    return label.rsplit(" s", 1)[0]


def _by_group(results) -> dict[str, dict[str, list]]:
    groups: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for result in results:
        groups[result.spec.group][_controller(result.spec.label)].append(result)
    return groups


def outcome(metrics: dict) -> str:
    """A run's outcome: ``metrics["outcome"]``, or (metrics written before it existed) from ``behaviour``."""
    value = metrics.get("outcome")
    if value is not None:
        return str(getattr(value, "value", value))
    behaviour = metrics.get("behaviour")
    if behaviour == "diverges":
        return DIVERGED
    if behaviour in ("settles", "chatters"):
        return REACHED
    return TRACKING  # moving, or not (yet) at the target


def counted(runs) -> list:
    """The runs the means are over: not diverged, and run (a refused pair has no numbers)."""
    return [r for r in runs if outcome(r.metrics) not in (DIVERGED, NOT_APPLICABLE)]


def _values(runs, key: str) -> np.ndarray:
    """The finite values of ``key`` over :func:`counted` runs; a missing key or None is no value."""
    raw = [r.metrics.get(key) for r in counted(runs)]
    values = np.array([v for v in raw if isinstance(v, (int, float)) and not isinstance(v, bool)], dtype=float)
    values = values[np.isfinite(values)]
    return np.abs(values) if key == "final_heading_error_rad" else values


@dataclass(frozen=True)
class Stat:
    """Mean, sample standard deviation (0 for one run) and number of runs of one metric."""

    mean: float
    std: float
    n: int


def stat(runs, key: str) -> Stat | None:
    """``key``'s :class:`Stat` over the counted runs that have it; None if none has."""
    values = _values(runs, key)
    if values.size == 0:
        return None
    return Stat(float(values.mean()), float(values.std(ddof=1)) if values.size > 1 else 0.0, int(values.size))


def _cell(runs, key: str, scale: float, fmt: str) -> str:
    s = stat(runs, key)
    if s is None:
        return "—"
    if s.n == 1:
        return f"{fmt.format(s.mean * scale)} (n=1)"
    return f"{fmt.format(s.mean * scale)} ± {fmt.format(s.std * scale)} (n={s.n})"


def task_type(runs_by_controller: dict[str, list]) -> str:
    """:data:`POINT` if the group's reference is a point target, else :data:`TRAJECTORY`."""
    runs = [r for rs in runs_by_controller.values() for r in rs]
    kinds = {getattr(r, "reference_kind", None) for r in runs} - {None}
    if kinds:
        return POINT if "point" in kinds else TRAJECTORY
    for run in runs:  # results without a reference kind (read back from elsewhere): a fixed reference is a point
        trajectory = getattr(run, "trajectory", None)
        if trajectory is not None:
            fixed = np.ptp(trajectory.x_ref) == 0 and np.ptp(trajectory.y_ref) == 0
            return POINT if fixed else TRAJECTORY
    return POINT if any(outcome(r.metrics) == REACHED for r in runs) else TRAJECTORY


def has_obstacles(runs_by_controller: dict[str, list]) -> bool:
    """Whether the group's problem has obstacles (a run's ``obstacles``; results without them have none)."""
    return any(getattr(r, "obstacles", ()) for runs in runs_by_controller.values() for r in runs)


def group_table(runs_by_controller: dict[str, list], task: str | None = None) -> str:
    """One group's table: a row per controller, its outcome counts and mean ± std (n) of the task's metrics.

    A group with obstacles (:func:`has_obstacles`) also gets :data:`OBSTACLE_COLUMNS`.
    """
    task = task or task_type(runs_by_controller)
    columns = COLUMNS[task] + (OBSTACLE_COLUMNS if has_obstacles(runs_by_controller) else ())
    header = ("| controller | runs | reached | tracking | diverged | collision | n/a | "
              + " | ".join(c[0] for c in columns) + " |")
    rule = "|---|---:|" + "---:|" * (len(OUTCOMES) + len(columns))
    rows = [header, rule]
    for name, runs in runs_by_controller.items():
        outcomes = [outcome(r.metrics) for r in runs]
        counts = [str(outcomes.count(kind)) for kind in OUTCOMES]
        cells = [_cell(runs, key, scale, fmt) for _, key, scale, fmt in columns]
        rows.append(f"| {name} | {len(runs)} | " + " | ".join(counts + cells) + " |")
    return "\n".join(rows) + "\n"


def _ranking(by_controller: dict[str, list], key: str) -> tuple[dict[str, Stat], str, str, list[str]]:
    """The controllers' stats of ``key``; the best, the worst, and those tied with the best (one std)."""
    stats = {name: s for name, runs in by_controller.items() if (s := stat(runs, key)) is not None}
    best = min(stats, key=lambda n: stats[n].mean)
    worst = max(stats, key=lambda n: stats[n].mean)
    # Runners-up closer to the best than either's standard deviation over the seeds are not beaten.
    tied = [name for name in sorted(stats, key=lambda n: stats[n].mean) if name != best
            and stats[name].mean - stats[best].mean <= max(stats[name].std, stats[best].std)]
    return stats, best, worst, tied


def _diverged(by_controller: dict[str, list]) -> str:
    names = [f"{name} ({sum(outcome(r.metrics) == DIVERGED for r in runs)}/{len(runs)})"
             for name, runs in by_controller.items() if any(outcome(r.metrics) == DIVERGED for r in runs)]
    return f"; diverged: {', '.join(names)}" if names else ""


def _point_line(group: str, by_controller: dict[str, list]) -> str:
    applicable = {n: runs for n, runs in by_controller.items()
                  if any(outcome(r.metrics) != NOT_APPLICABLE for r in runs)}
    always = [n for n, runs in applicable.items() if all(outcome(r.metrics) == REACHED for r in runs)]
    parts = [f"reached in every run by {len(always)} of {len(applicable)} controllers"
             + (f" ({', '.join(always)})" if always else "")]
    times = {n: s for n, runs in applicable.items() if (s := stat(runs, "time_to_1mm_s")) is not None}
    if times:
        fastest = min(times, key=lambda n: times[n].mean)
        parts.append(f"fastest to 1 mm {fastest} ({times[fastest].mean:.2f} s, n={times[fastest].n})")
    if any(stat(runs, "final_position_error_m") for runs in applicable.values()):
        stats, best, worst, tied = _ranking(applicable, "final_position_error_m")
        tie = f", tied within one standard deviation with {', '.join(tied)}" if tied else ""
        parts.append(f"lowest final error {best} ({stats[best].mean * 1e3:.2f} mm){tie}; highest {worst} "
                     f"({stats[worst].mean * 1e3:.2f} mm)")
    refused = [n for n in by_controller if n not in applicable]
    if refused:
        parts.append(f"not applicable: {', '.join(refused)}")
    return f"- {group}: " + "; ".join(parts) + _diverged(applicable) + "."


def _trajectory_line(group: str, by_controller: dict[str, list]) -> str:
    if not any(stat(runs, "rms_position_error_tail_m") for runs in by_controller.values()):
        return f"- {group}: no run that did not diverge has a tail RMS error" + _diverged(by_controller) + "."
    stats, best, worst, tied = _ranking(by_controller, "rms_position_error_tail_m")
    tie = f", tied within one standard deviation with {', '.join(tied)}" if tied else ""
    return (f"- {group}: lowest tail RMS error {best} ({stats[best].mean * 1e3:.2f} mm){tie}; highest {worst} "
            f"({stats[worst].mean * 1e3:.2f} mm)" + _diverged(by_controller) + ".")


def _clearance_line(group: str, by_controller: dict[str, list]) -> str:
    """Per controller of an obstacle group: its smallest clearance over every run (diverged too) and its collisions."""
    parts = []
    for name, runs in by_controller.items():
        ran = [r for r in runs if outcome(r.metrics) != NOT_APPLICABLE]
        gaps = [g for r in ran if isinstance(g := r.metrics.get("min_clearance_m"), (int, float))]
        if not gaps:
            continue
        collided = sum(outcome(r.metrics) == COLLISION for r in ran)
        parts.append(f"{name} {min(gaps) * 1e3:.2f} mm" + (f" ({collided}/{len(ran)} collided)" if collided else ""))
    if not parts:
        return f"- {group}: no run has a clearance."
    return f"- {group}: smallest clearance to an obstacle per controller (over every run): " + ", ".join(parts) + "."


def _ratio_lines(task: str, groups: dict[str, dict[str, list]]) -> list[str]:
    key, _, title, _ = PRIMARY[task]
    lines = []
    for numerator, denominator in RATIO_PAIRS[task]:
        ratios = []
        for by in groups.values():
            top, bottom = stat(by.get(numerator, []), key), stat(by.get(denominator, []), key)
            if top is not None and bottom is not None:
                ratios.append(max(top.mean, ERROR_FLOOR_M) / max(bottom.mean, ERROR_FLOOR_M))
        if ratios:
            lines.append(f"- Over {_groups(len(ratios))}, {numerator}'s mean {title} is {np.median(ratios):.1f} × "
                         f"{denominator}'s (median of the ratios, errors floored at {ERROR_FLOOR_M * 1e3:.0f} mm; "
                         f"range {min(ratios):.1f} … {max(ratios):.1f}).")
    return lines


@dataclass(frozen=True)
class Conditions:
    """What a group's runs faced: the sample time (s), the start's distance from the reference (m), its speed (m/s)."""

    dt: float | None
    start_distance_m: float | None
    speed_m_s: float | None


def conditions(by_controller: dict[str, list]) -> Conditions:
    """A group's :class:`Conditions`, from its runs' metrics and any of its trajectories."""
    runs = [r for rs in by_controller.values() for r in rs]
    dts = [r.metrics["dt"] for r in runs if isinstance(r.metrics.get("dt"), (int, float))]
    trajectory = next((t for r in runs if (t := getattr(r, "trajectory", None)) is not None), None)
    if trajectory is None:
        return Conditions(float(np.median(dts)) if dts else None, None, None)
    start = float(np.hypot(trajectory.x[0] - trajectory.x_ref[0], trajectory.y[0] - trajectory.y_ref[0]))
    return Conditions(float(np.median(dts)) if dts else None, start, float(np.mean(np.abs(trajectory.v_ref))))


def holds_its_own(by_controller: dict[str, list], task: str) -> bool | None:
    """Whether the group's best linear MPC is within :data:`HOLDS_OWN_FACTOR` of its best nonlinear MPC.

    On the task's primary metric (errors floored at :data:`ERROR_FLOOR_M`), with no larger share of
    diverged runs. None when the group lacks a linear or a nonlinear MPC with numbers.
    """
    key = PRIMARY[task][0]
    best: dict[str, tuple[float, float]] = {}
    for name, runs in by_controller.items():
        kind = family(name)
        s = stat(runs, key)
        if kind not in (LINEAR, NONLINEAR) or s is None:
            continue
        diverged = sum(outcome(r.metrics) == DIVERGED for r in runs) / len(runs)
        score = (max(s.mean, ERROR_FLOOR_M), diverged)
        if kind not in best or score < best[kind]:
            best[kind] = score
    if LINEAR not in best or NONLINEAR not in best:
        return None
    (linear, linear_diverged), (nonlinear, nonlinear_diverged) = best[LINEAR], best[NONLINEAR]
    return linear <= HOLDS_OWN_FACTOR * nonlinear and linear_diverged <= nonlinear_diverged


#: (Conditions field, its name, the end it may favour the linear MPC at, words for that end and for the other,
#: format of a value, scale)
_FACTORS = (
    ("start_distance_m", "start distance", "low", "near the reference", "far from it", "{:.0f} mm", 1e3),
    ("speed_m_s", "mean reference speed", "low", "at low speed", "at high speed", "{:.3f} m/s", 1.0),
    ("dt", "dt", "high", "at long sample times", "at short ones", "{:.2f} s", 1.0),
)


def _groups(n: int) -> str:
    return f"{n} group" if n == 1 else f"{n} groups"


def holds_own_lines(groups: dict[str, dict[str, list]]) -> list[str]:
    """Where the linear MPC holds its own, per task type and by condition: shares of groups, from the numbers."""
    lines = []
    favoured: list[str] = []
    for task in TASKS:
        judged = {g: (verdict, conditions(by)) for g, by in groups.items()
                  if task_type(by) == task and (verdict := holds_its_own(by, task)) is not None}
        if not judged:
            continue
        _, _, title, _ = PRIMARY[task]
        holding = [g for g, (verdict, _) in judged.items() if verdict]
        lines.append(f"- {TASK_TITLES[task]}: the best linear MPC is within {HOLDS_OWN_FACTOR:g} × the best "
                     f"nonlinear MPC's {title} (and diverges no more often) in {len(holding)} of "
                     f"{_groups(len(judged))}" + (f": {', '.join(holding)}." if holding else "."))
        for field_name, title, end, near_words, far_words, fmt, scale in _FACTORS:
            values = {g: getattr(c, field_name) for g, (_, c) in judged.items()}
            values = {g: v for g, v in values.items() if v is not None}
            if len(set(values.values())) < 2:
                continue  # one value only: this condition does not vary here
            split = float(np.median(list(values.values())))
            # The end the linear MPC might like (small distance, low speed, long dt) against the rest.
            at_end = [g for g, v in values.items() if (v <= split if end == "low" else v >= split)]
            rest = [g for g in values if g not in at_end]
            if not rest:
                continue
            share_end = sum(judged[g][0] for g in at_end) / len(at_end)
            share_rest = sum(judged[g][0] for g in rest) / len(rest)
            relation = "≤" if end == "low" else "≥"
            lines.append(f"  - {near_words} ({title} {relation} {fmt.format(split * scale)}): "
                         f"{sum(judged[g][0] for g in at_end)} of {_groups(len(at_end))}; {far_words}: "
                         f"{sum(judged[g][0] for g in rest)} of {len(rest)}.")
            if share_end > share_rest:
                favoured.append(f"{near_words} ({TASK_TITLES[task].lower()})")
    if lines:
        plainly = (f"In plain words: the linear MPC holds its own {'; '.join(favoured)}, more often than elsewhere."
                   if favoured else "In plain words: none of near the reference, low speed or long sample times "
                   "makes the linear MPC hold its own more often in these runs.")
        lines.append(f"- {plainly}")
    return lines


def conclusions(groups: dict[str, dict[str, list]]) -> str:
    """The conclusions, per task type, every number computed from the runs."""
    sections = []
    for task in TASKS:
        mine = {g: by for g, by in groups.items() if task_type(by) == task}
        if not mine:
            continue
        line = _point_line if task == POINT else _trajectory_line
        body = [line(g, by) for g, by in mine.items()] + _ratio_lines(task, mine)
        sections.append(f"### {TASK_TITLES[task]}\n\n" + "\n".join(body) + "\n")
    obstacles = [_clearance_line(g, by) for g, by in groups.items() if has_obstacles(by)]
    if obstacles:
        sections.append("### Obstacles\n\n" + "\n".join(obstacles) + "\n")
    own = holds_own_lines(groups)
    if own:
        sections.append("### Where the linear MPC holds its own\n\n" + "\n".join(own) + "\n")
    return "\n".join(sections)


def _grid_positions(names: Sequence[str]) -> tuple[dict, int, int]:
    """Groups named "ROW / COLUMN" on a rows × columns grid; any other names in one column."""
    parts = [name.split(" / ") for name in names]
    if all(len(p) == 2 for p in parts):
        rows, columns = list(dict.fromkeys(p[0] for p in parts)), list(dict.fromkeys(p[1] for p in parts))
        return {n: (rows.index(p[0]), columns.index(p[1])) for n, p in zip(names, parts)}, len(rows), len(columns)
    return {n: (i, 0) for i, n in enumerate(names)}, len(names), 1


def _panel_grid(groups: dict[str, Any], width: float, height: float, layout: str | None = None):
    positions, n_rows, n_columns = _grid_positions(list(groups))
    fig, axes = plt.subplots(n_rows, n_columns, figsize=(width * n_columns, height * n_rows), squeeze=False,
                             layout=layout)
    for ax in axes.ravel():
        ax.set_visible(False)
    return fig, axes, positions


def boxplot(groups: dict[str, dict[str, list]], path: Path) -> Path:
    """Each group's primary error per controller over the runs that did not diverge: one panel per group."""
    fig, axes, positions = _panel_grid(groups, 4.2, 2.9)
    for group, by_controller in groups.items():
        key, scale, title, unit = PRIMARY[task_type(by_controller)]
        data = {name: _values(runs, key) * scale for name, runs in by_controller.items()}
        data = {name: values for name, values in data.items() if values.size}
        ax = axes[positions[group]]
        ax.set_visible(True)
        ax.set_title(group, fontsize=9)
        if not data:
            continue
        ax.boxplot(list(data.values()))
        ax.set_xticks(range(1, len(data) + 1), list(data), fontsize=7, rotation=45, ha="right")
        ax.set_ylabel(f"{title} [{unit}]", fontsize=8)
        if min(float(v.min()) for v in data.values()) > 0:
            ax.set_yscale("log")
        ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


#: Marker shapes of the summary figures; with :data:`~nmpc_khepera.plotting.COLOURS`, one look per controller.
MARKERS = ("o", "s", "^", "v", "D", "P", "X", "<", ">", "*", "h")


def controller_looks(names: Sequence[str]) -> dict[str, dict]:
    """A (colour, marker) per controller, no pair repeated, the same in every panel."""
    looks = {}
    for index, name in enumerate(dict.fromkeys(names)):
        looks[name] = {"color": COLOURS[index % len(COLOURS)],
                       "marker": MARKERS[(index + index // len(COLOURS)) % len(MARKERS)]}
    return looks


def _duration(runs) -> float:
    return max((float(r.trajectory.t[-1]) for r in runs if getattr(r, "trajectory", None) is not None),
               default=float("nan"))


def summary_figure(groups: dict[str, dict[str, list]], task: str):
    """The task type's summary: one marker per controller with error bars over the seeds, one panel per group.

    Points: final position error against time to 1 mm (hollow, drawn at the run's end: never within 1 mm).
    Trajectories: tail RMS error against effort. Returns None if no group is of ``task``.
    """
    mine = {g: by for g, by in groups.items() if task_type(by) == task}
    if not mine:
        return None
    looks = controller_looks([name for by in mine.values() for name in by])
    fig, axes, positions = _panel_grid(mine, 4.6, 3.6, "constrained")  # room for the legend below
    x_key, x_label = (("time_to_1mm_s", "time to 1 mm [s]") if task == POINT else ("effort_m2_s", "effort [m²/s]"))
    y_key, y_scale, y_title, y_unit = PRIMARY[task]
    shown: dict[str, Any] = {}
    for group, by_controller in mine.items():
        ax = axes[positions[group]]
        ax.set_visible(True)
        for name, runs in by_controller.items():
            y = stat(runs, y_key)
            if y is None:
                continue
            x = stat(runs, x_key)
            hollow = x is None and task == POINT
            if x is None and not hollow:
                continue  # no x value at all (a metric this run's metrics lack)
            x_mean, x_std = (x.mean, x.std) if x is not None else (_duration(runs), 0.0)
            handle = ax.errorbar(x_mean, y.mean * y_scale, xerr=x_std, yerr=y.std * y_scale, ls="none", ms=7,
                                 mfc="none" if hollow else looks[name]["color"], capsize=2, **looks[name])
            shown.setdefault(name, handle)
        ax.set_xlabel(x_label + (" (hollow: never within 1 mm)" if task == POINT else ""), fontsize=8)
        ax.set_ylabel(f"{y_title} [{y_unit}]", fontsize=8)
        ax.set_yscale("log")
        ax.grid(True, alpha=0.3)
        ax.set_title(group, fontsize=9)
    if shown:
        fig.legend(list(shown.values()), list(shown), loc="outside lower center", ncols=min(len(shown), 6),
                   fontsize=8)
    fig.suptitle(f"{TASK_TITLES[task]}: mean ± std over the runs that did not diverge")
    return fig


def _save(fig, path: Path, dpi: int = 120) -> Path:
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return path


def solve_histogram(results, path: Path) -> Path:
    """Histogram of per-step solve times per controller (all runs), log scale."""
    times: dict[str, list] = defaultdict(list)
    for result in results:
        if result.trajectory is None:  # not applicable: never ran
            continue
        stamps = result.trajectory.solve_time_s[:-1]
        times[_controller(result.spec.label)].extend(stamps[stamps > 0].tolist())
    fig, ax = plt.subplots(figsize=(8, 4.5))
    edges = np.logspace(-6, -1, 60)
    drawn = [name for name, values in times.items() if values]
    for index, name in enumerate(drawn):
        # Colour and style both differ, so no two controllers look alike (a pair repeats after 49).
        style = STYLES[(index + index // len(COLOURS)) % len(STYLES)]
        ax.hist(np.asarray(times[name]), bins=list(edges), histtype="step", lw=1.4, label=name,
                color=COLOURS[index % len(COLOURS)], ls=style)
    ax.set_xscale("log")
    ax.set_xlabel("solve time per step [s]")
    ax.set_ylabel("steps")
    ax.grid(True, alpha=0.3)
    if drawn:
        ax.legend(fontsize=8)
    ax.set_title("controller step times (the real-time iterations: their feedback phase)")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


#: File names of the summary figures per task type.
SUMMARY_FIGURES = {POINT: "point_summary.png", TRAJECTORY: "trajectory_summary.png"}

_READING = ("Per controller: the number of runs and of each outcome; then mean ± standard deviation over "
            "the runs that did not diverge, with (n=…) the runs behind each number (a run without the "
            "number, e.g. never within 1 mm, is not among them); — : no such run. The ideal plant is "
            "deterministic: one seed. Not applicable: the controller refuses the task (a θ_ref MPC or a "
            "trajectory tracker at a point target, a controller without constraints facing obstacles) and was "
            "not run.\n")


def write_report(experiment, results: Sequence, directory: Path, report_path: Path | None = None) -> str:
    """Write the figures into ``directory`` and ``report.md`` (or ``report_path``); return the Markdown.

    Links in the report are relative to the report file's folder.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    report_path = Path(report_path) if report_path is not None else directory / "report.md"
    link = "" if report_path.parent.resolve() == directory.resolve() else f"{directory.name}/"
    groups = _by_group(results)
    sections = [f"# {experiment.name}\n\n{experiment.description}\n", _READING]
    index = 0
    for task in TASKS:
        mine = {g: by for g, by in groups.items() if task_type(by) == task}
        if not mine:
            continue
        sections.append(f"## {TASK_TITLES[task]}\n")
        for group, by_controller in mine.items():
            section = f"### {group}\n\n{group_table(by_controller, task)}"
            first = [(name, runs[0].trajectory) for name, runs in by_controller.items()
                     if runs[0].trajectory is not None]
            if first:
                folder = directory / f"group_{index:02d}"
                folder.mkdir(parents=True, exist_ok=True)
                world = next(iter(by_controller.values()))[0]  # a group runs in one world: its problem's
                plot_all(first, folder, group, arena=world.arena, obstacles=world.obstacles)
                section += f"\n![paths]({link}{folder.name}/path.png)\n"
            index += 1
            sections.append(section)
    figures = []
    for task, name in SUMMARY_FIGURES.items():
        fig = summary_figure(groups, task)
        if fig is not None:
            _save(fig, directory / name)
            figures.append(f"![{TASK_TITLES[task].lower()}]({link}{name})")
    boxplot(groups, directory / "error_boxplot.png")
    solve_histogram(results, directory / "solve_times.png")
    sections.append("## Summary figures\n\n" + "\n\n".join(figures) + "\n")
    sections.append(f"## Distributions\n\n![errors]({link}error_boxplot.png)\n\n"
                    f"![solve times]({link}solve_times.png)\n")
    sections.append("## Conclusions\n\n" + conclusions(groups))
    text = "\n".join(sections)
    report_path.write_text(text)
    return text
