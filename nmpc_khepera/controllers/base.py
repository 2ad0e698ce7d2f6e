"""What every controller is: ``reset(problem)``, then ``step(t, x_hat, reference) -> Command``."""

from __future__ import annotations

import abc
import dataclasses
from dataclasses import dataclass
from typing import Any, ClassVar, Mapping

import numpy as np

from ..command import Command, SolveInfo, Status
from ..errors import ProblemError, UnknownNameError
from ..problem import Problem
from ..references import Reference


@dataclass(frozen=True)
class NoParams:
    """A controller with no ``controller.<param>`` settings."""


class Controller(abc.ABC):
    """Base class of the controllers.

    Subclasses set :attr:`name`, :attr:`summary` and :attr:`Params`, a frozen
    dataclass of the ``controller.<param>`` settings they accept.
    """

    name: ClassVar[str]
    summary: ClassVar[str]
    Params: ClassVar[type] = NoParams

    def __init__(self, params: Mapping[str, Any] | None = None) -> None:
        self.params = self.parse_params(params or {})

    @classmethod
    def parse_params(cls, params: Mapping[str, Any]):
        """Check ``controller.<param>`` settings against :attr:`Params`."""
        fields = {f.name: f for f in dataclasses.fields(cls.Params)}
        unknown = sorted(set(params) - set(fields))
        if unknown:
            valid = ", ".join(f"controller.{n}" for n in fields) or "(none)"
            raise UnknownNameError(f"--set: unknown key 'controller.{unknown[0]}' for {cls.name}; valid: {valid}")
        try:
            return cls.Params(**params)
        except (TypeError, ValueError) as exc:
            raise ProblemError(f"controller: {exc}") from exc

    @abc.abstractmethod
    def reset(self, problem: Problem) -> None:
        """Prepare for a run of ``problem`` (build matrices, clear memory)."""

    @abc.abstractmethod
    def step(self, t: float, x_hat: np.ndarray, reference: Reference) -> Command:
        """The command for sample time ``t`` (s) given the estimated pose ``x_hat``."""
