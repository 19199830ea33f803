"""Closed-loop acceptance of the extended Kalman filter (docs/results.md): Case 1 with the S1
sensors (`scenarios/case1_sensors.toml`) for three seeds, and with exact sensors.

The figures are the issue's, on the TRUE pose over the final 30 s: with S1 noise the
docking error within 5 mm and 2.5 mrad per DoF and the input chatter within 8 N and 5 N m,
no fallbacks; with the filter on exact measurements the docking of today (2 mm, 2 mrad).
"""

from __future__ import annotations

import numpy as np
import pytest

from auvctl.metrics import summarize
from auvctl.run import run_scenario
from auvctl.scenario import load_scenario

pytestmark = pytest.mark.closed_loop

DOF = ("x", "y", "z", "phi", "theta", "psi")
TAU = ("X", "Y", "Z", "K", "M", "N")


def summary(name: str, seed: int, *overrides: str) -> dict:
    loaded = load_scenario(name, [f"simulation.seed={seed}", *overrides])
    res = run_scenario(loaded)
    assert res.complete, res.stop_reason
    return summarize(res)


def docking_error(s: dict) -> np.ndarray:
    return np.array([s[f"docking_error_{d}"] for d in DOF])


def input_rate(s: dict) -> np.ndarray:
    return np.array([s[f"input_rate_{d}"] for d in TAU])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_case1_with_s1_sensors_and_the_ekf_docks_within_5_mm_without_chatter(seed):
    s = summary("case1_sensors", seed)
    err, rate = docking_error(s), input_rate(s)
    assert np.all(err[:3] <= 0.005), err  # m
    assert np.all(err[3:] <= 0.0025), err  # rad
    assert np.all(rate[:3] <= 8.0), rate  # N
    assert np.all(rate[3:] <= 5.0), rate  # N m
    assert s["fallbacks"] == 0
    assert s["degraded_steps"] == 0


def test_case1_with_the_ekf_on_exact_sensors_docks_as_without_it():
    """No bias from the filter: the estimate of exact measurements of a plant under current
    and waves (which the filter's model does not have) docks within 2 mm and 2 mrad."""
    s = summary("case1_spiral", 0, 'estimator.type="ekf"')
    err = docking_error(s)
    assert np.all(err[:3] <= 0.002), err
    assert np.all(err[3:] <= 0.002), err
    assert s["fallbacks"] == 0
