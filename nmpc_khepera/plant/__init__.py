"""Plants the loop drives: ``reset(x0)``, then ``apply(command, dt) -> state``."""

from __future__ import annotations

from ..problem import PlantKind, Problem
from .ideal import IdealPlant


def make_plant(problem: Problem, seed: int | None = None) -> IdealPlant:
    """The plant named by ``problem.plant``; ``seed`` feeds plants that draw random numbers."""
    factories = {PlantKind.IDEAL: lambda: IdealPlant(problem.model.axle_length, problem.mismatch)}
    return factories[problem.plant]()


__all__ = ["IdealPlant", "make_plant"]
