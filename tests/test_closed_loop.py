"""Closed-loop acceptance of the paper's scenarios, with current and waves on.

Each scenario runs in full for seeds 0, 1 and 2 (select with ``-m closed_loop``; they run in
CI). The figures are those of the controller issue: offset-free docking in Case 1 (the
paper's Section IV-B1), the baseline's steady-state offset, and Case 2's reachable points.
"""

from __future__ import annotations

import numpy as np
import pytest

from auvctl.controller.base import CLIP_TOL
from auvctl.run import run_scenario
from auvctl.scenario import load_scenario
from auvctl.simulator import SimulationResult

pytestmark = pytest.mark.closed_loop

SEEDS = [0, 1, 2]
TAU_MAX = np.array([600.0, 600.0, 600.0, 300.0, 300.0, 300.0])  # paper, Section IV-A
V_MAX = np.array([1.5, 1.0, 0.5])

_runs: dict[tuple, SimulationResult] = {}


def run(name: str, seed: int, *overrides: str) -> SimulationResult:
    """Run a shipped scenario once per (name, seed, overrides) for the whole module."""
    key = (name, seed, *overrides)
    if key not in _runs:
        loaded = load_scenario(name, [f"simulation.seed={seed}", *overrides])
        _runs[key] = run_scenario(loaded)
    return _runs[key]


def final_window(res: SimulationResult, seconds: float = 30.0) -> np.ndarray:
    return res.time >= res.time[-1] - seconds - 1e-9


def docking_error(res: SimulationResult) -> np.ndarray:
    """Mean |y - y^d| per DoF over the final 30 s."""
    w = final_window(res)
    return np.abs(res.eta[w] - res.desired[w]).mean(axis=0)


@pytest.mark.parametrize("seed", SEEDS)
def test_case1_proposed_controller_tracks_and_docks_offset_free(seed):
    res = run("case1_spiral", seed)
    assert res.complete, res.stop_reason
    assert not res.degraded.any()
    # no fallback step (seed 0's one "almost solved" governor answer that failed
    # the plan check, at t = 271.7 s, is re-solved accurately and used)
    assert res.fallback_steps() == 0
    err = docking_error(res)
    assert np.all(err[:3] <= 0.01), err  # m
    assert np.all(err[3:] <= 0.005), err  # rad
    # the input as planned: a clip beyond the solver tolerance would make it unusable
    assert np.all(np.abs(res.tau_unclipped) <= TAU_MAX * (1 + CLIP_TOL))
    assert np.abs(res.eta[:, 4]).max() <= 1.0
    assert np.all(np.abs(res.nu[:, :3]).max(axis=0) <= 1.1 * V_MAX)


@pytest.mark.parametrize("seed", SEEDS)
def test_case1_baseline_with_matched_weights_keeps_a_steady_state_offset(seed):
    """The paper's point: without the velocity form, persistent disturbances leave an
    offset at the docking pose at least ten times the proposed controller's."""
    proposed = run("case1_spiral", seed)
    baseline = run("case1_spiral", seed, "controller.type=baseline")
    assert baseline.complete, baseline.stop_reason

    def position_error(res):
        w = final_window(res)
        return np.linalg.norm(res.eta[w, :3] - res.desired[w, :3], axis=1).mean()

    assert position_error(baseline) >= 10.0 * position_error(proposed)


@pytest.mark.parametrize("seed", SEEDS)
def test_case2_test1_reaches_the_end_of_the_lines(seed):
    res = run("case2_test1", seed)
    assert res.complete, res.stop_reason
    assert np.linalg.norm(res.eta[-1, :2] - [20.0, 30.0]) <= 0.05


@pytest.mark.parametrize("seed", SEEDS)
def test_case2_test2_settles_at_the_nearest_reachable_point_of_the_workspace(seed):
    res = run("case2_test2", seed)
    assert res.complete, res.stop_reason
    assert np.linalg.norm(res.eta[-1, :2] - [16.0, 25.0]) <= 0.05
    assert res.eta[:, 0].max() <= 16.1
    assert res.eta[:, 1].max() <= 25.1
    r = res.reachable
    assert np.all(np.abs(r[:, 0]) <= 16.0 + 1e-6) and np.all(np.abs(r[:, 1]) <= 25.0 + 1e-6)


FAST = ("solver.preset=fast",)


def test_case1_fastest_solver_option_meets_the_same_figures():
    """The preset "fast" (the condensed QPs solved by DAQP directly, warm-started): the
    same acceptance figures as the default."""
    solver = load_scenario("case1_spiral", list(FAST)).scenario.solver
    assert (solver.name, solver.formulation, solver.interface) == ("DAQP", "condensed",
                                                                   "direct")
    res = run("case1_spiral", 0, *FAST)
    assert res.complete, res.stop_reason
    assert res.fallback_steps() <= 0.01 * res.n
    err = docking_error(res)
    assert np.all(err[:3] <= 0.01) and np.all(err[3:] <= 0.005), err
    # the input as planned: a clip beyond the solver tolerance would make it unusable
    assert np.all(np.abs(res.tau_unclipped) <= TAU_MAX * (1 + CLIP_TOL))
    assert np.all(np.abs(res.nu[:, :3]).max(axis=0) <= 1.1 * V_MAX)


def test_case1_skip_on_and_off_give_the_same_reference():
    """The governor skip is exact: over the first 100 s of Case 1 (the spiral climbs at the
    heave bound from t = 70 s, where a skip judged by the full bounds moved r by 10 mm),
    r(k) with and without the skip agree to 1 mm (solver accuracy, added up in closed
    loop)."""
    on = run("case1_spiral", 0, "simulation.duration=100", "solver.skip_governor=true")
    off = run("case1_spiral", 0, "simulation.duration=100", "solver.skip_governor=false")
    assert on.complete and off.complete
    assert np.abs(on.reachable - off.reachable).max() <= 1e-3
    # the skip was taken on a good share of the steps, and tried and refused on others
    gov = on.solver["governor"]["status"]
    assert np.count_nonzero(gov == 4) >= 0.2 * on.n  # SKIPPED
    assert np.count_nonzero(on.solver["mpc_trial"]["status"] != 4) > 0


def test_case2_test2_from_outside_the_workspace_enters_it_and_ends_at_the_corner():
    """The box narrowed to 4 <= x <= 16: the start (0, 0) is 4 m outside, beyond what
    N Ts = 2 s at 1.5 m/s can reach, so (20) is infeasible at first. The recovery brings
    the reference (and the vehicle) toward the box; once it is reachable the governor
    takes over, the vehicle enters, stays in and ends at (16, 25), the reachable point of
    the box nearest the target (20, 30)."""
    from auvctl.controller.base import Fallback, SolveStatus

    res = run("case2_test2", 0, "workspace.x=[4.0, 16.0]", "simulation.duration=200")
    assert res.complete, res.stop_reason
    gov = res.solver["governor"]
    assert gov["status"][0] == SolveStatus.INFEASIBLE
    assert gov["fallback"][0] == Fallback.WORKSPACE_RECOVERY
    assert res.reachable[0, 0] >= 2.0  # r moved 2 m and more toward the box at once
    distance = 4.0 - res.eta[:, 0]  # to the face x = 4
    recovery = gov["fallback"] == Fallback.WORKSPACE_RECOVERY
    # from within 2 m, the box is reachable (from rest r moves 2.5 m): no recovery there
    assert recovery.any() and np.all(distance[recovery] > 2.0)
    entered = int(np.argmax(res.eta[:, 0] >= 4.0))
    assert entered > 0
    assert not np.any(gov["fallback"][entered:])  # no governor fallback once inside
    assert res.eta[entered:, 0].min() >= 4.0 - 0.1  # stays in (the tolerance of Case 2)
    assert res.eta[:, 0].max() <= 16.1 and res.eta[:, 1].max() <= 25.1
    r = res.reachable[entered:]
    assert np.all((r[:, 0] >= 4.0 - 1e-6) & (r[:, 0] <= 16.0 + 1e-6))
    assert np.linalg.norm(res.eta[-1, :2] - [16.0, 25.0]) <= 0.05
