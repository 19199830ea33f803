"""Controllers: the proposed velocity-form LPV-MPC (Algorithm 1) and the baseline MPC.

The package itself is light: the interface and the records the simulator and the log use
(`auvctl.controller.base`) load without CVXPY. The controllers, and `build_controller`
which builds the one a scenario asks for (`auvctl.controller.factory`), are loaded on
first use (PEP 562), so ``from auvctl.controller import build_controller`` still works.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from auvctl.controller.base import (
    ConstraintSet,
    Controller,
    ControlStep,
    Fallback,
    SolveRecord,
    SolveStatus,
)

if TYPE_CHECKING:
    from auvctl.controller.factory import build_controller, constraint_set, weights
    from auvctl.controller.velocity_mpc import MPCWeights, VelocityFormMPC

# name -> module that defines it; these import CVXPY, so they load when first asked for
_LAZY = {
    "build_controller": "auvctl.controller.factory",
    "constraint_set": "auvctl.controller.factory",
    "weights": "auvctl.controller.factory",
    "MPCWeights": "auvctl.controller.velocity_mpc",
    "VelocityFormMPC": "auvctl.controller.velocity_mpc",
}

__all__ = ["ConstraintSet", "ControlStep", "Controller", "Fallback", "MPCWeights",
           "SolveRecord", "SolveStatus", "VelocityFormMPC", "build_controller",
           "constraint_set", "weights"]


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
