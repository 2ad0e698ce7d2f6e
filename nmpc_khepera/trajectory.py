"""The record of one closed-loop run, and its ``trajectory.csv`` form (docs/design.md §6.4)."""

from __future__ import annotations

import csv
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

#: Columns of trajectory.csv, in order; docs/design.md fixes the first thirteen.
COLUMNS = (
    "t", "x", "y", "theta", "x_ref", "y_ref", "theta_ref", "v", "omega", "v_left", "v_right",
    "solve_time_s", "status", "iterations", "v_ref", "omega_ref", "v_left_applied", "v_right_applied",
)  # fmt: skip
#: The camera's measurement and the estimate the controller saw (NaN where there is none), after COLUMNS.
ESTIMATION_COLUMNS = ("x_meas", "y_meas", "theta_meas", "x_est", "y_est", "theta_est")
#: The keep-out slack of each step (m, :class:`~nmpc_khepera.command.SolveInfo`), after the timing columns, for
#: problems with obstacles or an arena.
SLACK_COLUMN = "slack_m"
#: Per-sample timing columns, s, after the measurement and estimate columns (docs/design.md §6.4):
#: frame age when used (capture to use), detector, estimator, feedback and prepare phases, serial
#: exchanges, and the latency from taking the measurement to the command's last byte written.
TIMING_COLUMNS = (
    "frame_age_s", "detect_time_s", "estimate_time_s", "feedback_time_s", "prepare_time_s", "exchange_time_s",
    "latency_s",
)  # fmt: skip


@dataclass
class Trajectory:
    """Samples k = 0 … N of a run; row 0 is the initial state.

    Row k holds the pose at t_k, the reference at t_k and the command given
    from t_k to t_{k+1} (the last row's command is the final stop). ``v``,
    ``omega``, ``v_left`` and ``v_right`` are the controller's command;
    ``v_left_applied`` and ``v_right_applied`` are the wheel speeds the plant
    applied for it, after the actuator's limits (``Applied.wheels``). Every
    field is an array with N + 1 entries; lengths in m, angles in rad, speeds
    in m/s and rad/s, times in s.
    """

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    theta: np.ndarray
    x_ref: np.ndarray
    y_ref: np.ndarray
    theta_ref: np.ndarray
    v: np.ndarray
    omega: np.ndarray
    v_left: np.ndarray
    v_right: np.ndarray
    solve_time_s: np.ndarray
    status: np.ndarray
    iterations: np.ndarray
    v_ref: np.ndarray
    omega_ref: np.ndarray
    v_left_applied: np.ndarray
    v_right_applied: np.ndarray
    measured: np.ndarray | None = None  # (N+1, 3) camera measurements, NaN where none arrived
    estimated: np.ndarray | None = None  # (N+1, 3) the estimates the controller saw
    timing: dict[str, np.ndarray] | None = None  # TIMING_COLUMNS, each N+1 values (NaN where not measured)
    slack: np.ndarray | None = None  # the keep-out slack of each step, m (problems with obstacles or an arena)

    def __len__(self) -> int:
        return len(self.t)

    @property
    def pose(self) -> np.ndarray:
        """Poses, shape (N + 1, 3)."""
        return np.column_stack([self.x, self.y, self.theta])

    @property
    def reference_pose(self) -> np.ndarray:
        """Reference poses, shape (N + 1, 3)."""
        return np.column_stack([self.x_ref, self.y_ref, self.theta_ref])

    def write_csv(self, path: Path) -> None:
        """Write ``trajectory.csv``: :data:`COLUMNS`, then the estimation columns when there are any."""
        names = list(COLUMNS)
        columns = [getattr(self, name) for name in COLUMNS]
        for prefix, values in (("meas", self.measured), ("est", self.estimated)):
            if values is not None:
                names += [f"x_{prefix}", f"y_{prefix}", f"theta_{prefix}"]
                columns += [values[:, 0], values[:, 1], values[:, 2]]
        if self.timing is not None:
            names += list(TIMING_COLUMNS)
            columns += [self.timing[name] for name in TIMING_COLUMNS]
        if self.slack is not None:
            names.append(SLACK_COLUMN)
            columns.append(self.slack)
        with open(path, "w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(names)
            for row in zip(*columns):
                writer.writerow([value if isinstance(value, str) else f"{value:.12g}" for value in row])

    @classmethod
    def read_csv(cls, path: Path) -> "Trajectory":
        """Read a file written by :meth:`write_csv`; ValueError names a missing column."""
        with open(path, newline="") as handle:
            reader = csv.DictReader(handle)
            rows = list(reader)
        missing = [name for name in COLUMNS if name not in (reader.fieldnames or ())]
        if missing:
            raise ValueError(f"{path}: missing trajectory column(s) {', '.join(missing)}")
        data: dict = {}
        for prefix, name in (("meas", "measured"), ("est", "estimated")):
            keys = [f"x_{prefix}", f"y_{prefix}", f"theta_{prefix}"]
            if rows and keys[0] in rows[0]:
                data[name] = np.array([[float(row[k]) for k in keys] for row in rows])
        if rows and TIMING_COLUMNS[0] in rows[0]:
            data["timing"] = {name: np.array([float(row[name]) for row in rows]) for name in TIMING_COLUMNS}
        if rows and SLACK_COLUMN in rows[0]:
            data["slack"] = np.array([float(row[SLACK_COLUMN]) for row in rows])
        for f in fields(cls):
            if f.name in ("measured", "estimated", "timing", "slack"):
                continue
            values = [row[f.name] for row in rows]
            if f.name == "status":
                data[f.name] = np.array(values, dtype=object)
            elif f.name == "iterations":
                data[f.name] = np.array(values, dtype=int)
            else:
                data[f.name] = np.array(values, dtype=float)
        return cls(**data)
