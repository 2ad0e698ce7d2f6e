"""What every controller is: ``reset``, then per sample ``feedback`` and ``prepare``.

``reset(problem)``, then ``feedback(t, x_hat, reference) -> Command`` and
``prepare(t_next)`` (:class:`nmpc_khepera.interfaces.Controller`).

The split is the real-time iteration's: ``feedback`` is what the measurement
waits for, ``prepare`` the work for the next sample that needs no
measurement, done once the command is sent. ``step`` is both, for scripts.

:meth:`Controller.feedback` defends the control law. A pose estimate that is not
finite, or not plausible (:func:`plausible_pose`), never reaches the law: the
feedback returns :meth:`Controller.safe_command` with status ``fallback``, and the
controller's memory (Δu, observers, integrators, warm starts) is left as it
was. The next valid sample then continues as if the bad one had not been seen.
A law that gives a non-finite command, or leaves a non-finite number in its
memory, from a valid estimate is rolled back the same way.
"""

from __future__ import annotations

import abc
import dataclasses
import logging
import math
import time
import typing
from dataclasses import dataclass
from typing import Any, ClassVar, Mapping

import numpy as np

from ..command import Command, Status
from ..errors import ProblemError, UnknownNameError
from ..interrupts import raise_if_interrupt
from ..problem import Problem
from ..references import Reference
from ..settings_text import coerce

log = logging.getLogger(__name__)

#: Largest plausible |x| and |y| of a pose estimate, m. The arenas are about a metre across:
#: a kilometre is no measurement but an overflowed plant or a corrupted estimate.
MAX_POSITION_M = 1e3
#: Largest plausible |θ|, rad. Unwrapped headings may count turns: 1e6 rad is 160 000 turns,
#: still resolved to 1e-10 rad in double precision; beyond, its sine and cosine are noise.
MAX_HEADING_RAD = 1e6


def plausible_pose(x_hat: np.ndarray) -> bool:
    """Whether the pose estimate (x, y, θ) is finite, with |x|, |y| ≤ MAX_POSITION_M and |θ| ≤ MAX_HEADING_RAD."""
    x, y, theta = np.asarray(x_hat, dtype=float).tolist()
    # NaN fails every comparison, ±inf the bounds.
    return abs(x) <= MAX_POSITION_M and abs(y) <= MAX_POSITION_M and abs(theta) <= MAX_HEADING_RAD


@dataclass(frozen=True)
class NoParams:
    """A controller with no ``controller.<param>`` settings."""


class Controller(abc.ABC):
    """Base class of the controllers.

    Subclasses set :attr:`Params`, a frozen dataclass of the
    ``controller.<param>`` settings they accept, and implement the control law
    in :meth:`_step`; callers use the guarded :meth:`feedback` then
    :meth:`prepare`, or :meth:`step` for both. The registry gives
    each instance its CLI :attr:`name`. A controller with work that needs no
    measurement does it in :meth:`prepare`.

    Notes
    -----
    :meth:`feedback` snapshots the instance's attributes with a shallow copy, so
    a law keeps its memory in attributes it rebinds (``self.speed = …``),
    never in arrays it changes in place; its numbers and float arrays are
    finite (a non-finite one is poison, and rolled back).
    """

    name: str = "controller"
    #: The problem of the last :meth:`reset` (every subclass keeps it).
    problem: Problem
    Params: ClassVar[type] = NoParams
    #: Whether ``solver.<option>`` settings reach a solver.
    takes_solver_options: ClassVar[bool] = False

    def __init__(self, params: Mapping[str, Any] | None = None, name: str | None = None) -> None:
        if name is not None:
            self.name = name
        self.params = self.parse_params(params or {}, self.name)

    @classmethod
    def parse_params(cls, params: Mapping[str, Any], name: str | None = None):
        """Check and convert ``controller.<param>`` settings (typed, or parsed text) against :attr:`Params`."""
        hints = typing.get_type_hints(cls.Params)
        names = [f.name for f in dataclasses.fields(cls.Params)]
        unknown = sorted(set(params) - set(names))
        if unknown:
            valid = ", ".join(f"controller.{n}" for n in names) or "(none)"
            raise UnknownNameError(f"--set: unknown key 'controller.{unknown[0]}' for {name or cls.name}; "
                                   f"valid: {valid}")
        values = {key: coerce(f"controller.{key}", hints[key], value) for key, value in params.items()}
        try:
            return cls.Params(**values)
        except ValueError as exc:
            raise ProblemError(str(exc)) from exc

    @abc.abstractmethod
    def reset(self, problem: Problem) -> None:
        """Prepare for a run of ``problem`` (build matrices, clear memory)."""

    def check(self, problem: Problem) -> None:
        """Raise :class:`~nmpc_khepera.errors.ProblemError` for a problem these settings cannot run.

        Called before anything is built (:func:`nmpc_khepera.controllers.checked_controller`); no check by default.
        """

    def step(self, t: float, x_hat: np.ndarray, reference: Reference) -> Command:
        """:meth:`feedback`, then :meth:`prepare` for the next sample, ``t + problem.dt``."""
        command = self.feedback(t, x_hat, reference)
        self.prepare(t + self.problem.dt)
        return command

    @property
    def continuous(self) -> bool:
        """Whether the loop integrates the controller's internal dynamics with the plant; sampled by default."""
        return False

    def prepare(self, t_next: float) -> None:
        """Work for the sample at ``t_next`` (s) that needs no measurement; none by default."""

    def feedback(self, t: float, x_hat: np.ndarray, reference: Reference) -> Command:
        """The command for sample time ``t`` (s) given the estimated pose ``x_hat`` (x, y, θ).

        An implausible ``x_hat`` (see :func:`plausible_pose`), or a law that
        gives a non-finite command or memory, gives :meth:`safe_command`
        (status ``fallback``) and leaves the controller's memory as it was
        before this call. A signal that CasADi turned into another error is
        raised as KeyboardInterrupt.
        """
        started = time.perf_counter()
        x_hat = np.asarray(x_hat, dtype=float)
        if x_hat.shape != (3,):
            raise ValueError(f"{self.name}: the pose estimate is (x, y, θ), got shape {x_hat.shape}")
        if not plausible_pose(x_hat):
            log.warning("t=%.3f s: %s: implausible pose estimate %s; fallback", t, self.name, x_hat)
            return self.safe_command(t, started)
        memory = dict(vars(self))
        try:
            command = self._step(t, x_hat, reference)
        except Exception as exc:  # CasADi hands a signal back as another error
            raise_if_interrupt(exc, self.name)
            raise
        if command.is_finite and not self._poisoned(memory):
            return command
        # Roll back what the law committed on its way to a non-finite command or memory.
        vars(self).clear()
        vars(self).update(memory)
        log.warning("t=%.3f s: %s gave a non-finite command (%s, %s) or memory; fallback", t, self.name,
                    command.v, command.omega)
        return self.safe_command(t, started)

    def _poisoned(self, memory: dict) -> bool:
        """Whether the law rebound an attribute to a non-finite number or float array (compared with ``memory``)."""
        for key, value in vars(self).items():
            if memory.get(key) is value:
                continue
            if isinstance(value, float) and not math.isfinite(value):
                return True
            if isinstance(value, np.ndarray) and value.dtype.kind == "f" and not np.isfinite(value).all():
                return True
        return False

    def _step(self, t: float, x_hat: np.ndarray, reference: Reference) -> Command:
        """The control law, called by :meth:`feedback` with a plausible ``x_hat``."""
        raise NotImplementedError(f"{type(self).__name__} implements no control law (_step)")

    def safe_command(self, t: float, started: float) -> Command:
        """The command when the estimate or the law's result cannot be used: stop, status ``fallback``.

        ``started`` is the :func:`time.perf_counter` stamp of the feedback's start.
        Predictive controllers apply their previous plan instead.
        """
        return Command.stop(Status.FALLBACK, time.perf_counter() - started)
