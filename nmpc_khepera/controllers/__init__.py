"""Controllers by name: ``make_controller("lmpc-thetaref", params)``.

A registry entry is a controller class with a typed preset of its
``controller.<param>`` values and a function that adapts a problem to the
controller (its own horizon and weights); user settings are applied over the
preset, so the family of linear MPCs is one parametrised class, not copies.
Names are resolved here, at the edge; inside, settings are typed.

An entry also declares the problems it refuses (``refuses``): the θ_ref
variants of the linear MPC and the trajectory trackers refuse a point
target, and the controllers that hold no constraints (the closed-form linear
MPCs, EBCUF, the baselines) refuse a problem with obstacles.
:func:`checked_controller`, the one check before a run, raises
:class:`NotApplicableError` for them; a sweep writes such a pair as a
``not_applicable`` row instead of running it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

from ..errors import ProblemError, UnknownNameError
from ..problem import Problem, with_settings
from ..references import Point
from ..settings_text import coerce, format_value, parse_assignments
from .base import Controller
from .baselines import DynamicFeedbackLinearisation, Kanayama
from .ebcuf import Ebcuf, EbcufCase
from .linear_mpc import Correction, HeadingSource, InputForm, LinearMpc, LinearPredictive
from .linear_mpc_qp import QpLinearMpc
from .nmpc import Nmpc
from .ocp import ModelKind
from .rti import RealTimeIteration

#: Typed changes by dotted path, as :func:`nmpc_khepera.problem.with_settings` takes them.
Changes = Mapping[str, Any]
#: ``(problem, controller) -> reason | None``: why the built controller does not apply to the problem.
Refusal = Callable[[Problem, Controller], "str | None"]


class NotApplicableError(ProblemError):
    """The controller does not apply to the problem (a θ_ref MPC or a tracker at a point target).

    A :class:`~nmpc_khepera.errors.ProblemError` (exit 2 on the command
    line); sweeps catch it and write the pair as a ``not_applicable`` row.
    """


def applies_everywhere(problem: Problem, controller: Controller) -> str | None:
    """The default capability: the controller refuses no problem."""
    return None


#: The reference kind of a fixed target (:class:`nmpc_khepera.references.Point`).
POINT = "point"


def needs_theta_ref(problem: Problem, controller: Controller) -> str | None:
    """A linear MPC evaluating B(θ) at θ_ref refuses a point target, where θ_ref is undefined.

    Its heading comes from the reference unless ``heading=measured`` or the
    §8 generator (whose straight line has a heading) replaces the reference.
    """
    params = controller.params
    if problem.reference.kind != POINT or params.heading is not HeadingSource.REFERENCE or params.generator:
        return None
    return (f"{controller.name}: θ_ref is undefined at a point target (reference.kind=point); use lmpc-thetameas "
            "(measured θ with the on-line trajectory generator, thesis §8), or set controller.heading=measured "
            "and controller.generator=true")


def tracks_trajectories(problem: Problem, controller: Controller) -> str | None:
    """A trajectory tracker (its law needs the reference's v_ref, ω_ref ≠ 0) refuses a point target."""
    if problem.reference.kind != POINT:
        return None
    return (f"{controller.name}: a trajectory tracker does not stabilise a point target (reference.kind=point); "
            "use lmpc-thetameas, nmpc-rti or ebcuf-c")


#: The controllers that keep the body clear of obstacles (soft keep-out constraints); the others refuse them.
CONSTRAINED = ("nmpc", "nmpc-rti", "nmpc-dyn", "lmpc-qp")


def holds_no_constraints(problem: Problem, controller: Controller) -> str | None:
    """A controller without constraints refuses obstacles: nothing in its law keeps the body clear of them.

    An arena alone is no reason: its walls are a physical contact, which no controller was asked to avoid.
    """
    if not problem.obstacles:
        return None
    return (f"{controller.name}: holds no constraints, so it cannot keep clear of obstacles (the problem has "
            f"{len(problem.obstacles)}); use one of {', '.join(CONSTRAINED)} (soft keep-out constraints), "
            "or obstacles=none")


def refusing(*reasons: Refusal) -> Refusal:
    """The refusal that gives the first reason of ``reasons`` (None if none refuses)."""

    def refuses(problem: Problem, controller: Controller) -> str | None:
        return next((r for r in (check(problem, controller) for check in reasons) if r is not None), None)

    return refuses


#: The refusals of a closed-form linear MPC with θ from the reference, and of a trajectory tracker.
THETA_REF_UNCONSTRAINED = refusing(needs_theta_ref, holds_no_constraints)
TRACKER_UNCONSTRAINED = refusing(tracks_trajectories, holds_no_constraints)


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
        Typed ``controller.<param>`` values the name stands for (``{"form": InputForm.INCREMENT}``).
    adapt : callable
        ``(problem, changes) -> problem``: the problem as this controller runs
        it, the typed ``changes`` (the problem's tuning, then the user's) applied
        last, in one go. The default applies the changes alone; the nonlinear
        MPCs first set their own horizon and weights, where the problem's (the
        thesis's linear-MPC tuning) do not fit them.
    fixed : tuple of str
        Preset parameters that define the name: setting them otherwise is an
        error (``nmpc-dyn`` with ``controller.model=kinematic`` would be ``nmpc-rti``).
    refuses : callable
        ``(problem, controller) -> str | None``: the one-line reason the built
        controller does not apply to ``problem`` (None: it applies). Checked
        by :func:`checked_controller`.
    """

    cls: type[Controller]
    summary: str
    preset: Mapping[str, Any] = field(default_factory=dict)
    adapt: Callable[[Problem, Changes], Problem] = with_settings
    fixed: tuple[str, ...] = ()
    refuses: Refusal = applies_everywhere

    @property
    def family(self) -> str:
        """The family the figures group the controller in: one of :data:`FAMILIES`."""
        if issubclass(self.cls, LinearPredictive):
            return FAMILIES[0]
        if issubclass(self.cls, (Nmpc, RealTimeIteration)):
            return FAMILIES[1]
        if issubclass(self.cls, Ebcuf):
            return FAMILIES[2]
        return FAMILIES[3]


#: Controller families, in the order the figures' panels show them.
FAMILIES = ("linear MPC", "nonlinear MPC", "flatness / EBCUF", "baselines")


#: The nonlinear MPCs' look-ahead, s, and their finest prediction step, s.
NMPC_LOOKAHEAD_S = 2.0
NMPC_STEP_S = 0.1


#: The nonlinear MPCs' input-rate weights (Rv, Rω) at a point target.
POINT_INPUT_RATE_WEIGHT = (1.0, 0.1)
#: Their input-rate weights (Rv, Rω) on a path among obstacles.
OBSTACLE_INPUT_RATE_WEIGHT = (0.0, 0.1)


def nmpc_adapt(problem: Problem, changes: Changes) -> Problem:
    """The nonlinear MPCs' own grid and weights: a 2 s look-ahead, 20 × 0.1 s at a 10 ms loop; then ``changes``.

    With the thesis's 0.1 s horizon and heavy heading weight the lateral error
    freezes as in the linear MPC. The step is never finer than the loop's dt
    (``dt`` as ``changes`` set it); Nc defaults to Np − 1 for a changed Np too.
    """
    # Text ("0.12") converts as with_settings converts it, so the grid adapts to it too; a wrong type fails here.
    dt = coerce("dt", float, changes["dt"]) if "dt" in changes else problem.dt
    Np = coerce("horizon.Np", int, changes["horizon.Np"]) if "horizon.Np" in changes else None
    step = max(NMPC_STEP_S, dt)
    if Np is None:
        Np = max(int(math.ceil(NMPC_LOOKAHEAD_S / step - 1e-9)), 1)
    # At a point target an input-rate weight keeps a resumed approach (after the terminal hold,
    # controllers/terminal.py) from turning hard to correct a millimetre (benchmarks/RESULTS.md, issue 17).
    # Beside a post a rate weight on ω damps the single Gauss-Newton step's limit cycle of turns at ±ω_max
    # (nmpc-dyn on the ideal course turned at ±5.7 rad/s in place under the first post, then diverged).
    if isinstance(problem.reference, Point):
        rate = POINT_INPUT_RATE_WEIGHT
    else:
        rate = OBSTACLE_INPUT_RATE_WEIGHT if changes.get("obstacles", problem.obstacles) else (0.0, 0.0)
    own = {"horizon.Np": Np, "horizon.Nc": max(Np - 1, 0), "horizon.dt": float(step),
           "weights.Q": (1000.0, 1000.0, 1.0), "weights.Lambda": (0.1, 0.01), "weights.R": rate}
    return with_settings(problem, {**own, **changes})


#: Registry of controllers by CLI name.
CONTROLLERS: dict[str, ControllerSpec] = {
    "lmpc-thetaref": ControllerSpec(LinearMpc, "thesis linear MPC, closed form, F from θ_ref (§3.5)",
                                    refuses=THETA_REF_UNCONSTRAINED),
    "lmpc-thetameas": ControllerSpec(
        LinearMpc, "thesis §8: F from the measured θ, on-line linear trajectory to the target",
        {"heading": HeadingSource.MEASURED, "generator": True}, refuses=holds_no_constraints,
    ),
    "lmpc-du": ControllerSpec(LinearMpc, "Δu form (App. B.2/B.5/C.2); correction=model_error gives B.3",
                              {"form": InputForm.INCREMENT}, refuses=THETA_REF_UNCONSTRAINED),
    "lmpc-offset-free": ControllerSpec(
        LinearMpc, "Δu form with an input-disturbance estimate: offset-free under model mismatch",
        {"form": InputForm.INCREMENT, "correction": Correction.DISTURBANCE}, refuses=THETA_REF_UNCONSTRAINED,
    ),
    "lmpc-qp": ControllerSpec(QpLinearMpc, "linear MPC as an OSQP QP over the inputs with wheel-speed (and Δu) bounds",
                              refuses=needs_theta_ref),
    "nmpc": ControllerSpec(Nmpc, "nonlinear MPC, multiple shooting (IPOPT or sqpmethod with qrqp / OSQP)",
                           adapt=nmpc_adapt),
    "nmpc-rti": ControllerSpec(RealTimeIteration,
                               "nonlinear MPC by real-time iteration (Gauss-Newton; Riccati or condensed)",
                               adapt=nmpc_adapt),
    "nmpc-dyn": ControllerSpec(RealTimeIteration, "RTI on the dynamic model: wheel lags, dry friction, motor commands "
                               "(model.motors)", {"model": ModelKind.DYNAMIC}, adapt=nmpc_adapt, fixed=("model",)),
    "ebcuf-a": ControllerSpec(Ebcuf, "EBCUF case A: v and ω from flatness, x and y measured (§4.4.1)",
                              {"case": EbcufCase.A}, refuses=holds_no_constraints),
    "ebcuf-b": ControllerSpec(Ebcuf, "EBCUF case B: v from flatness, ω = Kp·(θ̂ − θ) (§4.4.2)", {"case": EbcufCase.B},
                              refuses=holds_no_constraints),
    "ebcuf-c": ControllerSpec(Ebcuf, "EBCUF case C: flat ω plus Kp·(θ̂ − θ) (§4.4.3, eq. 69)", {"case": EbcufCase.C},
                              refuses=holds_no_constraints),
    "ebcuf-d": ControllerSpec(Ebcuf, "EBCUF case D: reduced-order observer of ẋ, ẏ (§4.4.4)", {"case": EbcufCase.D},
                              refuses=holds_no_constraints),
    "ebcuf-track": ControllerSpec(Ebcuf, "flatness-based tracking: reference feedforward plus EBCUF feedback",
                                  {"case": EbcufCase.TRACK}, refuses=holds_no_constraints),
    "kanayama": ControllerSpec(Kanayama, "Kanayama's tracking law (baseline)", refuses=TRACKER_UNCONSTRAINED),
    "dfl": ControllerSpec(DynamicFeedbackLinearisation, "dynamic feedback linearisation (baseline)",
                          refuses=TRACKER_UNCONSTRAINED),
}  # fmt: skip


def lookup(name: str) -> ControllerSpec:
    """The registry entry of ``name``; the error lists the valid names."""
    try:
        return CONTROLLERS[name]
    except KeyError:
        raise UnknownNameError(f"controller: unknown name {name!r}; valid: {', '.join(CONTROLLERS)}") from None


def configure(problem: Problem, name: str, changes: Changes | Sequence[str] = ()) -> Problem:
    """``problem`` as controller ``name`` runs it.

    First the controller's defaults, then the problem's tuning for it, then
    ``changes`` (typed, by dotted path; or ``KEY=VALUE`` texts, parsed at this edge).

    Everything is applied in one go: later settings win, and cross-field checks see them all.
    """
    spec = lookup(name)
    if not isinstance(changes, Mapping):
        changes = parse_assignments(problem, changes)
    tuning = {key: value for family, values in problem.tuning.items()
              if name == family or name.startswith(f"{family}-") for key, value in values.items()}
    return spec.adapt(problem, {**tuning, **changes})


def checked_controller(problem: Problem, name: str) -> Controller:
    """Build ``name`` for ``problem``; reject settings it would ignore and problems it does not apply to.

    The one check before a run (``simulate``, ``compare``, ``run``, the API, a sweep's validation).

    Raises
    ------
    UnknownNameError
        ``solver.*`` settings for a controller without a solver.
    NotApplicableError
        The registry entry refuses the problem (``refuses``): e.g. ``lmpc-qp`` at a point target.
    """
    controller = make_controller(name, problem.controller)
    if problem.solver and not controller.takes_solver_options:
        key = next(iter(problem.solver))
        solvers = ", ".join(n for n, s in CONTROLLERS.items() if s.cls.takes_solver_options)
        raise UnknownNameError(f"--set: {name} has no solver options, got 'solver.{key}'; "
                               f"controllers with a solver: {solvers}")
    reason = lookup(name).refuses(problem, controller)
    if reason is not None:
        raise NotApplicableError(reason)
    controller.check(problem)
    return controller


def make_controller(name: str, params: Mapping[str, Any] | None = None) -> Controller:
    """Build the controller registered as ``name`` with its ``controller.<param>`` settings."""
    spec = lookup(name)
    params = dict(params or {})
    chosen = spec.cls.parse_params({**spec.preset, **params}, name)
    for key in spec.fixed:
        if key in params and getattr(chosen, key) != spec.preset[key]:
            raise ProblemError(f"controller.{key}: {name} is defined by {key}={format_value(spec.preset[key])}, "
                               f"got {params[key]!r}")
    return spec.cls({**spec.preset, **params}, name=name)


__all__ = ["CONTROLLERS", "FAMILIES", "Controller", "ControllerSpec", "NotApplicableError", "checked_controller",
           "configure", "lookup", "make_controller"]
