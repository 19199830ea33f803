"""Obstacles on the wire: visualization_msgs/Marker to and from `auvctl.obstacles.Obstacle`,
and the book of the obstacles a node was given (docs/ros.md#obstacles).

A SPHERE marker is a sphere: ``pose.position`` its centre, ``scale.x = scale.y = scale.z``
its diameter. A CYLINDER marker is a vertical cylinder: ``pose.position`` the centre of its
axis (half-way up), ``scale.x = scale.y`` the diameter, ``scale.z`` the height (``inf``:
every depth), its orientation turning the marker's z axis onto the world's vertical (any
rotation about it, or upside down). Positions are in the world frame of the node's
``frames`` (`auvctl.ros.frames`); the project's obstacles are in NED.

An obstacle is named by its marker's ``(ns, id)``. Its velocity is estimated from two
successive poses of the same name, ``(p_2 - p_1) / (t_2 - t_1)`` over the stamps (a first
sighting is at rest), and held constant from the last one, as the QPs' rows predict it.
Imports only the message package (no rclpy): tested without ROS processes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker

from auvctl.kinematics import Array
from auvctl.obstacles import Obstacle
from auvctl.ros import frames as fr
from auvctl.ros.solids import (  # noqa: F401 (INFLATED_*, UNBOUNDED_HEIGHT: the node's names)
    INFLATED_COLOR,
    INFLATED_NS,
    OBSTACLE_COLOR,
    UNBOUNDED_HEIGHT,
    solid_of_obstacle,
)

#: the marker types that are obstacles, and the names of the others (for the rejections)
SHAPES = {Marker.SPHERE: "sphere", Marker.CYLINDER: "cylinder"}
TYPE_NAMES = ("ARROW", "CUBE", "SPHERE", "CYLINDER", "LINE_STRIP", "LINE_LIST", "CUBE_LIST",
              "SPHERE_LIST", "POINTS", "TEXT_VIEW_FACING", "MESH_RESOURCE", "TRIANGLE_LIST",
              "ARROW_STRIP")
#: relative difference above which two scale entries that must be equal are not
SCALE_TOLERANCE = 1e-9
#: ``1 - |z_axis . e_z|`` above which a cylinder marker is not vertical (about 0.08 deg)
VERTICAL_TOLERANCE = 1e-6

Key = tuple[str, int]


@dataclass(frozen=True)
class Sighting:
    """One marker's obstacle at its stamp.

    Attributes
    ----------
    shape : {"sphere", "cylinder"}
    position : (3,) array
        m, NED: a sphere's centre, a cylinder's axis half-way up (z 0 for every depth).
    radius : float
        m
    half_height : float
        m, half a cylinder's height (``inf``: every depth; 0 for a sphere).
    ns : int
        The marker's stamp, ns.
    """

    shape: str
    position: Array
    radius: float
    half_height: float
    ns: int

    def same_solid(self, other: Sighting) -> bool:
        """The same shape, pose and size (a retransmission, whatever its stamp)."""
        return (self.shape == other.shape and np.array_equal(self.position, other.position)
                and self.radius == other.radius and self.half_height == other.half_height)

    def obstacle(self, velocity: Array) -> Obstacle:
        """The obstacle moving at ``velocity`` (3,), m/s NED, with ``t = 0`` at this
        sighting's stamp."""
        v = np.asarray(velocity, dtype=float)
        c = self.position.copy()
        z = np.array([-np.inf, np.inf])
        if self.shape == "cylinder":
            if math.isfinite(self.half_height):
                z = c[2] + np.array([-self.half_height, self.half_height])
            c[2] = 0.0
        return Obstacle(self.shape, c, self.radius, v, z)


def rebased(o: Obstacle, t_ref: float) -> Obstacle:
    """``o`` (its ``t = 0`` at some instant) on a clock on which that instant is
    ``t_ref`` s: the same motion, ``center_at(t)`` of the result is ``o.center_at(t -
    t_ref)``."""
    if t_ref == 0.0:
        return o
    shift = t_ref * o.velocity
    c = o.center - shift
    if o.shape == "cylinder":
        c[2] = 0.0
    return Obstacle(o.shape, c, o.radius, o.velocity, o.z_range - shift[2])


def _finite(*arrays: Array) -> bool:
    return all(np.all(np.isfinite(a)) for a in arrays)


def _equal(a: float, b: float) -> bool:
    return math.isclose(a, b, rel_tol=SCALE_TOLERANCE, abs_tol=0.0)


def sighting_of_marker(m: Marker, frames: str, world_frame: str, ns: int) -> Sighting:
    """The obstacle of an ADD/MODIFY marker, stamped ``ns`` (the marker's stamp, ns).

    Raises
    ------
    ValueError
        With the reason: another marker type; a frame other than ``world_frame``; a
        non-finite number or a non-unit quaternion; a scale that is not positive or not
        uniform (a sphere's three entries, a cylinder's x and y); a cylinder whose axis is
        not vertical.
    """
    if m.type not in SHAPES:
        name = TYPE_NAMES[m.type] if 0 <= m.type < len(TYPE_NAMES) else "unknown"
        raise ValueError(f"marker type {m.type} ({name}): an obstacle is a SPHERE "
                         f"({Marker.SPHERE}) or a CYLINDER ({Marker.CYLINDER})")
    shape = SHAPES[m.type]
    if m.header.frame_id != world_frame:
        raise ValueError(f"frame {m.header.frame_id!r}, not the world frame {world_frame!r}")
    pose, s = m.pose, m.scale
    p = np.array([pose.position.x, pose.position.y, pose.position.z], dtype=float)
    q = np.array([pose.orientation.x, pose.orientation.y, pose.orientation.z,
                  pose.orientation.w], dtype=float)
    scale = np.array([s.x, s.y, s.z], dtype=float)
    height_ok = shape == "cylinder" and scale[2] == math.inf  # every depth
    if not _finite(p, q, scale[:2]) or not (math.isfinite(scale[2]) or height_ok):
        raise ValueError("a non-finite number in its pose or scale")
    if not fr.is_unit(q):
        raise ValueError(f"quaternion of norm {np.linalg.norm(q):.6g}, not 1")
    if not np.all(scale > 0):
        raise ValueError(f"scale {scale.tolist()}: every entry must be positive (m)")
    if shape == "sphere" and not (_equal(s.x, s.y) and _equal(s.x, s.z)):
        raise ValueError(f"non-uniform scale {scale.tolist()}: a sphere's x, y and z are "
                         "its diameter (m)")
    if shape == "cylinder":
        if not _equal(s.x, s.y):
            raise ValueError(f"non-uniform scale {scale.tolist()}: a cylinder's x and y are "
                             "its diameter (m), z its height")
        axis = fr.z_axis_of_quat(q / np.linalg.norm(q))
        if 1.0 - abs(axis[2]) > VERTICAL_TOLERANCE:
            tilt = math.degrees(math.acos(min(1.0, abs(axis[2]))))
            raise ValueError(f"a cylinder tilted {tilt:.3g} deg off the vertical: only "
                             "vertical cylinders (the marker's z axis up or down)")
    position = fr.position_from_wire(p, frames)
    half = 0.0 if shape == "sphere" else 0.5 * float(scale[2])
    if not math.isfinite(half):
        position[2] = 0.0
    return Sighting(shape, position, 0.5 * float(s.x), half, int(ns))


def marker_of_obstacle(o: Obstacle, t: float, frames: str, header: Header, key: Key,
                       grow: float = 0.0, unbounded_height: float = math.inf,
                       color: tuple[float, float, float, float] = OBSTACLE_COLOR,
                       ) -> Marker:
    """``o`` at time ``t`` (s, on ``o``'s clock) as an ADD marker named ``key = (ns, id)``,
    grown by ``grow`` m (radius, and a cylinder's span at both ends, as the QPs' rows
    grow it); a cylinder of every depth is ``unbounded_height`` m tall (centred at depth
    0). The inverse of `sighting_of_marker` for ``grow = 0``."""
    m = Marker(header=header, ns=key[0], id=int(key[1]), type=next(
        k for k, v in SHAPES.items() if v == o.shape), action=Marker.ADD)
    p, scale = solid_of_obstacle(o, t, frames, grow, unbounded_height)
    m.scale.x, m.scale.y, m.scale.z = (float(v) for v in scale)
    m.pose.position.x, m.pose.position.y, m.pose.position.z = (float(v) for v in p)
    m.color = ColorRGBA(r=color[0], g=color[1], b=color[2], a=color[3])
    return m


@dataclass(frozen=True)
class Entry:
    """One obstacle of a `ObstacleBook`: ``obstacle`` with its ``t = 0`` at the stamp
    ``ref_ns`` (None: the scenario's ``t = 0``, for a scenario's obstacle), and the
    sighting it came from (None for a scenario's)."""

    obstacle: Obstacle
    ref_ns: int | None
    sighting: Sighting | None = None


class ObstacleBook:
    """The obstacles a node uses, by name ``(ns, id)``, in the order they came."""

    def __init__(self, scenario: list[Obstacle] | None = None):
        self.entries: dict[Key, Entry] = {
            ("scenario", i): Entry(o, None) for i, o in enumerate(scenario or [])}

    def proposed(self, key: Key, s: Sighting) -> Entry | None:
        """The entry a new sighting of ``key`` makes: its velocity from the last sighting
        of the same shape (at rest on a first one); None when it is the last sighting again
        (the same stamp and solid: nothing new).

        Raises
        ------
        ValueError
            The stamp is not after the last sighting's (and not its retransmission).
        """
        last = self.entries.get(key)
        prev = None if last is None else last.sighting
        if prev is None or prev.shape != s.shape:
            return Entry(s.obstacle(np.zeros(3)), s.ns, s)
        if s.ns == prev.ns and s.same_solid(prev):
            return None
        if s.ns <= prev.ns:
            raise ValueError(f"stamp {s.ns * 1e-9:.9f} s is not after its last sighting's, "
                             f"{prev.ns * 1e-9:.9f} s")
        v = (s.position - prev.position) / ((s.ns - prev.ns) * 1e-9)
        if s.shape == "cylinder" and not (math.isfinite(s.half_height)
                                          and math.isfinite(prev.half_height)):
            v[2] = 0.0  # no depth to move: a cylinder of every depth
        return Entry(s.obstacle(v), s.ns, s)

    def put(self, key: Key, entry: Entry) -> None:
        self.entries[key] = entry

    def delete(self, key: Key) -> bool:
        """Remove ``key``; False when there is no such obstacle."""
        return self.entries.pop(key, None) is not None

    def delete_all(self, ns: str = "") -> int:
        """Remove every obstacle (of namespace ``ns`` when not empty: the marker's rule);
        returns how many."""
        gone = [k for k in self.entries if not ns or k[0] == ns]
        for k in gone:
            del self.entries[k]
        return len(gone)

    def obstacles(self, t0_ns: int) -> list[Obstacle]:
        """The obstacles on the scenario's clock, whose ``t = 0`` is the stamp ``t0_ns``."""
        return [e.obstacle if e.ref_ns is None else rebased(e.obstacle, (e.ref_ns - t0_ns) * 1e-9)
                for e in self.entries.values()]
