"""Obstacle layouts as a Monte Carlo study (docs/robustness.md#obstacle-layouts) and the
narrow-gap warning before a run (docs/obstacles.md#narrow-gaps): the pillars drawn in the
corridor, deterministic, clear of the start and the dock; ``--vary`` on an obstacle's
keys; gaps computed by hand."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import invoke

from auvctl.errors import InputError
from auvctl.layouts import Corridor, draw_pillars, layout_value, parse_layout
from auvctl.log import read_log
from auvctl.montecarlo import plan_draws, run_montecarlo, variant_stats
from auvctl.obstacles import Obstacle, ObstacleSettings, narrow_gaps
from auvctl.scenario import load_scenario
from auvctl.study import RunRow

#: an 8 m line along x at depth 0, docked at its end (the held last waypoint): 40 s
LINE = """
name = "line_pillars"
[simulation]
duration = 40.0
[reference]
type = "waypoints"
points = [[0.0, 0.0, 0.0], [8.0, 0.0, 0.0]]
speed = 0.25
[solver]
preset = "fast"
[disturbance.current]
enabled = false
[disturbance.waves]
enabled = false
[[obstacles]]
shape = "cylinder"
center = [4.0, 2.5]
radius = 0.5
"""
#: the Naminow-D's hull_radius and the default margin, m
GROW = 1.4 + 0.3


@pytest.fixture
def line(tmp_path: Path) -> str:
    path = tmp_path / "line.toml"
    path.write_text(LINE)
    return str(path)


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    h = np.clip((p - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + h * (b - a))))


def test_a_layout_is_deterministic_per_seed_and_draw(line):
    corridor = Corridor.of(load_scenario(line).scenario)
    layout = parse_layout("pillars:3-6")
    first = [layout_value(layout, corridor, i, seed=7) for i in range(5)]
    assert first == [layout_value(layout, corridor, i, seed=7) for i in range(5)]
    assert first != [layout_value(layout, corridor, i, seed=8) for i in range(5)]
    # draw 3's layout depends on its index only, not on the draws before it
    assert layout_value(layout, corridor, 3, seed=7) == first[3]


def test_the_pillars_lie_in_the_corridor_and_keep_the_start_and_the_dock_clear(line):
    corridor = Corridor.of(load_scenario(line).scenario)
    layout = parse_layout("pillars:4-6,radius=0.5-1.5,corridor=2.5")
    start, dock = np.zeros(2), np.array([8.0, 0.0])
    blocked_first = 0
    for i in range(40):
        pillars = layout_value(layout, corridor, i, seed=0)
        assert 4 <= len(pillars) <= 6
        for p in pillars:
            c = np.array(p["center"])
            assert p["shape"] == "cylinder" and "z_range" not in p  # every depth
            assert 0.5 <= p["radius"] <= 1.5
            # the line's xy-track is the segment from (0, 0) to (8, 0)
            assert _segment_distance(c, start, dock) <= 2.5
            # the inflated pillar (radius + 1.7 m) holds neither the start nor the dock
            assert np.linalg.norm(c - start) - p["radius"] >= GROW
            assert np.linalg.norm(c - dock) - p["radius"] >= GROW
        # the stream's first layout, before any redraw: the check had something to do
        first = draw_pillars(layout, corridor, np.random.default_rng([0, i, 1]))
        blocked_first += corridor.blocked(first)
    assert blocked_first > 5


def test_a_layout_round_the_spiral_lies_round_its_xy_track():
    # Case 1: a circle of 10 m round the origin (350 s at 0.03 rad/s: more than a turn),
    # the start (2, 8) joined to the spiral's start (0, 10), the docking line to (-9, -12)
    s = load_scenario("case1_spiral", ["solver.preset=fast"]).scenario
    corridor = Corridor.of(s)
    p_end = 10.0 * np.array([math.sin(0.03 * 350.0), math.cos(0.03 * 350.0)])
    for i in range(20):
        for p in layout_value(parse_layout("pillars:3-6"), corridor, i, seed=1):
            c = np.array(p["center"])
            d = min(abs(np.linalg.norm(c) - 10.0),
                    _segment_distance(c, np.array([2.0, 8.0]), np.array([0.0, 10.0])),
                    _segment_distance(c, p_end, np.array([-9.0, -12.0])))
            assert d <= 3.0 + 1e-9


def test_the_layout_text_is_checked():
    assert parse_layout("pillars:4").n_min == parse_layout("pillars:4").n_max == 4
    for bad in ("pillars", "cubes:3", "pillars:6-3", "pillars:0-2", "pillars:2.5",
                "pillars:3,radius=0-1", "pillars:3,corridor=-1", "pillars:3,size=2"):
        with pytest.raises(InputError, match="--layout"):
            parse_layout(bad)


def test_vary_on_an_obstacles_keys_changes_the_scenario_as_asked(line, tmp_path):
    plan = plan_draws(line, ["obstacles[0].radius=0.2:0.6", "obstacles[0].center[1]=2:3"],
                      4, tmp_path / "runs")
    for task in plan.tasks:
        s = load_scenario(task.scenario, task.overrides).scenario
        (o,) = s.obstacles
        assert o.radius == task.values["obstacles[0].radius"] and 0.2 <= o.radius <= 0.6
        assert o.center == [4.0, task.values["obstacles[0].center[1]"]]
    assert len({t.values["obstacles[0].radius"] for t in plan.tasks}) == 4
    with pytest.raises(InputError, match="not a scalar"):
        plan_draws(line, ["obstacles[0].center=2:3"], 2, tmp_path / "runs")
    with pytest.raises(InputError, match="past the array"):
        plan_draws(line, ["obstacles[1].radius=0.2:0.6"], 2, tmp_path / "runs")


def _cylinder(x: float, y: float, r: float = 0.5) -> Obstacle:
    return Obstacle.from_settings(ObstacleSettings(shape="cylinder", center=[x, y], radius=r))


#: the line's path, 0 to 20 m along x at 0.25 m/s
PATH = np.c_[np.linspace(0.0, 20.0, 201), np.zeros(201), np.zeros(201)]
TIMES = np.linspace(0.0, 80.0, 201)


def test_a_gap_narrower_than_the_inflated_hull_on_the_path_is_reported():
    # two pillars of 0.5 m with axes 3 m apart: surfaces 2 m apart < 2 (1.4 + 0.3) = 3.4
    (msg,) = narrow_gaps([_cylinder(10.0, 1.5), _cylinder(10.0, -1.5)], PATH, TIMES, 1.4, 0.3)
    assert msg.startswith("obstacles[0] and obstacles[1]: a gap of 2 m at [10, 0, 0] m")
    assert "= 3.4 m: the vehicle cannot pass between them" in msg
    # 4 m apart: wide enough
    assert narrow_gaps([_cylinder(10.0, 2.5), _cylinder(10.0, -2.5)], PATH, TIMES, 1.4,
                       0.3) == []
    # 2 m apart, but 20 m off the path
    assert narrow_gaps([_cylinder(10.0, 21.5), _cylinder(10.0, 18.5)], PATH, TIMES, 1.4,
                       0.3) == []
    # overlapping pillars are one solid: no gap between them
    assert narrow_gaps([_cylinder(10.0, 0.3), _cylinder(10.0, -0.3)], PATH, TIMES, 1.4,
                       0.3) == []


def test_a_gap_to_a_workspace_face_and_a_moving_gap_are_reported():
    box = (np.array([-np.inf, -1.0, -np.inf]), np.full(3, np.inf))
    # the pillar's surface at y = 1, the face y = -1: 2 m
    (msg,) = narrow_gaps([_cylinder(10.0, 1.5)], PATH, TIMES, 1.4, 0.3, box)
    assert msg.startswith("obstacles[0] and the workspace face y = -1 m: a gap of 2 m "
                          "at [10, 0, 0] m")
    # a sphere of 0.5 m moving at 0.25 m/s in y toward a pillar at y = 1.5: the gap,
    # surface to surface 1.0 - (y_c + 0.5), is first below 3.4 m when its centre y_c is
    # past -2.9 m, at t = (-2.9 + 11.5) / 0.25 = 34.4 s (the path's times: every 0.4 s)
    sphere = Obstacle.from_settings(ObstacleSettings(
        shape="sphere", center=[10.0, -11.5, 0.0], radius=0.5, velocity=[0.0, 0.25, 0.0]))
    (msg,) = narrow_gaps([_cylinder(10.0, 1.5), sphere], PATH, TIMES, 1.4, 0.3)
    t = float(msg.split("at t = ")[1].split(" s")[0])
    assert 34.4 <= t <= 34.8


def test_validate_warns_of_a_narrow_gap_and_still_exits_0(tmp_path):
    path = tmp_path / "gap.toml"
    path.write_text(LINE.replace("center = [4.0, 2.5]", "center = [4.0, 1.5]")
                    + '[[obstacles]]\nshape = "cylinder"\ncenter = [4.0, -1.5]\nradius = 0.5\n')
    r = invoke("validate", path)
    assert r.exit_code == 0
    assert "obstacles[0] and obstacles[1]: a gap of 2 m at [4, 0, 0] m" in r.output
    # the line's own pillar, alone: no gap
    path.write_text(LINE)
    r = invoke("validate", path)
    assert r.exit_code == 0 and "gap" not in r.output
    # the summary's obstacles row: the shapes and the inflation, 1.4 m + 0.3 m
    assert "1 cylinder; grown by hull_radius 1.4 m + margin 0.3 m" in " ".join(r.output.split())


def _row(stem: str, **metrics) -> RunRow:
    return RunRow(log=f"/x/{stem}.h5", variant="scenario", metrics={"complete": True,
                                                                      **metrics})


def test_the_study_counts_contact_and_stuck_runs_and_skips_missing_metrics():
    rows = [_row("draw000", clearance_min=0.31, obstacle_status="clear"),
            _row("draw001", clearance_min=-0.02, obstacle_status="stuck since t = 30 s",
                 stuck_reason="slow against obstacles[2] for 20 s"),
            _row("draw002", clearance_min=0.0, obstacle_status="stuck since t = 41 s")]
    (s,) = variant_stats(rows, ["scenario"], {}, ("clearance_min", "slack_max"))
    assert (s.cleared, s.contact) == (3, 2)
    assert s.stuck == [("draw001", "slow against obstacles[2] for 20 s"), ("draw002", "")]
    assert s.worst["clearance_min"] == -0.02  # smaller is worse
    assert math.isnan(s.median["slack_max"])  # no run has it: the table leaves it out
    (s,) = variant_stats([_row("draw000")], ["scenario"], {}, ("clearance_min",))
    assert (s.cleared, s.contact, s.stuck) == (0, 0, [])


@pytest.mark.closed_loop
def test_a_small_layout_study_runs_and_each_run_can_be_rerun_alone(line, tmp_path):
    res = run_montecarlo(line, draws=2, layout="pillars:1-2", workers=2,
                         outdir=tmp_path / "mc")
    assert res.failed == [] and res.keys == ["obstacles"]
    assert res.layout == "pillars:1-2,radius=0.5-1.5,corridor=3"
    for row in res.rows:
        # the summary's obstacles text, set on the scenario alone, is the run's scenario
        again = load_scenario(line, [f"obstacles={row.texts['obstacles']}"])
        assert again.text == read_log(row.log).metadata["scenario"]
        assert 1 <= len(again.scenario.obstacles) <= 2
    header = (tmp_path / "mc" / "summary.csv").read_text().splitlines()[0].split(",")
    assert header[:4] == ["draw", "variant", "seed", "obstacles"]
