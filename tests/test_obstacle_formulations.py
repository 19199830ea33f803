"""The obstacles' rows in the three formulations (docs/obstacles.md#rows): the stage-wise
CVXPY problems, the condensed ones through CVXPY (both solved by Clarabel) and the condensed
ones handed to DAQP directly give the same answers near a pillar and a moving sphere; the
sparse problems stay DPP and compiled once; the pillar is passed on the default sparse
formulation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_obstacles import PILLAR

from auvctl.controller.base import SolveStatus
from auvctl.controller.condensed import CondensedWorkspaceRecovery
from auvctl.controller.direct import DirectDAQP
from auvctl.controller.factory import build_controller
from auvctl.controller.solve import CvxpySolve
from auvctl.controller.velocity_form import WorkspaceRecoveryProblem
from auvctl.obstacles import clearance, obstacles_from
from auvctl.run import build_reference, run_scenario
from auvctl.scenario import scenario_from_dict
from auvctl.vehicle import load_vehicle

#: a sphere of radius 0.5 m crossing the line at 0.5 m/s: at t = 8 s its centre is at
#: (11, 0, 0), at the horizon's end (t = 10 s) at (11, 1, 0)
SPHERE = {"shape": "sphere", "center": [11.0, -4.0, 0.0], "radius": 0.5,
          "velocity": [0.0, 0.5, 0.0]}
SOLVERS = {"sparse": {}, "condensed": {"formulation": "condensed"}, "direct": {"preset": "fast"}}
#: Clarabel on the condensed QPs at tight tolerances: at the default ones the governor's
#: r stopped ~2 mm off (its Hessian is a rank-6 matrix plus the plan regulariser, the cost
#: flat there) and the MPC's yaw moments 1.1 N m off, where the sparse form and DAQP
#: agree to 3e-6 m and 1e-9 N m
TIGHT = {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12}
#: the inflated radius the rows keep the body origin out of: hull 1.4 m + margin 0.3 m
GROW = 1.7


def _scenario(obstacle: str, solver: dict):
    import tomllib

    data = tomllib.loads(PILLAR)
    data["solver"] = solver
    if obstacle == "sphere":
        data["obstacles"] = [SPHERE]
    return scenario_from_dict(data, "test").scenario


def _controllers(obstacle: str) -> dict:
    out = {}
    for name, solver in SOLVERS.items():
        s = _scenario(obstacle, solver)
        out[name] = build_controller(s, load_vehicle(s.vehicle), build_reference(s))
    return out


def _solve(name: str, qp, options: dict | None = None):
    if name == "direct":
        rec = DirectDAQP()(qp.dense)
    else:
        rec = CvxpySolve("CLARABEL", options)(qp.problem, qp.variables)
    # at TIGHT, Clarabel may stop "almost solved" on the condensed governor: its answer
    # is still held to the others'
    ok = (SolveStatus.OPTIMAL, SolveStatus.INACCURATE) if options else (SolveStatus.OPTIMAL,)
    assert rec.status in ok, (name, rec.message)
    return rec


def _state(x0: float) -> np.ndarray:
    x = np.zeros(12)
    x[0], x[6] = x0, 0.25  # on the line at 0.25 m/s
    return x


def _answers(ctrls: dict, t: float, x: np.ndarray, target: np.ndarray,
             plan: np.ndarray | None, which: str) -> dict:
    """Each formulation's governor (``which``) for ``y^d = target`` or MPC for
    ``r = target`` at ``x`` (at rest before: ``x(k-1) = x``, ``tau(k-1) = 0``), the rows
    along ``plan``."""
    out = {}
    for name, c in ctrls.items():
        c.options.obstacles.begin_step(t, plan)
        model, _ = c._model(x)
        qp = c.governor if which == "governor" else c.mpc
        args = (target,) if which == "governor" else (target, False)
        qp.update(model, x, x, np.zeros(6), *args)
        _solve(name, qp, TIGHT if name == "condensed" else None)
        tight, slack = qp.qp.block_state()
        out[name] = {"plan": qp.plan(), "pos": qp.predicted_positions(), "slack": slack,
                     "tight": tight, "slots": c.options.obstacles.slots.copy()}
        if which == "governor":
            out[name]["r"] = qp.reference()
    return out


def _assert_agree(out: dict) -> None:
    ref = out["sparse"]
    for name in ("condensed", "direct"):
        a = out[name]
        assert np.array_equal(a["slots"], ref["slots"])
        if "r" in ref:  # to the plan regularisers' difference (1e-8 sparse, 1e-6 condensed)
            np.testing.assert_allclose(a["r"], ref["r"], atol=1e-5, err_msg=name)
        else:
            # the plans in N against tau_max = 600 N and the positions, to the tolerance
            # the plain QPs' sparse and condensed forms are held to (the governor's plans
            # are only made unique by the regularisers, which differ)
            np.testing.assert_allclose(a["plan"], ref["plan"], atol=1e-3 * 600.0,
                                       err_msg=name)
            np.testing.assert_allclose(a["pos"], ref["pos"], atol=1e-3, err_msg=name)
        np.testing.assert_allclose(a["slack"], ref["slack"], atol=1e-6, err_msg=name)


# (obstacle, state x, time, the governor's target beyond the obstacle, the MPC's r inside
# it at the horizon's end)
CASES = [
    ("pillar", 7.5, 30.0, [12.0, 0.5, 0.0], [9.5, 0.3, 0.0]),
    ("sphere", 7.5, 8.0, [12.0, 0.0, 0.0], [9.5, 0.0, 0.0]),
]


@pytest.mark.parametrize(("obstacle", "x0", "t", "beyond", "inside"), CASES,
                         ids=[c[0] for c in CASES])
def test_three_formulations_agree_with_the_rows(obstacle, x0, t, beyond, inside):
    ctrls = _controllers(obstacle)
    x = _state(x0)
    o = obstacles_from(_scenario(obstacle, {}).obstacles)[0]
    prev_plan = None
    for step, plan in ((0, None), (1, "shifted")):
        if plan is not None:
            # the next step along the first one's plan: the rows linearise along it
            plan = prev_plan
            x = x.copy()
            x[0] += 0.025
        tk = t + 0.1 * step
        # the governor for a target beyond the obstacle: the rows stop r short of it (they
        # hold with equality, no slack); the MPC for that r, and for a point inside the
        # obstacle at the horizon's end (then the slack is needed)
        gov = _answers(ctrls, tk, x, np.array([*beyond, 0.0, 0.0, 0.0]), plan, "governor")
        _assert_agree(gov)
        r = gov["sparse"]["r"]
        assert np.all(gov["sparse"]["slack"] < 1e-6) and gov["sparse"]["tight"].sum() > 0
        assert np.linalg.norm(r[:3] - beyond) > 0.5
        held = _answers(ctrls, tk, x, r, plan, "mpc")
        _assert_agree(held)
        s = held["sparse"]
        assert np.all(s["slack"] < 1e-6)
        # the sparse plan keeps clear of the inflated obstacle (the rows are inside the
        # free space), to the solver's accuracy
        times = tk + 0.1 * np.arange(1, 21)
        assert np.min(o.distance(s["pos"], times)) - GROW > -1e-6
        pushed = _answers(ctrls, tk, x, np.array([*inside, 0.0, 0.0, 0.0]), plan, "mpc")
        _assert_agree(pushed)
        assert pushed["sparse"]["slack"][0] > 0.3
        prev_plan = s["plan"]


def test_sparse_problems_with_rows_are_dpp_and_compiled_once(compile_counts):
    ctrl = _controllers("pillar")["sparse"]
    assert ctrl.governor.problem.is_dpp() and ctrl.mpc.problem.is_dpp()
    # 3 s toward the pillar from 2.7 m before its inflated face: the rows change every
    # step, the governor is solved and skipped; the two problems are compiled once each
    import tomllib

    data = tomllib.loads(PILLAR)
    del data["solver"]
    data["simulation"]["duration"] = 3.0
    data["initial"] = {"eta": [5.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                       "nu": [0.25, 0.0, 0.0, 0.0, 0.0, 0.0]}
    data["reference"]["points"][0] = [5.0, 0.0, 0.0]
    res = run_scenario(scenario_from_dict(data, "pillar"))
    assert len(compile_counts) == 2, compile_counts  # the governor and the MPC
    assert all(c == 1 for c in compile_counts.values()), compile_counts
    assert not res.degraded.any()


def test_workspace_recovery_keeps_the_rows_in_both_forms():
    # the box x >= 16 is 8.5 m ahead, out of reach: the recovery pushes r as far ahead as
    # it can, into the pillar's rows, which hold (1e3 per m of slack against the box
    # excess's 1 per m^2)
    ctrls = _controllers("pillar")
    x = _state(7.5)
    out = {}
    for name in ("sparse", "condensed"):
        c = ctrls[name]
        lim = dataclasses.replace(c.gov_limits, box_lo=np.array([16.0, -np.inf, -np.inf]))
        build = WorkspaceRecoveryProblem if name == "sparse" else CondensedWorkspaceRecovery
        qp = build(c.N, c.Nu, c._Bnu, lim, c.weights.P, obstacles=c.options.obstacles)
        c.options.obstacles.begin_step(30.0, None)
        model, _ = c._model(x)
        qp.update(model, x, x, np.zeros(6), np.array([20.0, 0, 0, 0, 0, 0]))
        _solve(name, qp, TIGHT if name == "condensed" else None)
        out[name] = (qp.reference(), qp.obstacle_slack(), qp.predicted_positions(),
                     qp.qp.block_state())
    np.testing.assert_allclose(out["condensed"][0], out["sparse"][0], atol=1e-4)
    assert out["sparse"][1] < 1e-6 and out["condensed"][1] < 1e-6
    # (the plans, fixed only by the regularisers, differ: each is held to the rows)
    pillar = obstacles_from(_scenario("pillar", {}).obstacles)[0]
    for name in ("sparse", "condensed"):
        assert out[name][3][0][0] > 0  # rows of the pillar's slot hold with equality
        assert np.min(pillar.distance(out[name][2], 30.0)) - GROW > -1e-6
    assert out["sparse"][0][0] < 16.0  # still short of the box


@pytest.mark.closed_loop
def test_a_pillar_is_passed_on_the_sparse_formulation():
    import tomllib

    data = tomllib.loads(PILLAR)
    del data["solver"]  # the default: the stage-wise problems, Clarabel through CVXPY
    loaded = scenario_from_dict(data, "pillar")
    assert loaded.scenario.solver.formulation == "sparse"
    res = run_scenario(loaded)
    s = loaded.scenario
    c = clearance(obstacles_from(s.obstacles), res.eta[:, :3], res.time,
                  load_vehicle(s.vehicle).spec.hull_radius)
    assert c.min() > 0.29
    assert np.linalg.norm(res.eta[-1, :3] - [20.0, 0.0, 0.0]) < 1e-3
    assert res.eta[:, 1].min() < -1.0  # round the far side
