"""The Python API: run a :class:`~nmpc_khepera.problem.Problem` with a named controller, get a :class:`Result`.

``nmpc_khepera.simulate(problem, "nmpc-rti")`` does what ``nmpc-khepera
simulate`` does on the command line, and gives the same metrics: the
problem is adapted to the controller (its own horizon and weights, the
problem's ``tuning`` for it, then ``settings``), checked, and run on its
plant. The controller's name is resolved here, at the edge; ``settings`` are
typed values by dotted path, as :func:`nmpc_khepera.problem.with_settings`
takes them (``{"horizon.Np": 6, "controller.Kp": 5.0}``). The contract: docs/design.md §13.7.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .bounds import Range
from .controllers import checked_controller, configure
from .errors import ProblemError, UnknownNameError
from .loop import closed_loop
from .output import atomic_directory, run_metrics, write_run
from .plant import make_plant
from .problem import PlantKind, Problem
from .trajectory import Trajectory

#: Seeds of everything random, as the CLI's ``--seed`` takes them.
SEEDS = Range(0, 2**32 - 1, integer=True)


@dataclass(frozen=True)
class Result:
    """One closed-loop run.

    Parameters
    ----------
    problem : Problem
        The problem as the controller ran it (after its own horizon, weights and settings).
    controller : str
        The controller's registered name.
    seed : int
        The seed of everything random (the twin's noise, the camera).
    trajectory : Trajectory
        Samples k = 0 … N (pose, reference, commands, solve times).
    metrics : dict
        The metrics of ``metrics.json`` (``nmpc-khepera simulate --json``).
    """

    problem: Problem
    controller: str
    seed: int
    trajectory: Trajectory
    metrics: dict[str, Any]

    def save(self, folder: str | os.PathLike[str]) -> Path:
        """Write ``trajectory.csv``, ``metrics.json`` and the figures into ``folder``, as ``simulate --out`` does.

        The output rules of the CLI hold: the folder is written aside and
        renamed into place when complete, and an existing folder is replaced
        only if it is an earlier output of this tool or empty (else
        :class:`~nmpc_khepera.errors.ProblemError`).

        Returns
        -------
        pathlib.Path
            ``folder``.
        """
        folder = Path(folder)
        with atomic_directory(folder, "folder") as scratch:
            write_run(scratch, self.trajectory, self.metrics, f"{self.problem.name}: {self.controller}",
                      self.problem.arena, self.problem.obstacles)
        return folder


def _plant_kind(plant: PlantKind | str) -> PlantKind:
    try:
        return PlantKind(plant)
    except ValueError:
        valid = ", ".join(kind.value for kind in PlantKind)
        raise UnknownNameError(f"plant: unknown plant {plant!r}; valid: {valid}") from None


def simulate(problem: Problem, controller: str, *, plant: PlantKind | str | None = None, seed: int = 0,
             settings: Mapping[str, Any] | None = None) -> Result:
    """Run ``problem`` in closed loop with the controller registered as ``controller``.

    Parameters
    ----------
    problem : Problem
        The scenario, as written (``Problem(name=…, reference=Sine(), …)``) or loaded.
    controller : str
        A registered name: ``lmpc-thetaref``, ``nmpc-rti``, ``ebcuf-c``, … (the README's table).
    plant : PlantKind or {"ideal", "khepera"}, optional
        The plant to drive; default: the problem's own (``problem.plant``).
    seed : int
        Seed of everything random, in [0, 2³² − 1].
    settings : mapping, optional
        Typed changes by dotted path, applied last (``{"horizon.Np": 6}``): what ``--set`` does.

    Returns
    -------
    Result

    Raises
    ------
    NmpcKheperaError
        One line naming the field: :class:`~nmpc_khepera.errors.UnknownNameError`
        for an unknown controller or plant (it lists the valid names),
        :class:`~nmpc_khepera.errors.ProblemError` for a value out of its range.
    """
    if not SEEDS.contains(seed):
        raise ProblemError(f"seed: must be {SEEDS}, got {seed!r}")
    configured = configure(problem, controller, dict(settings or {}))
    if plant is not None:
        configured = dataclasses.replace(configured, plant=_plant_kind(plant))
    built = checked_controller(configured, controller)
    trajectory = closed_loop(configured, built, make_plant(configured, seed))
    metrics = run_metrics(configured, controller, trajectory)
    metrics["seed"] = seed  # as ``simulate --json`` reports it
    return Result(configured, controller, seed, trajectory, metrics)


__all__ = ["Result", "SEEDS", "simulate"]
