"""Closed-loop figures of reference preview and predicted scheduling, current and
waves on, seeds 0-2 (select with ``-m closed_loop``).

Case 1: the preview removes the lag behind the spiral in x and y (the paper's formulation
leaves about 0.3 m in each), docking stays offset-free. Case 2: the lines are followed
without cutting the corner, the end points are those of the paper's formulation.
"""

from __future__ import annotations

import numpy as np
import pytest

from auvctl.metrics import summarize
from auvctl.run import run_scenario
from auvctl.scenario import load_scenario
from auvctl.simulator import SimulationResult

pytestmark = pytest.mark.closed_loop

SEEDS = [0, 1, 2]
TAU_MAX = np.array([600.0, 600.0, 600.0, 300.0, 300.0, 300.0])  # paper, Section IV-A
V_MAX = np.array([1.5, 1.0, 0.5])
PREDICTED = ("controller.scheduling=predicted",)


def run(name: str, seed: int, *overrides: str) -> SimulationResult:
    return run_scenario(load_scenario(name, [f"simulation.seed={seed}", *overrides]))


def check_common(res: SimulationResult) -> dict:
    """Docking as with the paper's formulation, bounds, no fallbacks; returns the summary."""
    assert res.complete, res.stop_reason
    s = summarize(res)
    assert s["degraded_steps"] == 0
    # no QP fell back on any step, counted from the log's arrays (not only the summary):
    # an "almost solved" answer that fails the plan check is re-solved, and must pass
    fell_back = np.zeros(res.n, dtype=bool)
    for d in res.solver.values():
        fell_back |= d["fallback"] != 0
    why = {float(res.time[k]): [str(d["message"][k]) for d in res.solver.values()]
           for k in np.nonzero(fell_back)[0]}
    assert not why and s["fallbacks"] == 0, why
    dock = [s[f"docking_error_{d}"] for d in ("x", "y", "z", "phi", "theta", "psi")]
    assert np.all(np.array(dock[:3]) <= 0.01), dock  # m
    assert np.all(np.array(dock[3:]) <= 0.005), dock  # rad
    assert np.all(np.abs(res.tau) <= TAU_MAX)
    assert np.all(np.abs(res.nu[:, :3]).max(axis=0) <= 1.1 * V_MAX)
    return s


@pytest.mark.parametrize("seed", SEEDS)
def test_case1_preview_tracks_the_spiral_without_lag_in_x_and_y(seed):
    s = check_common(run("case1_preview", seed))
    assert s["rms_error_steady_x"] <= 0.02 and s["rms_error_steady_y"] <= 0.02, s
    assert s["rms_error_steady"] <= 0.35, s


@pytest.mark.parametrize("seed", SEEDS)
def test_case1_preview_with_predicted_scheduling_keeps_up_with_the_climb(seed):
    # seed 2 had two steps whose "almost solved" answer missed y(k+N|k) = r by 2e-5 m; their
    # accurate re-solve passes the check, so they no longer fall back
    s = check_common(run("case1_preview", seed, *PREDICTED))
    assert s["rms_error_steady"] <= 0.10, s


def corner_distance(res: SimulationResult, corner=(20.0, 15.0)) -> float:
    """Closest approach of the path to the corner of Case 2's lines, m."""
    return float(np.min(np.linalg.norm(res.eta[:, :2] - np.asarray(corner), axis=1)))


@pytest.mark.parametrize("seed", SEEDS)
def test_case2_test1_with_preview_follows_the_lines_through_the_corner(seed):
    res = run("case2_test1", seed, "controller.preview=true")
    check_common(res)
    s = summarize(res)
    assert s["rms_error"] <= 0.02, s
    assert corner_distance(res) <= 0.1
    assert np.linalg.norm(res.eta[-1, :2] - [20.0, 30.0]) <= 0.05


@pytest.mark.parametrize("seed", SEEDS)
def test_case2_test2_with_preview_stays_in_the_box_and_settles_at_its_corner(seed):
    res = run("case2_test2", seed, "controller.preview=true")
    assert res.complete, res.stop_reason
    assert summarize(res)["fallbacks"] == 0
    assert np.linalg.norm(res.eta[-1, :2] - [16.0, 25.0]) <= 0.05
    assert res.eta[:, 0].max() <= 16.1 and res.eta[:, 1].max() <= 25.1
    r = res.reachable
    assert np.all(np.abs(r[:, 0]) <= 16.0 + 1e-6) and np.all(np.abs(r[:, 1]) <= 25.0 + 1e-6)
