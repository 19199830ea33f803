"""A run log as an MCAP file with ROS 2 messages (docs/ros.md#export), without a ROS install.

`export_mcap` reads a log (`auvctl.log.read_log`) and writes what the ROS nodes of
`auvctl.ros` would have published during that run, stamped with the simulated time
``t_k`` (ns from 0): ``/odometry`` (true state), ``/estimate`` and ``/measurement`` (when
the log has them) as nav_msgs/Odometry, ``/reference`` (``y^d``) and ``/reachable`` (``r``)
as geometry_msgs/PoseStamped, ``/wrench`` (``tau``) as geometry_msgs/WrenchStamped, ``/tf``
(world -> body) as tf2_msgs/TFMessage, ``/clock`` as rosgraph_msgs/Clock, ``/thrust`` (the
thruster commands, when the log has them) as std_msgs/Float64MultiArray, ``/diagnostics``
(each QP's outcome, as the controller node reports it) as diagnostic_msgs/DiagnosticArray,
``/error`` (``eta - y^d``) as std_msgs/Float64MultiArray, ``/obstacles`` (the run's
obstacles at ``t_k``, when it has some) and ``/obstacles/inflated`` (once) as
visualization_msgs/MarkerArray and ``/predicted_path`` as nav_msgs/Path (the positions
the plan of each step predicts, as the controller node computes them). Frames and frame
ids are those of the nodes (`auvctl.ros.frames`): NED/FRD or REP-103's ENU/FLU.

The messages are built as dicts (`step_messages`, `path_message`: a live stream reuses
them), CDR-encoded (`encode_cdr`) per the ROS 2 ``.msg`` definitions below
(`MSG_DEFINITIONS`, which the file carries) and written in time order, in zstd-compressed
chunks. The scenario text and the log's root attributes are the MCAP metadata records
``scenario`` and ``auvctl_log``.
"""

from __future__ import annotations

import functools
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import h5py
import numpy as np

from auvctl.controller.base import Fallback, SolveRecord, SolveStatus
from auvctl.errors import AuvctlError, InputError
from auvctl.files import atomic_write
from auvctl.kinematics import Array
from auvctl.metrics import pose_errors
from auvctl.obstacles import Obstacle, ObstacleSettings, obstacles_from
from auvctl.ros import frames as fr
from auvctl.ros.solids import (
    INFLATED_COLOR,
    INFLATED_NS,
    OBSTACLE_COLOR,
    UNBOUNDED_HEIGHT,
    solid_of_obstacle,
)
from auvctl.ros.status import HARDWARE_ID, solve_status
from auvctl.simulator import SOLVER_MESSAGE, SimulationResult

if TYPE_CHECKING:
    from auvctl.vehicle import Vehicle

#: the own fields of each message type used, every field type fully qualified (the ROS 2
#: ``.msg`` text of the standard packages, without the comments and with only the Marker
#: constants used; DiagnosticStatus's levels all four)
_FIELDS: dict[str, str] = {
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec",
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id",
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1",
    "geometry_msgs/Pose": "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation",
    "geometry_msgs/PoseWithCovariance": "geometry_msgs/Pose pose\nfloat64[36] covariance",
    "geometry_msgs/Twist": "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular",
    "geometry_msgs/TwistWithCovariance": "geometry_msgs/Twist twist\nfloat64[36] covariance",
    "geometry_msgs/PoseStamped": "std_msgs/Header header\ngeometry_msgs/Pose pose",
    "geometry_msgs/Wrench": "geometry_msgs/Vector3 force\ngeometry_msgs/Vector3 torque",
    "geometry_msgs/WrenchStamped": "std_msgs/Header header\ngeometry_msgs/Wrench wrench",
    "geometry_msgs/Transform": ("geometry_msgs/Vector3 translation\n"
                                "geometry_msgs/Quaternion rotation"),
    "geometry_msgs/TransformStamped": ("std_msgs/Header header\nstring child_frame_id\n"
                                       "geometry_msgs/Transform transform"),
    "nav_msgs/Odometry": ("std_msgs/Header header\nstring child_frame_id\n"
                          "geometry_msgs/PoseWithCovariance pose\n"
                          "geometry_msgs/TwistWithCovariance twist"),
    "nav_msgs/Path": "std_msgs/Header header\ngeometry_msgs/PoseStamped[] poses",
    "tf2_msgs/TFMessage": "geometry_msgs/TransformStamped[] transforms",
    "rosgraph_msgs/Clock": "builtin_interfaces/Time clock",
    "std_msgs/MultiArrayDimension": "string label\nuint32 size\nuint32 stride",
    "std_msgs/MultiArrayLayout": "std_msgs/MultiArrayDimension[] dim\nuint32 data_offset",
    "std_msgs/Float64MultiArray": "std_msgs/MultiArrayLayout layout\nfloat64[] data",
    "std_msgs/ColorRGBA": "float32 r\nfloat32 g\nfloat32 b\nfloat32 a",
    "builtin_interfaces/Duration": "int32 sec\nuint32 nanosec",
    "sensor_msgs/CompressedImage": "std_msgs/Header header\nstring format\nuint8[] data",
    "visualization_msgs/UVCoordinate": "float32 u\nfloat32 v",
    "visualization_msgs/MeshFile": "string filename\nuint8[] data",
    # the definition of Iron and later (the texture and mesh fields), as the message
    # packages of the [ros] extra have it
    "visualization_msgs/Marker": (
        "int32 SPHERE=2\nint32 CYLINDER=3\nint32 ADD=0\nint32 DELETEALL=3\n"
        "std_msgs/Header header\nstring ns\nint32 id\nint32 type\nint32 action\n"
        "geometry_msgs/Pose pose\ngeometry_msgs/Vector3 scale\nstd_msgs/ColorRGBA color\n"
        "builtin_interfaces/Duration lifetime\nbool frame_locked\n"
        "geometry_msgs/Point[] points\nstd_msgs/ColorRGBA[] colors\n"
        "string texture_resource\nsensor_msgs/CompressedImage texture\n"
        "visualization_msgs/UVCoordinate[] uv_coordinates\nstring text\n"
        "string mesh_resource\nvisualization_msgs/MeshFile mesh_file\n"
        "bool mesh_use_embedded_materials"),
    "visualization_msgs/MarkerArray": "visualization_msgs/Marker[] markers",
    "diagnostic_msgs/KeyValue": "string key\nstring value",
    "diagnostic_msgs/DiagnosticStatus": (
        "byte OK=0\nbyte WARN=1\nbyte ERROR=2\nbyte STALE=3\n"
        "byte level\nstring name\nstring message\nstring hardware_id\n"
        "diagnostic_msgs/KeyValue[] values"),
    "diagnostic_msgs/DiagnosticArray": ("std_msgs/Header header\n"
                                        "diagnostic_msgs/DiagnosticStatus[] status"),
}
_SEPARATOR = "=" * 80


def _dependencies(datatype: str, seen: list[str]) -> list[str]:
    """The message types ``datatype`` uses, depth first, each once."""
    for line in _FIELDS[datatype].splitlines():
        ftype = line.split()[0].split("[")[0]
        if ftype in _FIELDS and ftype not in seen:
            seen.append(ftype)
            _dependencies(ftype, seen)
    return seen


def msg_definition(datatype: str) -> str:
    """The full ``.msg`` text of ``datatype`` (``pkg/Type``) as a ROS 2 bag stores it: its
    fields, then each type it uses after a line of ``=`` and ``MSG: pkg/Type``."""
    parts = [_FIELDS[datatype]]
    for dep in _dependencies(datatype, []):
        parts.append(f"{_SEPARATOR}\nMSG: {dep}\n{_FIELDS[dep]}")
    return "\n".join(parts) + "\n"


#: ``pkg/Type`` -> full definition, for every type of `_FIELDS`
MSG_DEFINITIONS: dict[str, str] = {t: msg_definition(t) for t in _FIELDS}

#: the message types of the channels (the others are parts of them)
CHANNEL_TYPES = ("rosgraph_msgs/Clock", "nav_msgs/Odometry", "tf2_msgs/TFMessage",
                 "geometry_msgs/PoseStamped", "geometry_msgs/WrenchStamped",
                 "std_msgs/Float64MultiArray", "nav_msgs/Path",
                 "visualization_msgs/MarkerArray", "diagnostic_msgs/DiagnosticArray")

#: frame ids of the two conventions, as the nodes name them
FRAME_IDS = fr.FRAME_IDS


def ns_of_time(t: float) -> int:
    """Nanoseconds of ``t`` s, as the nodes stamp step ``k``: ``round(k Ts 1e9)``."""
    return round(t * 1e9)


def _time(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def _floats(v: Array) -> list[float]:
    # tolist: Python floats of the same values, in one call (indexing an array entry by
    # entry took a third of a pose's time)
    return v.tolist() if isinstance(v, np.ndarray) else [float(e) for e in v]


def _xyz(v: Array) -> dict[str, float]:
    x, y, z = _floats(v)
    return {"x": x, "y": y, "z": z}


def _quat(q: Array) -> dict[str, float]:
    x, y, z, w = _floats(q)
    return {"x": x, "y": y, "z": z, "w": w}


def _pose(eta: Array, frames: fr.Frames) -> dict[str, Any]:
    p, q = fr.pose_to_wire(eta, frames)
    return {"position": _xyz(p), "orientation": _quat(q)}


def _header(ns: int, frame_id: str) -> dict[str, Any]:
    return {"stamp": _time(ns), "frame_id": frame_id}


def odometry(eta: Array, nu: Array, ns: int, frames: fr.Frames) -> dict[str, Any]:
    """nav_msgs/Odometry of ``eta`` (m, rad; world frame) and ``nu`` (m/s, rad/s; body)."""
    world, body = FRAME_IDS[frames]
    lin, ang = fr.twist_to_wire(nu, frames)
    zero = [0.0] * 36
    return {"header": _header(ns, world), "child_frame_id": body,
            "pose": {"pose": _pose(eta, frames), "covariance": zero},
            "twist": {"twist": {"linear": _xyz(lin), "angular": _xyz(ang)},
                      "covariance": zero}}


def pose_stamped(eta: Array, ns: int, frames: fr.Frames) -> dict[str, Any]:
    """geometry_msgs/PoseStamped of ``eta`` in the world frame."""
    return {"header": _header(ns, FRAME_IDS[frames][0]), "pose": _pose(eta, frames)}


def wrench_stamped(tau: Array, ns: int, frames: fr.Frames) -> dict[str, Any]:
    """geometry_msgs/WrenchStamped of ``tau`` (N, N m) in the body frame."""
    f, t = fr.wrench_to_wire(tau, frames)
    return {"header": _header(ns, FRAME_IDS[frames][1]),
            "wrench": {"force": _xyz(f), "torque": _xyz(t)}}


def transform(eta: Array, ns: int, frames: fr.Frames) -> dict[str, Any]:
    """tf2_msgs/TFMessage of the one transform world -> body at ``eta``."""
    world, body = FRAME_IDS[frames]
    p, q = fr.pose_to_wire(eta, frames)
    return {"transforms": [{"header": _header(ns, world), "child_frame_id": body,
                            "transform": {"translation": _xyz(p), "rotation": _quat(q)}}]}


def _multiarray(values: Array, label: str) -> dict[str, Any]:
    """std_msgs/Float64MultiArray of ``values``, one dimension named ``label``."""
    n = len(values)
    return {"layout": {"dim": [{"label": label, "size": n, "stride": n}], "data_offset": 0},
            "data": [float(v) for v in values]}


def thrust(F: Array) -> dict[str, Any]:
    """std_msgs/Float64MultiArray of the thruster forces (N), one dimension ``thruster``,
    as the controller node publishes them."""
    return _multiarray(F, "thruster")


#: the dimension label of ``/error``: what the six entries are, in which units and frame
ERROR_LABEL = "eta - y^d: x y z (m, NED), roll pitch yaw (rad, wrapped)"


def pose_error(e: Array) -> dict[str, Any]:
    """std_msgs/Float64MultiArray ``/error`` of one row of `auvctl.metrics.pose_errors`:
    ``eta - y^d`` (6,), positions in m in NED and angles in rad wrapped to [-pi, pi),
    whatever the messages' frames (it is the project's tracking error, as the log's
    metrics have it, not a pose on the wire)."""
    return _multiarray(e, ERROR_LABEL)


def solve_records(res: SimulationResult, k: int) -> dict[str, SolveRecord]:
    """Each QP's `SolveRecord` of row ``k``, rebuilt from the log's ``/solver/<qp>``
    series (status, fallback, time, iterations, objective, message), in the log's order
    of the QPs (the controller's own for `VelocityFormMPC`: governor, mpc, mpc_trial)."""
    return {qp: SolveRecord(status=SolveStatus(int(d["status"][k])),
                            fallback=Fallback(int(d["fallback"][k])),
                            time=float(d["time"][k]), iterations=int(d["iterations"][k]),
                            objective=float(d["objective"][k]),
                            message=str(d[SOLVER_MESSAGE][k]))
            for qp, d in res.solver.items()}


def diagnostics(records: dict[str, SolveRecord], ns: int, frames: fr.Frames,
                ) -> dict[str, Any]:
    """diagnostic_msgs/DiagnosticArray of the QPs' records of one step, one status per QP
    (`auvctl.ros.status.solve_status`: the strings the controller node publishes),
    stamped ``ns`` in the world frame as the node stamps its step's diagnostics."""
    statuses = []
    for qp, rec in records.items():
        s = solve_status(qp, rec)
        statuses.append({"level": s.level, "name": s.name, "message": s.message,
                         "hardware_id": HARDWARE_ID,
                         "values": [{"key": k, "value": v} for k, v in s.values.items()]})
    return {"header": _header(ns, FRAME_IDS[frames][0]), "status": statuses}


#: Marker's ``type`` of each obstacle shape, and its ``action``s ADD and DELETEALL
MARKER_TYPES = {"sphere": 2, "cylinder": 3}
MARKER_ADD = 0
MARKER_DELETEALL = 3


def _rgba(c: tuple[float, float, float, float]) -> dict[str, float]:
    return dict(zip("rgba", c, strict=True))


#: the colours of the node's markers (`auvctl.ros.solids`), as std_msgs/ColorRGBA
OBSTACLE_RGBA, INFLATED_RGBA = _rgba(OBSTACLE_COLOR), _rgba(INFLATED_COLOR)


def log_obstacles(res: SimulationResult) -> list[Obstacle]:
    """The run's obstacles (the log's ``/obstacles`` table), on the run's clock; none
    without."""
    table = res.metadata.get("obstacles")
    if not table:
        return []
    return obstacles_from([ObstacleSettings(**o) for o in table["obstacles"]])


def _marker(header: dict[str, Any], key: tuple[str, int], mtype: int, action: int,
            position: Array, scale: Array, color: dict[str, float]) -> dict[str, Any]:
    """visualization_msgs/Marker named ``key = (ns, id)``, every other field at its
    default (identity orientation, no lifetime, points, texture or mesh)."""
    return {
        "header": header, "ns": key[0], "id": key[1], "type": mtype, "action": action,
        "pose": {"position": _xyz(position), "orientation": _quat([0.0, 0.0, 0.0, 1.0])},
        "scale": _xyz(scale), "color": color,
        "lifetime": {"sec": 0, "nanosec": 0}, "frame_locked": False, "points": [],
        "colors": [], "texture_resource": "",
        "texture": {"header": _header(0, ""), "format": "", "data": b""},
        "uv_coordinates": [], "text": "", "mesh_resource": "",
        "mesh_file": {"filename": "", "data": b""}, "mesh_use_embedded_materials": False,
    }


def obstacle_markers(obstacles: list[Obstacle], t: float, ns: int,
                     frames: fr.Frames) -> dict[str, Any]:
    """visualization_msgs/MarkerArray of the obstacles at ``t`` s, one ADD marker each
    named ``("scenario", i)`` as the controller node names a scenario's obstacles, in the
    world frame (`auvctl.ros.solids.solid_of_obstacle`)."""
    header = _header(ns, FRAME_IDS[frames][0])
    out = []
    for i, o in enumerate(obstacles):
        p, scale = solid_of_obstacle(o, t, frames)
        out.append(_marker(header, ("scenario", i), MARKER_TYPES[o.shape], MARKER_ADD, p,
                           scale, OBSTACLE_RGBA))
    return {"markers": out}


def inflation(res: SimulationResult) -> float:
    """How far the rows keep the body origin off an obstacle's surface, m: the log's
    ``hull_radius + margin``."""
    meta = res.metadata["obstacles"]
    return float(meta["hull_radius"] + meta["margin"])


def inflated_markers(obstacles: list[Obstacle], grow: float,
                     frames: fr.Frames) -> dict[str, Any]:
    """visualization_msgs/MarkerArray ``/obstacles/inflated`` of a run with obstacles, as
    the controller node publishes it (its ``_publish_inflated``): a DELETEALL marker, then
    each obstacle grown by ``grow`` m (`inflation`; radius, and a cylinder's span at both
    ends; `auvctl.ros.solids.solid_of_obstacle`) where it is at ``t = 0``, stamped 0,
    named ``("inflated/scenario", i)``, orange and translucent.

    One message at ``t = 0``, not one per step: the node publishes the inflated set
    latched when it starts and again only when its set of obstacles changes, which a
    scenario's obstacles never do; so a moving obstacle's inflated marker stays where the
    obstacle was at the start, on the node's topic as here (``/obstacles`` follows it).
    """
    world = FRAME_IDS[frames][0]
    header = _header(0, world)
    out = [_marker(header, ("", 0), 0, MARKER_DELETEALL, np.zeros(3), np.zeros(3),
                   {"r": 0.0, "g": 0.0, "b": 0.0, "a": 0.0})]
    for i, o in enumerate(obstacles):
        p, scale = solid_of_obstacle(o, 0.0, frames, grow, UNBOUNDED_HEIGHT)
        out.append(_marker(header, (INFLATED_NS + "scenario", i), MARKER_TYPES[o.shape],
                           MARKER_ADD, p, scale, INFLATED_RGBA))
    return {"markers": out}


@dataclass(frozen=True)
class PathModel:
    """What `predicted_outputs` needs besides the log: the scenario's vehicle and its
    control period ``Ts`` (s)."""

    vehicle: Vehicle
    Ts: float


def path_model(res: SimulationResult) -> PathModel | None:
    """The `PathModel` of the log's scenario; None when its vehicle file cannot be
    loaded (no path then)."""
    from auvctl.scenario import scenario_from_text
    from auvctl.vehicle import load_vehicle

    try:
        s = scenario_from_text(res.metadata["scenario"], "stored scenario").scenario
        return PathModel(load_vehicle(s.vehicle), s.simulation.Ts)
    except InputError:
        return None


def predicted_row(res: SimulationResult, k: int, model: PathModel) -> Array | None:
    """``y(k+j|k)`` (N, 6), j = 1..N, of row ``k``'s plan, as the controller node
    computes its predicted path (`auvctl.controller.lpv.predicted_outputs` at the state
    it got, ``x(k-1)`` being ``x(k)`` at the first step); None when the plan is not
    finite."""
    from auvctl.controller.lpv import lpv_model, predicted_outputs

    dnu = res.dnu[k]
    if not np.all(np.isfinite(dnu)):
        return None
    x = res.x_given_at(k)
    x_prev = res.x_given_at(k - 1) if k > 0 else x
    return predicted_outputs(lpv_model(model.vehicle, x, model.Ts), x, x_prev, dnu)


def predicted_positions(res: SimulationResult) -> Iterator[tuple[int, Array]]:
    """``(k, y(k+j|k))`` (N, 6) for each step whose plan is finite (`predicted_row`).
    Nothing when the scenario's vehicle file cannot be loaded."""
    model = path_model(res)
    if model is None:
        return
    for k in range(len(res.time)):
        ys = predicted_row(res, k, model)
        if ys is not None:
            yield k, ys


def path_message(res: SimulationResult, k: int, frames: fr.Frames,
                 model: PathModel) -> dict[str, Any] | None:
    """nav_msgs/Path ``/predicted_path`` of row ``k`` (`predicted_row`), in the world
    frame, stamped ``t_k`` (each pose too, as the node stamps them); None when row
    ``k``'s plan is not finite. ``model``: `path_model` of the log."""
    ys = predicted_row(res, k, model)
    if ys is None:
        return None
    header = _header(ns_of_time(float(res.time[k])), FRAME_IDS[frames][0])
    return {"header": header, "poses": [{"header": header, "pose": _pose(y, frames)}
                                        for y in ys]}


def _text(v: Any) -> str:
    if isinstance(v, bytes):
        return v.decode("utf-8")
    if isinstance(v, np.ndarray):
        return " ".join(_text(e) for e in v.ravel())
    return str(v)


def root_attributes(path: str | Path) -> dict[str, str]:
    """The log's root attributes as text (the MCAP metadata ``auvctl_log``)."""
    with h5py.File(path, "r") as f:
        return {k: _text(v) for k, v in f.attrs.items()}


def step_messages(res: SimulationResult, k: int, frames: fr.Frames,
                  obstacles: list[Obstacle] | None = None, *,
                  errors: Array | None = None, grow: float | None = None,
                  ) -> Iterator[tuple[str, str, dict[str, Any]]]:
    """``(topic, pkg/Type, message)`` of every message of row ``k`` but the path
    (`path_message`).

    With ``obstacles`` (`log_obstacles`) not empty: their markers at ``t_k`` on
    ``/obstacles``, and at row 0 the inflated ones (`inflated_markers`, published once).
    ``errors``: `auvctl.metrics.pose_errors` ``(res)[0]``, for a caller that asks for many
    rows (row ``k``'s computed here when None, as the live view asks while the later rows
    are still empty). ``grow``: the inflation, m (default: the log's, `inflation`; a run
    still going has no metadata yet).
    """
    t = float(res.time[k])
    ns = ns_of_time(t)
    if obstacles:
        if k == 0:
            yield ("/obstacles/inflated", "visualization_msgs/MarkerArray",
                   inflated_markers(obstacles, inflation(res) if grow is None else grow,
                                    frames))
        yield ("/obstacles", "visualization_msgs/MarkerArray",
               obstacle_markers(obstacles, t, ns, frames))
    yield "/clock", "rosgraph_msgs/Clock", {"clock": _time(ns)}
    yield "/odometry", "nav_msgs/Odometry", odometry(res.eta[k], res.nu[k], ns, frames)
    yield "/tf", "tf2_msgs/TFMessage", transform(res.eta[k], ns, frames)
    for topic, eta, nu in (("/estimate", res.estimated_eta, res.estimated_nu),
                           ("/measurement", res.measured_eta, res.measured_nu)):
        if eta is not None and nu is not None:
            yield topic, "nav_msgs/Odometry", odometry(eta[k], nu[k], ns, frames)
    yield "/reference", "geometry_msgs/PoseStamped", pose_stamped(res.desired[k], ns, frames)
    yield ("/reachable", "geometry_msgs/PoseStamped",
           pose_stamped(res.reachable[k], ns, frames))
    yield "/wrench", "geometry_msgs/WrenchStamped", wrench_stamped(res.tau[k], ns, frames)
    if res.thrust is not None:
        yield "/thrust", "std_msgs/Float64MultiArray", thrust(res.thrust[k])
    e = errors[k] if errors is not None else pose_errors(res, slice(k, k + 1))[0][0]
    yield "/error", "std_msgs/Float64MultiArray", pose_error(e)
    yield ("/diagnostics", "diagnostic_msgs/DiagnosticArray",
           diagnostics(solve_records(res, k), ns, frames))


# -- CDR ------------------------------------------------------------------------------------
# The messages' bytes as rmw writes them: plain CDR, little endian, after the 4-byte
# encapsulation header; each number aligned to its size (at most 8) from the end of that
# header, a string as its uint32 length with the NUL, its UTF-8 bytes and the NUL, a
# sequence as its uint32 count and its elements. mcap_ros2's encoder writes the same bytes
# (tests/test_export.py compares them) but interprets the definitions anew for every field
# of every message, which took more than half of an export's time; here each type's writer
# is made once, and a type of numbers of one size only (a pose, a time, a colour) is packed
# in one go.

_CDR_HEADER = b"\x00\x01\x00\x00"
_AFTER_HEADER = len(_CDR_HEADER)  # alignment is counted from the end of the header
#: struct codes of the scalar types `_FIELDS` uses
_SCALARS = {"bool": "?", "byte": "B", "uint8": "B", "int32": "i", "uint32": "I",
            "float32": "f", "float64": "d"}
_U32 = struct.Struct("<I")

_Write = Callable[[bytearray, Any], None]


def _align(buf: bytearray, size: int) -> None:
    pad = (_AFTER_HEADER - len(buf)) % size
    if pad:
        buf.extend(bytes(pad))


def _count(buf: bytearray, n: int) -> None:
    _align(buf, 4)
    buf.extend(_U32.pack(n))


@functools.lru_cache(maxsize=1024)
def _string_bytes(v: str) -> bytes:
    """A string's bytes after its alignment: the uint32 length, UTF-8, NUL (the frame ids,
    names and keys recur in every message)."""
    data = v.encode("utf-8")
    return _U32.pack(len(data) + 1) + data + b"\0"


def _string(buf: bytearray, v: str) -> None:
    _align(buf, 4)
    buf.extend(_string_bytes(v))


def _packer(codes: str) -> _Write:
    """Numbers of one size (``codes``, struct codes), after one alignment to it."""
    s = struct.Struct("<" + codes)
    pack, size = s.pack, struct.calcsize(codes[0])

    def write(buf: bytearray, values: Any) -> None:
        pad = (_AFTER_HEADER - len(buf)) % size
        if pad:
            buf.extend(bytes(pad))
        buf.extend(pack(*values))
    return write


def _array(base: str, size: int | None) -> _Write:
    """A field ``base[size]`` (``size`` None: ``base[]``, a sequence)."""
    if base in _SCALARS:
        code = _SCALARS[base]
        item = struct.calcsize(code)

        def write_numbers(buf: bytearray, v: Any) -> None:
            n = len(v)
            if size is None:
                _count(buf, n)
            elif n != size:
                raise ValueError(f"{n} values for a {base}[{size}]")
            if n:
                _align(buf, item)
                buf.extend(v if isinstance(v, bytes) else struct.pack(f"<{n}{code}", *v))
        return write_numbers
    element = _message(base)

    def write_items(buf: bytearray, v: Any) -> None:
        if size is None:
            _count(buf, len(v))
        elif len(v) != size:
            raise ValueError(f"{len(v)} items for a {base}[{size}]")
        for e in v:
            element(buf, e)
    return write_items


def _field(ftype: str) -> _Write:
    base, bracket, rest = ftype.partition("[")
    if bracket:
        return _array(base, int(rest[:-1]) if rest[:-1] else None)
    if base == "string":
        return _string
    if base in _SCALARS:
        pack = _packer(_SCALARS[base])
        return lambda buf, v: pack(buf, (v,))
    return _message(base)


def _fields(datatype: str) -> list[tuple[str, str]]:
    """``(type, name)`` of each field of ``datatype`` (its constants left out)."""
    return [(ftype, name) for ftype, name, *_ in
            (line.split() for line in _FIELDS[datatype].splitlines()) if "=" not in name]


def _codes(datatype: str) -> str | None:
    """The struct codes of ``datatype``'s numbers in order, at any depth, when it holds
    numbers only, all of one size (then it has no padding inside); None otherwise."""
    codes = ""
    for ftype, _ in _fields(datatype):
        sub = _SCALARS.get(ftype) or (_codes(ftype) if ftype in _FIELDS else None)
        if sub is None:
            return None
        codes += sub
    return codes if len({struct.calcsize(c) for c in codes}) == 1 else None


@functools.cache
def _numbers(datatype: str) -> Callable[[dict[str, Any]], list[Any]]:
    """A message's numbers in the order of `_codes`."""
    parts = [(name, None if ftype in _SCALARS else _numbers(ftype))
             for ftype, name in _fields(datatype)]

    def numbers(msg: dict[str, Any]) -> list[Any]:
        out: list[Any] = []
        for name, sub in parts:
            if sub is None:
                out.append(msg[name])
            else:
                out.extend(sub(msg[name]))
        return out
    return numbers


@functools.cache
def _message(datatype: str) -> _Write:
    codes = _codes(datatype)
    if codes is not None:
        pack, numbers = _packer(codes), _numbers(datatype)
        return lambda buf, msg: pack(buf, numbers(msg))
    fields = [(name, _field(ftype)) for ftype, name in _fields(datatype)]

    def write(buf: bytearray, msg: dict[str, Any]) -> None:
        for name, w in fields:
            w(buf, msg[name])
    return write


def encode_cdr(datatype: str, msg: dict[str, Any]) -> bytes:
    """The CDR bytes of ``msg`` (a dict of every field of ``datatype``, a type of
    `_FIELDS`; ``bytes`` or a list of ints for a ``uint8[]``), as a ROS 2 publisher
    serialises it.

    Raises
    ------
    KeyError
        A field is missing.
    ValueError
        A fixed-size array of another length.
    """
    buf = bytearray(_CDR_HEADER)
    _message(datatype)(buf, msg)
    return bytes(buf)

#: bytes of messages per chunk, before compression. 4 MiB and 32 MiB chunks made Case 1's
#: file no smaller (the predicted path's numbers do not compress, whatever the window);
#: a reader loads a chunk whole, so the smaller one seeks faster
CHUNK_SIZE = 1024 * 1024


def _write_mcap(out: Path, res: SimulationResult, attrs: dict[str, str],
                frames: fr.Frames, path: bool) -> None:
    """The messages of each row in turn (the row's path last), in time order, in chunks of
    `CHUNK_SIZE` compressed by zstd at level 3, the one mcap's writer uses and does not let
    one set (Case 1's file: 3.5 % smaller at level 9, 5.6 % at level 19 for nearly three
    times the export's time)."""
    from mcap.well_known import MessageEncoding, Profile, SchemaEncoding
    from mcap.writer import CompressionType
    from mcap.writer import Writer as McapWriter

    from auvctl import __version__

    with open(out, "wb") as fh:
        w = McapWriter(fh, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        w.start(profile=Profile.ROS2, library=f"auvctl {__version__}")
        schemas = {t: w.register_schema(t, SchemaEncoding.ROS2, MSG_DEFINITIONS[t].encode())
                   for t in CHANNEL_TYPES}
        channels: dict[str, int] = {}
        w.add_metadata("scenario", {"text": res.metadata["scenario"]})
        w.add_metadata("auvctl_log", attrs)
        obstacles = log_obstacles(res)
        errors = pose_errors(res)[0]
        model = path_model(res) if path else None
        for k in range(len(res.time)):
            ns = ns_of_time(float(res.time[k]))
            messages = step_messages(res, k, frames, obstacles, errors=errors)
            msg = None if model is None else path_message(res, k, frames, model)
            if msg is not None:
                messages = (*messages, ("/predicted_path", "nav_msgs/Path", msg))
            for topic, datatype, m in messages:
                if topic not in channels:
                    channels[topic] = w.register_channel(topic, MessageEncoding.CDR,
                                                         schemas[datatype])
                w.add_message(channels[topic], log_time=ns, data=encode_cdr(datatype, m),
                              publish_time=ns, sequence=k)
        w.finish()


def export_mcap(log: str | Path, output: str | Path | None = None,
                frames: fr.Frames = "ned", *, predicted_path: bool = True) -> Path:
    """Write the log ``log`` as an MCAP file of ROS 2 messages.

    Parameters
    ----------
    log : str or Path
        An auvctl log (`auvctl.log.write_log`).
    output : str or Path, optional
        The MCAP file; default: ``log`` with the suffix ``.mcap``. Written to a temporary
        file beside it and renamed once complete.
    frames : {"ned", "enu"}
        The frame convention of the messages, as the nodes' ROS parameter ``frames``.
    predicted_path : bool
        Add ``/predicted_path`` (it re-evaluates the model at every step).

    Returns
    -------
    Path
        The file written.

    Raises
    ------
    InputError
        ``log`` is missing, not an auvctl log, truncated or damaged.
    AuvctlError
        ``output`` cannot be written.
    """
    from auvctl.log import read_log

    if frames not in fr.FRAMES:
        raise ValueError(f"frames must be one of {fr.FRAMES}, not {frames!r}")
    log = Path(log)
    res = read_log(log)
    attrs = root_attributes(log)
    out = Path(output) if output is not None else log.with_suffix(".mcap")
    if out.resolve() == log.resolve():
        raise AuvctlError(f"{out}: the output would overwrite the log it is made from")
    try:
        with atomic_write(out) as tmp:
            _write_mcap(tmp, res, attrs, frames, predicted_path)
    except OSError as exc:
        raise AuvctlError(f"{out}: cannot write the MCAP file: {exc.strerror or exc}") from None
    return out


__all__ = ["FRAME_IDS", "MSG_DEFINITIONS", "export_mcap"]
