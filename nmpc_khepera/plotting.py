"""Figures of one run or of several runs overlaid (like thesis Fig. 14–23).

The ``*_figure`` functions build a figure; :func:`plot_all` saves them. All
take a sequence of ``(label, Trajectory)`` pairs, draw the reference, label
every axis with its unit and save a PNG headlessly (Agg).

A reader can tell at most a handful of overlaid lines apart: an axes holds at
most :data:`MAX_LINES` lines (the reference's included), each run with its
own colour and line style. More runs become small multiples, one panel per
controller family (linear MPC, nonlinear MPC, flatness / EBCUF, baselines;
see :attr:`nmpc_khepera.controllers.ControllerSpec.family`), split further
where a family has more runs than a panel holds; every panel draws the
reference and the target.

Path figures draw the world under the paths: the arena's walls and each
obstacle, filled, with a dashed circle of radius r + body radius around it:
where the robot's centre may not go.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .metrics import tracking_errors  # noqa: E402
from .trajectory import Trajectory  # noqa: E402
from .world import BODY_RADIUS_M, Arena, Obstacle  # noqa: E402

Runs = Sequence[tuple[str, Trajectory]]

_MM = 1e3  # errors are drawn in mm: the thesis's unit, and readable at this scale
_DPI = 150
#: Lines per axes at most, the reference (or zero line, or limit) included.
MAX_LINES = 8
#: Runs per panel: the rest of an axes' lines is the reference.
RUNS_PER_PANEL = MAX_LINES - 1
# Runs differ in colour and in line style, so a run hidden under another still shows and a grey-scale print
# still tells them apart. Never black nor dashed: those are the reference's.
COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink")
STYLES = ("-", "-.", ":", (0, (5, 1.5, 1, 1.5)), (0, (8, 2)), (0, (3, 1, 1, 1, 1, 1)), (0, (10, 2, 2, 2)))
#: The panel of runs whose labels name no registered controller.
OTHER = "other runs"


def _style(index: int) -> dict:
    return {"color": COLOURS[index % len(COLOURS)], "ls": STYLES[index % len(STYLES)],
            "lw": 1.6 if index == 0 else 1.3}


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=_DPI)
    plt.close(fig)
    return path


def family(label: str) -> str:
    """The controller family of a run label ("lmpc-qp s3", "nmpc-rti"), or :data:`OTHER`."""
    from .controllers import CONTROLLERS  # here, not at import: the controllers need not load for a figure

    name = label.split(" ")[0]
    return CONTROLLERS[name].family if name in CONTROLLERS else OTHER


def panels(runs: Runs) -> list[tuple[str, list[tuple[str, Trajectory]]]]:
    """``runs`` as the panels show them: (title, runs) with at most :data:`RUNS_PER_PANEL` runs each.

    Up to :data:`RUNS_PER_PANEL` runs share one untitled panel; more are split
    by controller family (in :data:`~nmpc_khepera.controllers.FAMILIES` order),
    and a family with more runs than a panel holds into several ("linear MPC (1/2)").
    """
    runs = list(runs)
    if len(runs) <= RUNS_PER_PANEL:
        return [("", runs)]
    from .controllers import FAMILIES

    by_family: dict[str, list[tuple[str, Trajectory]]] = {name: [] for name in (*FAMILIES, OTHER)}
    for label, run in runs:
        by_family[family(label)].append((label, run))
    result = []
    for name, members in by_family.items():
        chunks = [members[i : i + RUNS_PER_PANEL] for i in range(0, len(members), RUNS_PER_PANEL)]
        for index, chunk in enumerate(chunks):
            result.append((f"{name} ({index + 1}/{len(chunks)})" if len(chunks) > 1 else name, chunk))
    return result


def _title(panel: str, title: str, default: str) -> str:
    if not panel:
        return title or default
    return f"{title}: {panel}" if title else panel


#: Below everything else on the axes: the world the paths run in.
_WORLD_ZORDER = 0.5


def draw_world(ax, arena: Arena | None = None, obstacles: Sequence[Obstacle] = ()) -> None:
    """Draw the arena's walls (a grey box) and each obstacle on ``ax``, under the paths.

    An obstacle is a filled grey disc (legend "obstacle") inside a dashed circle of radius
    r + :data:`~nmpc_khepera.world.BODY_RADIUS_M` (legend "body clearance"): where the robot's
    centre may not go without the body touching it.
    """
    if arena is not None:
        ax.add_patch(plt.Rectangle((arena.x_min, arena.y_min), arena.x_max - arena.x_min, arena.y_max - arena.y_min,
                                   fill=False, ec="0.35", lw=2.0, zorder=_WORLD_ZORDER, label="arena walls"))
    for index, obstacle in enumerate(obstacles):
        first = index == 0  # one legend entry for all the obstacles
        ax.add_patch(plt.Circle((obstacle.x, obstacle.y), obstacle.radius, fc="0.6", ec="0.3", lw=0.8,
                                zorder=_WORLD_ZORDER, label="obstacle" if first else None))
        ax.add_patch(plt.Circle((obstacle.x, obstacle.y), obstacle.radius + BODY_RADIUS_M, fill=False, ec="0.3",
                                ls="--", lw=0.9, zorder=_WORLD_ZORDER, label="body clearance" if first else None))


def path_figure(runs: Runs, title: str = "", arena: Arena | None = None, obstacles: Sequence[Obstacle] = ()):
    """XY paths with the reference (dashed), its end or target (cross), start (circle) and end (square) markers.

    The arena and the obstacles (``Problem.arena``, ``Problem.obstacles``) are drawn under the
    paths (:func:`draw_world`).
    """
    split = panels(runs)
    columns = min(len(split), 2)
    rows = math.ceil(len(split) / columns)
    fig, axes = plt.subplots(rows, columns, figsize=(6.4 * columns, 5.6 * rows), squeeze=False)
    _, first = runs[0]
    for ax in axes.ravel()[len(split):]:
        fig.delaxes(ax)
    for ax, (panel, members) in zip(axes.ravel(), split):
        draw_world(ax, arena, obstacles)
        ax.plot(first.x_ref, first.y_ref, "k--", lw=1.2, label="reference")
        # A fixed-point reference is a single point: mark where the reference ends (the target).
        ax.plot(first.x_ref[-1], first.y_ref[-1], "kx", ms=9, mew=2, label="reference end")
        for index, (label, run) in enumerate(members):
            (line,) = ax.plot(run.x, run.y, label=label, **_style(index))
            ax.plot(run.x[0], run.y[0], "o", color=line.get_color(), ms=6, mfc="none")
            ax.plot(run.x[-1], run.y[-1], "s", color=line.get_color(), ms=5)
        ax.plot([], [], "ko", mfc="none", label="start")
        ax.plot([], [], "ks", label="end")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, loc="best")
        ax.set_title(_title(panel, title, "path in the plane"), fontsize=10)
    return fig


def _time_axis(ax, log_time: bool) -> None:
    if log_time:
        # Linear for the first 0.1 s, logarithmic after: fast transients and the long run both show.
        ax.set_xscale("symlog", linthresh=0.1, linscale=1.0)
    ax.set_xlim(left=0.0)
    ax.set_xlabel("t [s] (linear to 0.1 s, logarithmic after)" if log_time else "t [s]")


def _time_grid(runs: Runs, height: float):
    """Three rows of time plots, one column per panel (the x axis shared down a column)."""
    split = panels(runs)
    fig, axes = plt.subplots(3, len(split), sharex="col", figsize=(7.0 * len(split), height), squeeze=False)
    return fig, axes, split


def errors_figure(runs: Runs, title: str = "", log_time: bool = False):
    """x, y and wrapped heading errors against time; zero error drawn as the reference."""
    fig, axes, split = _time_grid(runs, 7.0)
    for column, (panel, members) in enumerate(split):
        column_axes = axes[:, column]
        for index, (label, run) in enumerate(members):
            errors = tracking_errors(run)
            column_axes[0].plot(run.t, errors["x"] * _MM, label=label, **_style(index))
            column_axes[1].plot(run.t, errors["y"] * _MM, label=label, **_style(index))
            column_axes[2].plot(run.t, errors["theta"], label=label, **_style(index))
        for ax, name in zip(column_axes, ("x − x_ref [mm]", "y − y_ref [mm]", "θ − θ_ref [rad]")):
            ax.axhline(0.0, color="k", ls="--", lw=1.0, label="reference (zero error)")
            ax.set_ylabel(name)
            ax.grid(True, alpha=0.3)
        column_axes[0].legend(fontsize=8, loc="best")
        _time_axis(column_axes[-1], log_time)
        column_axes[0].set_title(_title(panel, title, "tracking errors"), fontsize=10)
    return fig


def inputs_figure(runs: Runs, title: str = "", log_time: bool = False, wheel_limit: float | None = None):
    """Commanded v, ω and the larger wheel speed against time, with the reference's v, ω and the wheel limit."""
    fig, axes, split = _time_grid(runs, 7.4)
    _, first = runs[0]
    for column, (panel, members) in enumerate(split):
        column_axes = axes[:, column]
        for index, (label, run) in enumerate(members):
            column_axes[0].step(run.t, run.v, where="post", label=label, **_style(index))
            column_axes[1].step(run.t, run.omega, where="post", label=label, **_style(index))
            wheel = np.maximum(np.abs(run.v_left), np.abs(run.v_right))
            column_axes[2].step(run.t, wheel, where="post", label=label, **_style(index))
        column_axes[0].plot(first.t, first.v_ref, "k--", lw=1.0, label="reference")
        column_axes[1].plot(first.t, first.omega_ref, "k--", lw=1.0, label="reference")
        if wheel_limit is not None:
            column_axes[2].axhline(wheel_limit, color="k", ls=(0, (1, 1)), lw=1.0, label="wheel-speed limit")
            column_axes[2].legend(fontsize=8, loc="best")
        column_axes[0].set_ylabel("v [m/s]")
        column_axes[1].set_ylabel("ω [rad/s]")
        column_axes[2].set_ylabel("max(|V_l|, |V_r|) [m/s]")
        _time_axis(column_axes[2], log_time)
        for ax in column_axes:
            ax.grid(True, alpha=0.3)
        column_axes[0].legend(fontsize=8, loc="best")
        column_axes[0].set_title(_title(panel, title, "inputs"), fontsize=10)
    return fig


#: File names written by :func:`plot_all`.
FIGURES = ("path.png", "errors.png", "inputs.png")


def plot_all(runs: Runs, directory: Path, title: str = "", log_time: bool = False,
             wheel_limit: float | None = None, arena: Arena | None = None,
             obstacles: Sequence[Obstacle] = ()) -> list[Path]:
    """Write every figure of :data:`FIGURES` into ``directory``; ``log_time`` for time plots.

    ``arena`` and ``obstacles`` are drawn under the paths (:func:`path_figure`).
    """
    directory = Path(directory)
    figures = (
        path_figure(runs, title, arena, obstacles),
        errors_figure(runs, title, log_time),
        inputs_figure(runs, title, log_time, wheel_limit),
    )
    return [_save(fig, directory / name) for fig, name in zip(figures, FIGURES)]
