"""The accurate re-solve of a rejected "almost solved" answer (docs/qps.md#checks).

Two steps of Case 1 (current and waves on, seed 0), captured from full runs at the step
where Clarabel, with the speed settings, answered "almost solved" with a plan that fails
the plan check: the baseline (matched weights) at t = 177.8 s, whose plan leaves a
velocity bound by 4.8e-5 of it, and the proposed controller's governor at t = 271.7 s, whose
plan ends with Delta nu(k+N|k) = 1.6e-5 m/s. Each is checked twice: the first answer fails
an independent numpy rollout, the re-solved one (the step the controller takes) passes it
and is used, with no fallback.
"""

from __future__ import annotations

import numpy as np
import pytest

from auvctl.controller import velocity_mpc
from auvctl.controller.base import Fallback, SolveStatus
from auvctl.controller.lpv import lpv_model
from auvctl.controller.solve import DEFAULT_OPTIONS, CvxpySolve
from auvctl.controller.velocity_mpc import select_Q
from auvctl.run import build_run
from auvctl.scenario import load_scenario

BOUND_TOL = 1e-6  # fraction of each bound (the check's tolerance, docs/qps.md#checks)
TERMINAL_TOL, TERMINAL_DNU_TOL = 1e-5, 1e-5  # m (rad), m/s (rad/s)

# the baseline, case1_spiral --set controller.type=baseline, seed 0, step 1778 (t = 177.8 s)
BASELINE_STEP = dict(
    k=1778,
    x=[-8.566202589340048, 5.363214932858187, -86.67634877709308, 0.02139233786697419,
       -0.16206481699831962, 0.5367823478017323, 0.17702431181367026, -0.053927759249789604,
       -0.47982477124723033, -0.22522219551202263, -0.004842303797745717,
       -0.07545550374707405],
    x_prev=[-8.59046699670783, 5.354220556438742, -86.63170058190828, 0.040451658237102533,
            -0.16181629612773613, 0.5452702696350442, 0.18094387937253192,
            -0.0745323054082677, -0.4799743159838115, -0.18373655606064002,
            -0.005398178527869744, -0.09618759364076236],
    tau_prev=[2.0052220846061704, -22.40777807213158, -102.25122702585888,
              -2.4803946736612548, 81.56596937546229, -3.2775436273275593],
)
# the proposed controller, case1_spiral, seed 0, step 2717 (t = 271.7 s); the last step's
# reference was reachable, so the governor-skip trial runs first (and fails)
GOVERNOR_STEP = dict(
    k=2717,
    x=[9.705154480822626, -2.5469685179731854, -135.03060783446247, 0.0011473111280308223,
       0.21655059224375214, 0.2953193577593343, -0.04394943093993981, -0.261912335620644,
       -0.500253890518648, 0.0019699476696037254, -0.021514515100308086,
       0.0027503635956060923],
    x_prev=[9.71189831269757, -2.517607155998427, -134.98267525105175, 0.0006514370386165316,
            0.21871391276729488, 0.2950070119141033, -0.04187379393898849,
            -0.2616685137342143, -0.5001397835328164, 0.006051997276955436,
            -0.021670909296069022, 0.0032640659367794518],
    tau_prev=[-10.869269806160279, -67.29506897849663, -185.20805321944698,
              0.010273414183909091, 50.901166883194975, 15.152466995204554],
)


def controller(*overrides: str):
    """The scenario's controller after the run's step 0. CVXPY sets Clarabel up on the first
    solve and afterwards only updates its data, so a later step's answer depends on step 0
    too (without it, the captured baseline step is solved optimally at once)."""
    loaded = load_scenario("case1_spiral", ["simulation.seed=0", *overrides])
    ctrl = build_run(loaded).controller
    s = loaded.scenario
    x0 = np.r_[s.initial.eta, s.initial.nu]
    out = ctrl.step(0, 0.0, x0, x0, np.zeros(6))
    assert all(rec.fallback == Fallback.NONE for rec in out.solves.values())
    return ctrl


def arrays(step: dict) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    return step["k"], np.array(step["x"]), np.array(step["x_prev"]), np.array(step["tau_prev"])


def positional_velocity_excess(model, x, plan, N, v_max) -> float:
    """Largest ``|u|, |v|, |w|`` of the baseline's positional prediction, as a fraction of
    its bound beyond it: ``x(k+j+1) = A x(k+j) + B tau(k+j)``, the last input held."""
    xj, worst = np.array(x), -np.inf
    for j in range(N):
        xj = model.A @ xj + model.B @ plan[min(j, len(plan) - 1)]
        worst = max(worst, float(np.max((np.abs(xj[6:9]) - v_max) / v_max)))
    return worst


def velocity_form_end(model, x, x_prev, tau_prev, plan, N):
    """Velocity-form prediction (17): ``x(k+N|k)``, ``Delta x(k+N|k)`` and the largest
    input and velocity over the horizon (``|tau|`` and ``|u|, |v|, |w|`` per axis)."""
    dx, xj, tau = np.array(x) - x_prev, np.array(x), np.array(tau_prev)
    tau_abs, vel_abs = np.zeros(6), np.zeros(3)
    for j in range(N):
        du = plan[j] if j < len(plan) else np.zeros(6)
        tau = tau + du
        dx = model.A @ dx + model.B @ du
        xj = xj + dx
        tau_abs, vel_abs = np.maximum(tau_abs, np.abs(tau)), np.maximum(vel_abs, np.abs(xj[6:9]))
    return xj, dx, tau_abs, vel_abs


def test_baseline_rejected_answer_is_re_solved_and_used():
    ctrl = controller("controller.type=baseline")
    k, x, x_prev, tau_prev = arrays(BASELINE_STEP)
    v_max = ctrl.limits.velocity_max
    model = lpv_model(ctrl.vehicle, x, ctrl.Ts)
    y_d = ctrl.reference.at_step(k)
    Q, _ = select_Q(y_d, ctrl.reference.at_step(k - 1), ctrl.weights)
    # the first answer, with the speed settings: "almost solved", beyond a velocity bound
    ctrl.mpc.update(model, x, tau_prev, y_d, Q)
    first = ctrl.solve(ctrl.mpc.problem, ctrl.mpc.variables)
    assert first.status == SolveStatus.INACCURATE
    assert positional_velocity_excess(model, x, ctrl.mpc.tau.value, ctrl.N, v_max) > 1e-5
    # the controller's step: rejected, re-solved, and the re-solved plan used
    solve, calls = ctrl.solve, []

    def counted(*args, **kwargs):
        r = solve(*args, **kwargs)
        calls.append((r.time, r.iterations))  # as returned, before the record is amended
        return r

    counted.solver = solve.solver
    ctrl.solve = counted
    out = ctrl.step(k, k * ctrl.Ts, x, x_prev, tau_prev)
    rec = out.solves["mpc"]
    assert rec.fallback == Fallback.NONE and rec.status == SolveStatus.OPTIMAL, rec
    assert "inaccurate answer rejected: |u, v, w| exceeds" in rec.message, rec.message
    assert rec.message.endswith("re-solved with iterative refinement: optimal"), rec.message
    plan = np.asarray(ctrl.mpc.tau.value)
    assert positional_velocity_excess(model, x, plan, ctrl.N, v_max) <= BOUND_TOL
    np.testing.assert_array_equal(out.tau, plan[0])  # this plan's input is applied
    # both solves of the step are counted: their times and iterations added up
    assert len(calls) == 2
    assert rec.time == calls[0][0] + calls[1][0]
    assert rec.iterations == calls[0][1] + calls[1][1] > first.iterations


def test_baseline_without_the_re_solve_falls_back_on_that_step(monkeypatch):
    """The same step with no re-solve settings for Clarabel: the shifted-plan fallback of
    today (so the re-solve is what rescues the step)."""
    monkeypatch.setattr(velocity_mpc, "RESOLVE_OPTIONS", {})
    ctrl = controller("controller.type=baseline")
    k, x, x_prev, tau_prev = arrays(BASELINE_STEP)
    rec = ctrl.step(k, k * ctrl.Ts, x, x_prev, tau_prev).solves["mpc"]
    assert rec.fallback == Fallback.SHIFTED_PLAN and rec.status == SolveStatus.INACCURATE
    assert "re-solved" not in rec.message


def test_governor_rejected_answer_is_re_solved_and_used():
    ctrl = controller()
    k, x, x_prev, tau_prev = arrays(GOVERNOR_STEP)
    ctrl._last_reachable = True  # as in the run: the skip trial comes first
    g, N, lim = ctrl.governor, ctrl.N, ctrl.gov_limits
    model = lpv_model(ctrl.vehicle, x, ctrl.Ts)
    y_d = ctrl.reference.at_step(k)

    def terminal_misses():
        xN, dxN, tau_abs, vel_abs = velocity_form_end(model, x, x_prev, tau_prev, g.plan(), N)
        assert np.all(tau_abs <= lim.tau_max * (1 + BOUND_TOL))
        assert np.all(vel_abs <= lim.velocity_max * (1 + BOUND_TOL))
        return (float(np.max(np.abs(xN[:6] - g.reference()))),
                float(np.max(np.abs(dxN[6:]))))

    # the first answer, with the speed settings: "almost solved", Delta nu(k+N|k) != 0
    g.update(model, x, x_prev, tau_prev, y_d)
    first = ctrl.solve(g.problem, g.variables)
    assert first.status == SolveStatus.INACCURATE
    assert terminal_misses()[1] > TERMINAL_DNU_TOL
    out = ctrl.step(k, k * ctrl.Ts, x, x_prev, tau_prev)
    rec = out.solves["governor"]
    assert rec.fallback == Fallback.NONE and rec.status == SolveStatus.OPTIMAL, rec
    assert "inaccurate answer rejected: Delta nu(k+N|k)" in rec.message, rec.message
    assert rec.message.endswith("re-solved with iterative refinement: optimal"), rec.message
    miss_y, miss_dnu = terminal_misses()
    assert miss_y <= TERMINAL_TOL and miss_dnu <= TERMINAL_DNU_TOL
    np.testing.assert_allclose(out.reachable, g.reference(), rtol=0, atol=0)
    assert out.solves["mpc"].fallback == Fallback.NONE


def test_re_solve_settings_do_not_outlive_the_re_solve():
    """The re-solve's settings apply to the re-solve only: after a rescued step, the
    Clarabel instance of the normal path still has the fast settings of DEFAULT_OPTIONS."""
    ctrl = controller("controller.type=baseline")
    k, x, x_prev, tau_prev = arrays(BASELINE_STEP)
    out = ctrl.step(k, k * ctrl.Ts, x, x_prev, tau_prev)
    assert "re-solved" in out.solves["mpc"].message
    settings = ctrl.mpc.problem._solver_cache["CLARABEL"].get_settings()
    assert settings.iterative_refinement_enable is False
    assert settings.max_step_fraction == pytest.approx(0.999, rel=0, abs=0)


def test_call_options_are_merged_over_the_instance_options_for_that_call():
    import cvxpy as cp

    x = cp.Variable(2)
    problem = cp.Problem(cp.Minimize(cp.sum_squares(x - 1.0)), [x <= 0.5])
    solve = CvxpySolve()
    first = solve(problem, [x])
    assert first.status == SolveStatus.OPTIMAL and first.iterations > 1
    # one iteration cannot solve it: the call's option was applied...
    capped = solve(problem, [x], options={"max_iter": 1})
    assert capped.status != SolveStatus.OPTIMAL and capped.iterations <= 1
    # ... to that call only: the next one solves as the first, with the instance's options
    again = solve(problem, [x])
    assert again.status == SolveStatus.OPTIMAL and again.iterations == first.iterations
    assert np.allclose(x.value, [0.5, 0.5], atol=1e-7)
    settings = problem._solver_cache["CLARABEL"].get_settings()
    assert settings.iterative_refinement_enable is False and settings.max_iter > 1
    assert solve.options == DEFAULT_OPTIONS["CLARABEL"]


def test_an_answer_cut_off_at_the_iteration_limit_is_checked_then_re_solved(monkeypatch):
    """Clarabel stopped by its iteration limit keeps its last iterate: reported INACCURATE
    ("solver status user_limit"), so the plan check decides, and a failing one is solved
    once more. The QP: the point nearest c = (2, -3, 0.5) in the box |x_i| <= 1, whose
    answer is the clipped c = (1, -1, 0.5) by hand."""
    import cvxpy as cp

    from auvctl.controller.velocity_mpc import checked_answer

    x = cp.Variable(3)
    c = np.array([2.0, -3.0, 0.5])
    problem = cp.Problem(cp.Minimize(cp.sum_squares(x - c)), [x <= 1, x >= -1])
    solve = CvxpySolve(options={"max_iter": 2})
    rec = solve(problem, [x])
    assert rec.status == SolveStatus.INACCURATE and "user_limit" in rec.message, rec
    assert np.all(np.isfinite(x.value))
    assert np.max(np.abs(x.value - [1.0, -1.0, 0.5])) > 1e-3  # two iterations: not there
    # a check that passes: the iterate is used as it is
    assert checked_answer(solve, problem, [x], rec, lambda: "")
    assert "inaccurate answer checked and used" in rec.message
    # a check that fails: solved once more (here with room to converge), then checked again
    monkeypatch.setattr(velocity_mpc, "RESOLVE_OPTIONS",
                        {"CLARABEL": {**velocity_mpc.RESOLVE_OPTIONS["CLARABEL"],
                                      "max_iter": 50}})
    rec = solve(problem, [x])

    def near_the_answer() -> str:
        miss = float(np.max(np.abs(x.value - [1.0, -1.0, 0.5])))
        return "" if miss <= 1e-6 else f"{miss:.1e} from the answer"

    assert checked_answer(solve, problem, [x], rec, near_the_answer)
    assert rec.status == SolveStatus.OPTIMAL
    assert "inaccurate answer rejected" in rec.message
    assert rec.message.endswith("re-solved with iterative refinement: optimal"), rec.message
    np.testing.assert_allclose(x.value, [1.0, -1.0, 0.5], atol=1e-6)
