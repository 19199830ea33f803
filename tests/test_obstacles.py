"""Obstacles: the scenario's tables and their checks, the QPs' half-space rows (against
hand-computed ones), DAQP against Clarabel on the same condensed QP, and a pillar passed
in closed loop (docs/obstacles.md)."""

from __future__ import annotations

import copy
from types import SimpleNamespace

import numpy as np
import pytest

from auvctl.controller.direct import DirectDAQP
from auvctl.controller.factory import build_controller
from auvctl.controller.obstacle_rows import ObstacleRows
from auvctl.controller.solve import CvxpySolve
from auvctl.errors import InputError
from auvctl.obstacles import AvoidanceSettings, Obstacle, clearance, obstacles_from
from auvctl.run import build_reference, run_scenario
from auvctl.scenario import scenario_from_dict, scenario_from_text
from auvctl.vehicle import load_vehicle

#: a 20 m line past a pillar 0.5 m off it (the Naminow-D: hull 1.4 m, margin 0.3 m)
PILLAR = """
name = "pillar"
[simulation]
duration = 120.0
[reference]
type = "waypoints"
points = [[0.0, 0.0, 0.0], [20.0, 0.0, 0.0]]
speed = 0.25
[solver]
preset = "fast"
[[obstacles]]
shape = "cylinder"
center = [10.0, 0.5]
radius = 0.5
"""


def _pillar() -> dict:
    import tomllib

    return tomllib.loads(PILLAR)


def _problem(data: dict) -> str:
    with pytest.raises(InputError) as exc:
        scenario_from_dict(data, "test")
    return str(exc.value)


def _with_obstacle(**changes) -> dict:
    data = _pillar()
    data["obstacles"][0].update(changes)
    return data


def test_start_or_dock_inside_an_inflated_obstacle_is_refused():
    # 1.4 m hull + 0.3 m margin: the start at 1 m from a 0.5 m pillar is inside
    msg = _problem(_with_obstacle(center=[1.0, 0.5]))
    assert "obstacles[0]" in msg and "start position" in msg
    msg = _problem(_with_obstacle(center=[19.0, 0.0]))
    assert "obstacles[0]" in msg and "docking position" in msg
    # a sphere that crosses the dock only at t = 40 s (it starts 20 m off, at 0.5 m/s)
    msg = _problem(_with_obstacle(shape="sphere", center=[20.0, -20.0, 0.0],
                                  velocity=[0.0, 0.5, 0.0]))
    assert "obstacles[0]" in msg and "at some time of the run" in msg
    # the same sphere 2 m below the dock's depth passes at 2 m > 0.5 + 1.7: accepted
    scenario_from_dict(_with_obstacle(shape="sphere", center=[20.0, -20.0, 2.3],
                                      velocity=[0.0, 0.5, 0.0]), "test")


def test_obstacle_keys_are_checked():
    assert "obstacles[0].z_range" in _problem(_with_obstacle(z_range=[3.0, 1.0]))
    assert "obstacles[0].center" in _problem(_with_obstacle(shape="sphere"))
    data = _pillar()
    del data["solver"]  # the sparse formulation carries the rows too
    assert scenario_from_dict(data, "test").scenario.solver.formulation == "sparse"


def test_a_scenario_without_obstacles_reads_as_before():
    data = _pillar()
    del data["obstacles"]
    text = scenario_from_dict(data, "test").text
    assert "obstacles" not in text and "avoidance" not in text
    s = scenario_from_text(PILLAR).scenario
    assert scenario_from_text(s.to_toml()).scenario == s


def test_signed_clearance_of_a_cut_cylinder():
    o = Obstacle.from_settings(scenario_from_text(PILLAR).scenario.obstacles[0])
    o = Obstacle(o.shape, o.center, o.radius, o.velocity, np.array([-1.0, 1.0]))
    p = np.array([[10.0, 0.5, 0.0], [13.0, 0.5, 0.0], [13.0, 4.5, 3.0], [10.0, 0.5, 4.0]])
    # inside (0.5 m from the side, 1 m from the caps), beside, off the rim's edge, below
    np.testing.assert_allclose(o.distance(p, 0.0), [-0.5, 2.5, np.hypot(4.5, 2.0), 3.0])
    np.testing.assert_allclose(clearance([o], p[1:2], np.zeros(1), 1.4), [[1.1]])


def _fake_prediction(points: np.ndarray, n: int = 3) -> SimpleNamespace:
    """A prediction whose stage positions are ``points + Gamma u`` with ``Gamma`` the
    identity on the first three entries of ``u`` at every stage."""
    N = len(points)
    X = np.zeros((N, 12))
    X[:, :3] = points
    Gx = np.zeros((N, 12, n))
    Gx[:, :3, :3] = np.eye(3)
    return SimpleNamespace(X_free=X, DX_free=np.zeros((N, 12)), Gx=Gx.reshape(12 * N, n),
                           tau_scale=np.ones(1))


def test_half_space_rows_by_hand():
    # a sphere of radius 1 at (5, 0, 0), hull 0.2 + margin 0.3; stages at (2, 0, 0) and
    # (5, 3, 0): the rows x <= 5 - 1.5 and y >= 1.5 (normals -x, +y)
    sphere = Obstacle("sphere", np.array([5.0, 0.0, 0.0]), 1.0, np.zeros(3),
                      np.array([-np.inf, np.inf]))
    rows = ObstacleRows([sphere], 0.2, AvoidanceSettings(max_in_reach=2), 0.1, 2, 1, 20.0)
    A, up = rows.rows(_fake_prediction(np.array([[2.0, 0, 0], [5.0, 3.0, 0]])))
    # -n^T (p + u) <= n^T p - (n^T c + 1.5)
    np.testing.assert_allclose(A[:2], [[1.0, 0, 0], [0, -1.0, 0]])
    np.testing.assert_allclose(up[:2], [-2.0 + 3.5, 3.0 - 1.5])
    assert np.all(A[2:] == 0) and np.all(up[2:] == 1.0)  # the unused slot
    assert list(rows.slots) == [0, -1]


def test_moving_sphere_rows_follow_its_predicted_centre():
    # at 1 m/s along +y from (5, -1, 0) at t = 10 s: at stages t + 0.5 and t + 1.0 its
    # centre is at y = -0.5 and 0; the stages sit at (5, 3, 0): y >= c_y + 1.5
    sphere = Obstacle("sphere", np.array([5.0, -11.0, 0.0]), 1.0, np.array([0.0, 1.0, 0.0]),
                      np.array([-np.inf, np.inf]))
    rows = ObstacleRows([sphere], 0.2, AvoidanceSettings(max_in_reach=1), 0.5, 2, 1, 20.0)
    rows.begin_step(10.0, None)
    A, up = rows.rows(_fake_prediction(np.array([[5.0, 3.0, 0], [5.0, 3.0, 0]])))
    np.testing.assert_allclose(A, [[0, -1.0, 0], [0, -1.0, 0]])
    np.testing.assert_allclose(up, [3.0 - (-0.5 + 1.5), 3.0 - (0.0 + 1.5)])


def test_obstacles_out_of_reach_are_pruned():
    far = Obstacle("sphere", np.array([50.0, 0.0, 0.0]), 1.0, np.zeros(3),
                   np.array([-np.inf, np.inf]))
    near = Obstacle("sphere", np.array([3.0, 0.0, 0.0]), 1.0, np.zeros(3),
                    np.array([-np.inf, np.inf]))
    # reach: 2 stages of 0.1 s at 20 m/s = 4 m
    rows = ObstacleRows([far, near], 0.2, AvoidanceSettings(max_in_reach=2), 0.1, 2, 1, 20.0)
    rows.rows(_fake_prediction(np.zeros((2, 3))))
    assert list(rows.slots) == [1, -1]


def _mpc_near_the_pillar(r: tuple = (9.5, 0.3)):
    """The pillar scenario's controller with its MPC written at (7.5, 0, 0), 0.25 m/s,
    aiming at ``r`` (default behind the pillar's inflated face)."""
    s = scenario_from_text(PILLAR).scenario
    vehicle = load_vehicle(s.vehicle)
    ctrl = build_controller(s, vehicle, build_reference(s))
    x = np.zeros(12)
    x[0], x[6] = 7.5, 0.25
    ctrl.options.obstacles.begin_step(30.0, None)
    model, _ = ctrl._model(x)
    ctrl.mpc.update(model, x, x, np.zeros(6), np.array([*r, 0, 0, 0, 0]), False)
    return ctrl


@pytest.mark.parametrize("r", [(7.9, -1.0), (9.5, 0.3)])
def test_daqp_and_clarabel_agree_with_the_rows(r):
    # without a previous plan the rows are tangent to the inflated pillar (2.2 m) where
    # the free response (straight on at 0.25 m/s) meets its normals: (7.9, -1.0) lies
    # 2.40 m from the pillar's axis along the last stage's normal, outside that row;
    # (9.5, 0.3) inside the pillar: y(k+N|k) = r then needs the slack
    ctrl = _mpc_near_the_pillar(r)
    qp = ctrl.mpc
    assert DirectDAQP()(qp.dense).status.name == "OPTIMAL"
    plan_daqp, slack_daqp = qp.plan().copy(), qp.obstacle_slack()
    pos_daqp = qp.predicted_positions()
    qp.dense.direct_solution = None
    rec = CvxpySolve("CLARABEL")(qp.problem, qp.variables)
    assert rec.status.name == "OPTIMAL"
    # the plans in N against tau_max = 600 N, to the tolerance the plain QPs' sparse
    # and condensed forms are held to (Clarabel's interior point, R = 0.05 a shallow cost)
    np.testing.assert_allclose(qp.plan(), plan_daqp, atol=1e-3 * 600.0)
    np.testing.assert_allclose(qp.predicted_positions(), pos_daqp, atol=1e-3)
    assert abs(qp.obstacle_slack() - slack_daqp) < 1e-6
    pillar = obstacles_from(scenario_from_text(PILLAR).scenario.obstacles)[0]
    gap = np.min(pillar.distance(pos_daqp, 30.0)) - 1.7
    if r[1] < 0:
        # a plan clear of the pillar exists: the exact penalty leaves no slack, and every
        # stage keeps its row, so (the rows are tangent planes) lies outside the
        # inflated pillar
        assert slack_daqp < 1e-9 and gap >= -1e-6
    else:
        # no such plan: the slack makes the QP feasible, and it is what the rows lack
        assert slack_daqp > 0.5 and gap >= -slack_daqp - 1e-6


@pytest.mark.closed_loop
def test_a_pillar_is_passed_with_clearance():
    loaded = scenario_from_text(PILLAR)
    res = run_scenario(loaded)
    s = loaded.scenario
    hull = load_vehicle(s.vehicle).spec.hull_radius
    c = clearance(obstacles_from(s.obstacles), res.eta[:, :3], res.time, hull)
    # the hull sphere stays clear; the margin (0.3 m) holds up to 1 cm
    assert c.min() > 0.29
    # past the pillar and docked at the line's end, within 1 mm
    assert np.linalg.norm(res.eta[-1, :3] - [20.0, 0.0, 0.0]) < 1e-3
    assert copy.deepcopy(res.eta[:, 1]).min() < -1.0  # it went round, on the far side
