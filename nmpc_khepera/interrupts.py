"""A signal ends the program, whatever is running: solvers, CasADi and compilers must not swallow it.

The CLI turns SIGINT and SIGTERM into :class:`KeyboardInterrupt`. CasADi polls
for signals inside its solvers (``PyErr_CheckSignals``), so that exception is
raised inside CasADi, which turns it into its own ``KeyboardInterruptException``.
What then reaches Python depends on the solver (CasADi 3.8, measured):

* IPOPT catches it and returns normally, with ``return_status``
  ``NonIpopt_Exception_Thrown`` (and the warning "KeyboardInterruptException"):
  the step would silently become a fallback;
* ``sqpmethod`` raises a RuntimeError whose message ends in "KeyboardInterrupt",
  or leaves the KeyboardInterrupt pending, to surface as a SystemError at the
  next conversion of a result;
* a plain CasADi call (a reference sampled with numpy arguments) raises a
  NotImplementedError ("Wrong number or type of arguments") caused by the
  KeyboardInterrupt raised while SWIG converted an argument;
* OSQP installs its own SIGINT handler while it solves, so Python never sees
  that signal. OSQP checks its flag between ADMM iterations: then the solve
  fails ("Problem in osqp_solve" through CasADi, the status ``OSQP_SIGINT``
  in the ``osqp`` package). A SIGINT during its polishing is only in the
  flag, which :func:`osqp_interrupt_flag` reads.

:func:`solve` gives each back as KeyboardInterrupt, and
:meth:`~nmpc_khepera.controllers.base.Controller.step` does the same for any
error of a control law (:func:`raise_if_interrupt`). Where CasADi threw the
interrupt away altogether, :func:`interrupt_checkpoints` still remembers the
signal: the loops, the builds and the CLI call its checkpoint between steps
(docs/design.md §5.3).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import threading
from pathlib import Path
from typing import Callable, Iterator

import casadi as ca
import numpy as np

#: The OSQP library that CasADi's ``osqp`` plugin links.
CASADI_OSQP_LIBRARY = Path(ca.__file__).parent / "libosqp.so"

#: IPOPT's status when an exception escaped into it. Our NLPs are CasADi expressions without Python
#: callbacks, so the only exception that can is CasADi's KeyboardInterruptException.
INTERRUPTED_STATUSES = frozenset({"NonIpopt_Exception_Thrown", "User_Requested_Stop"})

#: fatrop's ``return_flag`` when an evaluation raised; with no callbacks in our NLPs, that is an interrupt
#: (measured with a SIGINT in CasADi 3.8.2; fatrop documents no name for it).
FATROP_EXCEPTION_FLAG = 4

#: Messages of errors that an interrupt became inside CasADi or OSQP.
_INTERRUPT_MESSAGES = ("KeyboardInterrupt", "Problem in osqp_solve")


def is_interrupt(exc: BaseException) -> bool:
    """Whether ``exc`` is a user interrupt that CasADi (or OSQP inside it) turned into another error."""
    seen: BaseException | None = exc
    while seen is not None:
        if isinstance(seen, KeyboardInterrupt) or any(m in str(seen) for m in _INTERRUPT_MESSAGES):
            return True
        seen = seen.__cause__ or seen.__context__
    return False


def raise_if_interrupt(exc: BaseException, where: str) -> None:
    """Raise KeyboardInterrupt (from ``exc``) when ``exc`` is an interrupt in disguise; else return."""
    if is_interrupt(exc):
        raise KeyboardInterrupt(f"{where}: interrupted") from exc


def osqp_interrupt_flag(library: str | os.PathLike) -> Callable[[], bool]:
    """OSQP's own ``osqp_is_interrupted()`` in the loaded ``library``: whether SIGINT came during its last solve.

    OSQP clears the flag when a solve starts. The function returned is always
    False when the library does not export the flag.
    """
    try:
        flag = ctypes.CDLL(os.fspath(library)).osqp_is_interrupted
    except (OSError, AttributeError):
        return lambda: False
    flag.restype, flag.argtypes = ctypes.c_int, []
    return lambda: bool(flag())


def solve(solver: ca.Function, arguments: dict,
          interrupted: Callable[[], bool] | None = None) -> tuple[dict[str, np.ndarray], dict]:
    """Call a CasADi solver; an interrupt during the call raises KeyboardInterrupt.

    Parameters
    ----------
    solver : casadi.Function
        An ``nlpsol`` (or a compiled one with the same inputs and outputs).
    arguments : dict
        Its inputs by name.
    interrupted : callable, optional
        A flag of an inner solver that takes the signal itself (:func:`osqp_interrupt_flag`).
        Within an SQP it tells of the last QP only: OSQP clears it at each QP.

    Returns
    -------
    result : dict of str to ndarray
        The outputs, flattened (converted here: a pending interrupt surfaces at the conversion).
    stats : dict
        ``solver.stats()``.
    """
    with signals_seen() as signalled:
        try:
            result = {name: np.asarray(value).ravel() for name, value in solver(**arguments).items()}
            stats = solver.stats()
        except Exception as exc:
            raise_if_interrupt(exc, solver.name())
            raise
    raise_if_interrupted(stats, solver.name(), interrupted, signalled)
    return result, stats


def raise_if_interrupted(stats: dict, where: str, interrupted: Callable[[], bool] | None = None,
                         signalled: Callable[[], bool] | None = None) -> None:
    """Raise KeyboardInterrupt if a solver's ``stats`` (or its inner QP's flag) tell of an interrupt.

    IPOPT reports an exception that escaped into it as a status (:data:`INTERRUPTED_STATUSES`);
    OSQP inside sqpmethod sets ``interrupted``. fatrop's :data:`FATROP_EXCEPTION_FLAG` also ends
    solves that no signal stopped (its line search failing on a hard problem), so it counts only with
    a signal seen during the solve (``signalled``, :func:`signals_seen`).
    """
    status = stats.get("return_status")
    fatrop_raised = stats.get("fatrop", {}).get("return_flag") == FATROP_EXCEPTION_FLAG
    if status in INTERRUPTED_STATUSES or (fatrop_raised and (signalled is None or signalled())):
        raise KeyboardInterrupt(f"{where}: interrupted ({status})")
    if interrupted is not None and interrupted():
        raise KeyboardInterrupt(f"{where}: interrupted (in its QP solver)")


@contextlib.contextmanager
def interrupt_checkpoints() -> Iterator[Callable[[], None]]:
    """A ``checkpoint()`` that raises KeyboardInterrupt if SIGINT or SIGTERM arrived since entering.

    The signals' Python handlers (the CLI's raise KeyboardInterrupt) still run as the signal comes, but CasADi's
    SWIG layer clears an exception raised inside its argument conversions, so a build that is interrupted
    while it assembles CasADi expressions would carry on: the checkpoint between its phases ends it.
    Signals left to the system's default action (or ignored) are not touched.
    """
    with signals_seen() as signalled:

        def checkpoint() -> None:
            if signalled():
                raise KeyboardInterrupt

        yield checkpoint


@contextlib.contextmanager
def signals_seen() -> Iterator[Callable[[], bool]]:
    """A ``signalled()`` that tells whether SIGINT or SIGTERM arrived since entering (their handlers still run)."""
    caught: list[int] = []

    def signalled() -> bool:
        return bool(caught)

    if threading.current_thread() is not threading.main_thread():  # only the main thread receives signals
        yield signalled
        return
    previous = {number: signal.getsignal(number) for number in (signal.SIGINT, signal.SIGTERM)}
    chained = {number: handler for number, handler in previous.items() if callable(handler)}

    def record(number, frame):
        caught.append(number)
        chained[number](number, frame)

    for number in chained:
        signal.signal(number, record)
    try:
        yield signalled
    finally:
        for number, handler in chained.items():
            signal.signal(number, handler)
