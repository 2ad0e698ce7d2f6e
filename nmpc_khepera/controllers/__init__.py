"""Controllers by name: ``make_controller("lmpc-thetaref", params)``.

A registry entry is a controller class with preset ``controller.<param>``
values; user settings are applied over the preset, so the family of linear
MPCs is one parametrised class, not copies.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

from ..errors import UnknownNameError
from .base import Controller
from .linear_mpc import LinearMpc
from .linear_mpc_qp import QpLinearMpc


@dataclass(frozen=True)
class ControllerSpec:
    """A registered controller: its class, preset parameters and one-line summary."""

    cls: type[Controller]
    summary: str
    preset: Mapping[str, Any] = field(default_factory=dict)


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
}  # fmt: skip


def make_controller(name: str, params: Mapping[str, Any] | None = None) -> Controller:
    """Build the controller registered as ``name`` with its ``controller.<param>`` settings."""
    try:
        spec = CONTROLLERS[name]
    except KeyError:
        raise UnknownNameError(f"controller: unknown name {name!r}; valid: {', '.join(CONTROLLERS)}") from None
    return spec.cls({**spec.preset, **(params or {})}, name=name)


__all__ = ["CONTROLLERS", "Controller", "ControllerSpec", "make_controller"]
