"""The governor's aim round obstacles and the stuck monitor (auvctl.controller.lookahead):
the aim's geometry against a hand construction of the tangent, the passing side kept over
an encounter, a crossing obstacle passed behind; in closed loop, a dead end that ends
"stuck" at the margin, and the two shipped scenarios among obstacles against their goals
(docs/obstacles.md)."""

from __future__ import annotations

import numpy as np
import pytest

from auvctl.controller.lookahead import LookAhead, StuckMonitor
from auvctl.metrics import summarize
from auvctl.obstacles import Obstacle, clearance, obstacles_from
from auvctl.run import run_scenario
from auvctl.scenario import load_scenario, scenario_from_text
from auvctl.vehicle import load_vehicle


def _pillar(x: float, y: float, radius: float = 1.0, velocity=(0.0, 0.0, 0.0)) -> Obstacle:
    return Obstacle("cylinder", np.array([x, y, 0.0]), radius, np.asarray(velocity, float),
                    np.array([-np.inf, np.inf]))


def test_a_free_line_keeps_the_goal():
    la = LookAhead([_pillar(10.0, 5.0)], grow=1.7)
    goal = np.array([4.0, 0.0, 1.0])
    assert np.array_equal(la.aim(0.0, np.zeros(3), goal), goal)
    assert la.sides == {}


def test_the_aim_lies_on_the_tangent_to_the_detour_circle():
    # a pillar of radius 1 m at (5, 0.2), grown by 1.7 m, the detour circle 0.3 m more:
    # R = 3 m; from the origin (D = |c| = 5.004 m) the tangent makes asin(R / D) with the
    # line of sight, and the centre lies left of the line to the goal (+y), so the aim
    # passes right (-y)
    c = np.array([5.0, 0.2, 0.0])
    la = LookAhead([_pillar(*c[:2])], grow=1.7, clearance=0.3, min_distance=0.5)
    p, goal = np.zeros(3), np.array([10.0, 0.0, 0.0])
    aim = la.aim(0.0, p, goal)  # no future: the pace is min_distance
    R, D = 3.0, np.linalg.norm(c)
    assert np.linalg.norm(aim - p) == pytest.approx(0.5, abs=1e-12)
    # the line p -> aim is tangent: its distance from the centre is R
    u = (aim - p) / np.linalg.norm(aim - p)
    dist = np.linalg.norm(np.cross(c - p, u))
    assert dist == pytest.approx(R, abs=1e-9)
    angle = np.arccos(u @ (c / D))
    assert angle == pytest.approx(np.arcsin(R / D), abs=1e-12)
    assert aim[1] < 0.0


def test_the_side_is_kept_over_an_encounter_and_forgotten_after_it():
    la = LookAhead([_pillar(5.0, 0.2)], grow=1.7)
    p = np.zeros(3)
    first = la.aim(0.0, p, np.array([10.0, 0.0, 0.0]))
    # the goal moves to the other side of the centre: the encounter keeps its side
    again = la.aim(0.1, p, np.array([10.0, 1.0, 0.0]))
    assert first[1] < 0 and again[1] < 0
    # far past the pillar (beyond twice the circle's radius) the encounter is over
    la.aim(0.2, np.array([20.0, 0.0, 0.0]), np.array([21.0, 0.0, 0.0]))
    assert la.sides == {}


def test_a_crossing_obstacle_is_passed_behind():
    # the sphere on the line of sight moves toward -y: pass it on +y, where it comes from
    o = Obstacle("sphere", np.array([5.0, 0.0, 0.0]), 1.0, np.array([0.0, -0.3, 0.0]),
                 np.array([-np.inf, np.inf]))
    aim = LookAhead([o], grow=1.7).aim(0.0, np.zeros(3), np.array([10.0, 0.0, 0.0]))
    assert aim[1] > 0.0


def test_inside_the_circle_and_heading_out_is_not_in_the_way():
    la = LookAhead([_pillar(0.0, 0.0)], grow=1.7)  # R = 3 m
    p = np.array([2.9, 0.0, 0.0])
    goal = np.array([3.5, 0.0, 0.0])  # straight away from the centre
    assert np.array_equal(la.aim(0.0, p, goal), goal)


def test_stuck_needs_slow_against_rows_without_progress_for_the_window():
    m = StuckMonitor(Ts=0.1, window=1.0, speed=0.05, progress=0.1)
    for _ in range(20):  # slow, against obstacles[0], the error steady: stuck at step 11
        status = m.update(0.01, 5.0, [0])
    assert status and "obstacles[0]" in m.reason
    assert not m.update(0.2, 5.0, [0])  # it moves again
    m2 = StuckMonitor(Ts=0.1, window=1.0)
    for k in range(30):  # slow but the error shrinks 0.02 m per step: progress
        assert not m2.update(0.01, 5.0 - 0.02 * k, [0])
    m3 = StuckMonitor(Ts=0.1, window=1.0)
    assert not any(m3.update(0.0, 5.0, []) for _ in range(30))  # no rows: waiting


DEAD_END = """
name = "dead_end"
[simulation]
duration = 100.0
[reference]
type = "waypoints"
points = [[0.0, 0.0, 0.0], [20.0, 0.0, 0.0]]
speed = 0.25
[workspace]
x = 30.0
y = 3.0
[solver]
preset = "fast"
[[obstacles]]
shape = "cylinder"
center = [10.0, 0.0]
radius = 2.0
"""


def _clearance(loaded, res):
    s = loaded.scenario
    hull = load_vehicle(s.vehicle).spec.hull_radius
    return clearance(obstacles_from(s.obstacles), res.eta[:, :3], res.time, hull)


@pytest.mark.closed_loop
def test_a_dead_end_ends_stuck_at_the_margin_without_contact():
    # the pillar grown by 1.7 m spans the whole corridor |y| <= 3 m: no way round
    loaded = scenario_from_text(DEAD_END)
    steps = []
    res = run_scenario(loaded, on_step=lambda k, n, t, out, dt: steps.append(out.obstacles))
    assert res.complete
    c = _clearance(loaded, res)
    assert c.min() > 0.29  # the margin, 0.3 m, to 1 cm
    assert steps[-1].stuck and "obstacles[0]" in steps[-1].reason
    # stopped, not oscillating: over the last 30 s the position moves less than 1 cm
    tail = res.eta[-300:, :3]
    assert np.ptp(tail, axis=0).max() < 0.01


def _goals(name: str) -> dict:
    """The run's summary (`auvctl.metrics.summarize`, the obstacle metrics checked by hand
    in tests/test_obstacle_log.py) and its docking error at the end."""
    loaded = load_scenario(f"scenarios/{name}.toml", ['solver.preset="fast"'])
    res = run_scenario(loaded)
    m = summarize(res)
    err = res.eta[-1] - res.desired[-1]
    return {"clearance": m["clearance_min"], "stall": m["stall_time_encounter_max"],
            "extra": m["path_length_extra_share"], "dock_m": np.linalg.norm(err[:3]),
            "dock_rad": np.abs(err[3:]).max(), "fallback": res.fallback_steps() / res.n,
            "complete": res.complete, "stuck": m["obstacle_status"]}


@pytest.mark.closed_loop
@pytest.mark.parametrize(("name", "least", "extra"), [("case1_obstacles", 0.15, 0.20),
                                                      ("case2_moving", 0.25, 0.15)])
def test_shipped_scenarios_among_obstacles_meet_their_goals(name, least, extra):
    g = _goals(name)
    assert g["complete"]
    assert g["clearance"] >= least
    assert g["stall"] <= 2.0
    assert 0.0 < g["extra"] <= extra
    assert g["dock_m"] <= 1e-3 and g["dock_rad"] <= 2e-3
    assert g["fallback"] <= 1e-3
    assert g["stuck"] == "clear"
