"""Obstacles in the log, the summary and the figures: the ``/obstacles`` group read back
(real HDF5), the metrics of a synthetic pass against numbers worked out by hand, the stuck
events, the figures rendered to files, and a short closed-loop pass of a pillar
(docs/obstacles.md#metrics, docs/log.md#obstacles)."""

from __future__ import annotations

import copy

import h5py
import numpy as np
import pytest
from test_obstacles import PILLAR as LONG_PILLAR

from auvctl.log import read_log, write_log
from auvctl.metrics import obstacle_metrics, summarize, summary_rows
from auvctl.obstacles import ObstacleStep
from auvctl.run import obstacle_metadata, run_scenario
from auvctl.scenario import scenario_from_dict, scenario_from_text
from auvctl.simulator import (
    OBSTACLE_FIELDS,
    STUCK_KIND,
    UNSTUCK_KIND,
    SimulationResult,
    _record_obstacles,
)
from auvctl.vehicle import load_vehicle

#: a sphere 2 m off the line y = 0 at x = 10, a pillar 2.5 m off it at x = 16, and a cut
#: pillar 10 m off it that moves along x (the Naminow-D: hull 1.4 m; margin 0.3 m)
SCENE = {
    "name": "synthetic pass",
    "simulation": {"duration": 46.0},
    "reference": {"type": "waypoints", "points": [[0.0, 0.0, 0.0], [18.0, 0.0, 0.0]],
                  "speed": 0.5},
    "solver": {"preset": "fast"},
    "obstacles": [
        {"shape": "sphere", "center": [10.0, 2.0, 0.0], "radius": 0.5},
        {"shape": "cylinder", "center": [16.0, -2.5], "radius": 0.5},
        {"shape": "cylinder", "center": [5.0, -10.0], "radius": 1.0,
         "velocity": [0.1, 0.0, 0.0], "z_range": [-2.0, 3.0]},
    ],
}
TS = 0.1
#: the rows of the synthetic pass: along x at 0.05 m a row (0.5 m/s), stopped at x = 9 m
#: on rows 181..220 and at x = 17 m on rows 381..400; the controller flags it stuck on
#: rows 191..220 (no reason given) and from row 390 to the end ("pinned")
STOP1, STOP2 = range(181, 221), range(381, 401)
N_ROWS = 461


def _x() -> np.ndarray:
    k = np.arange(N_ROWS)
    x = 0.05 * k
    x[221:381] = 0.05 * (k[221:381] - 40)
    x[401:] = 0.05 * (k[401:] - 60)
    x[list(STOP1)], x[list(STOP2)] = 9.0, 17.0
    return x


def _synthetic(obstacles: bool = True) -> SimulationResult:
    """The pass, with its obstacle series recorded step by step as the simulator does."""
    data = copy.deepcopy(SCENE)
    if not obstacles:
        del data["obstacles"]
    loaded = scenario_from_dict(data, "test")
    s = loaded.scenario
    res = SimulationResult.allocate(N_ROWS, 2, ("mpc",))
    res.time = TS * np.arange(N_ROWS)
    for name in ("eta", "nu", "tau", "tau_wave", "current_body"):
        getattr(res, name)[:] = 0.0
    res.eta[:, 0] = _x()
    res.nu[:, 0] = 0.5
    res.nu[list(STOP1) + list(STOP2), 0] = 0.0
    res.desired[:] = 0.0
    res.desired[:, 0] = np.minimum(0.05 * np.arange(N_ROWS), 18.0)  # 18 m of path
    res.reachable[:] = res.desired
    res.metadata = {"scenario": loaded.text, "scenario_name": s.name, "Ts": TS,
                    "limits": s.limits.model_dump(), "workspace": None,
                    "obstacles": obstacle_metadata(s, load_vehicle(s.vehicle))}
    if not obstacles:
        return res
    for k in range(N_ROWS):
        stuck = 191 <= k <= 220 or k >= 390
        active = np.array([3 if stuck and k < 300 else 0, 0])
        slack = np.array([0.02 if k == 200 else 0.0, 0.0])
        _record_obstacles(res, k, ObstacleStep(
            np.array([0, 1]), active, slack, res.desired[k, :3].copy(), stuck,
            "pinned" if k >= 390 else ""))
    return res


def test_metrics_of_a_pass_by_hand():
    m = obstacle_metrics(_synthetic())
    # the sphere: |p - c| = sqrt((x - 10)^2 + 4), less radius 0.5 and hull 1.4
    assert m["clearance_min"] == pytest.approx(2.0 - 1.9, abs=1e-12)
    assert m["violation_margin"] == pytest.approx(0.3 - 0.1, abs=1e-12)
    # inside the margin: sqrt((x - 10)^2 + 4) < 2.2, |x - 10| < 0.917: x = 9.1..10.9
    assert m["time_in_margin"] == pytest.approx(37 * TS)
    assert m["slack_max"] == 0.02
    # within 1.5 m: |x - 10| < 2.75 (the sphere), |x - 16| < 2.30 (the pillar); the
    # moving pillar stays 7.6 m off. The stops: 40 rows at 9 m, 20 at 17 m; a stall is
    # 0.1 m or more from y^d, which moves on 0.05 m a row: at 9 m the first two rows are
    # 0.05 m and 0.1 m (less rounding) from it, so 38 rows count there
    assert m["encounters"] == 2
    assert m["stall_time"] == pytest.approx(58 * TS)
    assert m["stall_time_encounter_max"] == pytest.approx(38 * TS)
    assert m["path_length"] == pytest.approx(20.0)
    assert m["path_length_reference"] == pytest.approx(18.0)
    assert m["path_length_extra"] == pytest.approx(2.0)
    # stuck on rows 191..220 and 390..460
    assert m["stuck_time"] == pytest.approx((30 + 71) * TS)
    assert m["stuck_events"] == 2
    assert m["obstacle_status"] == "stuck since t = 39 s"
    assert m["stuck_reason"] == "pinned"
    # the table shows the status; the reason follows it as the event's line
    rows = {label: value for label, value, _ in summary_rows(summarize(_synthetic()))}
    assert rows["obstacles: status at the end"] == "stuck since t = 39 s"
    assert rows["smallest clearance, hull sphere to an obstacle's surface"] == "0.1"
    assert "pinned" not in rows.values()


def test_stuck_events_say_why():
    res = _synthetic()
    assert [(e.time, e.kind) for e in res.events] == [
        (pytest.approx(19.1), STUCK_KIND), (pytest.approx(22.1), UNSTUCK_KIND),
        (pytest.approx(39.0), STUCK_KIND)]
    # row 191: stopped at 9 m for 1 s, the reference at 9.55 m; 5 s before on it
    assert res.events[0].text == ("speed 0 m/s, obstacles[0] active, position error "
                                  "0.55 m (+0.55 m in 5 s)")
    assert res.events[1].text.startswith("speed 0.5 m/s, no obstacle's rows active")
    assert res.events[2].text == "pinned"
    # freed again at the end: the status is clear
    res.events.append(type(res.events[0])(45.0, UNSTUCK_KIND, "free"))
    m = obstacle_metrics(res)
    assert (m["obstacle_status"], m["stuck_reason"]) == ("clear", "")


def test_truncate_keeps_the_obstacle_rows_and_events():
    res = _synthetic()
    res.truncate(200)
    for name in OBSTACLE_FIELDS:
        assert len(getattr(res, name)) == 200, name
    assert [e.kind for e in res.events] == [STUCK_KIND]


def test_obstacle_group_round_trip(tmp_path):
    res = _synthetic()
    path = write_log(res, tmp_path / "pass.h5")
    back = read_log(path)
    assert back.metadata["obstacles"] == res.metadata["obstacles"]
    assert back.metadata["obstacles"]["obstacles"][1]["center"] == [16.0, -2.5]
    assert back.metadata["obstacles"]["obstacles"][0]["z_range"] is None
    for name in OBSTACLE_FIELDS:
        np.testing.assert_array_equal(getattr(back, name), getattr(res, name), err_msg=name)
        assert getattr(back, name).dtype == getattr(res, name).dtype, name
    assert back.events == res.events
    with h5py.File(path) as f:
        g = f["obstacles"]
        assert g.attrs["hull_radius"] == 1.4 and g.attrs["margin"] == 0.3
        assert list(g["shape"].asstr()[()]) == ["sphere", "cylinder", "cylinder"]
        np.testing.assert_array_equal(g["z_range"][2], [-2.0, 3.0])
        assert g["slots"].shape == (N_ROWS, 2) and g["stuck"].dtype == bool
        assert f["events/kind"].attrs["long_name"] == "what it is (stuck, unstuck)"
    _same_summary(summarize(back), summarize(res))  # the metrics of the log read back


def _same_summary(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert a[k] == b[k] or (a[k] != a[k] and b[k] != b[k]), k  # NaN == NaN


def test_the_obstacle_group_opens_in_xarray(tmp_path):
    import xarray as xr

    path = write_log(_synthetic(), tmp_path / "pass.h5")
    with xr.open_dataset(path, engine="h5netcdf", group="obstacles") as ds:
        assert ds.center.dims == ("obstacle", "position")
        assert ds.slots.dims == ("time", "slot")
        assert ds.aim.dims == ("time", "position")
        np.testing.assert_array_equal(ds.obstacle.values, [0, 1, 2])
        assert float(ds.radius.sel(obstacle=2)) == 1.0
        assert float(ds.slack.sel(time=20.0, slot=1)) == 0.02


def test_a_log_without_obstacles_has_no_obstacle_group(tmp_path):
    res = _synthetic(obstacles=False)
    assert res.metadata["obstacles"] is None and res.obstacle_slots is None
    path = write_log(res, tmp_path / "plain.h5")
    with h5py.File(path) as f:
        assert not {"obstacles", "obstacle", "slot", "position", "z_end", "events"} & set(f)
    back = read_log(path)
    assert back.metadata["obstacles"] is None
    assert all(getattr(back, name) is None for name in OBSTACLE_FIELDS)
    assert not {"clearance_min", "obstacle_status", "path_length"} & set(summarize(back))


def _gids(fig) -> list[str]:
    return [a.get_gid() for ax in fig.axes for a in (*ax.patches, *ax.lines,
                                                     *ax.collections, *ax.texts)]


def test_figures_draw_the_obstacles_and_the_clearance(tmp_path):
    from auvctl.plots import build_figures, render_figures

    res = _synthetic()
    figs = build_figures([res])
    xy = figs["fig9_xy"].axes[0]
    discs = [p for p in xy.patches if p.get_gid() == "obstacle"]
    assert [tuple(p.center) for p in discs] == [(10.0, 2.0), (16.0, -2.5), (5.0, -10.0)]
    grown = sorted(p.radius for p in xy.patches if p.get_gid() == "obstacle_inflated")
    # 0.5 + 1.7 for the sphere and the pillar, 1 + 1.7 for the moving pillar at both ends
    assert grown == pytest.approx([2.2, 2.2, 2.7, 2.7])
    # the moving pillar again at t = 46 s, 4.6 m on
    end = [p for p in xy.patches if p.get_gid() == "obstacle_end"]
    assert [tuple(p.center) for p in end] == [pytest.approx((9.6, -10.0))]
    assert "obstacle_motion" in _gids(figs["fig9_xy"])
    assert {"obstacle", "obstacle_inflated", "obstacle_motion"} <= set(
        _gids(figs["fig4_trajectory_3d"]))
    ax = figs["fig12_clearance"].axes[0]
    curves = [ln for ln in ax.lines if ln.get_label().startswith("obstacles[")]
    assert len(curves) == 3
    assert float(np.min(curves[0].get_ydata())) == pytest.approx(0.1, abs=1e-12)
    margin = [ln for ln in ax.lines if ln.get_gid() == "margin"]
    assert margin and margin[0].get_ydata()[0] == 0.3
    assert "stuck" in _gids(figs["fig12_clearance"])

    paths = render_figures([res], tmp_path / "figs")
    assert (tmp_path / "figs" / "fig12_clearance.png") in paths
    assert all(p.stat().st_size > 1000 for p in paths)


def test_figures_of_a_run_without_obstacles_have_none():
    from auvctl.plots import build_figures

    figs = build_figures([_synthetic(obstacles=False)])
    assert "fig12_clearance" not in figs
    assert not any(g and g.startswith("obstacle") for f in figs.values() for g in _gids(f))


def test_auvctl_plot_of_a_saved_log(tmp_path):
    from cli_helpers import invoke

    path = write_log(_synthetic(), tmp_path / "run.h5")
    r = invoke("plot", path, "-o", tmp_path / "figs")
    assert r.exit_code == 0, r.output
    assert "fig12_clearance.png" in r.output
    assert (tmp_path / "figs" / "fig12_clearance.png").stat().st_size > 1000


#: the pillar of tests/test_obstacles.py, nearer the start and passed in 50 s
PILLAR = (LONG_PILLAR.replace("duration = 120.0", "duration = 50.0")
          .replace("center = [10.0, 0.5]", "center = [6.0, 0.5]"))


@pytest.mark.closed_loop
def test_a_pillar_run_logs_its_obstacles_and_summarises_them(tmp_path):
    assert "duration = 50.0" in PILLAR and "[6.0, 0.5]" in PILLAR
    res = run_scenario(scenario_from_text(PILLAR))
    assert res.complete
    assert res.obstacle_slots.shape == (res.n, 4)
    assert set(np.unique(res.obstacle_slots)) <= {-1, 0}
    assert np.any(res.obstacle_slots == 0)  # the pillar came into reach
    back = read_log(write_log(res, tmp_path / "pillar.h5"))
    s = summarize(back)
    _same_summary(s, summarize(res))
    # the margin kept to 1 cm (the measured pass: 0.301 m), and past the pillar
    assert s["clearance_min"] > 0.29
    assert s["time_in_margin"] < 1.0
    assert s["path_length"] > 12.0 and s["path_length_reference"] == pytest.approx(12.5,
                                                                                   abs=0.05)
    assert s["obstacle_status"] == "clear"
    np.testing.assert_array_equal(back.obstacle_active_rows, res.obstacle_active_rows)
