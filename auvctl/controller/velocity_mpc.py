"""The proposed controller: Algorithm 1 of the paper.

Each step ``k``:

1. ``Q = Q2`` if ``y^d(k) = y^d(k-1)`` (constant reference, point stabilisation), else ``Q1``;
2. solve the reachable-reference problem (20) for ``r(k)``;
3. solve the velocity-form MPC (22) with ``r(k)``;
4. apply ``tau(k) = tau(k-1) + Delta tau*(k|k)``, eq. (23).

The docking transition (eqs. (18)-(19)) is part of the reference (`auvctl.reference`).

Solver outcomes never end a run: if (22) fails (or its answer fails the checks), the
governor's plan (feasible by construction) is applied; if both fail, the previous plan
shifted by one step (Step I of the proof); when that is used up, ``tau(k-1)`` is held
and the step is marked degraded.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import TYPE_CHECKING, Any

import numpy as np

from auvctl.controller.base import (
    DATA_ERRORS,
    USABLE,
    ConstraintSet,
    ControlStep,
    Fallback,
    SolveRecord,
    SolveStatus,
    apply_increment,
)
from auvctl.controller.condensed import (
    CondensedGovernor,
    CondensedMPC,
    CondensedPrediction,
    CondensedWorkspaceRecovery,
)
from auvctl.controller.lpv import (
    StageSchedule,
    ad_message,
    check_plan,
    lpv_model,
    predicted_schedule,
)
from auvctl.kinematics import Array
from auvctl.reference import Reference
from auvctl.vehicle import Vehicle

if TYPE_CHECKING:
    from auvctl.controller.direct import DirectDAQP
    from auvctl.controller.solve import CvxpySolve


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


def checked_answer(solve: Callable[..., SolveRecord], problem: Any, variables: list,
                   rec: SolveRecord, check: Callable[[], str]) -> bool:
    """Whether a solve's answer may be used; an inaccurate one that fails its check is
    solved once more, more accurately (`RESOLVE_OPTIONS`), before it is given up.

    Parameters
    ----------
    solve : callable
        The controller's solve function (`CvxpySolve`); its ``solver`` attribute picks the
        re-solve's settings (a solver without them is not re-solved).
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
    options = RESOLVE_OPTIONS.get(getattr(solve, "solver", ""))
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
    """The last optimal plan, for the shifted-plan fallback (Step I of the proof)."""

    def __init__(self, Nu: int):
        self.plan = np.zeros((Nu, 6))
        self.shift = 0

    def store(self, plan: Array) -> None:
        self.plan = np.array(plan, dtype=float)
        self.shift = 0

    def next_shifted(self) -> Array | None:
        """``Delta tau(k|k-s)`` of the plan made ``s`` steps ago, or None when used up."""
        self.shift += 1
        if self.shift >= len(self.plan):
            return None
        return self.plan[self.shift]

    def fallback(self) -> tuple[Array, Fallback]:
        """The increment to apply when no QP gave a plan: the next one of the shifted plan,
        or zero (hold ``tau(k-1)``, the run is degraded) when the plan is used up."""
        shifted = self.next_shifted()
        if shifted is not None:
            return shifted, Fallback.SHIFTED_PLAN
        return np.zeros(6), Fallback.HOLD

    def fallback_input(self, tau_prev: Array, tau_max: Array) -> tuple[Array, Array, Fallback]:
        """`fallback` applied by eq. (23): ``(tau(k), clipped, kind)``. A ``tau(k-1)``
        beyond the bounds (given by a caller, never by a controller) is held, clipped."""
        dtau, kind = self.fallback()
        applied = apply_increment(tau_prev, dtau, tau_max)
        if applied is None:
            held = np.clip(tau_prev, -tau_max, tau_max)
            return held, held - tau_prev, Fallback.HOLD
        return applied[0], applied[1], kind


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
    solve : CvxpySolve, optional
        How each QP is solved (CLARABEL by default); tests inject faulty solvers here.
    governor_margin : float
        Fraction by which the governor tightens the input, velocity and pitch bounds, so
        that ``r(k)`` lies strictly inside what (22) can reach and (22) keeps an interior.
    formulation : {"sparse", "condensed"}
        The stage-wise CVXPY problems (`auvctl.controller.velocity_form`) or the same
        problems condensed (`auvctl.controller.condensed`).
    skip_governor : bool
        When the last target was reachable, first solve (22) with ``r`` = the minimiser of
        (20) without its reachability constraint (`unconstrained_reference`: ``y^d(k)``,
        or its projection on the workspace box). If the plan, rolled out through the
        prediction model, meets the governor's TIGHTENED bounds and the terminal conditions
        (`auvctl.controller.lpv.check_plan`), the target lies in (20)'s feasible set and
        is its minimiser: (20) is skipped and that plan is used. Otherwise the trial is
        recorded as ``mpc_trial`` and (20) and (22) are solved as usual. The skip gives
        the answer of (20) to solver accuracy, never a reference (20) would not give.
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
        numbers to rounding), when numba is available, from step `KERNELS_AFTER` on
        (``kernels_after``). False: numpy only.
    hold_model : Vehicle, optional
        ``controller.hold_mass``: on the steps where Algorithm 1 takes ``Q2`` (a constant
        reference: the docked hold) every prediction's input matrix is
        ``B = [0; Ts M_h^-1]`` with ``hold_model``'s ``M``; ``Ad``, and ``B`` on the
        other steps, keep ``vehicle``'s. The condensed QPs take ``B`` with each step's
        model; the sparse ones then carry it as a parameter. Needs frozen scheduling.
        None: the paper's controller.

    Notes
    -----
    Every usable answer is checked before it is applied: an INACCURATE one only when its
    plan meets the constraints and terminal conditions (`check_plan`, through the same
    stage matrices as the QP); the input ``tau(k-1) + Delta tau(k|k)`` only when it is
    within ``tau_max`` up to `CLIP_TOL` of it (that overshoot is clipped and reported in
    ``ControlStep.tau_clipped``). An INACCURATE answer that fails its check is solved once
    more, accurately (`checked_answer`); a plan that still fails falls back as a failed
    solve does.
    """

    #: ``mpc_trial``: the governor-skip trial of (22) when it did not prove the target
    #: reachable (then the governor and (22) are solved as usual); SKIPPED otherwise
    qp_names = ("governor", "mpc", "mpc_trial")

    def __init__(
        self,
        vehicle: Vehicle,
        reference: Reference,
        Ts: float,
        N: int,
        Nu: int,
        weights: MPCWeights,
        limits: ConstraintSet,
        solve: CvxpySolve | DirectDAQP | None = None,
        governor_margin: float = 0.01,
        formulation: str = "sparse",
        skip_governor: bool = True,
        preview: bool = False,
        scheduling: str = "frozen",
        scheduling_iterations: int = 1,
        kernels: bool = False,
        kernels_after: int = KERNELS_AFTER,
        hold_model: Vehicle | None = None,
    ):
        self.vehicle, self.reference, self.Ts = vehicle, reference, float(Ts)
        self.N, self.Nu, self.weights, self.limits = N, Nu, weights, limits
        self.horizon = N
        if solve is None:
            from auvctl.controller.solve import CvxpySolve

            solve = CvxpySolve()
        self.solve = solve
        self._Bnu = Bnu = Ts * vehicle.M_inv
        #: the vehicle whose M gives B on this step (`hold_model` on the Q2 steps)
        self._input_model = vehicle
        self.hold_model = hold_model
        if hold_model is not None:
            if scheduling != "frozen":
                raise ValueError("a hold_model needs frozen scheduling")
            self._Bnu_of = {False: Bnu, True: Ts * hold_model.M_inv}
        self.gov_limits = gov_limits = limits.tightened(governor_margin)
        self._boxed = boxed = bool(np.any(np.isfinite(limits.box_lo))
                                   or np.any(np.isfinite(limits.box_hi)))
        if scheduling not in ("frozen", "predicted"):
            raise ValueError(f"unknown scheduling {scheduling!r}")
        self.preview, self.scheduling = bool(preview), scheduling
        self.scheduling_iterations = int(scheduling_iterations)
        scheduled = scheduling == "predicted"
        if formulation == "condensed":
            # one prediction per step for both problems (scaled by the MPC's tau_max)
            pred = CondensedPrediction(N, Nu, Bnu, limits.tau_max)
            self.governor = CondensedGovernor(N, Nu, Bnu, gov_limits, weights.P, pred=pred)
            self.mpc = CondensedMPC(N, Nu, Bnu, limits, weights.Q1, weights.Q2, weights.R,
                                    pred=pred)
            recovery = CondensedWorkspaceRecovery
        elif formulation == "sparse":
            # the CVXPY problems: they load CVXPY (the condensed ones only if solved by it)
            from auvctl.controller.velocity_form import (
                ReachableReferenceProblem,
                VelocityMPCProblem,
                WorkspaceRecoveryProblem,
            )

            # with a hold_model B is a parameter, written from each step's model
            var_b = hold_model is not None
            self.governor = ReachableReferenceProblem(N, Nu, Bnu, gov_limits, weights.P,
                                                      scheduled=scheduled, variable_b=var_b)
            self.mpc = VelocityMPCProblem(N, Nu, Bnu, limits, weights.Q1, weights.Q2,
                                          weights.R, preview=preview, scheduled=scheduled,
                                          variable_b=var_b)
            recovery = partial(WorkspaceRecoveryProblem, variable_b=var_b)
        else:
            raise ValueError(f"unknown formulation {formulation!r}")
        # (20) when the box is out of reach; compiled on its first use only
        self.recovery = recovery(N, Nu, Bnu, gov_limits, weights.P) if boxed else None
        self.formulation = formulation
        #: the compiled frozen-model rollout check (None: `check_plan` in numpy)
        self._rollout_kernel = None
        #: the compiled LPV model (None: `lpv_model` in numpy)
        self._lpv_kernel = None
        self._kernels_pending = kernels and formulation == "condensed"
        self.kernels_after = int(kernels_after)
        self._steps = 0
        if self._kernels_pending and self.kernels_after <= 0:
            # from the first step on (numba loads their cached code at their first call,
            # in that step)
            self._load_kernels()
        self.memory = PlanMemory(Nu)
        self.r_prev: Array | None = None
        self.skip_governor = skip_governor
        self._last_reachable = False
        # the plan the next step's "predicted" schedule is built along (None: frozen)
        self._schedule_plan: Array | None = None
        #: the stage matrices of the last step (None: frozen), for diagnostics and tests
        self.schedule: StageSchedule | None = None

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
        if not self.preview:
            return self.reference.at_step(k), None
        refs = np.array([self.reference.at_step(k + j) for j in range(1, self.N + 1)])
        return refs[-1], self.clip_to_workspace(refs[:-1])

    def stage_schedule(self, model, x: Array, x_prev: Array) -> StageSchedule | None:
        """The ``"predicted"`` schedule along the previous plan shifted by one step, or
        None (frozen: the paper's scheduling, step 0, after a step without a plan)."""
        if self.scheduling != "predicted" or self._schedule_plan is None:
            return None
        plan = self._schedule_plan
        shifted = np.vstack((plan[1:], np.zeros((1, 6))))
        return predicted_schedule(model, x, x_prev, shifted, self.N)

    def unconstrained_reference(self, y_d: Array) -> Array | None:
        """The minimiser of (20) without the reachability constraint, or None if it has no
        closed form: ``y^d(k)`` itself, or with a workspace and a diagonal ``P``, ``y^d(k)``
        with its position clipped to the box. When it is reachable it is the answer of (20).
        """
        lim = self.limits
        if not self._boxed or ((y_d[:3] >= lim.box_lo) & (y_d[:3] <= lim.box_hi)).all():
            return y_d
        P = self.weights.P
        if not np.array_equal(P, np.diag(np.diag(P))):
            return None
        out = y_d.copy()
        out[:3] = np.clip(y_d[:3], lim.box_lo, lim.box_hi)
        return out

    def _update_and_solve(self, qp, *data, **kw) -> SolveRecord:
        """Write the step's data into ``qp`` and solve it. Data a QP cannot take (the
        condensed Hessian of a diverging state is not numerically positive definite, say)
        count as a failed solve, so the fallbacks take over; any other exception is a bug
        and raises."""
        try:
            qp.update(*data, **kw)
        except DATA_ERRORS as exc:
            return SolveRecord(status=SolveStatus.ERROR, message=f"{type(exc).__name__}: {exc}")
        return self.solve(*self.solve_args(qp))

    def solve_args(self, qp) -> tuple:
        """What ``self.solve`` takes for ``qp``: a direct solver the condensed QP itself (its
        CVXPY problem is then never built), any other the CVXPY problem and variables."""
        dense = getattr(qp, "qp", None)
        if dense is not None and getattr(self.solve, "takes_dense_qp", False):
            return dense, None
        return qp.problem, qp.variables

    def _checked(self, rec: SolveRecord, qp, r: Callable[[], Array], limits: ConstraintSet,
                 data: tuple, schedule: StageSchedule | None = None) -> bool:
        """Whether ``qp``'s answer may be used (`checked_answer`): OPTIMAL, or INACCURATE
        with a plan that, rolled out through the prediction model, meets ``limits`` and the
        terminal conditions (`check_plan`), re-solved once when it does not. ``r`` gives
        the terminal reference of the answer the QP holds (the governor's is its own)."""
        model, x, x_prev, tau_prev = data
        return checked_answer(
            self.solve, *self.solve_args(qp), rec,
            lambda: self._check_plan(model, x, x_prev, tau_prev, qp.plan(), limits, r(),
                                     schedule))

    def _load_kernels(self) -> None:
        """Switch the prediction and the rollout checks to the compiled kernels (once)."""
        from auvctl.controller.fast_kernel import kernels as compiled

        self._kernels_pending = False
        ks = compiled()
        if ks is not None:
            predict, _, self._rollout_kernel, mpc_data, gov_data, self._lpv_kernel = ks[:6]
            self.mpc.pred.kernel = predict
            self.mpc.kernel, self.governor.kernel = mpc_data, gov_data
            if hasattr(self.solve, "use_kernels"):  # DirectDAQP
                self.solve.use_kernels(*ks[6:8])

    def _model(self, x: Array):
        """Eq. (16) at ``x`` (`lpv_model`, or its compiled twin) and whether ``Ad`` is known
        to be far from singular (then `ad_message` has nothing to say; False: ask it)."""
        if self._lpv_kernel is None:
            return lpv_model(self.vehicle, x, self.Ts, self._input_model), False
        from auvctl.controller.fast_kernel import frozen_model

        return frozen_model(self._lpv_kernel, self.vehicle, x, self.Ts, self._Bnu)

    def _check_plan(self, model, x: Array, x_prev: Array, tau_prev: Array, plan: Array,
                    limits: ConstraintSet, r: Array | None,
                    schedule: StageSchedule | None = None) -> str:
        """`check_plan`, through the compiled rollout for the frozen model when the
        controller has it."""
        if schedule is not None or self._rollout_kernel is None:
            return check_plan(model, x, x_prev, tau_prev, plan, self.N, limits, r, schedule)
        from auvctl.controller.fast_kernel import check_frozen

        return check_frozen(self._rollout_kernel, model, x, x_prev, tau_prev, plan, self.N,
                            limits, r)

    def reachable_reference(self, rec: SolveRecord, x: Array, data: tuple, y_d: Array,
                            schedule: StageSchedule | None = None
                            ) -> tuple[Array, SolveRecord, object | None]:
        """The outcome of (20); when the workspace is out of reach within the horizon
        ((20) infeasible), that of the recovery problem; on failure fall back to
        ``r(k-1)``, then ``y(k)``.

        Returns
        -------
        r : (6,) array
        rec : SolveRecord
            The governor's record (the recovery's time and iterations added to it).
        source : QP or None
            The problem whose plan is the MPC's fallback (None: no plan).
        """
        g = self.governor
        if rec.status in USABLE and self._checked(rec, g, g.reference, self.gov_limits,
                                                  data, schedule):
            rec.objective = g.objective()
            return g.reference(), rec, g
        if rec.status == SolveStatus.INFEASIBLE and self.recovery is not None:
            b = self.recovery
            rb = self._update_and_solve(b, *data, y_d)
            rec.time += rb.time
            rec.iterations += max(rb.iterations, 0)
            lim = self.gov_limits
            unboxed = ConstraintSet(lim.tau_max, lim.velocity_max, lim.theta_max,
                                    np.full(3, -np.inf), np.full(3, np.inf))
            if rb.status in USABLE and self._checked(rb, b, b.reference, unboxed, data):
                r = b.reference()
                out = float(np.max(np.maximum(lim.box_lo - r[:3], r[:3] - lim.box_hi)))
                rec.fallback, rec.objective = Fallback.WORKSPACE_RECOVERY, b.objective()
                rec.note(f"workspace out of reach within the horizon; recovery QP: r is "
                         f"{max(out, 0.0):.3g} m outside the box"
                         + (f" ({rb.message})" if rb.message else ""))
                return r, rec, b
            rec.note(f"workspace recovery failed: {rb.status.name} {rb.message}".rstrip())
        rec.fallback = Fallback.PREVIOUS_REFERENCE
        r = self.r_prev if self.r_prev is not None else x[:6].copy()
        return r, rec, None

    def _solve_pair(self, model, x: Array, x_prev: Array, tau_prev: Array, y_d: Array,
                    use_Q2: bool, stage_refs: Array | None, schedule: StageSchedule | None):
        """(20) for ``r`` (or its exact skip), then (22) with it; ``y_d`` is the governor's
        target (``y^d(k)``, or ``y^d(k+N)`` with preview).

        Returns
        -------
        r, rec_g, rec_m, source, target, trial, mpc_ok
            The reference, the governor's and the MPC's records, the QP whose plan is the
            MPC's fallback (None: none), the skip's target, the skip trial's record and
            whether (22)'s answer passed its checks.
        """
        m = self.mpc
        data = (model, x, x_prev, tau_prev)
        mpc_kw = {} if stage_refs is None and schedule is None else {
            "stage_refs": stage_refs, "schedule": schedule}
        gov_kw = {} if schedule is None else {"schedule": schedule}
        rec_m, mpc_ok, source = None, False, None
        trial = SolveRecord(status=SolveStatus.SKIPPED)
        target = self.unconstrained_reference(y_d) if self.skip_governor else None
        if target is not None and self._last_reachable:
            # (22) with r = target. Its plan is a witness that the target is reachable under
            # the governor's tightened bounds only if it meets them: then the target is the
            # minimiser of (20) and (20) need not be solved. The status alone proves nothing.
            rec = self._update_and_solve(m, *data, target, use_Q2, **mpc_kw)
            why = rec.message or rec.status.name
            if rec.status in USABLE:
                why = self._check_plan(*data, m.plan(), self.gov_limits, target, schedule)
            if not why:
                r, rec_m, rec_g = target, rec, SolveRecord(status=SolveStatus.SKIPPED)
                mpc_ok = True
                if rec.status == SolveStatus.INACCURATE:  # tightened bounds imply the full
                    rec.note("inaccurate answer checked and used")
            else:
                trial = rec
                trial.message = f"skip trial: target not shown reachable ({why})"
        if rec_m is None:
            rec_g = self._update_and_solve(self.governor, *data, y_d, **gov_kw)
            r, rec_g, source = self.reachable_reference(rec_g, x, data, y_d, schedule)
            rec_m = self._update_and_solve(m, *data, r, use_Q2, **mpc_kw)
            mpc_ok = rec_m.status in USABLE and self._checked(rec_m, m, lambda: r,
                                                              self.limits, data, schedule)
        return r, rec_g, rec_m, source, target, trial, mpc_ok

    def step(self, k: int, t: float, x: Array, x_prev: Array, tau_prev: Array) -> ControlStep:
        """One pass of Algorithm 1's loop; see the class docstring."""
        if self._kernels_pending and self._steps >= self.kernels_after:
            self._load_kernels()
        self._steps += 1
        y_d = self.reference.at_step(k)
        _, use_Q2 = select_Q(y_d, self.reference.at_step(k - 1), self.weights)
        if self.hold_model is not None:
            # the QPs take B with the step's model (the sparse ones as a parameter)
            self._input_model = self.hold_model if use_Q2 else self.vehicle
            self._Bnu = self._Bnu_of[bool(use_Q2)]
        model, far_from_singular = self._model(x)
        y_goal, stage_refs = self.horizon_references(k) if self.preview else (y_d, None)
        schedule = self.stage_schedule(model, x, x_prev)
        passes = self.scheduling_iterations if schedule is not None else 1
        m = self.mpc
        mpc_ok = None
        for _ in range(passes):
            if mpc_ok is not None:
                if not mpc_ok:
                    break
                schedule = predicted_schedule(model, x, x_prev, m.plan(),
                                              self.N, base=schedule)
            r, rec_g, rec_m, source, target, trial, mpc_ok = self._solve_pair(
                model, x, x_prev, tau_prev, y_goal, use_Q2, stage_refs, schedule)
        self.schedule = schedule
        # a heuristic for the order of the solves only (exactness comes from the witness
        # check in `_solve_pair`), so a loose tolerance that absorbs solver accuracy is
        # right here
        # (np.allclose with rtol = 0 for finite r, target, at a fraction of its cost)
        self._last_reachable = target is not None and bool(
            np.max(np.abs(np.subtract(r, target))) <= 1e-4)
        self.r_prev = r
        ad = "" if far_from_singular else ad_message(model)
        if ad:
            rec_m.note(ad)
        tmax = self.limits.tau_max
        applied = None
        dnu = None
        if mpc_ok:
            plan = m.plan()
            applied = apply_increment(tau_prev, plan[0], tmax)  # eq. (23)
            if applied is None:
                rec_m.note(_overshoot(tau_prev + plan[0], tmax))
            else:
                rec_m.objective = m.objective()
                self.memory.store(plan)
                dnu = m.predicted_dnu()
        if applied is None and source is not None:
            rec_m.fallback = Fallback.GOVERNOR_PLAN
            governor_plan = source.plan()
            applied = apply_increment(tau_prev, governor_plan[0], tmax)
            if applied is None:
                rec_m.note("governor plan: " + _overshoot(tau_prev + governor_plan[0], tmax))
            else:
                self.memory.store(governor_plan)
                dnu = source.predicted_dnu()
        degraded = False
        if applied is None:
            tau, clipped, rec_m.fallback = self.memory.fallback_input(tau_prev, tmax)
            degraded = rec_m.fallback == Fallback.HOLD
        else:
            tau, clipped = applied
        # the next step's "predicted" schedule follows this step's plan, if it made one
        self._schedule_plan = (self.memory.plan.copy() if rec_m.fallback in
                               (Fallback.NONE, Fallback.GOVERNOR_PLAN) else None)
        return ControlStep(
            tau=tau,
            desired=y_d,
            reachable=np.asarray(r, dtype=float),
            solves={"governor": rec_g, "mpc": rec_m, "mpc_trial": trial},
            dnu=dnu,
            degraded=degraded,
            tau_clipped=clipped,
        )


def _overshoot(tau: Array, tau_max: Array) -> str:
    excess = float(np.max((np.abs(tau) - tau_max) / tau_max))
    return f"plan unusable: tau(k) exceeds tau_max by {excess:.2e} of it"
