"""Timing of the plant: one control interval, the plant runs use against the numpy
reference path of the same model."""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from auvctl.bench.replay import ReplayData
from auvctl.bench.report import PlantTiming
from auvctl.bench.stats import ms_stats
from auvctl.kinematics import Array

#: intervals of a replay timed on the numpy path (milliseconds each: a subset is enough)
NUMPY_PLANT_INTERVALS = 200
#: intervals of one path of the plant timed in a row before the other's (`plant_timing`)
PLANT_BLOCK = 20

Advance = Callable[[Array, Array], Array]


def _timed(advance: Advance, x: Array, tau: Array, rows: range,
           sec: Array, out: Array | None = None) -> None:
    """``advance(x[k], tau[k])`` for each ``k`` of ``rows``, its wall time into ``sec[k]``
    (s) and, with ``out``, its state into ``out[k]``."""
    for k in rows:
        t0 = time.perf_counter()
        xk = advance(x[k], tau[k])
        sec[k] = time.perf_counter() - t0
        if out is not None:
            out[k] = xk


def plant_timing(replay: ReplayData) -> PlantTiming:
    """Time one control interval of the plant on the replay's logged ``x(k)``, ``tau(k)``.

    Two paths of the same model, each with a fresh plant of the scenario: the one runs
    use (compiled, `auvctl.plant_kernel`, when numba is installed) and the numpy
    reference path (``AUVCTL_PLANT=numpy``: `auvctl.simulator.Plant` with
    ``compiled=False``, `auvctl.dynamics.rk4_interval` run in CPython). The first is timed
    on every interval (its statistics); the ratio comes from the two taken in turn on each of the
    first `NUMPY_PLANT_INTERVALS` intervals, in blocks of `PLANT_BLOCK` (pairing, as the
    machine drifts).

    Returns
    -------
    PlantTiming
    """
    from auvctl.plant_kernel import interval_kernel
    from auvctl.run import build_plant
    from auvctl.vehicle import load_vehicle

    s = replay.loaded.scenario
    Ts, substeps = s.simulation.Ts, s.simulation.substeps
    vehicle = load_vehicle(s.vehicle)
    n = replay.n - 1
    few = min(n, NUMPY_PLANT_INTERVALS)
    x, tau = replay.x, replay.tau

    def plant(compiled: bool) -> Advance:
        p = build_plant(s, vehicle)
        p.compile_after = 0
        p.compiled = p.compiled and compiled
        return lambda a, b: p.advance(a, b, Ts, substeps)

    plant(True)(x[0].copy(), tau[0].copy())  # load / compile, untimed
    fast_s, fast_x = np.zeros(n), np.zeros((n, 12))
    _timed(plant(True), x, tau, range(n), fast_s, fast_x)
    # the ratio from the two paths taken in turn, in blocks of `PLANT_BLOCK` intervals
    # (fresh plants, each its own waves): the machine's speed drifts, so one pass after
    # another would time it; a block keeps each path's data in cache
    paths = (plant(True), plant(False))
    turn_s, ref_x = np.zeros((2, few)), np.zeros((few, 12))
    for start in range(0, few, PLANT_BLOCK):
        block = range(start, min(start + PLANT_BLOCK, few))
        _timed(paths[0], x, tau, block, turn_s[0])
        _timed(paths[1], x, tau, block, turn_s[1], ref_x)
    pair_s, ref_s = turn_s
    med = lambda a: float(np.median(a)) if a.size else math.nan  # noqa: E731
    return PlantTiming(
        compiled=interval_kernel() is not None,
        substeps=substeps,
        intervals={"plant": n, "numpy": few},
        interval_ms=ms_stats(fast_s),
        numpy_interval_ms=ms_stats(ref_s),
        ratio_to_numpy=med(pair_s) / med(ref_s),
        max_abs_difference=float(np.abs(fast_x[:few] - ref_x).max()) if few else None,
    )
