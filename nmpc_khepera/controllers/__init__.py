"""Controllers by name: ``make_controller("lmpc-thetaref", params)``."""

from __future__ import annotations

from typing import Any, Mapping

from ..errors import UnknownNameError
from .base import Command, Controller, SolveInfo, Status
from .linear_mpc import ThetaRefLinearMpc

#: Registry of controller classes by CLI name.
CONTROLLERS: dict[str, type[Controller]] = {cls.name: cls for cls in (ThetaRefLinearMpc,)}


def make_controller(name: str, params: Mapping[str, Any] | None = None) -> Controller:
    """Build the controller registered as ``name`` with its ``controller.<param>`` settings."""
    try:
        cls = CONTROLLERS[name]
    except KeyError:
        raise UnknownNameError(f"controller: unknown name {name!r}; valid: {', '.join(CONTROLLERS)}") from None
    return cls(params)


__all__ = ["CONTROLLERS", "Command", "Controller", "SolveInfo", "Status", "make_controller"]
