"""The proposed controller: Algorithm 1 of the paper.

Each step ``k``:

1. ``Q = Q2`` if ``y^d(k) = y^d(k-1)`` (constant reference, point stabilisation), else ``Q1``;
2. solve the reachable-reference problem (20) for ``r(k)``;
3. solve the velocity-form MPC (22) with ``r(k)``;
4. apply ``tau(k) = tau(k-1) + Delta tau*(k|k)``, eq. (23).

For a vehicle with thrusters the controller's input is the thruster forces ``F`` (n)
instead of ``tau`` (docs/qps.md#inputs): both QPs decide ``Delta F``, the model's input
matrix is ``B = [0; Ts M^-1 T]``, the thrusters' bounds replace ``|tau| <= tau_max``, and
``tau(k) = T F(k)`` with ``F(k) = F(k-1) + Delta F*(k|k)``.

The docking transition (eqs. (18)-(19)) is part of the reference (`auvctl.reference`).

Solver outcomes never end a run: if (22) fails (or its answer fails the checks), the
governor's plan (feasible by construction) is applied; if both fail, the previous plan
shifted by one step (Step I of the proof); when that is used up, ``tau(k-1)`` is held
and the step is marked degraded.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from auvctl.controller.allocation_term import DEFAULT_ALLOCATION_WEIGHT, AllocationTerm
from auvctl.controller.base import (
    DATA_ERRORS,
    USABLE,
    ConstraintSet,
    ControlStep,
    Fallback,
    InputBounds,
    SolveRecord,
    SolveStatus,
    apply_increment,
    input_bounds,
)
from auvctl.controller.condensed import CondensedFormulation
from auvctl.controller.formulation import (
    MPCQP,
    QP,
    Formulation,
    GovernorQP,
    QPSolver,
    QPSpec,
    RecoveryQP,
    StepData,
    solve_args,
)
from auvctl.controller.lookahead import LookAhead, StuckMonitor
from auvctl.controller.lpv import (
    StageSchedule,
    ad_message,
    check_plan,
    lpv_model,
    predicted_schedule,
)
from auvctl.controller.solvers import FORMULATIONS
from auvctl.kinematics import Array, rotation_zyx
from auvctl.obstacles import ObstacleStep, pressing_obstacles
from auvctl.reference import Reference
from auvctl.vehicle import Vehicle

if TYPE_CHECKING:
    from auvctl.controller.fast_kernel import ControllerKernels
    from auvctl.controller.obstacle_rows import ObstacleRows


@dataclass(frozen=True)
class MPCWeights:
    """Weights of Algorithm 1 and eqs. (20)-(21), 6x6 matrices.

    Attributes
    ----------
    Q1 : array
        Output weight while ``y^d`` moves (trajectory tracking).
    Q2 : array
        Output weight while ``y^d`` is constant (point stabilisation).
    R : array
        Weight on input increments.
    P : array
        Weight of the reachable-reference problem (20).
    """

    Q1: Array
    Q2: Array
    R: Array
    P: Array


def select_Q(y_d: Array, y_d_prev: Array, weights: MPCWeights) -> tuple[Array, bool]:
    """Algorithm 1, lines 4-8: ``Q2`` when ``Delta y^d(k) / Ts = 0``, else ``Q1``.

    Returns
    -------
    Q : (6, 6) array
    constant : bool
        True when the reference is constant (``Q2`` chosen).
    """
    constant = bool((np.asarray(y_d) == y_d_prev).all())  # np.array_equal, for (6,) arrays
    return (weights.Q2 if constant else weights.Q1), constant


#: steps on numpy before the compiled kernels take over (``kernels``): a short run never
#: pays for importing numba and loading the kernels (as the plant's `COMPILE_AFTER`); a
#: scenario run that reaches it takes them from the start (`auvctl.jit.kernels_from`)
KERNELS_AFTER = 250
#: the largest obstacle slack (m) of a skip trial's plan that still counts as a witness
OBSTACLE_WITNESS_TOL = 1e-6

#: Settings of the one more accurate re-solve of a QP whose "almost solved" answer failed
#: its check, per solver (merged over the solver's options for that call only). Clarabel:
#: its own defaults for what `DEFAULT_OPTIONS` changes for speed, iterative refinement on
#: and a step of 0.99 of the way to the boundary (presolve stays off). Without refinement
#: the regularised KKT solves lose accuracy as the iterates near the boundary, and Clarabel
#: stops at its reduced tolerances (feasibility 1e-4): the plans that missed the check by
#: 1e-5-1e-4. On the 8 rejected answers of Case 1 (default, preview + predicted, baseline
#: with matched weights) these settings gave OPTIMAL answers that pass the check in 8-15
#: iterations; refinement alone left one 1.1e-6 beyond a velocity bound, the shorter step
#: alone three (two stalled at 200 iterations), tighter tolerances alone stayed inaccurate.
#: Both keys are in `DEFAULT_OPTIONS`, so the next solve sets them back: CVXPY updates the
#: cached Clarabel solver with the options it is given and keeps its other settings.
RESOLVE_OPTIONS: dict[str, dict[str, Any]] = {
    "CLARABEL": {"iterative_refinement_enable": True, "max_step_fraction": 0.99},
}


def checked_answer(solve: QPSolver, problem: Any, variables: Any, rec: SolveRecord,
                   check: Callable[[], str]) -> bool:
    """Whether a solve's answer may be used; an inaccurate one that fails its check is
    solved once more, more accurately (`RESOLVE_OPTIONS`), before it is given up.

    Parameters
    ----------
    solve : QPSolver
        The controller's solver; its ``solver`` name picks the re-solve's settings (a
        solver without them is not re-solved).
    problem, variables
        The QP just solved, as passed to ``solve``.
    rec : SolveRecord
        Its record, updated in place: the check's outcome goes into the message; a re-solve
        adds its time and iterations, and when its answer is used, its status and objective.
    check : callable
        The check of the answer the variables hold now (`check_plan` on the QP's plan):
        ``""`` when it passes, else what it violates.

    Returns
    -------
    bool
        True for an OPTIMAL answer, or an INACCURATE one whose plan passes ``check``
        (either the first answer or that of the re-solve).
    """
    if rec.status == SolveStatus.OPTIMAL:
        return True
    if rec.status != SolveStatus.INACCURATE:
        return False
    why = check()
    if not why:
        rec.note("inaccurate answer checked and used")
        return True
    rec.note(f"inaccurate answer rejected: {why}")
    options = RESOLVE_OPTIONS.get(solve.solver)
    if options is None:
        return False
    again = solve(problem, variables, options=options)
    rec.time += again.time
    rec.iterations = max(rec.iterations, 0) + max(again.iterations, 0)
    # the re-solved answer passes the same check, whatever its status: the check is the
    # proof, and its cost (one rollout) is paid only here
    why = check() if again.status in USABLE else (again.message or again.status.name)
    outcome = again.status.name.lower() + (f", rejected: {why}" if why else "")
    rec.note(f"re-solved with iterative refinement: {outcome}")
    if why:
        return False
    rec.status, rec.objective = again.status, again.objective
    return True


class PlanMemory:
    """The last optimal plan, for the shifted-plan fallback (Step I of the proof).

    Parameters
    ----------
    Nu : int
    m : int
        Entries of the input (6 for ``tau``; the number of thrusters).
    """

    def __init__(self, Nu: int, m: int = 6):
        self.plan = np.zeros((Nu, m))
        self.shift = 0

    def store(self, plan: Array) -> None:
        self.plan = np.array(plan, dtype=float)
        self.shift = 0

    def next_shifted(self) -> Array | None:
        """``Delta u(k|k-s)`` of the plan made ``s`` steps ago, or None when used up."""
        self.shift += 1
        if self.shift >= len(self.plan):
            return None
        return self.plan[self.shift]

    def fallback(self) -> tuple[Array, Fallback]:
        """The increment to apply when no QP gave a plan: the next one of the shifted plan,
        or zero (hold ``u(k-1)``, the run is degraded) when the plan is used up."""
        shifted = self.next_shifted()
        if shifted is not None:
            return shifted, Fallback.SHIFTED_PLAN
        return np.zeros(self.plan.shape[1]), Fallback.HOLD

    def fallback_input(self, tau_prev: Array, bounds: InputBounds | Array
                       ) -> tuple[Array, Array, Fallback]:
        """`fallback` applied by eq. (23) within ``bounds`` (``tau_max``, or
        `InputBounds`): ``(u(k), clipped, kind)``. A ``u(k-1)`` beyond the bounds (given
        by a caller, or left outside new bounds by a thruster fault) is held, clipped."""
        dtau, kind = self.fallback()
        applied = apply_increment(tau_prev, dtau, bounds)
        if applied is None:
            held = input_bounds(bounds).clip(np.asarray(tau_prev, dtype=float))
            return held, held - tau_prev, Fallback.HOLD
        return applied[0], applied[1], kind


@dataclass(frozen=True)
class VelocityMPCOptions:
    """How `VelocityFormMPC` is set up beyond its horizons, weights and limits: the
    scenario's ``[solver]`` and ``[controller]`` choices (`auvctl.controller.factory`
    builds them). The defaults are the paper's controller on the default path.

    Attributes
    ----------
    formulation : {"sparse", "condensed"}
        The stage-wise CVXPY problems (`auvctl.controller.velocity_form`) or the same
        problems condensed (`auvctl.controller.condensed`).
    governor_margin : float
        Fraction by which the governor tightens the input, velocity and pitch bounds, so
        that ``r(k)`` lies strictly inside what (22) can reach and (22) keeps an interior.
    skip_governor : bool
        When the last target was reachable, first solve (22) with ``r`` = the minimiser of
        (20) without its reachability constraint (`VelocityFormMPC.unconstrained_reference`:
        ``y^d(k)``, or its projection on the workspace box). If the plan, rolled out
        through the prediction model, meets the governor's TIGHTENED bounds and the
        terminal conditions (`auvctl.controller.lpv.check_plan`), the target lies in (20)'s
        feasible set and is its minimiser: (20) is skipped and that plan is used.
        Otherwise the trial is recorded as ``mpc_trial`` and (20) and (22) are solved as
        usual. The skip gives the answer of (20) to solver accuracy, never a reference
        (20) would not give.
    preview : bool
        ``controller.preview``: (22)'s stage cost compares ``y(k+j|k)`` with ``y^d(k+j)``
        (its position clipped into the workspace box), ``j = 1..N-1``, and (20) returns
        the reachable terminal reference ``r_N(k)`` nearest ``y^d(k+N)``, which (22)
        imposes as ``y(k+N|k) = r_N(k)`` with ``Delta nu(k+N|k) = 0``. The skip and the
        fallbacks work as without preview, on ``y^d(k+N)``; Algorithm 1's choice of ``Q``
        still compares ``y^d(k)`` with ``y^d(k-1)``. False is the paper's formulation.
    scheduling : {"frozen", "predicted"}
        ``controller.scheduling``: eq. (16) at ``x(k)`` for every stage (the paper), or the
        stage matrices along the previous plan shifted by one step
        (`auvctl.controller.lpv.StageSchedule`). Step 0, and the step after one without a
        usable plan, use the frozen model.
    scheduling_iterations : int
        Passes with ``"predicted"``: pass ``i > 1`` re-schedules the stages along the plan
        of pass ``i - 1`` and solves (20) and (22) again.
    kernels : bool
        With ``"condensed"``: the frozen-model prediction and the rollout checks through
        the numba kernels of `auvctl.controller.fast_kernel` (the fast path; the same
        numbers to rounding), when numba is available, from step ``kernels_after`` on.
        False: numpy only.
    kernels_after : int
        Steps on numpy before the kernels take over (`KERNELS_AFTER`; 0: from the start).
    hold_model : Vehicle, optional
        ``controller.hold_mass``: on the steps where Algorithm 1 takes ``Q2`` (a constant
        reference: the docked hold) every prediction's input matrix is
        ``B = [0; Ts M_h^-1]`` (``[0; Ts M_h^-1 T]`` with thrusters) with ``hold_model``'s
        ``M``; ``Ad``, and ``B`` on the other steps, keep the controller's vehicle's. The
        condensed QPs take ``B`` with each step's model; the sparse ones then carry it as
        a parameter. Needs frozen scheduling. None: the paper's controller.
    allocation_weight : float
        ``controller.allocation_weight``, for a vehicle with thrusters: the weight of the
        MPC's allocation term (`auvctl.controller.allocation_term`), relative to the cost
        scale; ignored without thrusters.

    Raises
    ------
    ValueError
        An unknown formulation or scheduling, or a hold model with predicted scheduling.
    """

    formulation: str = "sparse"
    governor_margin: float = 0.01
    skip_governor: bool = True
    preview: bool = False
    scheduling: str = "frozen"
    scheduling_iterations: int = 1
    kernels: bool = False
    kernels_after: int = KERNELS_AFTER
    hold_model: Vehicle | None = None
    allocation_weight: float = DEFAULT_ALLOCATION_WEIGHT
    #: the obstacles' rows of both QPs (None: no obstacles)
    obstacles: ObstacleRows | None = None

    def __post_init__(self) -> None:
        if self.hold_model is not None and self.scheduling != "frozen":
            raise ValueError("a hold_model needs frozen scheduling")
        if self.scheduling not in ("frozen", "predicted"):
            raise ValueError(f"unknown scheduling {self.scheduling!r}")
        if self.formulation not in FORMULATIONS:
            raise ValueError(f"unknown formulation {self.formulation!r}")


def build_formulation(name: str, spec: QPSpec) -> Formulation:
    """The QPs of ``spec`` in formulation ``name`` (`VelocityMPCOptions.formulation`)."""
    if name == "condensed":
        return CondensedFormulation.build(spec)
    # the CVXPY problems: they load CVXPY (the condensed ones only if solved by it)
    from auvctl.controller.velocity_form import SparseFormulation

    return SparseFormulation.build(spec)


@dataclass
class GovernorOutcome:
    """What the governor gave (`VelocityFormMPC.reachable_reference`)."""

    #: ``r(k)``, (6,), m and rad
    r: Array
    #: the governor's record (a workspace recovery's time and iterations added to it)
    record: SolveRecord
    #: the QP whose plan is the MPC's fallback (None: no plan)
    source: QP | None


@dataclass
class PairOutcome:
    """What one pass of (20) then (22) gave (`VelocityFormMPC._solve_pair`)."""

    #: the reference (22) was solved with, (6,), m and rad
    r: Array
    #: the records of the governor (SKIPPED when the skip proved the target reachable),
    #: of (22), and of the skip's trial of (22) when it failed (else SKIPPED)
    governor: SolveRecord
    mpc: SolveRecord
    trial: SolveRecord
    #: the QP whose plan is the MPC's fallback (None: none)
    source: QP | None
    #: the skip's target (None: no skip tried)
    target: Array | None
    #: whether (22)'s answer passed its checks
    mpc_ok: bool


class AppliedInput(NamedTuple):
    """The input of a step and how it came about (`VelocityFormMPC._applied_input`)."""

    #: ``u(k)``: ``tau(k)``, N and N m, or the thruster forces ``F(k)``, N
    tau: Array
    #: what the clip to the input bounds added (`ControlStep.tau_clipped`,
    #: `ControlStep.thrust_clipped`)
    clipped: Array
    #: the applied plan's ``Delta nu(k+j|k)`` (None: no plan)
    dnu: Array | None
    #: ``tau(k-1)`` held: no plan left
    degraded: bool


class VelocityFormMPC:
    """The velocity-form LPV-MPC with the reachable-reference governor (Algorithm 1).

    Parameters
    ----------
    vehicle : Vehicle
        Supplies ``M`` and ``C``, ``D`` for the LPV model (16).
    reference : Reference
        ``y^d(k)``, including the docking transition.
    Ts : float
        Control step, s.
    N, Nu : int
        Prediction and control horizons.
    weights : MPCWeights
    limits : ConstraintSet
    solve : QPSolver, optional
        How each QP is solved (`CvxpySolve`, CLARABEL, by default; `DirectDAQP` for the
        condensed QPs); tests inject faulty solvers here.
    options : VelocityMPCOptions, optional
        The formulation, the governor skip, preview, scheduling, the compiled kernels and
        the hold's mass matrix; the defaults are the paper's controller.

    Notes
    -----
    With thrusters (``vehicle.thrusters``; ``limits.thrust`` then holds their bounds) the
    input is ``F``: ``step`` takes ``F(k-1)`` for ``tau_prev``, returns ``tau(k) = T F(k)``
    with ``ControlStep.thrust = F(k)``, and `set_input_bounds` changes the thrusters'
    bounds (a known fault).

    Every usable answer is checked before it is applied: an INACCURATE one only when its
    plan meets the constraints and terminal conditions (`check_plan`, through the same
    stage matrices as the QP); the input ``u(k-1) + Delta u(k|k)`` only when it is
    within its bounds up to `CLIP_TOL` of the scale (that overshoot is clipped and
    reported in ``ControlStep.tau_clipped``, and ``thrust_clipped``). An INACCURATE
    answer that fails its check is solved once more, accurately (`checked_answer`); a plan
    that still fails falls back as a failed solve does.
    """

    #: ``mpc_trial``: the governor-skip trial of (22) when it did not prove the target
    #: reachable (then the governor and (22) are solved as usual); SKIPPED otherwise
    qp_names = ("governor", "mpc", "mpc_trial")

    def __init__(self, vehicle: Vehicle, reference: Reference, Ts: float, N: int, Nu: int,
                 weights: MPCWeights, limits: ConstraintSet, solve: QPSolver | None = None,
                 options: VelocityMPCOptions | None = None):
        options = options if options is not None else VelocityMPCOptions()
        self.vehicle, self.reference, self.Ts = vehicle, reference, float(Ts)
        self.N, self.Nu, self.weights, self.limits = N, Nu, weights, limits
        self.horizon = N
        self.options = options
        if solve is None:
            from auvctl.controller.solve import CvxpySolve

            solve = CvxpySolve()
        self.solve: QPSolver = solve
        self._init_input_model(Ts, options.hold_model)
        self.gov_limits = limits.tightened(options.governor_margin)
        self.qps = build_formulation(options.formulation, QPSpec(
            N, Nu, self._Bnu, limits, self.gov_limits, weights, preview=bool(options.preview),
            scheduled=options.scheduling == "predicted",
            variable_b=options.hold_model is not None,
            allocation=self._allocation_term(options.allocation_weight),
            obstacles=options.obstacles))
        self._init_kernels(options)
        self.memory = PlanMemory(Nu, self._Bnu.shape[1])
        self._init_avoidance(options.obstacles)
        self.r_prev: Array | None = None
        self._last_reachable = False
        # the plan the next step's "predicted" schedule is built along (None: frozen)
        self._schedule_plan: Array | None = None
        #: the stage matrices of the last step (None: frozen), for diagnostics and tests
        self.schedule: StageSchedule | None = None

    @property
    def governor(self) -> GovernorQP:
        """The governor's QP, the reachable-reference problem (20)."""
        return self.qps.governor

    @property
    def mpc(self) -> MPCQP:
        """The velocity-form MPC's QP (22)."""
        return self.qps.mpc

    @property
    def recovery(self) -> RecoveryQP | None:
        """(20) when the workspace box is out of reach (None without a box; compiled on
        first use)."""
        return self.qps.recovery

    def _init_input_model(self, Ts: float, hold_model: Vehicle | None) -> None:
        """``B``'s block ``Ts M^-1`` of the vehicle (``Ts M^-1 T`` with thrusters), and of
        the hold model on the steps that take it (`_select_input_model`)."""
        thrusters = self.vehicle.thrusters
        if (thrusters is None) != (self.limits.thrust is None):
            raise ValueError("the limits' input bounds must be the vehicle's: the thrusters' "
                             "bounds (limits.thrust) exactly when it has thrusters")
        #: ``T`` (6, n) of the vehicle's thrusters, None: the input is tau
        self.allocation = None if thrusters is None else thrusters.T
        #: B's block on this step (the hold model's on the Q2 steps)
        self._Bnu = Bnu = self._input_block(Ts, self.vehicle)
        self.hold_model = hold_model
        if hold_model is not None:
            self._Bnu_of = {False: Bnu, True: self._input_block(Ts, hold_model)}

    def _input_block(self, Ts: float, model: Vehicle) -> Array:
        """``Ts M^-1`` of ``model``'s ``M`` (times ``T`` with thrusters)."""
        Bnu = Ts * model.M_inv
        return Bnu if self.allocation is None else Bnu @ self.allocation

    def _allocation_term(self, weight: float) -> AllocationTerm | None:
        """The MPC's allocation term of the vehicle's thrusters (None without)."""
        t = self.vehicle.thrusters
        if t is None:
            return None
        return AllocationTerm.of(t.T, float(np.max(self.limits.inputs.scale)), weight)

    def set_input_bounds(self, lo: Array, hi: Array) -> None:
        """The thrusters' bounds from the next step on: ``lo <= F <= hi`` (n,), N, for the
        MPC, and the governor's tightened by its margin (a known fault: a dead thruster
        is ``[0, 0]``). The decision variables keep their scale.

        Raises
        ------
        ValueError
            The vehicle has no thrusters, or the bounds have the wrong size or
            ``lo > hi``.
        """
        if self.allocation is None:
            raise ValueError("a vehicle without thrusters has no thruster bounds")
        lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
        n = self.allocation.shape[1]
        if lo.shape != (n,) or hi.shape != (n,) or not (lo <= hi).all():
            raise ValueError(f"thruster bounds must be {n} pairs with lo <= hi")
        self.limits = self.limits.with_thrust_bounds(lo, hi)
        self.gov_limits = self.limits.tightened(self.options.governor_margin)
        self.qps.set_input_bounds(self.limits, self.gov_limits)

    def _select_input_model(self, use_Q2: bool) -> None:
        """The step's input matrix: the hold model's on Algorithm 1's ``Q2`` steps."""
        if self.hold_model is not None:
            # the QPs take B with the step's model (the sparse ones as a parameter)
            self._Bnu = self._Bnu_of[bool(use_Q2)]

    def _init_kernels(self, options: VelocityMPCOptions) -> None:
        """The compiled kernels, pending until step ``kernels_after`` (loaded now when 0)."""
        #: the compiled kernels (None: the numpy prediction, `lpv_model`, `check_plan`)
        self.kernels: ControllerKernels | None = None
        self._kernels_pending = options.kernels
        self.kernels_after = int(options.kernels_after)
        self._steps = 0
        if self._kernels_pending and self.kernels_after <= 0:
            # from the first step on (numba loads their cached code at their first call,
            # in that step)
            self._load_kernels()

    def _load_kernels(self) -> None:
        """Switch the prediction, the QPs' data, the LPV model, the rollout checks and the
        solver's own arithmetic to the compiled kernels (once)."""
        from auvctl.controller.fast_kernel import kernels as compiled

        self._kernels_pending = False
        ks = compiled()
        if ks is not None and self.qps.use_kernels(ks):
            self.kernels = ks
            self.solve.use_kernels(ks)

    def clip_to_workspace(self, y: Array) -> Array:
        """``y`` with its position clipped into the workspace box (a copy)."""
        out = np.array(y, dtype=float)
        out[..., :3] = np.clip(out[..., :3], self.limits.box_lo, self.limits.box_hi)
        return out

    def horizon_references(self, k: int) -> tuple[Array, Array | None]:
        """The governor's target and (22)'s stage references at step ``k``.

        Returns
        -------
        target : (6,) array
            ``y^d(k)`` (the paper), or ``y^d(k+N)`` with preview.
        stage_refs : (N-1, 6) array or None
            With preview, ``y^d(k+j)`` clipped into the workspace, ``j = 1..N-1``.
        """
        if not self.options.preview:
            return self.reference.at_step(k), None
        refs = np.array([self.reference.at_step(k + j) for j in range(1, self.N + 1)])
        return refs[-1], self.clip_to_workspace(refs[:-1])

    def stage_schedule(self, model, x: Array, x_prev: Array) -> StageSchedule | None:
        """The ``"predicted"`` schedule along the previous plan shifted by one step, or
        None (frozen: the paper's scheduling, step 0, after a step without a plan)."""
        if self.options.scheduling != "predicted" or self._schedule_plan is None:
            return None
        plan = self._schedule_plan
        shifted = np.vstack((plan[1:], np.zeros((1, plan.shape[1]))))
        return predicted_schedule(model, x, x_prev, shifted, self.N)

    def unconstrained_reference(self, y_d: Array) -> Array | None:
        """The minimiser of (20) without the reachability constraint, or None if it has no
        closed form: ``y^d(k)`` itself, or with a workspace and a diagonal ``P``, ``y^d(k)``
        with its position clipped to the box. When it is reachable it is the answer of (20).
        """
        lim = self.limits
        if not lim.boxed or ((y_d[:3] >= lim.box_lo) & (y_d[:3] <= lim.box_hi)).all():
            return y_d
        P = self.weights.P
        if not np.array_equal(P, np.diag(np.diag(P))):
            return None
        out = y_d.copy()
        out[:3] = np.clip(y_d[:3], lim.box_lo, lim.box_hi)
        return out

    def _update_and_solve(self, qp: QP, *data, **kw) -> SolveRecord:
        """Write the step's data into ``qp`` and solve it. Data a QP cannot take (the
        condensed Hessian of a diverging state is not numerically positive definite, say)
        count as a failed solve, so the fallbacks take over; any other exception is a bug
        and raises."""
        try:
            qp.update(*data, **kw)
        except DATA_ERRORS as exc:
            return SolveRecord(status=SolveStatus.ERROR, message=f"{type(exc).__name__}: {exc}")
        return self.solve(*self.solve_args(qp))

    def solve_args(self, qp: QP) -> tuple:
        """What ``self.solve`` takes for ``qp`` (`auvctl.controller.formulation.solve_args`:
        a direct solver the condensed QP itself, any other the CVXPY problem and
        variables)."""
        return solve_args(self.solve, qp)

    def _checked(self, rec: SolveRecord, qp: QP, r: Callable[[], Array],
                 limits: ConstraintSet, data: StepData,
                 schedule: StageSchedule | None = None) -> bool:
        """Whether ``qp``'s answer may be used (`checked_answer`): OPTIMAL, or INACCURATE
        with a plan that, rolled out through the prediction model, meets ``limits`` and the
        terminal conditions (`check_plan`), re-solved once when it does not. ``r`` gives
        the terminal reference of the answer the QP holds (the governor's is its own)."""
        return checked_answer(
            self.solve, *self.solve_args(qp), rec,
            lambda: self._check_plan(*data, qp.plan(), limits, r(), schedule))

    def _model(self, x: Array):
        """Eq. (16) at ``x`` (`lpv_model`, or its compiled twin) and whether ``Ad`` is known
        to be far from singular (then `ad_message` has nothing to say; False: ask it)."""
        if self.kernels is None:
            return lpv_model(self.vehicle, x, self.Ts, Bnu=self._Bnu), False
        from auvctl.controller.fast_kernel import frozen_model

        return frozen_model(self.kernels.lpv, self.vehicle, x, self.Ts, self._Bnu)

    def _check_plan(self, model, x: Array, x_prev: Array, tau_prev: Array, plan: Array,
                    limits: ConstraintSet, r: Array | None,
                    schedule: StageSchedule | None = None) -> str:
        """`check_plan`, through the compiled rollout for the frozen model when the
        controller has it."""
        if schedule is not None or self.kernels is None:
            return check_plan(model, x, x_prev, tau_prev, plan, self.N, limits, r, schedule)
        from auvctl.controller.fast_kernel import check_frozen

        return check_frozen(self.kernels.check, model, x, x_prev, tau_prev, plan, self.N,
                            limits, r)

    def reachable_reference(self, rec: SolveRecord, data: StepData, y_d: Array,
                            schedule: StageSchedule | None = None) -> GovernorOutcome:
        """The outcome of (20), whose record is ``rec``; when the workspace is out of reach
        within the horizon ((20) infeasible), that of the recovery problem; on failure
        fall back to ``r(k-1)``, then ``y(k)``."""
        g = self.governor
        if rec.status in USABLE and self._checked(rec, g, g.reference, self.gov_limits,
                                                  data, schedule):
            rec.objective = g.objective()
            return GovernorOutcome(g.reference(), rec, g)
        if rec.status == SolveStatus.INFEASIBLE and self.recovery is not None:
            recovered = self._recover(rec, data, y_d)
            if recovered is not None:
                return recovered
        rec.fallback = Fallback.PREVIOUS_REFERENCE
        r = self.r_prev if self.r_prev is not None else data.x[:6].copy()
        return GovernorOutcome(r, rec, None)

    def _recover(self, rec: SolveRecord, data: StepData, y_d: Array) -> GovernorOutcome | None:
        """The workspace recovery after (20) proved the box out of reach: its outcome, its
        time and iterations added to the governor's record ``rec`` (None: it failed)."""
        b = self.recovery
        rb = self._update_and_solve(b, *data, y_d)
        rec.time += rb.time
        rec.iterations += max(rb.iterations, 0)
        lim = self.gov_limits
        unboxed = replace(lim, box_lo=np.full(3, -np.inf), box_hi=np.full(3, np.inf))
        if rb.status in USABLE and self._checked(rb, b, b.reference, unboxed, data):
            r = b.reference()
            out = float(np.max(np.maximum(lim.box_lo - r[:3], r[:3] - lim.box_hi)))
            rec.fallback, rec.objective = Fallback.WORKSPACE_RECOVERY, b.objective()
            rec.note(f"workspace out of reach within the horizon; recovery QP: r is "
                     f"{max(out, 0.0):.3g} m outside the box"
                     + (f" ({rb.message})" if rb.message else ""))
            return GovernorOutcome(r, rec, b)
        rec.note(f"workspace recovery failed: {rb.status.name} {rb.message}".rstrip())
        return None

    def _skip_trial(self, data: StepData, target: Array, use_Q2: bool, mpc_kw: dict,
                    schedule: StageSchedule | None) -> tuple[SolveRecord, str]:
        """(22) with ``r`` = the skip's target, and why its plan does not prove the target
        reachable (``""``: it does). Its plan is a witness that the target is reachable
        under the governor's tightened bounds only if it meets them: then the target is
        the minimiser of (20) and (20) need not be solved. The status alone proves
        nothing."""
        rec = self._update_and_solve(self.mpc, *data, target, use_Q2, **mpc_kw)
        why = rec.message or rec.status.name
        if rec.status in USABLE:
            why = self._check_plan(*data, self.mpc.plan(), self.gov_limits, target, schedule)
            if not why and self.options.obstacles is not None:
                # the governor carries the same rows: a witness keeps clear of them
                slack = self.mpc.obstacle_slack()
                if slack > OBSTACLE_WITNESS_TOL:
                    why = f"obstacle slack {slack:.2e} m"
        return rec, why

    def _solve_pair(self, data: StepData, y_d: Array, use_Q2: bool,
                    stage_refs: Array | None, schedule: StageSchedule | None) -> PairOutcome:
        """(20) for ``r`` (or its exact skip), then (22) with it; ``y_d`` is the governor's
        target (``y^d(k)``, or ``y^d(k+N)`` with preview)."""
        m = self.mpc
        mpc_kw = {} if stage_refs is None and schedule is None else {
            "stage_refs": stage_refs, "schedule": schedule}
        gov_kw = {} if schedule is None else {"schedule": schedule}
        trial = SolveRecord(status=SolveStatus.SKIPPED)
        target = self.unconstrained_reference(y_d) if self.options.skip_governor else None
        if target is not None and self._last_reachable:
            rec, why = self._skip_trial(data, target, use_Q2, mpc_kw, schedule)
            if not why:
                if rec.status == SolveStatus.INACCURATE:  # tightened bounds imply the full
                    rec.note("inaccurate answer checked and used")
                return PairOutcome(target, SolveRecord(status=SolveStatus.SKIPPED), rec, trial,
                                   None, target, True)
            trial = rec
            trial.message = f"skip trial: target not shown reachable ({why})"
        rec_g = self._update_and_solve(self.governor, *data, y_d, **gov_kw)
        gov = self.reachable_reference(rec_g, data, y_d, schedule)
        r = gov.r
        rec_m = self._update_and_solve(m, *data, r, use_Q2, **mpc_kw)
        mpc_ok = rec_m.status in USABLE and self._checked(rec_m, m, lambda: r, self.limits,
                                                          data, schedule)
        return PairOutcome(r, gov.record, rec_m, trial, gov.source, target, mpc_ok)

    def _solve_passes(self, k: int, data: StepData, y_d: Array, use_Q2: bool) -> PairOutcome:
        """(20) and (22) at step ``k``: once, or with ``"predicted"`` scheduling once per
        pass, each pass re-scheduled along the last one's plan (none after a pass whose
        plan failed its checks)."""
        y_goal, stage_refs = self.horizon_references(k) if self.options.preview else (y_d, None)
        if self.lookahead is not None:
            y_goal = self._aimed(k, data.x, y_goal)
        schedule = self.stage_schedule(data.model, data.x, data.x_prev)
        passes = int(self.options.scheduling_iterations) if schedule is not None else 1
        pair = self._solve_pair(data, y_goal, use_Q2, stage_refs, schedule)
        for _ in range(passes - 1):
            if not pair.mpc_ok:
                break
            schedule = predicted_schedule(data.model, data.x, data.x_prev, self.mpc.plan(),
                                          self.N, base=schedule)
            pair = self._solve_pair(data, y_goal, use_Q2, stage_refs, schedule)
        self.schedule = schedule
        return pair

    def _apply_plan(self, qp: QP, tau_prev: Array, rec: SolveRecord,
                    what: str = "") -> AppliedInput | None:
        """Eq. (23) with ``qp``'s plan, kept for the shifted-plan fallback; None (noted in
        ``rec``, after ``what``) when its input leaves its bounds."""
        bounds = self.limits.inputs
        plan = qp.plan()
        applied = apply_increment(tau_prev, plan[0], bounds)
        if applied is None:
            rec.note(what + _overshoot(tau_prev + plan[0], bounds, self.allocation is None))
            return None
        self.memory.store(plan)
        return AppliedInput(applied[0], applied[1], qp.predicted_dnu(), False)

    def _applied_input(self, pair: PairOutcome, tau_prev: Array) -> AppliedInput:
        """The step's input: (22)'s plan when it passed its checks, else the governor's
        (its fallback), else the shifted previous plan or ``tau(k-1)`` held (degraded);
        the choice goes into the MPC's record."""
        rec = pair.mpc
        if pair.mpc_ok:
            applied = self._apply_plan(self.mpc, tau_prev, rec)
            if applied is not None:
                rec.objective = self.mpc.objective()
                return applied
        if pair.source is not None:
            rec.fallback = Fallback.GOVERNOR_PLAN
            applied = self._apply_plan(pair.source, tau_prev, rec, "governor plan: ")
            if applied is not None:
                return applied
        tau, clipped, rec.fallback = self.memory.fallback_input(tau_prev, self.limits.inputs)
        return AppliedInput(tau, clipped, None, rec.fallback == Fallback.HOLD)

    def step(self, k: int, t: float, x: Array, x_prev: Array, tau_prev: Array) -> ControlStep:
        """One pass of Algorithm 1's loop; see the class docstring."""
        if self._kernels_pending and self._steps >= self.kernels_after:
            self._load_kernels()
        self._steps += 1
        if self.options.obstacles is not None:  # the rows linearise along the last plan
            self.options.obstacles.begin_step(t, self._schedule_plan)
        y_d = self.reference.at_step(k)
        _, use_Q2 = select_Q(y_d, self.reference.at_step(k - 1), self.weights)
        self._select_input_model(use_Q2)
        model, far_from_singular = self._model(x)
        pair = self._solve_passes(k, StepData(model, x, x_prev, tau_prev), y_d, use_Q2)
        # a heuristic for the order of the solves only (exactness comes from the witness
        # check in `_solve_pair`), so a loose tolerance that absorbs solver accuracy is
        # right here
        # (np.allclose with rtol = 0 for finite r, target, at a fraction of its cost)
        self._last_reachable = pair.target is not None and bool(
            np.max(np.abs(np.subtract(pair.r, pair.target))) <= 1e-4)
        self.r_prev = pair.r
        ad = "" if far_from_singular else ad_message(model)
        if ad:
            pair.mpc.note(ad)
        applied = self._applied_input(pair, tau_prev)
        # the next step's "predicted" schedule follows this step's plan, if it made one
        self._schedule_plan = (self.memory.plan.copy() if pair.mpc.fallback in
                               (Fallback.NONE, Fallback.GOVERNOR_PLAN) else None)
        out = ControlStep(
            tau=applied.tau,
            desired=y_d,
            reachable=np.asarray(pair.r, dtype=float),
            solves={"governor": pair.governor, "mpc": pair.mpc, "mpc_trial": pair.trial},
            dnu=applied.dnu,
            degraded=applied.degraded,
            tau_clipped=applied.clipped,
        )
        if self.allocation is not None:  # the input was F: tau = T F
            out.thrust, out.thrust_clipped = applied.tau, applied.clipped
            out.tau, out.tau_clipped = self.allocation @ applied.tau, \
                self.allocation @ applied.clipped
        if self.options.obstacles is not None:
            out.obstacles = self._obstacle_step(pair, x, y_d)
        return out

    def _init_avoidance(self, rows: ObstacleRows | None) -> None:
        """The governor's look-ahead round obstacles and the stuck monitor (None: none)."""
        self.lookahead = None if rows is None else LookAhead(
            rows.obstacles, rows.grow, horizon_steps=self.N, reach=rows.reach)
        self.stuck = None if rows is None else StuckMonitor(self.Ts)
        self._aim = np.full(3, np.nan)

    def _aimed(self, k: int, x: Array, y_goal: Array) -> Array:
        """The governor's target at step ``k`` with its position moved round an obstacle
        in the way (`LookAhead.aim`; ``y^d``'s future from the reference)."""
        rows = self.options.obstacles
        self.lookahead.obstacles = rows.obstacles  # a replaced set is followed
        lead = self.N if self.options.preview else 0  # the goal is y^d(k + lead)

        def future(j: int) -> tuple[float, Array]:
            return rows.t + (j + lead) * self.Ts, self.reference.at_step(k + lead + j)[:3]

        out = np.array(y_goal, dtype=float)
        out[:3] = self._aim = self.lookahead.aim(rows.t + lead * self.Ts, x[:3],
                                                 y_goal[:3], future)
        return out

    def _obstacle_step(self, pair: PairOutcome, x: Array, y_d: Array) -> ObstacleStep:
        """The step's `ObstacleStep`: the rows of the QP whose plan was applied, and the
        stuck monitor's verdict."""
        rows = self.options.obstacles
        qp = self.mpc if pair.mpc_ok or pair.source is None else pair.source
        active, slack = qp.qp.block_state()
        against = pressing_obstacles(rows.slots, active, slack)
        v = rotation_zyx(*x[3:6]) @ x[6:9]  # NED, m/s
        if against and all(rows.obstacles[i].shape == "cylinder" for i in against):
            v[2] = 0.0  # along a pillar's axis is no way past it
        stuck = self.stuck.update(float(np.linalg.norm(v)),
                                  float(np.linalg.norm(y_d[:3] - x[:3])), against)
        return ObstacleStep(rows.slots.copy(), active, slack, self._aim.copy(), stuck,
                            self.stuck.reason)


def _overshoot(u: Array, bounds: InputBounds, box: bool) -> str:
    """Why an input ``u(k)`` beyond its bounds is unusable (``box``: ``u`` is ``tau``)."""
    excess = float(np.max(bounds.excess(u)))
    if box:
        return f"plan unusable: tau(k) exceeds tau_max by {excess:.2e} of it"
    return f"plan unusable: F(k) exceeds the thruster bounds by {excess:.2e} of their scale"
