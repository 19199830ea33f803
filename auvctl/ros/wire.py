"""Messages in and out: the project's arrays to and from the standard ROS 2 messages, and
the ROS parameters both nodes share. Imports rclpy's message packages (only the node
modules import this one)."""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import rclpy
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, PoseStamped, Quaternion, Vector3, WrenchStamped
from nav_msgs.msg import Odometry, Path
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray, Header, MultiArrayDimension

from auvctl.controller.base import SolveRecord
from auvctl.kinematics import Array
from auvctl.ros import frames as fr
from auvctl.ros import status as st

#: the topics of docs/ros.md, by role; each name is the ROS parameter ``topics.<role>``
TOPICS = {
    "odometry": "odometry",
    "wrench": "wrench",
    "reference": "reference",
    "reachable": "reachable",
    "predicted_path": "predicted_path",
    "diagnostics": "diagnostics",
    "goal": "goal",
    "thrust": "thrust",
    "obstacles": "obstacles",
    "inflated_obstacles": "obstacles/inflated",
}
#: frame ids of the two conventions (`auvctl.ros.frames.FRAME_IDS`)
FRAME_IDS = fr.FRAME_IDS
#: the diagnostics status of one QP is named ``auvctl_controller/<qp>``
DIAG_PREFIX = st.DIAG_PREFIX
#: how long (s) a RuntimeError of the bindings waits for a shutdown under way to show
#: (`shutdown_as_interrupt`)
SHUTDOWN_GRACE = 1.0

OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR


@dataclass
class WireSettings:
    """The ROS parameters both nodes read (``--ros-args -p name:=value``)."""

    frames: str
    world_frame: str
    body_frame: str
    topics: dict[str, str]


#: set by the nodes' Ctrl-C / SIGTERM handler (`deferred_interrupts`)
_INTERRUPTED = threading.Event()


@contextmanager
def deferred_interrupts() -> Iterator[None]:
    """Ctrl-C and SIGTERM, while a node runs, set a flag instead of raising at once.

    Python raises ``KeyboardInterrupt`` at whatever line runs when the signal comes, and
    inside rclpy that can be half-way through an object's ``__init__`` (an executor's
    ``Task``): the interrupt is handled, but the half-built object's ``__del__`` later
    prints a traceback ("Exception ignored in ... Task.__del__"), once in a few dozen CI
    runs. So the handler only sets a flag, and the nodes raise the interrupt at points of
    their own (`check_interrupt`, `shutdown_as_interrupt`).

    Enter it before ``rclpy.init``: rclpy's own handler, installed then, shuts the context
    down (which wakes a waiting spin) and calls the handler it found, this one. The
    previous handlers are restored on exit.
    """
    _INTERRUPTED.clear()
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    for sig in previous:
        signal.signal(sig, lambda *_: _INTERRUPTED.set())
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def check_interrupt() -> None:
    """Raise ``KeyboardInterrupt`` if Ctrl-C or SIGTERM came (`deferred_interrupts`)."""
    if _INTERRUPTED.is_set():
        raise KeyboardInterrupt


@contextmanager
def ros_session(ros_args: list[str], name: str) -> Iterator[float | None]:
    """rclpy initialised with ``ros_args`` under `deferred_interrupts`, and shut down on
    exit; yields the ROS parameter ``Ts`` given to node ``name`` (`startup_Ts`).

    Parameters
    ----------
    ros_args : list of str
        The ``--ros-args ...`` part of the command line.
    name : str
        The node's name (its parameters are read as ``name``'s).
    """
    with deferred_interrupts():
        rclpy.init(args=["auvctl", *ros_args])
        try:
            check_interrupt()  # a signal before rclpy.init did not shut the context
            yield startup_Ts(name)
        finally:
            if rclpy.ok():
                rclpy.shutdown()


@contextmanager
def shutdown_as_interrupt() -> Iterator[None]:
    """Turn rclpy's shutdown on Ctrl-C or SIGTERM into ``KeyboardInterrupt``.

    rclpy's signal handler shuts the context down, and a spin then raises
    ``ExternalShutdownException`` -- or, when the signal lands while a message is being
    taken, a bare ``RuntimeError`` from the bindings ("Unable to convert call argument").
    Either, once the signal has come or the context is down, is the interrupt, not a
    failure of the node. A signal that came while the body ran is raised at its end.
    """
    try:
        yield
    except ExternalShutdownException:
        raise KeyboardInterrupt from None
    except RuntimeError:
        # rclpy shuts the context down from its own signal thread: the bindings' error can
        # come while that is still under way, so give it a moment before calling the error
        # real (seen once in ~20 CI runs with ok() still true at the first look)
        deadline = time.monotonic() + SHUTDOWN_GRACE
        while rclpy.ok() and not _INTERRUPTED.is_set() and time.monotonic() < deadline:
            time.sleep(0.01)
        if rclpy.ok() and not _INTERRUPTED.is_set():
            raise  # the context is up and no signal came: a real error
        raise KeyboardInterrupt from None
    check_interrupt()


def declare_fixed(node: Node, name: str, default, *, any_type: bool = False):
    """Declare the ROS parameter ``name`` read-only and return its value.

    Every parameter of these nodes is read once, when the node starts (a frame convention,
    a topic name or the control period cannot change under a running loop), so a later
    ``ros2 param set`` is refused with "read-only" rather than accepted and ignored.

    Parameters
    ----------
    node : rclpy.node.Node
    name : str
    default : bool, int, float, str or list
        The value when the command line does not give one (``-p name:=value``).
    any_type : bool
        Accept a command-line value of another type (``Ts:=1`` for a float ``Ts``).
    """
    desc = ParameterDescriptor(read_only=True, dynamic_typing=any_type)
    return node.declare_parameter(name, default, desc).value


def declare_wire(node: Node) -> WireSettings:
    """Declare and read ``frames``, ``world_frame``, ``body_frame`` and ``topics.*``.

    Raises
    ------
    ValueError
        When ``frames`` is neither ``ned`` nor ``enu``.
    """
    frames = declare_fixed(node, "frames", "ned")
    if frames not in fr.FRAMES:
        raise ValueError(f"ROS parameter frames: must be one of {fr.FRAMES}, not {frames!r}")
    world, body = FRAME_IDS[frames]
    world = declare_fixed(node, "world_frame", world)
    body = declare_fixed(node, "body_frame", body)
    topics = {role: declare_fixed(node, f"topics.{role}", name)
              for role, name in TOPICS.items()}
    return WireSettings(frames, world, body, topics)


def startup_Ts(name: str) -> float | None:
    """The ROS parameter ``Ts`` given on the command line (None when absent), read by a
    short-lived node before the scenario, which it changes, is built (rclpy initialised)."""
    probe = Node(name + "_params", automatically_declare_parameters_from_overrides=True)
    try:
        return float(probe.get_parameter("Ts").value) if probe.has_parameter("Ts") else None
    finally:
        probe.destroy_node()


def ns_of_time(t: float) -> int:
    """Nanoseconds of ``t`` s (the stamps of step ``k`` are ``round(k Ts 1e9)``)."""
    return round(t * 1e9)


def stamp(ns: int) -> Time:
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def ns_of_stamp(s: Time) -> int:
    return int(s.sec) * 1_000_000_000 + int(s.nanosec)


def _xyz(v) -> Array:
    return np.array([v.x, v.y, v.z], dtype=float)


def _quat(q) -> Array:
    return np.array([q.x, q.y, q.z, q.w], dtype=float)


def odometry_msg(x: Array, ns: int, w: WireSettings) -> Odometry:
    """``x = [eta; nu]`` as Odometry: pose in the world frame, twist in the body frame."""
    m = Odometry()
    m.header = Header(stamp=stamp(ns), frame_id=w.world_frame)
    m.child_frame_id = w.body_frame
    p, q = fr.pose_to_wire(x[:6], w.frames)
    m.pose.pose.position = Point(x=p[0], y=p[1], z=p[2])
    m.pose.pose.orientation = Quaternion(x=q[0], y=q[1], z=q[2], w=q[3])
    lin, ang = fr.twist_to_wire(x[6:], w.frames)
    m.twist.twist.linear = Vector3(x=lin[0], y=lin[1], z=lin[2])
    m.twist.twist.angular = Vector3(x=ang[0], y=ang[1], z=ang[2])
    return m


def state_of_odometry(m: Odometry, frames: str, psi_prev: float | None) -> Array:
    """The state ``[eta; nu]`` (12,) of an Odometry message.

    Raises
    ------
    ValueError
        On a non-finite number or a quaternion that is not of unit norm (within
        `auvctl.ros.frames.UNIT_TOLERANCE`): such a message is rejected, never used.
    """
    pose, tw = m.pose.pose, m.twist.twist
    p, q = _xyz(pose.position), _quat(pose.orientation)
    lin, ang = _xyz(tw.linear), _xyz(tw.angular)
    if not all(np.all(np.isfinite(a)) for a in (p, q, lin, ang)):
        raise ValueError("odometry with a non-finite number")
    if not fr.is_unit(q):
        raise ValueError(f"odometry quaternion of norm {np.linalg.norm(q):.6g}, not 1")
    return np.concatenate((fr.pose_from_wire(p, q, frames, psi_prev),
                           fr.twist_from_wire(lin, ang, frames)))


def wrench_msg(tau: Array, header: Header, frames: str) -> WrenchStamped:
    """``tau`` (6,) in FRD as a body-frame WrenchStamped with ``header``."""
    f, t = fr.wrench_to_wire(tau, frames)
    m = WrenchStamped(header=header)
    m.wrench.force = Vector3(x=f[0], y=f[1], z=f[2])
    m.wrench.torque = Vector3(x=t[0], y=t[1], z=t[2])
    return m


def tau_of_wrench(m: WrenchStamped, frames: str) -> Array:
    """``tau`` (6,) in FRD of a body-frame wrench (may be non-finite: callers check)."""
    return fr.wrench_from_wire(_xyz(m.wrench.force), _xyz(m.wrench.torque), frames)


def thrust_msg(F: Array) -> Float64MultiArray:
    """The thruster forces ``F`` (n,), N, in the vehicle file's order, as a
    Float64MultiArray of one dimension labelled ``thruster`` (the thruster setpoints of
    ros2_control's forward command controllers and of Stonefish: no header, so no stamp)."""
    n = len(F)
    m = Float64MultiArray(data=[float(v) for v in F])
    m.layout.dim = [MultiArrayDimension(label="thruster", size=n, stride=n)]
    return m


def floats_text(a: Array) -> str:
    """Numbers as text that reads back bit for bit (`floats_of_text`): ``repr`` of each,
    space separated (a diagnostics value is a string)."""
    return " ".join(repr(float(v)) for v in np.ravel(a))


def floats_of_text(text: str) -> Array:
    """The numbers of `floats_text`.

    Raises
    ------
    ValueError
        Text that is not numbers.
    """
    return np.array([float(v) for v in text.split()], dtype=float)


def pose_msg(eta: Array, header: Header, frames: str) -> PoseStamped:
    p, q = fr.pose_to_wire(eta, frames)
    m = PoseStamped(header=header)
    m.pose.position = Point(x=p[0], y=p[1], z=p[2])
    m.pose.orientation = Quaternion(x=q[0], y=q[1], z=q[2], w=q[3])
    return m


def eta_of_pose(m: PoseStamped, frames: str, psi_prev: float | None = None) -> Array:
    """``eta`` (6,) of a PoseStamped.

    Raises
    ------
    ValueError
        On a non-finite number or a non-unit quaternion.
    """
    p, q = _xyz(m.pose.position), _quat(m.pose.orientation)
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
        raise ValueError("pose with a non-finite number")
    if not fr.is_unit(q):
        raise ValueError(f"pose quaternion of norm {np.linalg.norm(q):.6g}, not 1")
    return fr.pose_from_wire(p, q, frames, psi_prev)


def path_msg(etas: Array, header: Header, frames: str) -> Path:
    return Path(header=header, poses=[pose_msg(e, header, frames) for e in etas])


def _kv(key: str, value: object) -> KeyValue:
    return KeyValue(key=key, value=st.value_text(value))


def status(name: str, level, message: str, **values: object) -> DiagnosticStatus:
    return DiagnosticStatus(level=level, name=name, message=message, hardware_id=st.HARDWARE_ID,
                            values=[_kv(k, v) for k, v in values.items()])


def solve_status(qp: str, rec: SolveRecord) -> DiagnosticStatus:
    """One QP's outcome (`auvctl.ros.status.solve_status`, which the MCAP export shares):
    OK when optimal without fallback, WARN otherwise."""
    s = st.solve_status(qp, rec)
    return status(s.name, bytes([s.level]), s.message, **s.values)


def diagnostics_msg(header: Header, statuses: list[DiagnosticStatus]) -> DiagnosticArray:
    return DiagnosticArray(header=header, status=statuses)


def values(s: DiagnosticStatus) -> dict[str, str]:
    return {kv.key: kv.value for kv in s.values}


def solve_record(s: DiagnosticStatus) -> SolveRecord:
    """The `SolveRecord` a `solve_status` carries (the inverse of `solve_status`)."""
    from auvctl.controller.base import Fallback, SolveStatus

    v = values(s)
    return SolveRecord(status=SolveStatus(int(v["status"])),
                       fallback=Fallback(int(v["fallback"])),
                       time=float(v["time"]), iterations=int(v["iterations"]),
                       objective=float(v["objective"]), message=v.get("reason", ""))
