"""``auvctl export``: a log as an MCAP file of ROS 2 messages, read back with the mcap
reader and decoded from the file's own schemas."""

from __future__ import annotations

import shutil
from collections import defaultdict
from pathlib import Path

import h5py
import numpy as np
import pytest
from cli_helpers import invoke, no_traceback
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from auvctl import export
from auvctl.log import read_log
from auvctl.ros import frames as fr

SHORT = ["--set", "simulation.duration=5"]  # 50 steps
STEP_TOPICS = ("/clock", "/odometry", "/tf", "/reference", "/reachable", "/wrench", "/error",
               "/diagnostics")
#: a made-up rejected solve in the log (row, QP, status, fallback, reason): a WARN status
MADE_UP = (7, "mpc", 1, 2, "made-up: inaccurate answer rejected")


@pytest.fixture(scope="module")
def log(tmp_path_factory) -> Path:
    """A short run of Case 2, Test 1, with made-up measurement and estimate series (the
    true state, offset) so that those channels are there without a run with sensors."""
    path = tmp_path_factory.mktemp("export") / "run.h5"
    result = invoke("simulate", "case2_test1", *SHORT, "-q", "-o", path)
    assert result.exit_code == 0, result.output
    with h5py.File(path, "a") as f:
        for group, offset in (("measurement", 0.01), ("estimate", -0.02)):
            for name in ("eta", "nu"):
                f[f"{group}/{name}"] = f[f"state/{name}"][()] + offset
        k, qp, status, fallback, reason = MADE_UP
        f[f"solver/{qp}/status"][k] = status
        f[f"solver/{qp}/fallback"][k] = fallback
        f[f"solver/{qp}/message"][k] = reason
    return path


def _read(path: Path) -> tuple[dict[str, list], dict[str, list[int]], dict[str, dict]]:
    """Decoded messages and log times (ns) per topic, and the metadata records."""
    msgs: dict[str, list] = defaultdict(list)
    times: dict[str, list[int]] = defaultdict(list)
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for _schema, channel, message, decoded in reader.iter_decoded_messages():
            msgs[channel.topic].append(decoded)
            times[channel.topic].append(message.log_time)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        summary = reader.get_summary()
    assert summary is not None and summary.chunk_indexes
    assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
    return msgs, times, meta


def _run(folder: Path, scenario: str, duration: float, *export_args: str):
    """Simulate ``scenario`` for ``duration`` s and export it: the log's result and the
    file's messages and log times per topic (`_read`)."""
    log = folder / f"{scenario}.h5"
    result = invoke("simulate", scenario, "--set", f"simulation.duration={duration}", "-q",
                    "-o", log)
    assert result.exit_code == 0, result.output
    result = invoke("export", log, "-o", folder / f"{scenario}.mcap", *export_args)
    assert result.exit_code == 0, result.output
    msgs, times, _ = _read(folder / f"{scenario}.mcap")
    return read_log(log), msgs, times


@pytest.fixture(scope="module")
def exported(log, tmp_path_factory) -> dict[str, tuple]:
    out = {}
    for frames in fr.FRAMES:
        path = tmp_path_factory.mktemp("mcap") / f"run_{frames}.mcap"
        result = invoke("export", log, "-o", path, "--frames", frames)
        assert result.exit_code == 0, result.output
        out[frames] = _read(path)
    return out


def _xyz(v) -> np.ndarray:
    return np.array([v.x, v.y, v.z])


def _quat(q) -> np.ndarray:
    return np.array([q.x, q.y, q.z, q.w])


def _etas(poses, frames: str) -> np.ndarray:
    """``eta`` of each pose, heading unwrapped along the series."""
    out, psi = [], None
    for p in poses:
        eta = fr.pose_from_wire(_xyz(p.position), _quat(p.orientation), frames, psi)
        psi = float(eta[5])
        out.append(eta)
    return np.array(out)


def test_every_step_is_on_every_channel_at_its_time(log, exported):
    res = read_log(log)
    msgs, times, _ = exported["ned"]
    n = len(res.time)
    for topic in (*STEP_TOPICS, "/measurement", "/estimate"):
        assert len(msgs[topic]) == n, topic
        assert times[topic] == [round(t * 1e9) for t in res.time], topic
    assert "/thrust" not in msgs  # the Naminow-D is driven by tau
    clock = [m.clock.sec * 10**9 + m.clock.nanosec for m in msgs["/clock"]]
    assert clock == times["/clock"]
    # a plan predicts N positions each step
    assert len(msgs["/predicted_path"]) == n
    assert {len(m.poses) for m in msgs["/predicted_path"]} == {res.dnu.shape[1]}


def test_ned_poses_twists_and_wrenches_are_the_log(log, exported):
    res = read_log(log)
    msgs, _, _ = exported["ned"]
    odo = msgs["/odometry"]
    assert {(m.header.frame_id, m.child_frame_id) for m in odo} == {("map_ned", "base_link_frd")}
    np.testing.assert_allclose(_etas([m.pose.pose for m in odo], "ned"), res.eta, rtol=0,
                               atol=1e-9)
    nu = [np.concatenate((_xyz(m.twist.twist.linear), _xyz(m.twist.twist.angular)))
          for m in odo]
    np.testing.assert_array_equal(nu, res.nu)  # NED: the body vectors as they are
    for topic, series in (("/reference", res.desired), ("/reachable", res.reachable)):
        np.testing.assert_allclose(_etas([m.pose for m in msgs[topic]], "ned"), series,
                                   rtol=0, atol=1e-9)
    for topic, (eta, nu) in (("/measurement", (res.measured_eta, res.measured_nu)),
                             ("/estimate", (res.estimated_eta, res.estimated_nu))):
        np.testing.assert_allclose(_etas([m.pose.pose for m in msgs[topic]], "ned"), eta,
                                   rtol=0, atol=1e-9)
        np.testing.assert_array_equal([_xyz(m.twist.twist.linear) for m in msgs[topic]],
                                      nu[:, :3])
    tau = [np.concatenate((_xyz(m.wrench.force), _xyz(m.wrench.torque)))
           for m in msgs["/wrench"]]
    np.testing.assert_array_equal(tau, res.tau)
    assert {m.header.frame_id for m in msgs["/wrench"]} == {"base_link_frd"}
    quats = [_quat(m.pose.pose.orientation) for m in odo]
    np.testing.assert_allclose(np.linalg.norm(quats, axis=1), 1.0, atol=1e-12)


def test_tf_is_the_odometry_pose(exported):
    msgs, _, _ = exported["ned"]
    for tf, odo in zip(msgs["/tf"], msgs["/odometry"], strict=True):
        (t,) = tf.transforms
        assert (t.header.frame_id, t.child_frame_id) == ("map_ned", "base_link_frd")
        assert ((t.header.stamp.sec, t.header.stamp.nanosec)
                == (odo.header.stamp.sec, odo.header.stamp.nanosec))
        np.testing.assert_array_equal(_xyz(t.transform.translation),
                                      _xyz(odo.pose.pose.position))
        np.testing.assert_array_equal(_quat(t.transform.rotation),
                                      _quat(odo.pose.pose.orientation))


def test_enu_is_the_nodes_mapping(log, exported):
    res = read_log(log)
    msgs, _, _ = exported["enu"]
    odo = msgs["/odometry"]
    assert {(m.header.frame_id, m.child_frame_id) for m in odo} == {("map", "base_link")}
    pos = np.array([_xyz(m.pose.pose.position) for m in odo])
    # REP-103 by hand: east, north, up
    np.testing.assert_array_equal(pos, res.eta[:, [1, 0, 2]] * [1, 1, -1])
    for m, eta, nu in zip(odo, res.eta, res.nu, strict=True):
        np.testing.assert_array_equal(_quat(m.pose.pose.orientation),
                                      fr.orientation_to_wire(eta[3:], "enu"))
        np.testing.assert_array_equal(_xyz(m.twist.twist.linear), nu[:3] * [1, -1, -1])
        np.testing.assert_array_equal(_xyz(m.twist.twist.angular), nu[3:] * [1, -1, -1])
    wrench = np.array([_xyz(m.wrench.torque) for m in msgs["/wrench"]])
    np.testing.assert_array_equal(wrench, res.tau[:, 3:] * [1, -1, -1])
    np.testing.assert_allclose(_etas([m.pose.pose for m in odo], "enu"), res.eta, rtol=0,
                               atol=1e-9)


def test_metadata_holds_the_scenario_and_the_log_attributes(log, exported):
    _, _, meta = exported["ned"]
    with h5py.File(log, "r") as f:
        scenario = f.attrs["scenario"]
        scenario = scenario.decode() if isinstance(scenario, bytes) else str(scenario)
    assert meta["scenario"]["text"] == scenario
    assert 'name = "case2_test1"' in scenario
    assert meta["auvctl_log"]["format"] == "auvctl-log"
    assert meta["auvctl_log"]["scenario"] == scenario


def test_default_output_is_beside_the_log(log, tmp_path):
    copy = tmp_path / "a.h5"
    shutil.copy(log, copy)
    result = invoke("export", copy)
    assert result.exit_code == 0, result.output
    assert (tmp_path / "a.mcap").is_file()


def _truncated(log: Path, folder: Path) -> Path:
    p = folder / "cut.h5"
    p.write_bytes(log.read_bytes()[:4000])
    return p


def _not_hdf5(log: Path, folder: Path) -> Path:
    p = folder / "text.h5"
    p.write_text("not a log\n")
    return p


def _other_hdf5(log: Path, folder: Path) -> Path:
    p = folder / "other.h5"
    with h5py.File(p, "w") as f:
        f["x"] = [1.0]
    return p


@pytest.mark.parametrize("make", [_truncated, _not_hdf5, _other_hdf5])
def test_a_bad_log_is_one_message_and_no_file(log, tmp_path, make):
    bad = make(log, tmp_path)
    before = set(tmp_path.iterdir())
    result = invoke("export", bad, "-o", tmp_path / "out.mcap")
    no_traceback(result)
    assert result.exit_code == 2
    assert str(bad) in result.output
    assert set(tmp_path.iterdir()) == before


def test_an_unwritable_output_is_one_message_and_no_file(log, tmp_path):
    target = tmp_path / "missing" / "out.mcap"
    result = invoke("export", log, "-o", target)
    no_traceback(result)
    assert result.exit_code == 2
    assert str(target) in result.output
    assert not target.parent.exists()
    # a folder in the output's place: the rename fails, the temporary file is removed
    folder = tmp_path / "dir.mcap"
    folder.mkdir()
    result = invoke("export", log, "-o", folder)
    assert result.exit_code == 2 and str(folder) in result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dir.mcap"]


def test_thruster_commands_are_on_thrust(tmp_path):
    res, msgs, _ = _run(tmp_path, "bluerov2_station", 2)
    assert res.thrust is not None
    np.testing.assert_array_equal([m.data for m in msgs["/thrust"]], res.thrust)
    m = res.thrust.shape[1]
    assert {(d.label, d.size, d.stride) for msg in msgs["/thrust"] for d in msg.layout.dim} \
        == {("thruster", m, m)}


def test_help_has_examples():
    result = invoke("export", "--help")
    assert result.exit_code == 0
    assert "Examples" in result.stdout and "auvctl export " in result.stdout
    assert "export" in invoke("--help").stdout


def test_obstacles_are_markers_where_they_are_at_each_step(tmp_path):
    res, msgs, _ = _run(tmp_path, "case2_moving", 2, "--frames", "enu")
    table = res.metadata["obstacles"]["obstacles"]
    assert len(msgs["/obstacles"]) == len(res.time)
    for t, m in zip(res.time, msgs["/obstacles"], strict=True):
        assert [(mk.ns, mk.id) for mk in m.markers] == [("scenario", i)
                                                        for i in range(len(table))]
        for mk, o in zip(m.markers, table, strict=True):
            assert mk.header.frame_id == "map"
            assert mk.type == {"sphere": 2, "cylinder": 3}[o["shape"]]
            np.testing.assert_allclose(_xyz(mk.scale)[:2], 2 * o["radius"], rtol=1e-15)
            c = np.array(o["center"], dtype=float)
            v = np.array(o["velocity"], dtype=float)
            ned = c[:2] + t * v[:2]  # north, east of the centre (or axis)
            np.testing.assert_allclose(_xyz(mk.pose.position)[:2], ned[::-1], rtol=0,
                                       atol=1e-12)  # ENU: east, north


def test_diagnostics_are_the_solver_records_of_each_step(log, exported):
    res = read_log(log)
    msgs, _, _ = exported["ned"]
    assert [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in msgs["/diagnostics"]] \
        == [round(t * 1e9) for t in res.time]
    warned = []
    for k, m in enumerate(msgs["/diagnostics"]):
        assert m.header.frame_id == "map_ned"
        assert [s.name for s in m.status] == [f"auvctl_controller/{qp}" for qp in res.solver]
        for s, (qp, d) in zip(m.status, res.solver.items(), strict=True):
            v = {kv.key: kv.value for kv in s.values}
            status, fallback = int(d["status"][k]), int(d["fallback"][k])
            assert (int(v["status"]), int(v["fallback"]), int(v["iterations"])) \
                == (status, fallback, int(d["iterations"][k]))
            assert float(v["time"]) == d["time"][k] and v["reason"] == d["message"][k]
            # OK (0) for an optimal or skipped solve without fallback, else WARN (1)
            assert s.level == (0 if status in (0, 4) and fallback == 0 else 1)
            if s.level:
                warned.append((k, qp, s.message))
    k, qp, *_ = MADE_UP
    assert (k, qp, "inaccurate, fallback shifted_plan") in warned


def test_diagnostics_are_the_controller_nodes_statuses(log, exported):
    """The same strings as the node's messages (`auvctl.ros.wire.solve_status`)."""
    pytest.importorskip("diagnostic_msgs", reason="needs the [ros] extra")
    from auvctl.ros import wire

    res = read_log(log)
    msgs, _, _ = exported["enu"]
    for k in (0, MADE_UP[0]):
        records = export.solve_records(res, k)
        for s, (qp, rec) in zip(msgs["/diagnostics"][k].status, records.items(), strict=True):
            node = wire.solve_status(qp, rec)
            assert (bytes([s.level]), s.name, s.message, s.hardware_id) \
                == (node.level, node.name, node.message, node.hardware_id)
            assert [(kv.key, kv.value) for kv in s.values] \
                == [(kv.key, kv.value) for kv in node.values]


def test_error_is_eta_minus_the_reference_whatever_the_frames(log, exported):
    res = read_log(log)
    e = res.eta - res.desired
    e[:, 3:] = (e[:, 3:] + np.pi) % (2 * np.pi) - np.pi
    for frames in fr.FRAMES:
        msgs, _, _ = exported[frames]
        np.testing.assert_allclose([m.data for m in msgs["/error"]], e, rtol=0, atol=1e-12)
        assert {(d.label, d.size, d.stride) for m in msgs["/error"] for d in m.layout.dim} \
            == {(export.ERROR_LABEL, 6, 6)}


def test_a_plan_that_is_not_finite_has_no_path(log):
    res = read_log(log)
    res.dnu[3] = np.nan
    model = export.path_model(res)
    assert export.path_message(res, 3, "ned", model) is None
    assert [k for k, _ in export.predicted_positions(res)] == [k for k in range(len(res.time))
                                                              if k != 3]
    m = export.path_message(res, 4, "enu", model)
    assert m["header"]["frame_id"] == "map" and len(m["poses"]) == res.dnu.shape[1]


def test_the_cdr_bytes_are_mcap_ros2s(log):
    """`export.encode_cdr` writes what mcap_ros2's own encoder writes, for every message
    type of a step (obstacles: `test_inflated_obstacles_are_the_nodes_markers`)."""
    from mcap_ros2._dynamic import serialize_dynamic

    res = read_log(log)
    model = export.path_model(res)
    for k in (0, MADE_UP[0]):
        for frames in fr.FRAMES:
            messages = [*export.step_messages(res, k, frames),
                        ("/predicted_path", "nav_msgs/Path",
                         export.path_message(res, k, frames, model))]
            for topic, datatype, m in messages:
                encode = serialize_dynamic(datatype, export.MSG_DEFINITIONS[datatype])[datatype]
                assert export.encode_cdr(datatype, m) == encode(m), topic


def test_inflated_obstacles_are_the_nodes_markers(tmp_path):
    """Once, at t = 0, as the controller node publishes them (latched): a DELETEALL, then
    each obstacle grown by hull_radius + margin, a cylinder of every depth 1000 m tall."""
    from mcap_ros2._dynamic import serialize_dynamic

    res, msgs, times = _run(tmp_path, "case1_obstacles", 0.5)
    meta = res.metadata["obstacles"]
    grow = meta["hull_radius"] + meta["margin"]
    assert grow == 1.4 + 0.3 and times["/obstacles/inflated"] == [0]
    (m,) = msgs["/obstacles/inflated"]
    assert (m.markers[0].action, m.markers[0].header.frame_id) == (3, "map_ned")
    assert [(mk.ns, mk.id) for mk in m.markers[1:]] \
        == [("inflated/scenario", i) for i in range(len(meta["obstacles"]))]
    for mk, o in zip(m.markers[1:], meta["obstacles"], strict=True):
        assert mk.type == {"sphere": 2, "cylinder": 3}[o["shape"]] and mk.action == 0
        np.testing.assert_allclose(_xyz(mk.scale)[:2], 2 * (o["radius"] + grow), rtol=1e-15)
        height = 2 * (o["radius"] + grow) if o["shape"] == "sphere" else 1000.0
        assert mk.scale.z == pytest.approx(height, rel=1e-15)
        np.testing.assert_array_equal(_xyz(mk.pose.position)[:len(o["center"])], o["center"])
    obstacles = export.log_obstacles(res)
    messages = list(export.step_messages(res, 0, "enu", obstacles))
    for topic, datatype, msg in messages:
        encode = serialize_dynamic(datatype, export.MSG_DEFINITIONS[datatype])[datatype]
        assert export.encode_cdr(datatype, msg) == encode(msg), topic
    pytest.importorskip("visualization_msgs", reason="needs the [ros] extra")
    from std_msgs.msg import Header

    from auvctl.ros import markers

    _, _, inflated = messages[0]
    for i, (o, mk) in enumerate(zip(obstacles, inflated["markers"][1:], strict=True)):
        node = markers.marker_of_obstacle(
            o, 0.0, "enu", Header(frame_id="map"), (markers.INFLATED_NS + "scenario", i),
            grow=grow, unbounded_height=markers.UNBOUNDED_HEIGHT, color=markers.INFLATED_COLOR)
        assert (mk["ns"], mk["id"], mk["type"]) == (node.ns, node.id, node.type)
        assert list(mk["scale"].values()) == [node.scale.x, node.scale.y, node.scale.z]
        assert list(mk["pose"]["position"].values()) \
            == [node.pose.position.x, node.pose.position.y, node.pose.position.z]
        assert list(mk["color"].values()) \
            == pytest.approx([node.color.r, node.color.g, node.color.b, node.color.a])


def test_no_path_leaves_out_the_predicted_path_only(log, exported, tmp_path):
    path = tmp_path / "no_path.mcap"
    result = invoke("export", log, "-o", path, "--no-path")
    assert result.exit_code == 0, result.output
    msgs, times, _ = _read(path)
    full, full_times, _ = exported["ned"]
    assert "/predicted_path" not in msgs
    assert {t: len(m) for t, m in msgs.items()} == {
        t: len(m) for t, m in full.items() if t != "/predicted_path"}
    assert times["/odometry"] == full_times["/odometry"]
