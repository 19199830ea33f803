"""Frame conventions on the wire: the project's NED/FRD and ROS's REP-103 ENU/FLU.

Pure functions on numpy arrays (no rclpy), so that they are tested on their own and the ROS
nodes only copy numbers in and out of messages.

The project's state is ``eta = [x, y, z, phi, theta, psi]`` in the world frame NED (x north,
y east, z down) with the ZYX Euler angles of the body frame FRD (x forward, y right, z down),
and ``nu = [u, v, w, p, q, r]`` in FRD. With ``frames = "ned"`` the messages carry exactly
that (position in NED, the quaternion of FRD in NED, twist and wrench in FRD). With
``frames = "enu"`` they follow REP-103: world ENU (x east, y north, z up), body FLU
(x forward, y left, z up). The two conversions are proper rotations (determinant +1):

- world: ``p_enu = A p_ned`` with ``A = [[0, 1, 0], [1, 0, 0], [0, 0, -1]]`` (swap north
  and east, flip down), a half-turn about the axis ``(1, 1, 0)/sqrt(2)``, quaternion
  ``q_A = (x, y, z, w) = (1/sqrt(2), 1/sqrt(2), 0, 0)``;
- body: ``v_flu = B v_frd`` with ``B = diag(1, -1, -1)``, a half-turn about x,
  ``q_B = (1, 0, 0, 0)``; it applies to every body vector alike (linear and angular
  velocity, force and moment: a rotation maps axial vectors as it maps vectors);
- orientation: ``R_enu_flu = A R_ned_frd B`` (B is its own inverse), as quaternions
  ``q_enu_flu = q_A * q_ned_frd * q_B``. A vehicle level and heading north (``eta`` angles
  zero) is, in ENU, yawed by +pi/2 (REP-103: yaw zero points east, counter-clockwise
  positive), so ``yaw_enu = pi/2 - psi`` for a level vehicle.

Quaternions are in ROS's order ``(x, y, z, w)``.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

from auvctl.kinematics import Array

Frames = Literal["ned", "enu"]
FRAMES: tuple[str, ...] = ("ned", "enu")
#: frame ids (world, body) of the two conventions (REP-105 names; the "_ned"/"_frd"
#: suffixes of REP-103)
FRAME_IDS = {"enu": ("map", "base_link"), "ned": ("map_ned", "base_link_frd")}

#: world NED -> ENU coordinates
A_WORLD = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
#: body FRD -> FLU coordinates (its own inverse)
B_BODY = np.diag([1.0, -1.0, -1.0])
_S = math.sqrt(0.5)
Q_WORLD = np.array([_S, _S, 0.0, 0.0])
Q_BODY = np.array([1.0, 0.0, 0.0, 0.0])
_Q_WORLD, _Q_BODY = tuple(Q_WORLD.tolist()), tuple(Q_BODY.tolist())

#: |(||q|| - 1)| above which a quaternion is rejected as not a rotation
UNIT_TOLERANCE = 1e-3


def _product(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, float, float, float]:
    """`quat_multiply` on Python floats: the same IEEE arithmetic as numpy's scalars,
    several times faster (an ENU export takes two products per pose)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz)


def quat_multiply(a: Array, b: Array) -> Array:
    """Hamilton product ``a * b`` of quaternions in ``(x, y, z, w)`` order."""
    return np.array(_product(tuple(np.asarray(a, dtype=float).tolist()),
                             tuple(np.asarray(b, dtype=float).tolist())))


def quat_from_euler(phi: float, theta: float, psi: float) -> Array:
    """Quaternion ``(x, y, z, w)`` of the ZYX Euler angles (rad), the rotation
    ``R_z(psi) R_y(theta) R_x(phi)`` of `auvctl.kinematics.rotation_zyx`."""
    cr, sr = math.cos(phi / 2), math.sin(phi / 2)
    cp, sp = math.cos(theta / 2), math.sin(theta / 2)
    cy, sy = math.cos(psi / 2), math.sin(psi / 2)
    return np.array([
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    ])


def euler_from_quat(q: Array) -> Array:
    """ZYX Euler angles ``(phi, theta, psi)`` (rad) of a unit quaternion ``(x, y, z, w)``;
    ``theta`` in [-pi/2, pi/2], ``phi`` and ``psi`` in (-pi, pi]."""
    x, y, z, w = q
    phi = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    theta = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    psi = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.array([phi, theta, psi])


def unwrap(angle: float, previous: float | None) -> float:
    """``angle`` plus the multiple of 2 pi that brings it nearest ``previous`` (rad): a
    quaternion forgets turns, the project's heading ``psi`` is continuous."""
    if previous is None:
        return angle
    return previous + math.remainder(angle - previous, 2 * math.pi)


def is_unit(q: Array, tol: float = UNIT_TOLERANCE) -> bool:
    """True when ``q`` is finite with ``| ||q|| - 1 | <= tol``."""
    q = np.asarray(q, dtype=float)
    return bool(np.all(np.isfinite(q)) and abs(float(np.linalg.norm(q)) - 1.0) <= tol)


def z_axis_of_quat(q: Array) -> Array:
    """The third column of the rotation of a unit quaternion ``(x, y, z, w)``: where the
    rotated frame's z axis points in the frame it is given in (both world frames have a
    vertical z, so a marker's axis is vertical when this is ``(0, 0, +-1)``)."""
    x, y, z, w = np.asarray(q, dtype=float)
    return np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])


def _check(frames: str) -> None:
    if frames not in FRAMES:
        raise ValueError(f"frames must be one of {FRAMES}, not {frames!r}")


def _mapped(half_turn: Array, v: Array, frames: Frames) -> Array:
    """``v`` through ``half_turn`` for ENU, a copy of it for NED."""
    _check(frames)
    v = np.asarray(v, dtype=float)
    return half_turn @ v if frames == "enu" else v.copy()


def position_to_wire(p_ned: Array, frames: Frames) -> Array:
    """World position (m) from NED to the wire's frame."""
    return _mapped(A_WORLD, p_ned, frames)


def position_from_wire(p: Array, frames: Frames) -> Array:
    """World position (m) from the wire's frame to NED (``A`` is its own inverse)."""
    return position_to_wire(p, frames)


def body_to_wire(v_frd: Array, frames: Frames) -> Array:
    """A body-frame vector (velocity, angular rate, force, moment) from FRD to the wire."""
    return _mapped(B_BODY, v_frd, frames)


def body_from_wire(v: Array, frames: Frames) -> Array:
    """A body-frame vector from the wire to FRD (``B`` is its own inverse)."""
    return body_to_wire(v, frames)


def orientation_to_wire(angles: Array, frames: Frames) -> Array:
    """Quaternion ``(x, y, z, w)`` on the wire of the project's ``(phi, theta, psi)``."""
    _check(frames)
    q = quat_from_euler(*np.asarray(angles, dtype=float))
    if frames == "enu":
        q = np.array(_product(_product(_Q_WORLD, tuple(q.tolist())), _Q_BODY))
    return q


def orientation_from_wire(q: Array, frames: Frames, psi_prev: float | None = None) -> Array:
    """The project's ``(phi, theta, psi)`` (rad) of a wire quaternion ``(x, y, z, w)``
    (normalised first); ``psi`` unwrapped next to ``psi_prev`` when given."""
    _check(frames)
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q)
    if frames == "enu":
        # q_ned_frd = q_A^-1 * q_enu_flu * q_B^-1; both are half-turns: q^-1 = -q
        q = quat_multiply(quat_multiply(-Q_WORLD, q), -Q_BODY)
    angles = euler_from_quat(q)
    angles[2] = unwrap(float(angles[2]), psi_prev)
    return angles


def pose_to_wire(eta: Array, frames: Frames) -> tuple[Array, Array]:
    """``eta`` (6,) as the wire's (position (3,), quaternion (4,))."""
    eta = np.asarray(eta, dtype=float)
    return position_to_wire(eta[:3], frames), orientation_to_wire(eta[3:], frames)


def pose_from_wire(position: Array, q: Array, frames: Frames,
                   psi_prev: float | None = None) -> Array:
    """The wire's position and quaternion as ``eta`` (6,), m and rad."""
    return np.concatenate((position_from_wire(position, frames),
                           orientation_from_wire(q, frames, psi_prev)))


def twist_to_wire(nu: Array, frames: Frames) -> tuple[Array, Array]:
    """``nu`` (6,) as the wire's body (linear, angular) velocity."""
    nu = np.asarray(nu, dtype=float)
    return body_to_wire(nu[:3], frames), body_to_wire(nu[3:], frames)


def twist_from_wire(linear: Array, angular: Array, frames: Frames) -> Array:
    """The wire's body twist as ``nu`` (6,), m/s and rad/s in FRD."""
    return np.concatenate((body_from_wire(linear, frames), body_from_wire(angular, frames)))


# a wrench is a pair of body vectors exactly as a twist is
wrench_to_wire = twist_to_wire
wrench_from_wire = twist_from_wire
