"""What every controller is: ``reset(problem)``, then ``step(t, x_hat, reference) -> Command``."""

from __future__ import annotations

import abc
import dataclasses
import enum
import typing
from dataclasses import dataclass
from typing import Any, ClassVar, Mapping

import numpy as np

from ..command import Command
from ..errors import ProblemError, UnknownNameError
from ..problem import Problem, parse_bool
from ..references import Reference


@dataclass(frozen=True)
class NoParams:
    """A controller with no ``controller.<param>`` settings."""


def _coerce_param(key: str, hint: Any, value: Any) -> Any:
    """Convert a parsed ``--set controller.<param>`` value to the parameter's type."""
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        if isinstance(value, hint):
            return value
        try:
            return hint(value)
        except ValueError:
            raise ProblemError(f"{key}: unknown value {value!r}; valid: {', '.join(m.value for m in hint)}") from None
    if hint is bool:
        return parse_bool(value, key)
    if hint is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise ProblemError(f"{key}: expected a number, got {value!r}")
    if hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ProblemError(f"{key}: expected an integer, got {value!r}")
    if typing.get_origin(hint) is tuple:
        values = value if isinstance(value, (tuple, list)) else (value,)
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
            raise ProblemError(f"{key}: expected comma-separated numbers, got {value!r}")
        return tuple(float(v) for v in values)
    return value


class Controller(abc.ABC):
    """Base class of the controllers.

    Subclasses set :attr:`Params`, a frozen dataclass of the
    ``controller.<param>`` settings they accept. The registry gives each
    instance its CLI :attr:`name`.
    """

    name: str = "controller"
    summary: ClassVar[str] = ""
    Params: ClassVar[type] = NoParams
    #: Whether ``solver.<option>`` settings reach a solver.
    takes_solver_options: ClassVar[bool] = False

    def __init__(self, params: Mapping[str, Any] | None = None, name: str | None = None) -> None:
        if name is not None:
            self.name = name
        self.params = self.parse_params(params or {}, self.name)

    @classmethod
    def parse_params(cls, params: Mapping[str, Any], name: str | None = None):
        """Check and convert ``controller.<param>`` settings against :attr:`Params`."""
        hints = typing.get_type_hints(cls.Params)
        names = [f.name for f in dataclasses.fields(cls.Params)]
        unknown = sorted(set(params) - set(names))
        if unknown:
            valid = ", ".join(f"controller.{n}" for n in names) or "(none)"
            raise UnknownNameError(f"--set: unknown key 'controller.{unknown[0]}' for {name or cls.name}; valid: {valid}")
        values = {key: _coerce_param(f"controller.{key}", hints[key], value) for key, value in params.items()}
        try:
            return cls.Params(**values)
        except ValueError as exc:
            raise ProblemError(str(exc)) from exc

    @abc.abstractmethod
    def reset(self, problem: Problem) -> None:
        """Prepare for a run of ``problem`` (build matrices, clear memory)."""

    @abc.abstractmethod
    def step(self, t: float, x_hat: np.ndarray, reference: Reference) -> Command:
        """The command for sample time ``t`` (s) given the estimated pose ``x_hat``."""
