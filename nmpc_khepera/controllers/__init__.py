"""Controllers by name: ``make_controller("lmpc-thetaref", params)``.

A registry entry is a controller class with preset ``controller.<param>``
values; user settings are applied over the preset, so the family of linear
MPCs is one parametrised class, not copies.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Mapping

from ..errors import ProblemError, UnknownNameError
from ..problem import Problem, apply_overrides
from .base import Controller
from .linear_mpc import LinearMpc
from .linear_mpc_qp import QpLinearMpc
from .nmpc import Nmpc
from .baselines import DynamicFeedbackLinearisation, Kanayama
from .ebcuf import Ebcuf
from .rti import RealTimeIteration


@dataclass(frozen=True)
class ControllerSpec:
    """A registered controller.

    Parameters
    ----------
    cls : type
        The controller class.
    summary : str
        One line for listings.
    preset : mapping
        ``controller.<param>`` values the name stands for.
    problem_defaults : callable
        ``(problem, user settings) -> KEY=VALUE settings`` applied before the
        user's own ``--set`` overrides: the controller's own horizon and
        weights, where the problem's (the thesis's linear-MPC tuning) do not
        fit it.
    fixed : tuple of str
        Preset parameters that define the name: setting them otherwise is an
        error (``nmpc-dyn`` with ``controller.model=kinematic`` would be ``nmpc-rti``).
    """

    cls: type[Controller]
    summary: str
    preset: Mapping[str, Any] = field(default_factory=dict)
    problem_defaults: Callable[[Problem, Mapping[str, str]], tuple[str, ...]] = lambda problem, user: ()
    fixed: tuple[str, ...] = ()


#: The nonlinear MPCs' look-ahead, s, and their finest prediction step, s.
NMPC_LOOKAHEAD_S = 2.0
NMPC_STEP_S = 0.1


def nmpc_defaults(problem: Problem, user: Mapping[str, str]) -> tuple[str, ...]:
    """The nonlinear MPCs' own grid and weights: a 2 s look-ahead, 20 × 0.1 s at a 10 ms loop.

    With the thesis's 0.1 s horizon and heavy heading weight the lateral error
    freezes as in the linear MPC. The step is never finer than the loop's dt
    (``dt`` as the user sets it); Nc defaults to Np − 1 for the user's Np too.
    """
    try:
        dt = float(user.get("dt", problem.dt))
        Np = int(user["horizon.Np"]) if "horizon.Np" in user else None
    except ValueError:
        return ()  # a malformed value: the user's own setting reports it
    step = max(NMPC_STEP_S, dt)
    if Np is None:
        Np = max(int(math.ceil(NMPC_LOOKAHEAD_S / step - 1e-9)), 1)
    return (f"horizon.Np={Np}", f"horizon.Nc={max(Np - 1, 0)}", f"horizon.dt={step!r}",
            "weights.Q=1000,1000,1", "weights.Lambda=0.1,0.01", "weights.R=0,0")


#: Registry of controllers by CLI name.
CONTROLLERS: dict[str, ControllerSpec] = {
    "lmpc-thetaref": ControllerSpec(LinearMpc, "thesis linear MPC, closed form, F from θ_ref (§3.5)"),
    "lmpc-thetameas": ControllerSpec(
        LinearMpc, "thesis §8: F from the measured θ, on-line linear trajectory to the target",
        {"heading": "measured", "generator": True},
    ),
    "lmpc-du": ControllerSpec(LinearMpc, "Δu form (App. B.2/B.5/C.2); correction=model_error gives B.3",
                              {"form": "increment"}),
    "lmpc-offset-free": ControllerSpec(
        LinearMpc, "Δu form with an input-disturbance estimate: offset-free under model mismatch",
        {"form": "increment", "correction": "disturbance"},
    ),
    "lmpc-qp": ControllerSpec(QpLinearMpc, "linear MPC as a sparse OSQP QP with wheel-speed (and Δu) bounds"),
    "nmpc": ControllerSpec(Nmpc, "nonlinear MPC, multiple shooting (IPOPT or sqpmethod with qrqp / OSQP)",
                           problem_defaults=nmpc_defaults),
    "nmpc-rti": ControllerSpec(RealTimeIteration, "nonlinear MPC by real-time iteration (Gauss-Newton, condensed)",
                               problem_defaults=nmpc_defaults),
    "nmpc-dyn": ControllerSpec(RealTimeIteration, "RTI on the dynamic model: wheel lags, dry friction, motor commands "
                               "(model.motors)", {"model": "dynamic"}, problem_defaults=nmpc_defaults,
                               fixed=("model",)),
    "ebcuf-a": ControllerSpec(Ebcuf, "EBCUF case A: v and ω from flatness, x and y measured (§4.4.1)", {"case": "a"}),
    "ebcuf-b": ControllerSpec(Ebcuf, "EBCUF case B: v from flatness, ω = Kp·(θ̂ − θ) (§4.4.2)", {"case": "b"}),
    "ebcuf-c": ControllerSpec(Ebcuf, "EBCUF case C: flat ω plus Kp·(θ̂ − θ) (§4.4.3, eq. 69)", {"case": "c"}),
    "ebcuf-d": ControllerSpec(Ebcuf, "EBCUF case D: reduced-order observer of ẋ, ẏ (§4.4.4)", {"case": "d"}),
    "ebcuf-track": ControllerSpec(Ebcuf, "flatness-based tracking: reference feedforward plus EBCUF feedback",
                                  {"case": "track"}),
    "kanayama": ControllerSpec(Kanayama, "Kanayama's tracking law (baseline)"),
    "dfl": ControllerSpec(DynamicFeedbackLinearisation, "dynamic feedback linearisation (baseline)"),
}  # fmt: skip


def lookup(name: str) -> ControllerSpec:
    """The registry entry of ``name``; the error lists the valid names."""
    try:
        return CONTROLLERS[name]
    except KeyError:
        raise UnknownNameError(f"controller: unknown name {name!r}; valid: {', '.join(CONTROLLERS)}") from None


def configure(problem: Problem, name: str, overrides: Iterable[str] = ()) -> Problem:
    """``problem`` as controller ``name`` runs it: the controller's defaults, the problem's tuning for it,
    then the user's overrides."""
    lookup(name)
    tuning = [a for key, values in problem.tuning.items() if name == key or name.startswith(f"{key}-")
              for a in values]
    overrides = [*tuning, *overrides]
    user = dict(a.partition("=")[::2] for a in overrides)
    user = {key.strip(): value for key, value in user.items()}
    # One application: the user's settings come later and win, and cross-field checks see both.
    return apply_overrides(problem, [*lookup(name).problem_defaults(problem, user), *overrides])


def checked_controller(problem: Problem, name: str) -> Controller:
    """Build ``name`` for ``problem`` and reject settings it would ignore (``solver.*`` without a solver)."""
    controller = make_controller(name, problem.controller)
    if problem.solver and not controller.takes_solver_options:
        key = next(iter(problem.solver))
        raise UnknownNameError(f"--set: {name} has no solver options, got 'solver.{key}'; "
                               f"controllers with a solver: {', '.join(n for n, s in CONTROLLERS.items() if s.cls.takes_solver_options)}")
    return controller


def make_controller(name: str, params: Mapping[str, Any] | None = None) -> Controller:
    """Build the controller registered as ``name`` with its ``controller.<param>`` settings."""
    spec = lookup(name)
    params = dict(params or {})
    for key in spec.fixed:
        if key in params and str(params[key]) != str(spec.preset[key]):
            raise ProblemError(f"controller.{key}: {name} is defined by {key}={spec.preset[key]}, got {params[key]!r}")
    return spec.cls({**spec.preset, **params}, name=name)


__all__ = ["CONTROLLERS", "Controller", "ControllerSpec", "checked_controller", "configure", "lookup", "make_controller"]
