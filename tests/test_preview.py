"""Reference preview (``controller.preview``) and predicted scheduling
(``controller.scheduling``): the QPs at logged closed-loop states against a numpy rollout,
the preview cost against its definition, the paper's formulation unchanged, and the
recursive feasibility of the shifted plan (the paper's proof, Step I).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from auvctl.controller.base import ConstraintSet, SolveStatus
from auvctl.controller.condensed import CondensedGovernor, CondensedMPC
from auvctl.controller.direct import DirectDAQP
from auvctl.controller.lpv import (
    TERMINAL_TOL,
    StageSchedule,
    lpv_model,
    predicted_schedule,
)
from auvctl.controller.solve import CvxpySolve
from auvctl.controller.velocity_form import (
    ReachableReferenceProblem,
    VelocityMPCProblem,
)
from auvctl.controller.velocity_mpc import MPCWeights, VelocityFormMPC, VelocityMPCOptions
from auvctl.reference import Docking, Reference, Spiral
from auvctl.run import run_scenario
from auvctl.scenario import load_scenario

TS, N, NU = 0.1, 20, 8
TAU_MAX = np.array([600.0, 600.0, 600.0, 300.0, 300.0, 300.0])
V_MAX = np.array([1.5, 1.0, 0.5])
THETA_MAX = 1.0
Q1 = np.diag([2000.0, 2000.0, 2000.0, 1000.0, 1000.0, 1000.0])
Q2 = 1000.0 * np.eye(6)
R = 0.05 * np.eye(6)
MARGIN = 0.01
MODES = [(f, p, s) for f in ("sparse", "condensed") for p in (False, True)
         for s in ("frozen", "predicted")]


def limits() -> ConstraintSet:
    return ConstraintSet(TAU_MAX, V_MAX, THETA_MAX, np.full(3, -np.inf), np.full(3, np.inf))


def case1_reference() -> Reference:
    spiral = Spiral(10.0, 0.03, -0.5, 350.0, attitude=(0.0, 0.0, np.pi / 6))
    dock = Docking(np.array([-9.0, -12.0, -175.0, 0.0, 0.0, np.pi / 6]), 0.15)
    return Reference(spiral, TS, dock)


def solve(qp) -> float:
    """Solve as the controller does: Clarabel with the project's settings, and the
    condensed problems by DAQP directly (the fast path, ``interface = "direct"``).

    Returns how closely the answer meets the terminal equalities: 1e-6 for an optimal
    one; for an "almost solved" one (Clarabel stops at its reduced tolerances) the
    controller's own acceptance check of such a plan, `TERMINAL_TOL` (its miss was
    1.2e-6 rad once, on an AMD EPYC's BLAS rounding)."""
    direct = qp.dense is not None
    rec = DirectDAQP()(qp.dense) if direct else CvxpySolve()(qp.problem, qp.variables)
    assert rec.status in (SolveStatus.OPTIMAL, SolveStatus.INACCURATE), rec
    return 1e-6 if rec.status == SolveStatus.OPTIMAL else TERMINAL_TOL


def rollout(models, x, x_prev, tau_prev, plan):
    """The velocity-form prediction with one (A_j, B) per stage, written out from (17):
    Delta x_{j+1} = A_j Delta x_j + B Delta tau_j, x_{j+1} = x_j + Delta x_{j+1}."""
    dx, xj, tau = x - x_prev, x.copy(), tau_prev.copy()
    xs, dxs, taus = [], [], []
    for j, m in enumerate(models):
        du = plan[j] if j < len(plan) else np.zeros(6)
        tau = tau + du
        dx = m.A @ dx + m.B @ du
        xj = xj + dx
        xs.append(xj)
        dxs.append(dx)
        taus.append(tau)
    return np.array(xs), np.array(dxs), np.array(taus)


@pytest.fixture(scope="module")
def logged():
    """Logged states of a short closed-loop Case 1 run with preview (the spiral's
    start-up: the governor is active, the reference moves)."""
    res = run_scenario(load_scenario("case1_spiral", ["simulation.duration=4",
                                                      "controller.preview=true"]))
    rows = [5, 15, 30]
    return [(np.r_[res.eta[k], res.nu[k]], np.r_[res.eta[k - 1], res.nu[k - 1]],
             res.tau[k - 1], k) for k in rows]


def build(vehicle, formulation: str, preview: bool, scheduled: bool):
    Bnu = TS * vehicle.M_inv
    lim = limits()
    if formulation == "sparse":
        gov = ReachableReferenceProblem(N, NU, Bnu, lim.tightened(MARGIN), np.eye(6),
                                        scheduled=scheduled)
        mpc = VelocityMPCProblem(N, NU, Bnu, lim, Q1, Q2, R, preview=preview,
                                 scheduled=scheduled)
    else:
        gov = CondensedGovernor(N, NU, Bnu, lim.tightened(MARGIN), np.eye(6))
        mpc = CondensedMPC(N, NU, Bnu, lim, Q1, Q2, R)
    return gov, mpc


def test_preview_and_scheduled_problems_are_dpp(vehicle):
    for formulation in ("sparse", "condensed"):
        gov, mpc = build(vehicle, formulation, True, True)
        assert gov.problem.is_dpp() and mpc.problem.is_dpp()


@pytest.mark.parametrize(("formulation", "preview", "scheduling"), MODES)
def test_qps_at_logged_states_meet_terminal_conditions_and_bounds(vehicle, logged,
                                                                  formulation, preview,
                                                                  scheduling):
    """Every mode: the governor's and the MPC's plans, rolled out in numpy through the
    same stage matrices, meet y(k+N|k) = r, Delta nu(k+N|k) = 0 and every bound, and the
    MPC's objective is the stage cost against the references it was given."""
    gov, mpc = build(vehicle, formulation, preview, scheduling == "predicted")
    ref = case1_reference()
    for x, x_prev, tau_prev, k in logged:
        model = lpv_model(vehicle, x, TS)
        schedule = None
        if scheduling == "predicted":
            # schedule along a plausible plan: the frozen governor's plan at this state
            g0, _ = build(vehicle, "sparse", False, False)
            g0.update(model, x, x_prev, tau_prev, ref.at_step(k + N))
            solve(g0)
            schedule = predicted_schedule(model, x, x_prev, g0.plan(), N)
            assert any(not np.allclose(m.TsJ2, model.TsJ2) for m in schedule.models)
        models = (schedule or StageSchedule.frozen(model, N)).models
        target = ref.at_step(k + N) if preview else ref.at_step(k)
        refs = np.array([ref.at_step(k + j) for j in range(1, N)]) if preview else None
        gov.update(model, x, x_prev, tau_prev, target, schedule=schedule)
        tol_gov = solve(gov)
        r = gov.reference()
        mpc.update(model, x, x_prev, tau_prev, r, False, stage_refs=refs, schedule=schedule)
        tol_mpc = solve(mpc)
        for plan, f, tol in ((gov.plan(), 1.0 - MARGIN, tol_gov), (mpc.plan(), 1.0, tol_mpc)):
            xs, dxs, taus = rollout(models, x, x_prev, tau_prev, plan)
            np.testing.assert_allclose(xs[-1, :6], r, atol=tol)  # y(k+N|k) = r
            np.testing.assert_allclose(dxs[-1, 6:], 0.0, atol=tol)  # Delta nu(k+N|k) = 0
            assert np.all(np.abs(taus) <= f * TAU_MAX + 1e-5)
            assert np.all(np.abs(xs[:, 6:9]) <= f * V_MAX + 1e-6)
            assert np.all(np.abs(xs[:, 4]) <= f * THETA_MAX + 1e-6)
        # (21) against what each stage was asked to track
        xs, _, _ = rollout(models, x, x_prev, tau_prev, mpc.plan())
        goal = refs if preview else np.tile(r, (N - 1, 1))
        e = xs[:-1, :6] - goal
        cost = np.einsum("ja,ab,jb->", e, Q1, e) + np.einsum("ja,ab,jb->", mpc.plan(), R,
                                                             mpc.plan())
        assert mpc.objective() == pytest.approx(cost, rel=1e-5, abs=1e-6)


def test_preview_on_a_constant_reference_is_the_papers_mpc(vehicle, logged):
    """When y^d(k+j) = y^d(k) over the horizon (docked), the preview cost is (21) and
    both problems give the same plan."""
    paper = VelocityMPCProblem(N, NU, TS * vehicle.M_inv, limits(), Q1, Q2, R)
    prev = VelocityMPCProblem(N, NU, TS * vehicle.M_inv, limits(), Q1, Q2, R, preview=True)
    for x, x_prev, tau_prev, _ in logged:
        model = lpv_model(vehicle, x, TS)
        r = x[:6] + np.r_[0.05, -0.04, 0.03, 0.0, 0.0, 0.01]
        paper.update(model, x, x_prev, tau_prev, r, True)
        prev.update(model, x, x_prev, tau_prev, r, True, stage_refs=np.tile(r, (N - 1, 1)))
        for p in (paper, prev):
            solve(p)
        np.testing.assert_allclose(prev.plan(), paper.plan(), atol=1e-4 * TAU_MAX.max())
        assert prev.objective() == pytest.approx(paper.objective(), rel=1e-5)


def test_sparse_and_condensed_agree_with_preview_and_schedule(vehicle, logged):
    _, sm = build(vehicle, "sparse", True, True)
    _, cm = build(vehicle, "condensed", True, True)
    ref = case1_reference()
    x, x_prev, tau_prev, k = logged[1]
    model = lpv_model(vehicle, x, TS)
    plan = np.tile([40.0, -30.0, -60.0, 2.0, 5.0, -3.0], (NU, 1))
    schedule = predicted_schedule(model, x, x_prev, plan, N)
    refs = np.array([ref.at_step(k + j) for j in range(1, N)])
    r = x[:6] + np.r_[0.4, 0.2, -0.5, 0.0, 0.0, 0.0]
    for m in (sm, cm):
        m.update(model, x, x_prev, tau_prev, r, False, stage_refs=refs, schedule=schedule)
        solve(m)
    np.testing.assert_allclose(sm.plan(), cm.plan(), atol=1e-3 * TAU_MAX.max())
    assert sm.objective() == pytest.approx(cm.objective(), rel=1e-4)


@pytest.mark.parametrize("scheduling", ["frozen", "predicted"])
def test_shifted_plan_is_feasible_at_the_next_step(vehicle, scheduling):
    """The paper's proof, Step I, at closed-loop states with preview.

    Nominal (the model of step k kept, x(k+1) = x(k+1|k)): the shifted plan meets every
    bound and Delta nu = 0 at the end, and reaches y(k+N+1|k), so (20) at k+1 is feasible
    and its answer is at least as close to y^d(k+N+1). Real (the model re-evaluated at the
    measured x(k+1)): the inputs of the shifted plan are unchanged (they do not depend on
    the model) and the QPs at k+1 are solved; the terminal residual is what the model
    change over one step leaves."""
    ctrl = VelocityFormMPC(vehicle, case1_reference(), TS, N, NU,
                           MPCWeights(Q1, Q2, R, np.eye(6)), limits(),
                           options=VelocityMPCOptions(preview=True, scheduling=scheduling,
                                                      skip_governor=False))
    res = run_scenario(load_scenario("case1_spiral", ["simulation.duration=3"]),
                       controller=ctrl)
    assert all(np.all(d["fallback"] == 0) for d in res.solver.values())
    k = 20
    x, x_prev, tau_prev = (np.r_[res.eta[k], res.nu[k]], np.r_[res.eta[k - 1], res.nu[k - 1]],
                           res.tau[k - 1])
    ctrl.step(k, k * TS, x, x_prev, tau_prev)
    schedule = ctrl.schedule or StageSchedule.frozen(lpv_model(vehicle, x, TS), N)
    gplan = ctrl.governor.plan()
    xs, _, taus = rollout(schedule.models, x, x_prev, tau_prev, gplan)
    shifted = np.vstack((gplan[1:], np.zeros((1, 6))))
    # nominal: the same stage matrices one step on (the tail repeats the last one)
    models = [*schedule.models[1:], schedule.models[-1]]
    xs1, dxs1, taus1 = rollout(models, xs[0], x, taus[0], shifted)
    f = 1.0 - MARGIN
    np.testing.assert_allclose(xs1[:-1], xs[1:], atol=1e-9)  # the same trajectory
    np.testing.assert_allclose(dxs1[-1, 6:], 0.0, atol=1e-6)  # Delta nu(k+1+N|k+1) = 0
    assert np.all(np.abs(taus1) <= f * TAU_MAX + 1e-5)
    assert np.all(np.abs(xs1[:, 6:9]) <= f * V_MAX + 1e-6)
    assert np.all(np.abs(xs1[:, 4]) <= f * THETA_MAX + 1e-6)
    y_next = xs1[-1, :6]
    model1 = models[0]
    gov = ReachableReferenceProblem(N, NU, TS * vehicle.M_inv, limits().tightened(MARGIN),
                                    np.eye(6), scheduled=True)
    y_d = ctrl.reference.at_step(k + 1 + N)
    gov.update(model1, xs[0], x, taus[0], y_d, schedule=StageSchedule(models))
    solve(gov)
    assert np.linalg.norm(gov.reference() - y_d) <= np.linalg.norm(y_next - y_d) + 1e-6
    # real: the logged next state with the model re-evaluated there
    out = ctrl.step(k + 1, (k + 1) * TS, np.r_[res.eta[k + 1], res.nu[k + 1]], x, res.tau[k])
    assert all(rec.fallback == 0 for rec in out.solves.values())


OLD_COMMIT = "bf7d29f"  # main before controller.preview and controller.scheduling
_RUN_OLD = """
import sys, numpy as np
from auvctl.run import run_scenario
from auvctl.scenario import load_scenario
res = run_scenario(load_scenario(sys.argv[1], ["simulation.duration=3", *sys.argv[3:]]))
np.savez(sys.argv[2], eta=res.eta, nu=res.nu, tau=res.tau, reachable=res.reachable,
         dnu=res.dnu)
"""


# The exact governor skip (docs/qps.md#skip) (it refuses a target the full bounds reach but the
# governor's tightened ones do not, and then solves (20)): from the third step of Case 1
# that moves r by ~1e-8 m against OLD_COMMIT, as expected. Everything else of the
# paper path is unchanged, which the comparison with the skip off shows to the last bit.
@pytest.mark.parametrize(("name", "overrides"), [
    ("case1_spiral", ("solver.skip_governor=false",)), ("case2_test1", ()),
])
def test_paper_formulation_is_bit_for_bit_the_code_before_preview(tmp_path, name,
                                                                   overrides):
    """preview = false, scheduling = "frozen" (the defaults) give the logs of the commit
    before these settings existed, to the last bit (the old code runs from `git archive`
    in a subprocess)."""
    repo = Path(__file__).resolve().parent.parent
    git = shutil.which("git")
    if git is None or subprocess.run([git, "-C", str(repo), "cat-file", "-e",
                                      f"{OLD_COMMIT}^{{commit}}"],
                                     capture_output=True).returncode != 0:
        pytest.skip(f"needs git and commit {OLD_COMMIT}")
    old = tmp_path / "old"
    old.mkdir()
    tar = subprocess.run([git, "-C", str(repo), "archive", OLD_COMMIT, "auvctl", "scenarios"],
                         capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(old)], input=tar, check=True)
    out = tmp_path / "old.npz"
    env = {**os.environ, "PYTHONPATH": str(old)}
    subprocess.run([sys.executable, "-c", _RUN_OLD, name, str(out), *overrides],
                   cwd=tmp_path, env=env, check=True)
    before = np.load(out)
    now = run_scenario(load_scenario(name, ["simulation.duration=3", *overrides]))
    for key in ("eta", "nu", "tau", "reachable", "dnu"):
        np.testing.assert_array_equal(getattr(now, key), before[key], err_msg=key)


def test_log_records_preview_and_reachable_terminal_reference(tmp_path):
    """The root attributes say whether preview was on; /reference/reachable holds r_N(k),
    the governor's answer for y^d(k+N); a version-1 log (no such attributes) reads as the
    paper's formulation."""
    import h5py

    from auvctl.log import read_log, write_log
    from auvctl.run import build_reference

    loaded = load_scenario("case2_test1", ["simulation.duration=2", "controller.preview=true"])
    res = run_scenario(loaded)
    path = write_log(res, tmp_path / "preview.h5")
    with h5py.File(path) as f:
        assert bool(f.attrs["preview"]) is True and f.attrs["scheduling"] == "frozen"
    back = read_log(path)
    assert back.metadata["preview"] is True
    # from rest, 0.5 m ahead at 0.25 m/s is reachable in N Ts = 2 s: r_N(k) = y^d(k+N)
    ref = build_reference(loaded.scenario)
    k = 10
    np.testing.assert_allclose(back.reachable[k], ref.at_step(k + N), atol=1e-4)
    with h5py.File(path, "r+") as f:
        del f.attrs["preview"], f.attrs["scheduling"]
        f.attrs["schema_version"] = 1
    assert read_log(path).metadata["preview"] is False


def test_skipping_the_governor_is_exact_with_preview(vehicle):
    """With preview the skip tries (22) with r = y^d(k+N): where it is feasible it is the
    answer of (20), so the skipping and the always-solving controller agree. States on
    Case 2's first line, moving with it (where y^d(k+N) is reachable)."""
    from auvctl.kinematics import rotation_zyx
    from auvctl.reference import Waypoints

    ref = Reference(Waypoints(np.array([[0.0, 0.0, 0.0], [20.0, 15.0, 0.0]]), 0.25), TS)
    kw = {"preview": True}
    a = VelocityFormMPC(vehicle, ref, TS, N, NU, MPCWeights(Q1, Q2, R, np.eye(6)), limits(),
                        options=VelocityMPCOptions(skip_governor=True, **kw))
    b = VelocityFormMPC(vehicle, ref, TS, N, NU, MPCWeights(Q1, Q2, R, np.eye(6)), limits(),
                        options=VelocityMPCOptions(skip_governor=False, **kw))
    skipped = 0
    tau = np.zeros(6)
    for k in range(100, 106):
        eta = ref.at_step(k)
        v_ned = (ref.at_step(k + 1)[:3] - ref.at_step(k - 1)[:3]) / (2 * TS)
        nu = np.r_[rotation_zyx(*eta[3:6]).T @ v_ned, np.zeros(3)]
        x = np.r_[eta + np.r_[0.01, -0.01, 0.005, 0.0, 0.0, 0.0], nu]
        x_prev = x - np.r_[TS * v_ned, np.zeros(9)]
        oa = a.step(k, k * TS, x, x_prev, tau)
        ob = b.step(k, k * TS, x, x_prev, tau)
        skipped += oa.solves["governor"].status == SolveStatus.SKIPPED
        np.testing.assert_allclose(oa.reachable, ob.reachable, atol=1e-4)
        np.testing.assert_allclose(oa.tau, ob.tau, atol=1e-3 * TAU_MAX.max())
        tau = ob.tau
    assert skipped > 0


@pytest.mark.parametrize(("override", "key"), [
    ("controller.scheduling=\"fancy\"", "controller.scheduling"),
    ("controller.scheduling_iterations=0", "controller.scheduling_iterations"),
    ("controller.preview=\"yes\"", "controller.preview"),
])
def test_bad_preview_and_scheduling_settings_name_their_key(override, key):
    from auvctl.errors import InputError

    with pytest.raises(InputError) as info:
        load_scenario("case1_spiral", [override])
    assert [p.key for p in info.value.problems] == [key], str(info.value)


class _FailOnce(CvxpySolve):
    """Fails every QP on one chosen call of the controller's step, solves for real else."""

    def __init__(self, step: int):
        super().__init__()
        self.fail_step, self.step = step, 0

    def __call__(self, problem, variables, options=None):
        from auvctl.controller.base import SolveRecord

        if self.step == self.fail_step:
            return SolveRecord(status=SolveStatus.ERROR)
        return super().__call__(problem, variables, options)


def test_predicted_scheduling_starts_frozen_and_falls_back_to_frozen(vehicle, monkeypatch):
    """Step 0 has no plan to schedule along, nor has the step after one without a plan:
    both use eq. (16) frozen; every other step uses the stage matrices (closed loop on the
    plant). No problem is compiled again after the first step."""
    import cvxpy.problems.problem as problem_module

    solve = _FailOnce(step=3)
    frozen, calls = [], []

    class Recording(VelocityFormMPC):
        def step(self, k, t, x, x_prev, tau_prev):
            solve.step = k
            out = super().step(k, t, x, x_prev, tau_prev)
            frozen.append(self.schedule is None)
            if k == 0:  # count compilations from here on
                real = problem_module.Problem._construct_chain

                def counting(prob, *args, **kwargs):
                    calls.append(1)
                    return real(prob, *args, **kwargs)

                monkeypatch.setattr(problem_module.Problem, "_construct_chain", counting)
            return out

    ctrl = Recording(vehicle, case1_reference(), TS, N, NU, MPCWeights(Q1, Q2, R, np.eye(6)),
                     limits(), solve, VelocityMPCOptions(preview=True, scheduling="predicted",
                                                         skip_governor=False))
    res = run_scenario(load_scenario("case1_spiral", ["simulation.duration=0.7"]),
                       controller=ctrl)
    fallback = res.solver["mpc"]["fallback"]
    assert fallback[3] != 0 and np.all(np.delete(fallback, 3) == 0)
    # step 3 fails (shifted-plan fallback), so step 4 schedules frozen again
    assert frozen == [True, False, False, False, True, False, False, False]
    assert calls == []
