"""What the ROS 2 nodes publish in lock-step is what ``auvctl export`` writes of the run.

``auvctl ros sim`` and ``auvctl ros control`` run as separate processes (as in
tests/test_ros.py), a listener in this process keeps the bytes of every message on the
topics both the wire and the export carry; the plant's log is then exported with the same
``--frames`` and, topic by topic and stamp by stamp, the two byte strings are decoded by
the same decoder (mcap_ros2's, from the MCAP file's schema) and compared field by field.
The controller node sends its plan in its step status, so the plant's log has it and its
export the predicted path.

DDS discovery stays on this machine: tests/conftest.py has set
``ROS_AUTOMATIC_DISCOVERY_RANGE``, ``ROS_LOCALHOST_ONLY`` and the run's own
``ROS_DOMAIN_ID`` before rclpy is imported (tests/test_ros.py's ``ros`` fixture, the
rclpy context of these tests, checks them).
"""

from __future__ import annotations

import math
import os
from collections import defaultdict
from pathlib import Path

import pytest

# tests/conftest.py has confined DDS discovery before this module imported rclpy
if os.environ.get("CI"):
    import rclpy  # CI installs the [ros] extra: these tests run there, never skipped
else:
    rclpy = pytest.importorskip("rclpy", reason="needs the [ros] extra")

from cli_helpers import invoke
from mcap.reader import make_reader
from mcap_ros2._dynamic import generate_dynamic
from test_ros import ros, spin_until, spin_while_running, start, stop  # noqa: F401 (a fixture)

SETS = ["--set", "simulation.duration=10"]  # 101 steps of Case 2 Test 1
STEPS = 101
#: the topics both sides carry, as the nodes name them: the plant node publishes /clock
#: and odometry, the controller node the others. Left out: /tf (the export's; the plant
#: node publishes no transform), /error (the export's tracking error, no node's topic)
PLANT_TOPICS = ("/clock", "odometry")
CONTROLLER_TOPICS = ("reference", "reachable", "wrench", "diagnostics", "predicted_path")
TOPICS = PLANT_TOPICS + CONTROLLER_TOPICS
#: steps a topic may miss on the wire (discovery is waited for, but a late match or a
#: reliable writer's keep-last history of 10 may still lose a few; none was lost in the
#: runs measured)
MISSED = 5
#: largest |wire - export| of a float field, per topic, against the plant's own log. The
#: state (odometry), the wrench and the clock are the same doubles through permutations
#: and sign flips: exact. The reference and reachable poses went wire -> Euler angles in
#: the log -> quaternion again: a few ulps of 1 at most (measured: 0, and 6e-36 on one
#: reachable orientation in ENU)
TOLERANCE = {"/clock": 0.0, "/odometry": 0.0, "/wrench": 0.0, "/diagnostics": 0.0,
             "/reference": 1e-15, "/reachable": 1e-15}
#: the predicted path: the controller node computes it from the state it got over the
#: wire and its plan in float64, the export from the logged state and the plan as the log
#: stores it, in float32 (m, and quaternion components; measured: 2.7e-9 in both frames)
PATH_TOLERANCE = 1e-8


def record_lock_step(tmp_path: Path, frames: str, log: Path) -> dict[str, list[bytes]]:
    """Run the two nodes in lock-step (``frames``, the plant logging to ``log``) with a
    listener on `TOPICS`; the serialised messages each topic carried, in arrival order."""
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseStamped, WrenchStamped
    from nav_msgs.msg import Odometry, Path
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock

    types = {"/clock": Clock, "odometry": Odometry, "reference": PoseStamped,
             "reachable": PoseStamped, "wrench": WrenchStamped,
             "diagnostics": DiagnosticArray, "predicted_path": Path}
    wire: dict[str, list[bytes]] = defaultdict(list)
    node = rclpy.create_node("test_bag_listener")
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    for topic in TOPICS:
        # raw: the bytes as they came (what serialize_message would give of the message),
        # and no work per message while the lock-step runs
        node.create_subscription(types[topic], topic, wire["/" + topic.lstrip("/")].append,
                                 qos, raw=True)
    args = ["--ros-args", "-p", f"frames:={frames}"]
    sim = None
    # the lock-step outruns discovery (101 steps in a few seconds; a listener matched to
    # the plant once saw no wrench at all when the controller started after it), so: the
    # controller first, until this listener sees its publishers; then the plant, which waits
    # until the controller and this listener both take its odometry
    ctl = start("ros", "control", "case2_test1", *SETS, *args, "-p", "use_sim_time:=true",
                log=tmp_path / "control.log")
    try:
        assert spin_until(node, lambda: all(node.count_publishers(t) > 0
                                            for t in CONTROLLER_TOPICS), 60), \
            (tmp_path / "control.log").read_text()
        sim = start("ros", "sim", "case2_test1", *SETS, "-o", str(log), "-q", *args, "-p",
                    "wrench_timeout:=30.0", "-p", "startup_subscribers:=2",
                    log=tmp_path / "sim.log")
        spin_while_running(node, sim, ctl, tmp_path / "control.log")
        assert sim.returncode == 0, (tmp_path / "sim.log").read_text()
        spin_until(node, lambda: False, 0.5)  # the last step's records still on their way
    finally:
        if sim is not None:
            stop(sim)
        stop(ctl)
        node.destroy_node()
    return wire


def read_bag(path: Path) -> tuple[dict[str, dict[int, bytes]], dict[str, object]]:
    """The messages' bytes of an MCAP file per topic and log time (ns), and a decoder per
    topic made from the file's schema."""
    bag: dict[str, dict[int, bytes]] = defaultdict(dict)
    decoders = {}
    with open(path, "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages():
            if channel.topic not in decoders:
                decoders[channel.topic] = generate_dynamic(
                    schema.name, schema.data.decode())[schema.name]
            bag[channel.topic][message.log_time] = message.data
    return bag, decoders


def stamp_ns(m) -> int:
    s = m.header.stamp if hasattr(m, "header") else m.clock
    return int(s.sec) * 1_000_000_000 + int(s.nanosec)


def fields(m, path: str = "") -> dict[str, object]:
    """Every leaf of a decoded message by its path (``.pose.position.x``, ``.poses[3]...``)."""
    if isinstance(m, (list, tuple)):
        return {k: v for i, e in enumerate(m) for k, v in fields(e, f"{path}[{i}]").items()}
    if isinstance(m, (bool, int, float, str, bytes)):
        return {path: m}
    return {k: v for name in m.__slots__ for k, v in fields(getattr(m, name),
                                                             f"{path}.{name}").items()}


def largest_difference(a, b) -> float:
    """The largest |a - b| of the float fields of two decoded messages; every other field
    (frame ids, stamps, levels, names, values, sizes) must be equal."""
    fa, fb = fields(a), fields(b)
    assert fa.keys() == fb.keys()
    worst = 0.0
    for key, va in fa.items():
        vb = fb[key]
        if isinstance(va, float):
            worst = max(worst, abs(va - vb) if math.isfinite(va - vb) else math.inf)
        else:
            assert type(va) is type(vb) and va == vb, (key, va, vb)
    return worst


def wire_messages(wire: dict[str, list[bytes]], decoders: dict) -> dict[str, dict[int, bytes]]:
    """The wire's bytes per topic and stamp; a stamp's repeats (step 0's odometry re-sent
    until its wrench came, and the controller's same answer) are the same bytes."""
    out: dict[str, dict[int, bytes]] = {}
    for topic, msgs in wire.items():
        out[topic] = {}
        for raw in msgs:
            ns = stamp_ns(decoders[topic](raw))
            assert out[topic].setdefault(ns, raw) == raw, (topic, ns)
    return out


@pytest.mark.closed_loop
@pytest.mark.usefixtures("ros")
@pytest.mark.parametrize("frames", ["enu", "ned"])
def test_a_lock_step_run_carries_what_its_export_writes(tmp_path, frames):
    """10 s of Case 2 Test 1 in lock-step: on every topic both carry, each stamp's message
    on the wire decodes to the export's of the plant's log, field by field (the
    diagnostics but the controller node's own step status)."""
    from auvctl.ros.controller_node import STEP_STATUS

    log = tmp_path / "ros.h5"
    wire = record_lock_step(tmp_path, frames, log)
    result = invoke("export", log, "-o", tmp_path / "ros.mcap", "--frames", frames)
    assert result.exit_code == 0, result.output
    bag, decoders = read_bag(tmp_path / "ros.mcap")
    on_wire = wire_messages(wire, decoders)
    measured = {}
    for topic, tol in TOLERANCE.items():
        assert len(bag[topic]) == STEPS and len(on_wire[topic]) >= STEPS - MISSED, topic
        assert on_wire[topic].keys() <= bag[topic].keys(), topic
        decode = decoders[topic]
        worst = 0.0
        for ns, raw in on_wire[topic].items():
            w, e = decode(raw), decode(bag[topic][ns])
            if topic == "/diagnostics":
                # the node's step status (k, degraded, step time, its counts) is no QP's
                # record: the log keeps the QPs' only, and so does the export
                assert [s.name for s in w.status][-1] == STEP_STATUS
                assert {kv.key: kv.value for kv in w.status[-1].values}["k"] \
                    == str(round(ns / 1e8))
                w.status = w.status[:-1]
            worst = max(worst, largest_difference(w, e))
        measured[topic] = worst
        assert worst <= tol, (topic, worst)
    path = on_wire["/predicted_path"]
    assert len(bag["/predicted_path"]) == STEPS and len(path) >= STEPS - MISSED
    decode = decoders["/predicted_path"]
    measured["/predicted_path"] = max(largest_difference(
        decode(raw), decode(bag["/predicted_path"][ns])) for ns, raw in path.items())
    print(frames, {t: len(on_wire[t]) for t in on_wire}, measured)
    assert measured["/predicted_path"] <= PATH_TOLERANCE
