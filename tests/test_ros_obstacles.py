"""Obstacles over ROS 2 (docs/ros.md#obstacles): the markers to and from the project's
obstacles (NED and ENU), the book's velocity estimates, and the controller node in a
process of its own taking, using, rejecting and deleting them.

DDS discovery stays on this machine (tests/conftest.py, as for tests/test_ros.py).
"""

from __future__ import annotations

import math
import os
import re
import subprocess
from types import SimpleNamespace

import numpy as np
import pytest

if os.environ.get("CI"):
    import rclpy  # CI installs the [ros] extra: these tests run there, never skipped
    import visualization_msgs.msg  # noqa: F401
else:
    rclpy = pytest.importorskip("rclpy", reason="needs the [ros] extra")
    pytest.importorskip("visualization_msgs.msg", reason="needs the [ros] extra")

import test_ros as lock_step  # the ROS tests' helpers: the nodes' processes, spinning
from std_msgs.msg import Header
from visualization_msgs.msg import Marker, MarkerArray

from auvctl.controller.factory import build_controller
from auvctl.controller.obstacle_rows import ObstacleRows
from auvctl.obstacles import AvoidanceSettings, Obstacle
from auvctl.ros import markers
from auvctl.ros.frames import A_WORLD, quat_from_euler
from auvctl.run import build_reference, build_run
from auvctl.scenario import scenario_from_text
from auvctl.vehicle import load_vehicle

ros = lock_step.ros  # the rclpy context on the test run's own domain (a fixture)
AUVCTL, spin_until, start, stop = (lock_step.AUVCTL, lock_step.spin_until, lock_step.start,
                                   lock_step.stop)

EVERY_DEPTH = np.array([-np.inf, np.inf])

#: a 20 m line along north at 0.25 m/s (the Naminow-D, the fast preset)
LINE = """
name = "line"
[simulation]
duration = 20.0
[reference]
type = "waypoints"
points = [[0.0, 0.0, 0.0], [20.0, 0.0, 0.0]]
speed = 0.25
[solver]
preset = "fast"
"""
#: a pillar just ahead, 0.2 m off the line: its rows shape the plan from step 3 on
PILLAR_TOML = """
[[obstacles]]
shape = "cylinder"
center = [2.1, 0.2]
radius = 0.3
z_range = [-5.0, 5.0]
"""


def grow() -> float:
    """hull_radius + margin of the Naminow-D at the default margin, m."""
    return load_vehicle().spec.hull_radius + AvoidanceSettings().margin


def pillar() -> Obstacle:
    return Obstacle("cylinder", np.array([2.1, 0.2, 0.0]), 0.3, np.zeros(3),
                    np.array([-5.0, 5.0]))


def marker(kind: int, position, scale, *, frame: str = "map", key=("test", 0),
           stamp_ns: int = 0, q=(0.0, 0.0, 0.0, 1.0), action: int = Marker.ADD) -> Marker:
    from auvctl.ros import wire

    m = Marker(header=Header(stamp=wire.stamp(stamp_ns), frame_id=frame), ns=key[0],
               id=key[1], type=kind, action=action)
    m.pose.position.x, m.pose.position.y, m.pose.position.z = (float(v) for v in position)
    o = m.pose.orientation
    o.x, o.y, o.z, o.w = q
    m.scale.x, m.scale.y, m.scale.z = (float(v) for v in scale)
    return m


# ---------------------------------------------------------------------------------------
# the conversions, without ROS processes


@pytest.mark.parametrize("frames", ["ned", "enu"])
def test_obstacles_round_trip_through_their_markers(frames):
    """Obstacle -> marker -> obstacle gives the same solid and motion, in both frame
    conventions; and the marker is placed as the frames say (ENU: (y, x, -z) of NED)."""
    world = "map" if frames == "enu" else "map_ned"
    cases = [
        Obstacle("sphere", np.array([1.0, 2.0, 3.0]), 0.5, np.array([0.1, -0.2, 0.05]),
                 EVERY_DEPTH),
        Obstacle("cylinder", np.array([4.0, -1.0, 0.0]), 0.75, np.array([0.0, 0.3, -0.1]),
                 np.array([-2.0, 5.0])),
        Obstacle("cylinder", np.array([-3.0, 6.0, 0.0]), 1.25, np.zeros(3), EVERY_DEPTH),
    ]
    t = 2.5  # s: the marker shows the obstacle then
    for o in cases:
        m = markers.marker_of_obstacle(o, t, frames, Header(frame_id=world), ("k", 3))
        p = np.array([m.pose.position.x, m.pose.position.y, m.pose.position.z])
        c = o.center_at(t)
        if o.shape == "cylinder":  # the axis half-way up its span (0: every depth)
            c[2] = 0.0 if np.isinf(o.z_range[0]) else 0.5 * sum(o.z_range) + t * o.velocity[2]
        assert np.array_equal(p, A_WORLD @ c if frames == "enu" else c)
        assert m.scale.x == m.scale.y == 2 * o.radius
        s = markers.sighting_of_marker(m, frames, world, 7)
        back = markers.rebased(s.obstacle(o.velocity), t)
        assert back.shape == o.shape and back.radius == o.radius
        np.testing.assert_allclose(back.center, o.center, rtol=0, atol=1e-12)
        np.testing.assert_allclose(back.z_range, o.z_range, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(back.velocity, o.velocity)
    # a cut cylinder's ENU marker: centre z = -(-2 + 5)/2 - 2.5 (-0.1) (z up), height 7
    m = markers.marker_of_obstacle(cases[1], t, "enu", Header(frame_id="map"), ("k", 3))
    assert (m.pose.position.z, m.scale.z) == pytest.approx((-1.25, 7.0), abs=1e-12)


def test_the_inflated_marker_is_grown_by_hull_and_margin():
    o = Obstacle("cylinder", np.array([4.0, -1.0, 0.0]), 0.75, np.zeros(3),
                 np.array([-2.0, 5.0]))
    m = markers.marker_of_obstacle(o, 0.0, "ned", Header(frame_id="map_ned"), ("k", 1),
                                   grow=1.7)
    assert (m.scale.x, m.scale.y, m.scale.z) == pytest.approx((4.9, 4.9, 10.4), abs=1e-12)
    tall = Obstacle("cylinder", np.zeros(3), 1.0, np.zeros(3), EVERY_DEPTH)
    m = markers.marker_of_obstacle(tall, 0.0, "ned", Header(frame_id="map_ned"), ("k", 1),
                                   grow=1.7, unbounded_height=markers.UNBOUNDED_HEIGHT)
    assert m.scale.z == markers.UNBOUNDED_HEIGHT and m.scale.x == pytest.approx(5.4)


def test_a_vertical_cylinder_may_be_yawed_or_upside_down():
    for q in (quat_from_euler(0.0, 0.0, 0.7), quat_from_euler(math.pi, 0.0, 0.2)):
        s = markers.sighting_of_marker(marker(Marker.CYLINDER, (1, 2, 3), (2, 2, 4), q=q),
                                       "enu", "map", 0)
        # ENU (1, 2, 3) is NED (2, 1, -3); a height of 4 m about it
        assert s.shape == "cylinder" and s.radius == 1.0 and s.half_height == 2.0
        assert np.array_equal(s.position, [2.0, 1.0, -3.0])
        np.testing.assert_array_equal(s.obstacle(np.zeros(3)).z_range, [-5.0, -1.0])
    s = markers.sighting_of_marker(marker(Marker.CYLINDER, (1, 2, 3), (2, 2, math.inf)),
                                   "enu", "map", 0)
    assert s.half_height == math.inf and np.array_equal(s.obstacle(np.zeros(3)).z_range,
                                                        EVERY_DEPTH)


@pytest.mark.parametrize(("m", "reason"), [
    (marker(Marker.CUBE, (0, 0, 0), (1, 1, 1)), "marker type 1 (CUBE)"),
    (marker(Marker.SPHERE, (0, 0, 0), (1, 1, 1), frame="map_ned"),
     "frame 'map_ned', not the world frame 'map'"),
    (marker(Marker.SPHERE, (0, 0, 0), (1, 1, 1.5)), "non-uniform scale"),
    (marker(Marker.CYLINDER, (0, 0, 0), (1, 2, 1)), "non-uniform scale"),
    (marker(Marker.SPHERE, (0, 0, 0), (1, 1, math.inf)), "non-finite"),
    (marker(Marker.CYLINDER, (0, 0, 0), (-1, -1, 1)), "positive"),
    (marker(Marker.SPHERE, (0, math.nan, 0), (1, 1, 1)), "non-finite"),
    (marker(Marker.SPHERE, (0, 0, 0), (1, 1, 1), q=(0, 0, 0, 1.2)), "not 1"),
    (marker(Marker.CYLINDER, (0, 0, 0), (1, 1, 1), q=tuple(quat_from_euler(0.1745, 0, 0))),
     "tilted 10 deg off the vertical"),
])
def test_markers_that_are_no_obstacle_are_rejected_with_the_reason(m, reason):
    with pytest.raises(ValueError, match=re.escape(reason)):
        markers.sighting_of_marker(m, "enu", "map", 0)


def test_the_book_estimates_velocity_from_two_stamps():
    book = markers.ObstacleBook()
    key = ("moving", 7)

    def seen(p, ns):
        return markers.sighting_of_marker(marker(Marker.SPHERE, p, (1, 1, 1), frame="map_ned"),
                                          "ned", "map_ned", ns)

    first = book.proposed(key, seen((10.0, 10.0, 3.0), 100_000_000_000))
    assert np.array_equal(first.obstacle.velocity, np.zeros(3))  # a first sighting: at rest
    book.put(key, first)
    assert book.proposed(key, seen((10.0, 10.0, 3.0), 100_000_000_000)) is None  # again
    second = book.proposed(key, seen((10.1, 10.05, 3.02), 100_500_000_000))
    np.testing.assert_allclose(second.obstacle.velocity, [0.2, 0.1, 0.04], rtol=0, atol=1e-9)
    book.put(key, second)
    with pytest.raises(ValueError, match="not after its last sighting"):
        book.proposed(key, seen((10.2, 10.1, 3.0), 100_200_000_000))
    # on the scenario's clock (t = 0 at the stamp 99.5 s), one second after the sighting
    (o,) = book.obstacles(99_500_000_000)
    np.testing.assert_allclose(o.center_at(2.0), [10.3, 10.15, 3.06], rtol=0, atol=1e-9)
    book.put(("other", 1), first)
    book.put(("moving", 8), first)
    assert book.delete_all("moving") == 2 and list(book.entries) == [("other", 1)]
    assert not book.delete(key) and book.delete_all() == 1


def test_set_obstacles_replaces_the_list_everyone_holds():
    """`ObstacleRows.set_obstacles`: the same list object (whoever keeps a reference
    sees the new set), the step's geometry computed again, the block's size kept."""
    far = Obstacle("sphere", np.array([50.0, 0.0, 0.0]), 1.0, np.zeros(3), EVERY_DEPTH)
    near = Obstacle("sphere", np.array([3.0, 0.0, 0.0]), 1.0, np.zeros(3), EVERY_DEPTH)
    rows = ObstacleRows([far], 0.2, AvoidanceSettings(max_in_reach=2), 0.1, 2, 1, 20.0)
    held = rows.obstacles
    N = 2
    X = np.zeros((N, 12))
    Gx = np.zeros((N, 12, 3))
    Gx[:, :3, :3] = np.eye(3)
    pred = SimpleNamespace(X_free=X, DX_free=np.zeros((N, 12)), Gx=Gx.reshape(12 * N, 3),
                           tau_scale=np.ones(1))
    rows.begin_step(0.0, None)
    A, _ = rows.rows(pred)
    assert list(rows.slots) == [-1, -1] and not np.any(A)
    rows.set_obstacles([far, near])  # within the same step: not the cached geometry
    A, up = rows.rows(pred)
    assert held is rows.obstacles and [id(o) for o in held] == [id(far), id(near)]
    assert list(rows.slots) == [1, -1]
    # the row x <= 3 - 1 - (0.2 + 0.3) at both stages (normal -x, at the origin)
    np.testing.assert_allclose(A[:2], [[1.0, 0, 0], [1.0, 0, 0]])
    np.testing.assert_allclose(up[:2], [1.5, 1.5])
    assert A.shape == (2 * N, 3)


# ---------------------------------------------------------------------------------------
# the controller node, in a process of its own


def state(k: int) -> np.ndarray:
    """Along the line at 0.2 m/s, toward the pillar."""
    return np.concatenate(([0.02 * k, 0.0, 0.0, 0.0, 0.0, 0.0], [0.2, 0, 0, 0, 0, 0]))


class Peer:
    """This process as the plant and the obstacles' source, in ``frames``."""

    def __init__(self, node, frames: str):
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseStamped, WrenchStamped
        from nav_msgs.msg import Odometry
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

        from auvctl.ros import wire

        self.node, self.frames = node, frames
        self.w = wire.WireSettings(frames, *wire.FRAME_IDS[frames], dict(wire.TOPICS))
        self.odom = node.create_publisher(Odometry, "odometry", 10)
        self.obstacles = node.create_publisher(MarkerArray, "obstacles", 10)
        self.goal = node.create_publisher(PoseStamped, "goal", 10)
        self.wrenches, self.diags, self.inflated = [], [], []
        node.create_subscription(WrenchStamped, "wrench", self.wrenches.append, 100)
        node.create_subscription(DiagnosticArray, "diagnostics", self.diags.append, 100)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        node.create_subscription(MarkerArray, "obstacles/inflated", self.inflated.append,
                                 latched)

    def ready(self, timeout: float = 60.0) -> bool:
        n = self.node
        return spin_until(n, lambda: n.count_subscribers("odometry") > 0
                          and n.count_subscribers("obstacles") > 0
                          and n.count_subscribers("goal") > 0 and self.inflated, timeout)

    def step(self, k: int, Ts: float = 0.1) -> np.ndarray | None:
        from auvctl.ros import wire

        ns = wire.ns_of_time(k * Ts)
        self.odom.publish(wire.odometry_msg(state(k), ns, self.w))
        got = lambda: [m for m in self.wrenches if wire.ns_of_stamp(m.header.stamp) == ns]  # noqa: E731
        spin_until(self.node, got, 60.0)
        return wire.tau_of_wrench(got()[0], self.frames) if got() else None

    def status(self, text: str, level=None, timeout: float = 10.0):
        """The first obstacles/goal status whose message holds ``text`` (None if none)."""
        def found():
            return [s for d in self.diags for s in d.status if text in s.message
                    and (level is None or s.level == level)]
        spin_until(self.node, found, timeout)
        return (found() or [None])[0]

    def inflated_with(self, n: int, timeout: float = 10.0) -> list[Marker]:
        """The obstacles of the last inflated set, once it holds ``n``."""
        def last():
            return [m for m in self.inflated[-1].markers if m.action == Marker.ADD]
        assert spin_until(self.node, lambda: len(last()) == n, timeout), self.inflated[-1]
        return last()


def test_the_node_takes_uses_rejects_and_deletes_obstacles(ros, tmp_path):
    """In ENU, a scenario without obstacles and ``take_obstacles:=true``: a pillar ahead
    on the path, published as a CYLINDER marker after step 0, shapes the wrenches of the
    next steps as an in-process controller given it at that step (to 1e-6 N, and unlike
    one without it); its inflated marker is radius + hull_radius + margin to 1e-9. A
    moving sphere's velocity comes from two stamps (to 1e-9); rejected with their reasons:
    an obstacle on the vehicle or on the goal, a CUBE, another frame, a stamp going back,
    and a goal inside the pillar; DELETE and DELETEALL remove them."""
    from diagnostic_msgs.msg import DiagnosticStatus
    from geometry_msgs.msg import PoseStamped

    from auvctl.ros import wire

    (tmp_path / "line.toml").write_text(LINE)
    ctl = start("ros", "control", "line.toml", "--ros-args", "-p", "take_obstacles:=true",
                "-p", "frames:=enu", log=tmp_path / "control.log")
    node = rclpy.create_node("test_obstacles_peer")
    peer = Peer(node, "enu")
    g = grow()
    try:
        assert peer.ready(), (tmp_path / "control.log").read_text()
        assert peer.inflated_with(0) == []  # latched: none yet
        taus = [peer.step(0)]
        assert taus[0] is not None, (tmp_path / "control.log").read_text()
        enu = lambda p: A_WORLD @ np.asarray(p, dtype=float)  # noqa: E731
        peer.obstacles.publish(MarkerArray(markers=[
            marker(Marker.SPHERE, enu([0.5, 0.0, 0.0]), (0.4,) * 3, key=("bad", 1)),
            marker(Marker.CUBE, enu([8.0, 0.0, 0.0]), (1, 1, 1), key=("bad", 2)),
            marker(Marker.SPHERE, [8.0, 0.0, 0.0], (1, 1, 1), frame="map_ned", key=("bad", 3)),
            marker(Marker.CYLINDER, enu([20.0, 0.5, 0.0]), (1, 1, 4), key=("bad", 4)),
            marker(Marker.CYLINDER, enu([2.1, 0.2, 0.0]), (0.6, 0.6, 10.0), key=("pillar", 1)),
        ]))
        ok = peer.status("1 obstacle(s) in use", DiagnosticStatus.OK)
        assert ok is not None, (tmp_path / "control.log").read_text()
        for key, reason in ((1, "the vehicle's position [0.0, 0.0, 0.0] m (NED) lies inside"),
                            (2, "marker type 1 (CUBE)"),
                            (3, "frame 'map_ned', not the world frame 'map'"),
                            (4, "the goal [20.0, 0.0, 0.0] m (NED) lies inside")):
            assert peer.status(f"obstacle 'bad'/{key} rejected: {reason}",
                               DiagnosticStatus.ERROR), reason
        (inflated,) = peer.inflated_with(1)
        assert inflated.ns == "inflated/pillar" and inflated.id == 1
        assert abs(inflated.scale.x - 2 * (0.3 + g)) < 1e-9
        assert abs(inflated.scale.y - 2 * (0.3 + g)) < 1e-9
        assert abs(inflated.scale.z - (10.0 + 2 * g)) < 1e-9
        assert inflated.header.frame_id == "map"
        np.testing.assert_allclose([inflated.pose.position.x, inflated.pose.position.y],
                                   [0.2, 2.1], rtol=0, atol=1e-12)
        for k in range(1, 5):
            taus.append(peer.step(k))
            assert taus[-1] is not None
        # a goal inside the pillar grown by hull + margin
        goal = PoseStamped(header=Header(frame_id="map"))
        goal.pose.position.x, goal.pose.position.y = 0.2, 2.1
        goal.pose.orientation.w = 1.0
        peer.goal.publish(goal)
        assert peer.status("m (NED) lies inside the obstacle 'pillar'/1 grown by "
                           "hull_radius + margin", DiagnosticStatus.ERROR)
        # a moving sphere, far off: at rest at first, then its velocity from two stamps
        p1, p2 = np.array([10.0, 10.0, 3.0]), np.array([10.1, 10.05, 3.02])
        for p, ns in ((p1, 100_000_000_000), (p2, 100_500_000_000)):
            peer.obstacles.publish(MarkerArray(markers=[marker(
                Marker.SPHERE, enu(p), (1, 1, 1), key=("moving", 7), stamp_ns=ns)]))
            assert peer.status("2 obstacle(s) in use") is not None
        moving = lambda: [wire.values(s).get("velocity moving/7") for d in peer.diags  # noqa: E731
                          for s in d.status if "2 obstacle(s)" in s.message]
        assert spin_until(node, lambda: len(moving()) == 2, 10)
        v0, v = (wire.floats_of_text(t) for t in moving())
        assert np.array_equal(v0, np.zeros(3))
        np.testing.assert_allclose(v, enu((p2 - p1) / 0.5), rtol=0, atol=1e-9)
        peer.obstacles.publish(MarkerArray(markers=[marker(
            Marker.SPHERE, enu(p1), (1, 1, 1), key=("moving", 7), stamp_ns=100_200_000_000)]))
        assert peer.status("obstacle 'moving'/7 rejected: stamp 100.200000000 s is not after "
                           "its last sighting's, 100.500000000 s", DiagnosticStatus.ERROR)
        peer.obstacles.publish(MarkerArray(markers=[marker(
            Marker.CYLINDER, (0, 0, 0), (1, 1, 1), key=("pillar", 1), action=Marker.DELETE)]))
        assert [m.ns for m in peer.inflated_with(1)] == ["inflated/moving"]
        peer.obstacles.publish(MarkerArray(markers=[marker(
            Marker.SPHERE, (0, 0, 0), (1, 1, 1), key=("", 0), action=Marker.DELETEALL)]))
        assert peer.status("0 obstacle(s) in use") is not None and peer.inflated_with(0) == []
    finally:
        stop(ctl)
        node.destroy_node()
    # the same steps in this process: the pillar given to the rows after step 0
    s = scenario_from_text(LINE).scenario
    with_rows = build_controller(s, load_vehicle(), build_reference(s), take_obstacles=True)
    plain = build_run(scenario_from_text(LINE)).controller
    u_rows = u_plain = np.zeros(6)
    gaps = []
    for k in range(5):
        if k == 1:
            with_rows.options.obstacles.set_obstacles([pillar()])
        x_prev = state(max(k - 1, 0))
        u_rows = with_rows.step(k, 0.1 * k, state(k), x_prev, u_rows).tau
        u_plain = plain.step(k, 0.1 * k, state(k), x_prev, u_plain).tau
        np.testing.assert_allclose(taus[k], u_rows, rtol=0, atol=1e-6)
        gaps.append(np.abs(u_rows - u_plain).max())
    print("the pillar's effect on the wrench, per step (N):", np.round(gaps, 3))
    assert gaps[0] == 0.0 and max(gaps) > 10.0


def test_a_scenarios_obstacles_are_the_nodes_from_the_start(ros, tmp_path):
    """A scenario with ``[[obstacles]]``: the node starts with them, published latched as
    inflated markers (radius + hull_radius + margin); with ``take_obstacles:=false`` a
    marker is rejected with how to take them."""
    from diagnostic_msgs.msg import DiagnosticStatus

    (tmp_path / "pillar.toml").write_text(LINE + PILLAR_TOML)
    ctl = start("ros", "control", "pillar.toml", "--ros-args", "-p", "take_obstacles:=false",
                log=tmp_path / "control.log")
    node = rclpy.create_node("test_obstacles_scenario")
    peer = Peer(node, "ned")
    try:
        assert peer.ready(), (tmp_path / "control.log").read_text()
        (m,) = peer.inflated_with(1)
        assert (m.ns, m.id, m.header.frame_id) == ("inflated/scenario", 0, "map_ned")
        assert abs(m.scale.x - 2 * (0.3 + grow())) < 1e-9
        assert (m.pose.position.x, m.pose.position.y) == (2.1, 0.2)
        peer.obstacles.publish(MarkerArray(markers=[marker(
            Marker.SPHERE, (8.0, 0.0, 0.0), (1, 1, 1), frame="map_ned")]))
        assert peer.status("obstacle 'test'/0 rejected: this node takes no obstacles: start "
                           "it with the ROS parameter take_obstacles:=true",
                           DiagnosticStatus.ERROR)
    finally:
        stop(ctl)
        node.destroy_node()


def test_taking_obstacles_needs_the_proposed_controller(tmp_path):
    r = subprocess.run([*AUVCTL, "ros", "control", "case2_test1", "--set",
                        'controller.type="pid"', "--ros-args", "-p", "take_obstacles:=true"],
                       capture_output=True, text=True, env=dict(os.environ), timeout=120)
    assert r.returncode == 2 and "take_obstacles" in r.stderr, r.stderr
    assert "proposed controller only" in r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.closed_loop
def test_lock_step_among_a_scenarios_moving_obstacle_equals_simulate(ros, tmp_path):
    """``case2_moving`` (a sphere crossing the first line) for its first 60 s, the
    encounter at 50 s: ``ros sim`` against ``ros control`` (which starts with the
    scenario's obstacle) gives ``simulate``'s positions to 1e-6 m, the margin kept."""
    from auvctl.log import read_log
    from auvctl.obstacles import clearance, obstacles_from
    from auvctl.run import run_scenario
    from auvctl.scenario import load_scenario

    sets = ["simulation.duration=60", 'solver.preset="fast"']
    log = tmp_path / "moving.h5"
    lock_step.lock_step(tmp_path, "case2_moving",
                        [a for s in sets for a in ("--set", s)], log)
    ros_res = read_log(log)
    loaded = load_scenario("case2_moving", sets)
    ref = run_scenario(loaded)
    assert ros_res.n == ref.n == 601
    assert np.abs(ros_res.eta[:, :3] - ref.eta[:, :3]).max() < 1e-6
    s = loaded.scenario
    c = clearance(obstacles_from(s.obstacles), ros_res.eta[:, :3], ros_res.time,
                  load_vehicle(s.vehicle).spec.hull_radius)
    print(f"least clearance {c.min():.4f} m")
    assert c.min() > s.avoidance.margin - 0.01
