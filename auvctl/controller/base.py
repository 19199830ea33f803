"""What every controller gives the simulator: the interface and the per-step record."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum
from typing import Protocol

import numpy as np

from auvctl.kinematics import Array


class SolveStatus(IntEnum):
    """Outcome of one QP solve, as stored in the logs (``/solver/<qp>/status``)."""

    OPTIMAL = 0
    INACCURATE = 1
    INFEASIBLE = 2
    ERROR = 3  # the solver raised, or returned non-finite numbers
    SKIPPED = 4  # not solved this step (e.g. the governor when y^d is reachable)


class Fallback(IntEnum):
    """What the controller used when a QP did not give a usable answer."""

    NONE = 0
    GOVERNOR_PLAN = 1  # the MPC failed; the governor's feasible plan was applied
    SHIFTED_PLAN = 2  # the previous plan, shifted by one step (Step I of the proof)
    HOLD = 3  # nothing left to shift: tau(k) = tau(k-1), the run is degraded
    PREVIOUS_REFERENCE = 4  # the governor failed; r(k-1) was kept


@dataclass
class SolveRecord:
    """One QP's outcome in one control step.

    Attributes
    ----------
    status : SolveStatus
    fallback : Fallback
    time : float
        Wall time of the solve call, s.
    iterations : int
        Solver iterations (-1 when unknown or not solved).
    objective : float
        Optimal objective (NaN when not solved).
    """

    status: SolveStatus = SolveStatus.SKIPPED
    fallback: Fallback = Fallback.NONE
    time: float = 0.0
    iterations: int = -1
    objective: float = float("nan")


@dataclass
class ControlStep:
    """What a controller returns at step ``k``.

    Attributes
    ----------
    tau : (6,) array
        Input ``tau(k)`` to hold on ``[t_k, t_{k+1})``, N and N m.
    desired : (6,) array
        Desired output ``y^d(k)``, m and rad.
    reachable : (6,) array
        Reference the MPC tracked, ``r(k)`` (``y^d(k)`` for the baseline).
    solves : dict of str to SolveRecord
        One record per QP, keyed by the controller's ``qp_names``.
    dnu : (N, 6) array or None
        Predicted velocity increments ``Delta nu(k+j|k)``, ``j = 1..N`` (Fig. 7).
    degraded : bool
        True when no plan was left and the previous input was held.
    """

    tau: Array
    desired: Array
    reachable: Array
    solves: dict[str, SolveRecord] = field(default_factory=dict)
    dnu: Array | None = None
    degraded: bool = False


class Controller(Protocol):
    """A discrete-time controller the simulator can close the loop with.

    The simulator calls `step` once per control step ``k`` with the state ``x(k)``
    measured at ``t_k = k Ts``, the previous state ``x(k-1)`` and the previous input
    ``tau(k-1)`` (``x(-1) = x(0)``, ``tau(-1) = 0``).
    """

    #: names of the QPs solved each step, for the logs
    qp_names: tuple[str, ...]
    #: prediction horizon N (rows of ``ControlStep.dnu``)
    horizon: int

    def step(self, k: int, t: float, x: Array, x_prev: Array, tau_prev: Array) -> ControlStep:
        """Compute ``tau(k)`` and the step's diagnostics."""
        ...


class ConstantInput:
    """A controller that applies one constant input: for tests of the plant and simulator.

    Parameters
    ----------
    tau : (6,) array_like
        The input, N and N m.
    horizon : int
    """

    qp_names: tuple[str, ...] = ()

    def __init__(self, tau=None, horizon: int = 1):
        self.tau = np.zeros(6) if tau is None else np.asarray(tau, dtype=float)
        self.horizon = horizon

    def step(self, k: int, t: float, x: Array, x_prev: Array, tau_prev: Array) -> ControlStep:
        return ControlStep(tau=self.tau.copy(), desired=np.zeros(6), reachable=np.zeros(6))
