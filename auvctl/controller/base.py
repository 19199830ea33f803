"""What every controller gives the simulator: the interface and the per-step record."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from enum import IntEnum
from functools import cached_property
from typing import TYPE_CHECKING, Protocol

import numpy as np

from auvctl.kinematics import Array

if TYPE_CHECKING:
    from auvctl.obstacles import ObstacleStep

#: what bad numbers in a QP's data raise (a factorisation of the model of a diverging
#: plant, say): counted as a failed solve, never a crash. A CVXPY solve adds CVXPY's
#: ``SolverError`` (`auvctl.controller.solve.NUMERICAL_ERRORS`).
DATA_ERRORS = (np.linalg.LinAlgError, ArithmeticError)


@dataclass(frozen=True)
class InputBounds:
    """``lo <= u <= hi`` on the controller's input ``u`` (docs/qps.md#inputs), and the scale
    of its increments in the QPs' decision variables.

    ``u`` is ``tau`` (N, N m) for a vehicle without thrusters, within the box
    ``|tau| <= tau_max``: ``lo = -tau_max``, ``hi = tau_max``, ``scale = tau_max``. For a
    vehicle with thrusters it is the thruster forces ``F`` (N, ``tau = T F``) within their
    bounds, and ``scale = max(|f_min|, f_max)`` of the vehicle's bounds, which a known fault
    or the governor's tightening does not change.

    Attributes
    ----------
    lo, hi : (m,) arrays
        Bounds of ``u``, ``lo <= hi``.
    scale : (m,) array
        Positive: the QPs' decision variables are ``Delta u / scale`` (order one).
    """

    lo: Array
    hi: Array
    scale: Array

    def excess(self, u: Array) -> Array:
        """How far ``u`` lies beyond the bounds, as a fraction of `scale` (negative
        inside); NaN where ``u`` is NaN. For ``lo = -hi = -scale`` this is
        ``(|u| - hi) / hi`` to the last bit."""
        return np.maximum(u - self.hi, self.lo - u) / self.scale

    def clip(self, u: Array) -> Array:
        """``u`` clipped into the bounds."""
        return np.minimum(np.maximum(u, self.lo), self.hi)


@dataclass(frozen=True)
class ConstraintSet:
    """Bounds shared by every QP (paper eqs. (8), (14); docs/qps.md#constraints).

    Attributes
    ----------
    tau_max : (6,) array or None
        N, N m: the input box ``|tau| <= tau_max`` of a vehicle without thrusters; None
        for one with thrusters (`thrust` holds their bounds).
    velocity_max : (3,) array
        Bounds on ``|u|, |v|, |w|``, m/s.
    theta_max : float
        Bound on ``|theta|``, rad.
    box_lo, box_hi : (3,) arrays
        Workspace box for ``r_xyz`` (m); infinite where unbounded.
    thrust : InputBounds, optional
        The thruster forces' bounds (N) when the controller's input is ``F``; None: the
        input is ``tau`` (the paper's).
    """

    tau_max: Array | None
    velocity_max: Array
    theta_max: float
    box_lo: Array
    box_hi: Array
    thrust: InputBounds | None = None

    @cached_property
    def inputs(self) -> InputBounds:
        """The bounds of the controller's input: `thrust`, or the box of ``tau_max``."""
        if self.thrust is not None:
            return self.thrust
        return InputBounds(-self.tau_max, self.tau_max, self.tau_max)

    @property
    def boxed(self) -> bool:
        """Whether the workspace box bounds ``r_xyz`` on some side."""
        return bool(np.any(np.isfinite(self.box_lo)) or np.any(np.isfinite(self.box_hi)))

    def tightened(self, margin: float) -> ConstraintSet:
        """The same set with input, velocity and pitch bounds shrunk by ``margin`` (a
        fraction): ``tau_max``, or both thruster bounds ``lo`` and ``hi`` (their scale
        kept); the workspace box is kept."""
        f = 1.0 - margin
        thrust = None if self.thrust is None else InputBounds(
            self.thrust.lo * f, self.thrust.hi * f, self.thrust.scale)
        return ConstraintSet(None if self.tau_max is None else self.tau_max * f,
                             self.velocity_max * f, self.theta_max * f, self.box_lo,
                             self.box_hi, thrust)

    def with_thrust_bounds(self, lo: Array, hi: Array) -> ConstraintSet:
        """The same set with the thruster bounds ``[lo, hi]`` (N; a known fault), their
        scale kept."""
        if self.thrust is None:
            raise ValueError("a set without thrusters has no thruster bounds")
        return replace(self, thrust=InputBounds(np.asarray(lo, dtype=float),
                                                np.asarray(hi, dtype=float),
                                                self.thrust.scale))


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
    WORKSPACE_RECOVERY = 5  # (20) infeasible (box out of reach): r moves toward the box


#: statuses whose answer may be used (an INACCURATE one only after its plan is checked)
USABLE = (SolveStatus.OPTIMAL, SolveStatus.INACCURATE)


@dataclass
class SolveRecord:
    """One QP's outcome in one control step.

    Attributes
    ----------
    status : SolveStatus
        Of the answer used: a re-solve's when a rejected inaccurate answer was re-solved
        and the new one passed (`auvctl.controller.velocity_mpc.checked_answer`).
    fallback : Fallback
    time : float
        Wall time of the solve call, s (with a re-solve's added).
    iterations : int
        Solver iterations (-1 when unknown or not solved; with a re-solve's added).
    objective : float
        Optimal objective (NaN when not solved).
    message : str
        Why the answer was not used as is: the solver's or the exception's text, the
        outcome of the check of an inaccurate answer and of its re-solve, a failed
        governor-skip trial...
        (``""`` when there is nothing to say).
    """

    status: SolveStatus = SolveStatus.SKIPPED
    fallback: Fallback = Fallback.NONE
    time: float = 0.0
    iterations: int = -1
    objective: float = float("nan")
    message: str = ""

    def note(self, text: str) -> None:
        """Append ``text`` to `message`."""
        self.message = f"{self.message}; {text}" if self.message else text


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
    tau_clipped : (6,) array or None
        What the clip to ``|tau| <= tau_max`` added to ``tau(k-1) + Delta tau(k|k)`` (a
        solver-tolerance overshoot, at most `CLIP_TOL` of ``tau_max``), N and N m: the
        unclipped input is ``tau - tau_clipped``. None means zero.
    thrust : (n,) array or None
        Thruster forces ``F(k)`` (N) when the vehicle has thrusters; then ``tau = T F``
        (`auvctl.thrusters`) and the plant is driven by ``F``. None: driven by ``tau``.
    thrust_clipped : (n,) array or None
        What the clip to the thruster bounds added to ``F(k)`` (N), as ``tau_clipped``.
    obstacles : ObstacleStep or None
        What the controller did about the scenario's obstacles (`auvctl.obstacles`); None:
        no obstacles.
    """

    tau: Array
    desired: Array
    reachable: Array
    solves: dict[str, SolveRecord] = field(default_factory=dict)
    dnu: Array | None = None
    degraded: bool = False
    tau_clipped: Array | None = None
    thrust: Array | None = None
    thrust_clipped: Array | None = None
    obstacles: ObstacleStep | None = None


#: largest overshoot of the input bounds (``|tau| <= tau_max``, or the thrusters'), as a
#: fraction of the input's scale (``tau_max``), that is taken for solver tolerance and
#: clipped (and logged); a larger one makes the plan unusable
CLIP_TOL = 1e-6


def input_bounds(bounds: InputBounds | Array) -> InputBounds:
    """``bounds`` as `InputBounds`; an array is ``tau_max`` (the box ``|tau| <= tau_max``)."""
    if isinstance(bounds, InputBounds):
        return bounds
    tau_max = np.asarray(bounds, dtype=float)
    return InputBounds(-tau_max, tau_max, tau_max)


def apply_increment(tau_prev: Array, dtau: Array, bounds: InputBounds | Array
                    ) -> tuple[Array, Array] | None:
    """Eq. (23), ``u(k) = u(k-1) + Delta u(k|k)``, within the input bounds (``tau_max``,
    an array, or `InputBounds`: ``u`` is ``tau`` or the thruster forces ``F``).

    Returns
    -------
    (u, clipped) or None
        The input and what the clip added to it (N, N m); None when the unclipped input
        exceeds the bounds by more than `CLIP_TOL` of the scale (the plan is not usable).
    """
    return clip_input(np.asarray(tau_prev, dtype=float) + dtau, bounds)


def clip_input(tau: Array, bounds: InputBounds | Array) -> tuple[Array, Array] | None:
    """``tau`` (or ``F``) clipped into the input bounds (``tau_max`` or `InputBounds`) and
    the amount added, or None when it exceeds them by more than `CLIP_TOL` of the scale
    (see `apply_increment`)."""
    b = input_bounds(bounds)
    # one comparison per side that is False for NaN and infinite entries too (`not <=`),
    # and clip as minimum(maximum(.)): the same numbers as np.clip, without its wrapper;
    # for the box of tau_max, the numbers of |tau| - tau_max to the last bit
    tol = CLIP_TOL * b.scale
    if not ((tau - b.hi <= tol) & (b.lo - tau <= tol)).all():
        return None
    out = b.clip(tau)
    return out, out - tau


class Controller(Protocol):
    """A discrete-time controller the simulator can close the loop with.

    The simulator calls `step` once per control step ``k`` with the state ``x(k)``
    measured at ``t_k = k Ts``, the previous state ``x(k-1)`` and the previous input
    ``tau(k-1)`` (``x(-1) = x(0)``, ``tau(-1) = 0``). For a vehicle with thrusters the
    previous input is the previous command of thruster forces ``F(k-1)`` (n,), N, the
    controller's own input; ``ControlStep.thrust`` carries ``F(k)``.

    A controller that can be told of a thruster fault (a scenario's ``[[faults]]`` with
    ``known = true``) also has ``set_input_bounds(lo, hi)``: the bounds of its input from
    then on, (n,) arrays, N.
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
