"""Plants the loop drives: ``reset(x0)``, then ``apply(command, dt)`` -> :class:`Applied` (state, wheel speeds)."""

from __future__ import annotations

from ..errors import ProblemError
from ..problem import PlantKind, Problem
from .base import Applied
from .ideal import IdealPlant
from .khepera import KheperaTwin


def make_plant(problem: Problem, seed: int | None = None):
    """The plant named by ``problem.plant``; ``seed`` feeds plants that draw random numbers."""
    if problem.wheel_pi.enabled and problem.plant is not PlantKind.KHEPERA:
        raise ProblemError("wheel_pi.enabled: the wheel PI loops need encoders; valid with --plant khepera")
    factories = {
        PlantKind.IDEAL: lambda: IdealPlant(problem.model.axle_length, problem.mismatch, problem.ideal),
        PlantKind.KHEPERA: lambda: KheperaTwin(problem.twin, problem.model.axle_length, seed, problem.wheel_pi,
                                               problem.arena, problem.obstacles),
    }
    return factories[problem.plant]()


__all__ = ["Applied", "IdealPlant", "KheperaTwin", "make_plant"]
