"""``auvctl simulate --live``: a real Foxglove WebSocket client on 127.0.0.1 subscribes to
the live view of a run in another process and gets the run's numbers; the log is the same
with and without the view."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

import h5py
import numpy as np
import pytest
from cli_helpers import invoke
from mcap_ros2._dynamic import generate_dynamic
from websockets.exceptions import ConnectionClosed
from websockets.sync import client as websockets_sync

from auvctl.log import read_log

# 3 s of Case 2, Test 1 at real pace: 31 rows, about 3 s of wall time
RUN = ["simulate", "case2_test1", "--set", "simulation.duration=3", "-q"]
#: the subprotocol of the Foxglove SDK's server (the Foxglove app offers it) and the
#: protocol's binary message-data opcode
SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 0x01


def _auvctl(*args: object) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "auvctl", *map(str, args)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "COLUMNS": "200"})


def _url(proc: subprocess.Popen) -> str:
    """The address the command prints before its run."""
    for line in proc.stderr:
        m = re.search(r"ws://127\.0\.0\.1:\d+", line)
        if m:
            return m.group(0)
    raise AssertionError(f"no address printed; exit {proc.wait()}")


def _watch(url: str) -> tuple[dict[str, dict], dict[str, list[tuple[int, bytes]]]]:
    """Connect as Foxglove does, subscribe to every advertised channel and take the
    messages until the server closes: the channels by topic, and per topic the
    ``(log time ns, payload)`` received."""
    channels: dict[int, dict] = {}
    got: dict[str, list[tuple[int, bytes]]] = defaultdict(list)
    with websockets_sync.connect(url, subprotocols=[SUBPROTOCOL], open_timeout=20) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        # the channels are advertised as the run makes them, before its first step:
        # take advertisements until none has come for a second
        while True:
            try:
                msg = json.loads(ws.recv(timeout=1 if channels else 30))
            except TimeoutError:
                break
            if msg["op"] == "advertise":
                channels.update({c["id"]: c for c in msg["channels"]})
        by_sub = dict(enumerate(channels))
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": sid, "channelId": cid} for sid, cid in by_sub.items()]}))
        try:
            while True:
                frame = ws.recv(timeout=30)
                if isinstance(frame, bytes) and frame[0] == MESSAGE_DATA:
                    sid, ns = struct.unpack_from("<IQ", frame, 1)
                    got[channels[by_sub[sid]]["topic"]].append((ns, frame[13:]))
        except ConnectionClosed:
            pass
    return {c["topic"]: c for c in channels.values()}, got


def _datasets(path: Path) -> dict[str, np.ndarray]:
    """Every dataset of a log but the wall-clock times."""
    out: dict[str, np.ndarray] = {}

    def visit(name: str, obj: object) -> None:
        if isinstance(obj, h5py.Dataset) and not name.endswith(("solve_time", "step_time")):
            out[name] = obj[()]
    with h5py.File(path, "r") as f:
        f.visititems(visit)
    return out


@pytest.fixture(scope="module")
def watched(tmp_path_factory) -> tuple[Path, dict, dict]:
    """A run watched live by a client from its first step (``--wait``), at real pace."""
    log = tmp_path_factory.mktemp("live") / "live.h5"
    proc = _auvctl(*RUN, "-o", log, "--live", "--port", "0", "--wait", "--pace", "real")
    try:
        url = _url(proc)
        box: dict = {}

        def client() -> None:
            try:
                box["ch"], box["got"] = _watch(url)
            except Exception as exc:  # reported below, and the run is killed
                box["error"] = exc
        thread = threading.Thread(target=client)
        thread.start()
        thread.join(120)
        if "error" in box:
            raise box["error"]
        assert proc.wait(120) == 0, proc.stderr.read()
    finally:
        proc.kill()
        proc.stdout.close()
        proc.stderr.close()
    return log, box["ch"], box["got"]


def test_the_live_view_sends_the_channels_of_the_export_with_the_runs_numbers(watched):
    log, channels, got = watched
    res = read_log(log)
    assert {"/clock", "/odometry", "/tf", "/reference", "/reachable", "/wrench",
            "/predicted_path"} <= set(channels)
    for c in channels.values():  # ROS 2 schemas, CDR
        assert (c["encoding"], c["schemaEncoding"]) == ("cdr", "ros2msg")
    decode = {t: generate_dynamic(c["schemaName"], c["schema"])[c["schemaName"]]
              for t, c in channels.items()}
    stamps = np.round(res.time * 1e9).astype(np.int64)
    # every row, in order, once per channel of the rows (--wait: subscribed before row 0)
    for topic in ("/clock", "/odometry", "/tf", "/reference", "/reachable", "/wrench"):
        assert [ns for ns, _ in got[topic]] == list(stamps), topic
    odom = [decode["/odometry"](p) for _, p in got["/odometry"]]
    pos = np.array([[m.pose.pose.position.x, m.pose.pose.position.y,
                     m.pose.pose.position.z] for m in odom])
    np.testing.assert_allclose(pos, res.eta[:, :3], rtol=0, atol=1e-9)  # NED, as logged
    for m, (phi, theta, psi) in zip(odom, res.eta[:, 3:], strict=True):
        q = m.pose.pose.orientation
        # ZYX Euler angles as a quaternion, written out by hand: qz(psi) qy(theta) qx(phi)
        c, s = np.cos(np.array([phi, theta, psi]) / 2), np.sin(np.array([phi, theta, psi]) / 2)
        want = [s[0] * c[1] * c[2] - c[0] * s[1] * s[2], c[0] * s[1] * c[2] + s[0] * c[1] * s[2],
                c[0] * c[1] * s[2] - s[0] * s[1] * c[2], c[0] * c[1] * c[2] + s[0] * s[1] * s[2]]
        got_q = [q.x, q.y, q.z, q.w]
        sign = np.sign(np.dot(got_q, want))  # q and -q are one rotation
        np.testing.assert_allclose(np.multiply(got_q, sign), want, rtol=0, atol=1e-9)
    force = np.array([[w.wrench.force.x, w.wrench.force.y, w.wrench.force.z]
                      for w in (decode["/wrench"](p) for _, p in got["/wrench"])])
    np.testing.assert_allclose(force, res.tau[:, :3], rtol=0, atol=1e-9)
    ref = [decode["/reference"](p).pose.position for _, p in got["/reference"]]
    np.testing.assert_allclose([[p.x, p.y, p.z] for p in ref], res.desired[:, :3],
                               rtol=0, atol=1e-9)
    paths = [decode["/predicted_path"](p) for _, p in got["/predicted_path"]]
    assert len(paths) == len(stamps) and all(len(p.poses) == res.dnu.shape[1] for p in paths)


def test_the_log_is_the_same_with_and_without_the_live_view(watched, tmp_path):
    log, _, _ = watched
    plain = tmp_path / "plain.h5"
    result = invoke(*RUN, "-o", plain)
    assert result.exit_code == 0, result.output
    with_view, without = _datasets(log), _datasets(plain)
    assert with_view.keys() == without.keys()
    for name, a in without.items():
        b = with_view[name]
        assert a.dtype == b.dtype and a.shape == b.shape, name
        if a.dtype == object:  # strings: their values, not their pointers
            assert a.tolist() == b.tolist(), name
        else:
            assert a.tobytes() == b.tobytes(), name  # bit for bit


def test_a_port_in_use_is_one_message_and_exit_2_with_no_log(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        log = tmp_path / "x.h5"
        result = invoke(*RUN, "-o", log, "--live", "--port", port)
    assert result.exit_code == 2, result.output
    assert f"127.0.0.1:{port}" in result.output and "Traceback" not in result.output
    assert not log.exists()


@pytest.mark.parametrize("option", [["--wait"], ["--port", "8765"], ["--pace", "fast"],
                                    ["--frames", "enu"]])
def test_the_live_options_need_live(option, tmp_path):
    result = invoke(*RUN, *option, "-o", tmp_path / "x.h5")
    assert result.exit_code == 2 and "--live" in result.output
    assert not (tmp_path / "x.h5").exists()


def test_with_nobody_connected_nothing_is_sent(tmp_path):
    from auvctl.live import LiveView
    from auvctl.log import load_scenario_or_log
    from auvctl.run import run_scenario

    loaded = load_scenario_or_log("case2_test1", ["simulation.duration=1"], None)
    with LiveView([], None, port=0, pace="fast") as view:
        res = run_scenario(loaded, on_row=view)
    assert res.complete and view.sent == 0 and len(view._channels) >= 6


def test_a_run_with_obstacles_streams_them_and_the_inflated_set(tmp_path):
    """case2_moving, 1 s, watched in this process: the sphere on ``/obstacles`` every row
    where its constant velocity puts it, and once on ``/obstacles/inflated``, grown by the
    vehicle's hull radius and the margin."""
    from auvctl.live import LiveView
    from auvctl.log import load_scenario_or_log
    from auvctl.run import run_scenario
    from auvctl.vehicle import load_vehicle

    loaded = load_scenario_or_log("case2_moving", ["simulation.duration=1",
                                                   "solver.preset=fast"], None)
    s = loaded.scenario
    box: dict = {}
    with LiveView.for_scenario(s, port=0, pace="fast", wait=True) as view:
        thread = threading.Thread(target=lambda: box.update(zip(("ch", "got"),
                                                                 _watch(view.url), strict=True)))
        thread.start()
        res = run_scenario(loaded, on_row=view)
    thread.join(60)
    channels, got = box["ch"], box["got"]
    decode = {t: generate_dynamic(c["schemaName"], c["schema"])[c["schemaName"]]
              for t, c in channels.items()}
    o = s.obstacles[0]
    center, velocity = np.array(o.center), np.array(o.velocity)
    seen = [decode["/obstacles"](p).markers[0] for _, p in got["/obstacles"]]
    assert len(seen) == res.n
    for m, t in zip(seen, res.time, strict=True):
        p = m.pose.position
        np.testing.assert_allclose([p.x, p.y, p.z], center + velocity * t, atol=1e-9)
        assert m.scale.x == pytest.approx(2 * o.radius)
    (inflated,) = [decode["/obstacles/inflated"](p) for _, p in got["/obstacles/inflated"]]
    grown = [m for m in inflated.markers if m.action == 0]
    want = o.radius + load_vehicle(s.vehicle).spec.hull_radius + s.avoidance.margin
    assert len(grown) == 1 and grown[0].scale.x == pytest.approx(2 * want)


def test_ctrl_c_while_waiting_for_a_client_ends_with_no_log(tmp_path):
    log = tmp_path / "w.h5"
    proc = _auvctl(*RUN, "-o", log, "--live", "--port", "0", "--wait")
    try:
        _url(proc)  # serving, and about to wait
        time.sleep(1)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(60) == 130
        assert "no log written" in proc.stderr.read()
    finally:
        proc.kill()
        proc.stdout.close()
        proc.stderr.close()
    assert not log.exists()


def test_a_failure_of_the_view_is_a_warning_and_the_run_goes_on(monkeypatch):
    import auvctl.export
    from auvctl.live import LiveView
    from auvctl.log import load_scenario_or_log
    from auvctl.run import run_scenario

    real, calls = auvctl.export.encode_cdr, []

    def failing(datatype, msg):
        calls.append(datatype)
        if len(calls) == 20:
            raise ValueError("made to fail")
        return real(datatype, msg)

    monkeypatch.setattr(auvctl.export, "encode_cdr", failing)
    loaded = load_scenario_or_log("case2_test1", ["simulation.duration=1"], None)
    box: dict = {}
    with LiveView.for_scenario(loaded.scenario, port=0, pace="fast", wait=True) as view:
        thread = threading.Thread(target=lambda: box.update(zip(("ch", "got"),
                                                                 _watch(view.url), strict=True)))
        thread.start()
        with pytest.warns(RuntimeWarning, match="live view: stopped sending at t = "):
            res = run_scenario(loaded, on_row=view)
    thread.join(60)
    assert res.complete and res.n == 11  # every row, after the view's failure too
    assert view.sent == 19 and len(calls) == 20  # nothing sent after it
    assert sum(len(v) for v in box["got"].values()) == 19
