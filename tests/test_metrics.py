"""Summary metrics against hand-made runs with answers worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from auvctl.metrics import (
    DOCKING_WINDOW,
    STEADY_START,
    steady_rows,
    summarize,
    summary_rows,
    tracking_rows,
)
from auvctl.simulator import SimulationResult

LIMITS = {"tau_max": [600.0, 600.0, 600.0, 300.0, 300.0, 300.0],
          "velocity_max": [1.5, 1.0, 0.5], "theta_max": 1.0}


def make(n: int, Ts: float = 1.0, workspace=None) -> SimulationResult:
    """A run of ``n`` rows at rest on a constant reference, inside every bound."""
    res = SimulationResult.allocate(n, 3, ("governor", "mpc"))
    res.time = Ts * np.arange(n)
    for name in ("eta", "nu", "tau", "desired", "reachable", "tau_wave", "current_body"):
        setattr(res, name, np.zeros((n, 6)))
    res.step_time = np.full(n, 0.02)
    res.metadata = {"limits": LIMITS, "workspace": workspace}
    return res


def test_tracking_rows_are_those_where_the_reference_changed():
    d = np.zeros((6, 6))
    d[2:4, 0] = [1.0, 2.0]  # moves at rows 2 and 3, jumps back at row 4
    np.testing.assert_array_equal(tracking_rows(d), [False, False, True, True, True, False])


def test_rms_position_error_only_while_the_reference_moves():
    res = make(20)
    res.desired[1:6, 1] = np.arange(1, 6)  # y^d moves on rows 1..5, then holds 5
    res.desired[6:, 1] = 5.0
    res.eta[:, :3] = [100.0, 100.0, 100.0]  # huge error everywhere else...
    res.eta[1:6, :3] = res.desired[1:6, :3] + [3.0, 4.0, 0.0]  # ...a 3-4-5 one while moving
    s = summarize(res)
    assert s["tracking_steps"] == 5
    assert s["rms_error_x"] == pytest.approx(3.0)
    assert s["rms_error_y"] == pytest.approx(4.0)
    assert s["rms_error_z"] == pytest.approx(0.0)
    assert s["rms_error"] == pytest.approx(5.0)


def test_rms_of_alternating_errors():
    res = make(5)
    res.desired[:, 0] = np.arange(5)  # moving on rows 1..4
    res.eta[1:, 0] = res.desired[1:, 0] + [1.0, -1.0, 3.0, -3.0]
    # sqrt((1 + 1 + 9 + 9) / 4) = sqrt(5)
    assert summarize(res)["rms_error_x"] == pytest.approx(math.sqrt(5.0))


def test_constant_reference_has_no_tracking_error():
    s = summarize(make(10))
    assert s["tracking_steps"] == 0 and math.isnan(s["rms_error"])


def test_docking_error_is_the_mean_over_the_final_30_s_with_wrapped_angles():
    res = make(101, Ts=1.0)  # t = 0..100 s: the window is t >= 70, 31 rows
    late = res.time >= res.time[-1] - DOCKING_WINDOW
    assert late.sum() == 31
    res.eta[:, 0] = 5.0
    res.eta[late, 0] = np.where(np.arange(31) % 2 == 0, 0.2, -0.2)  # |e| = 0.2 throughout
    res.eta[:, 5] = math.pi - 0.05
    res.desired[:, 5] = -math.pi + 0.05  # 0.1 rad apart across the +-pi seam
    s = summarize(res)
    assert s["docking_error_x"] == pytest.approx(0.2)
    assert s["docking_error_psi"] == pytest.approx(0.1)
    assert s["docking_error_y"] == 0.0


def test_no_violation_inside_the_bounds():
    res = make(10, workspace={"x": 16.0, "y": 25.0, "z": None})
    res.tau[:] = [600.0, -600.0, 0.0, 300.0, 0.0, -300.0]  # on the bound is within
    res.nu[:, :3] = [-1.5, 1.0, 0.5]
    res.eta[:, :3] = [16.0, -25.0, 1e3]  # z is unbounded
    s = summarize(res)
    for key in ("tau_force", "tau_moment", "velocity", "theta", "workspace"):
        assert s[f"violation_{key}"] == 0.0, key


def test_largest_violation_per_bound():
    res = make(10, workspace={"x": 16.0, "y": [-5.0, 25.0], "z": None})
    res.tau[3, 0] = 650.0  # 50 N over
    res.tau[4, 1] = -610.0
    res.tau[5, 5] = -320.0  # 20 N m over
    res.nu[2, 1] = 1.2  # 0.2 m/s over on v
    res.nu[3, 2] = -0.55
    res.eta[6, 4] = -1.1  # 0.1 rad over
    res.eta[7, :3] = [16.5, 0.0, 0.0]  # 0.5 m past x = 16
    res.eta[8, :3] = [0.0, -6.0, 0.0]  # 1 m past y = -5
    s = summarize(res)
    assert s["violation_tau_force"] == pytest.approx(50.0)
    assert s["violation_tau_moment"] == pytest.approx(20.0)
    assert s["violation_velocity"] == pytest.approx(0.2)
    assert s["violation_theta"] == pytest.approx(0.1)
    assert s["violation_workspace"] == pytest.approx(1.0)


def test_no_workspace_box_is_not_applicable():
    assert math.isnan(summarize(make(5))["violation_workspace"])


def test_fallback_and_degraded_counts():
    res = make(10)
    res.solver["mpc"]["fallback"][[2, 3, 7]] = [1, 2, 3]
    res.solver["governor"]["fallback"][5] = 4
    res.solver["governor"]["fallback"][7] = 4  # the same step as an mpc fallback
    res.degraded[[7, 8]] = True
    s = summarize(res)
    # steps 2, 3, 5 and 7 had a fallback; step 7 counts once although both QPs fell back
    assert (s["fallbacks_mpc"], s["fallbacks_governor"], s["fallbacks"]) == (3, 2, 4)
    assert res.fallback_steps() == 4
    assert s["degraded_steps"] == 2


def test_input_violation_is_that_of_the_planned_input_before_the_clip():
    """The log's tau is clipped to tau_max; the metric adds back what the clip removed."""
    res = make(10)
    res.tau[4, 2] = 600.0  # applied: on the bound
    res.tau_clipped[4, 2] = -0.25  # the plan asked for 600.25 N
    res.tau[6, 4] = -300.0
    res.tau_clipped[6, 4] = 1e-4  # and for -300.0001 N m
    s = summarize(res)
    assert s["violation_tau_force"] == pytest.approx(0.25)
    assert s["violation_tau_moment"] == pytest.approx(1e-4)


def test_step_time_median_and_p99_in_ms():
    res = make(100)
    res.step_time = np.arange(1, 101) * 1e-3  # 1..100 ms
    s = summarize(res)
    assert s["step_time_median"] == pytest.approx(50.5)
    # linear interpolation at rank 0.99 * 99 = 98.01 between 99 and 100 ms
    assert s["step_time_p99"] == pytest.approx(99.01)


def test_nan_rows_of_a_partial_run_are_ignored():
    res = make(10)
    res.desired[:, 0] = np.arange(10)
    res.eta[:, 0] = res.desired[:, 0] + 2.0
    res.eta[9] = np.nan
    res.tau[9] = np.nan
    s = summarize(res)
    assert s["tracking_steps"] == 8
    assert s["rms_error_x"] == pytest.approx(2.0)
    assert s["violation_tau_force"] == 0.0


def test_summary_rows_for_a_table():
    res = make(10)
    res.solver["mpc"]["fallback"][0] = 1
    rows = summary_rows(summarize(res))
    by_label = {label.strip(): (value, unit) for label, value, unit in rows}
    assert by_label["RMS position error while tracking"] == ("—", "m")
    assert by_label["fallback steps, mpc"] == ("1", "")
    assert by_label["controller step time, median"] == ("20", "ms")
    labels = [r[0].strip() for r in rows]
    assert labels.index("fallback steps, all QPs") < labels.index("fallback steps, mpc")


def test_input_rate_is_the_mean_absolute_increment_over_the_final_window():
    Ts = 0.5
    n = int(3 * DOCKING_WINDOW / Ts)
    res = make(n, Ts=Ts)
    res.tau[:, 0] = 1000.0 * np.arange(n)  # huge steps early: outside the window...
    final = res.time >= res.time[-1] - DOCKING_WINDOW
    first = int(np.argmax(final))
    k = np.arange(n)
    res.tau[first - 1:, 0] = np.where(k[first - 1:] % 2 == 0, 3.0, -3.0)  # chatter +-3 N
    res.tau[:, 5] = 0.25 * k  # a ramp of 0.25 N m per step
    s = summarize(res)
    # by hand: |(+-3) - (-+3)| = 6 N on every row of the window, 0.25 N m for the ramp
    assert s["input_rate_X"] == pytest.approx(6.0)
    assert s["input_rate_N"] == pytest.approx(0.25)
    assert s["input_rate_Y"] == 0.0
    rows = {label: unit for label, _, unit in summary_rows(s)}
    assert rows[f"mean |tau_X(k) - tau_X(k-1)|, final {DOCKING_WINDOW:g} s"] == "N"
    assert rows[f"mean |tau_N(k) - tau_N(k-1)|, final {DOCKING_WINDOW:g} s"] == "N m"


def test_input_rate_of_a_short_run_counts_the_first_step_from_tau_minus_1_zero():
    res = make(5)  # 4 s, inside one window
    res.tau[:, 1] = 5.0
    # tau(-1) = 0 (docs/conventions.md#time): one step of 5 N over five rows
    assert summarize(res)["input_rate_Y"] == pytest.approx(1.0)


def test_steady_rms_runs_from_the_start_up_to_the_end_of_the_moving_reference():
    """Rows 0..STEADY_START-1 (start-up) and those after the reference stops are left out;
    rows on which y^d pauses inside the moving stretch count (a docking transition)."""
    n, start = 100, int(STEADY_START)
    res = make(n)  # Ts = 1 s
    res.desired[1:80, 0] = np.arange(1, 80)  # moves on rows 1..79, then holds
    res.desired[80:, 0] = 79.0
    res.desired[50:55, 0] = res.desired[49, 0]  # a pause inside the moving stretch
    res.eta[:, :3] = res.desired[:, :3] + [50.0, 50.0, 50.0]  # start-up and hold errors...
    res.eta[start:80, :3] = res.desired[start:80, :3] + [0.0, 3.0, 4.0]  # ...a 3-4-5 one
    rows = steady_rows(res.time, res.desired)
    np.testing.assert_array_equal(np.flatnonzero(rows), np.arange(start, 80))
    s = summarize(res)
    assert s["rms_error_steady_x"] == pytest.approx(0.0)
    assert s["rms_error_steady_y"] == pytest.approx(3.0)
    assert s["rms_error_steady_z"] == pytest.approx(4.0)
    assert s["rms_error_steady"] == pytest.approx(5.0)
    # the tracking RMS keeps its definition: the moving rows only, start-up included
    assert s["tracking_steps"] == 79 - 5


def test_steady_rms_is_nan_for_a_constant_reference():
    s = summarize(make(50))
    assert math.isnan(s["rms_error_steady"]) and math.isnan(s["rms_error_steady_x"])
