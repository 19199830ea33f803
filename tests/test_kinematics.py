"""Kinematics: S(a), J1 = R_zyx and J2 = T_zyx (docs/conventions.md#frames, Fossen's)."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from auvctl.kinematics import euler_rate_zyx, kinematics_matrix, rotation_zyx, skew, wrap_angle

# no example database in the shared work tree, no timing deadline on a busy machine
SETTINGS = settings(max_examples=60, deadline=None, database=None)

angle = st.floats(-math.pi, math.pi, allow_nan=False)
# away from the singularity theta = +-pi/2 of J2
pitch = st.floats(-1.4, 1.4, allow_nan=False)
rate = st.floats(-2.0, 2.0, allow_nan=False)
vec3 = st.lists(st.floats(-10.0, 10.0, allow_nan=False), min_size=3, max_size=3)


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@SETTINGS
@given(vec3, vec3)
def test_skew_is_the_cross_product(a, b):
    a, b = np.array(a), np.array(b)
    np.testing.assert_allclose(skew(a) @ b, np.cross(a, b), atol=1e-12)
    np.testing.assert_array_equal(skew(a), -skew(a).T)


@SETTINGS
@given(angle, angle, angle)
def test_J1_is_a_rotation(phi, theta, psi):
    R = rotation_zyx(phi, theta, psi)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert abs(np.linalg.det(R) - 1.0) < 1e-12


@SETTINGS
@given(angle, angle, angle)
def test_J1_is_yaw_then_pitch_then_roll(phi, theta, psi):
    # second formulation: the product of the three elementary rotations, R = Rz Ry Rx
    np.testing.assert_allclose(
        rotation_zyx(phi, theta, psi), _rz(psi) @ _ry(theta) @ _rx(phi), atol=1e-12
    )


def test_J1_hand_cases():
    # heading east (psi = 90 deg): forward motion is +y (east) in NED
    np.testing.assert_allclose(rotation_zyx(0, 0, math.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    # nose up (theta = 90 deg): forward motion is -z (up) in NED
    np.testing.assert_allclose(rotation_zyx(0, math.pi / 2, 0) @ [1, 0, 0], [0, 0, -1], atol=1e-15)
    # rolled to starboard (phi = 90 deg): the body y-axis points down
    np.testing.assert_allclose(rotation_zyx(math.pi / 2, 0, 0) @ [0, 1, 0], [0, 0, 1], atol=1e-15)


@SETTINGS
@given(angle, pitch, angle, rate, rate, rate)
def test_J2_matches_finite_difference_of_J1(phi, theta, psi, p, q, r):
    # The attitude kinematics dR/dt = R S(omega_body): moving the Euler angles at the rates
    # J2 omega must rotate R by exactly that, to first order.
    omega = np.array([p, q, r])
    rates = euler_rate_zyx(phi, theta) @ omega
    dt = 1e-6
    angles = np.array([phi, theta, psi])
    Rp = rotation_zyx(*(angles + dt * rates))
    Rm = rotation_zyx(*(angles - dt * rates))
    dR = (Rp - Rm) / (2 * dt)
    expected = rotation_zyx(phi, theta, psi) @ skew(omega)
    # central difference: truncation O(dt^2 |rates|^3), rounding O(eps / dt)
    np.testing.assert_allclose(dR, expected, atol=2e-8 * (1 + np.abs(rates).max() ** 3))


def test_J2_hand_case():
    # level: Euler rates are the body rates
    np.testing.assert_allclose(euler_rate_zyx(0.0, 0.0), np.eye(3), atol=0)
    # rolled 90 deg: a body pitch rate q turns the heading (psi' = sin(phi) q / cos(theta))
    np.testing.assert_allclose(
        euler_rate_zyx(math.pi / 2, 0.0) @ [0, 1, 0], [0, 0, 1], atol=1e-15
    )


def test_J_is_block_diagonal():
    eta = np.array([1.0, -2.0, 3.0, 0.3, -0.4, 2.0])
    J = kinematics_matrix(eta)
    np.testing.assert_array_equal(J[:3, :3], rotation_zyx(0.3, -0.4, 2.0))
    np.testing.assert_array_equal(J[3:, 3:], euler_rate_zyx(0.3, -0.4))
    assert not J[:3, 3:].any() and not J[3:, :3].any()


@SETTINGS
@given(st.floats(-50.0, 50.0, allow_nan=False))
def test_wrap_angle_is_the_same_direction_in_minus_pi_to_pi(a):
    w = float(wrap_angle(a))
    assert -math.pi <= w < math.pi
    # the same direction: equal sine and cosine, and a whole number of turns apart
    assert math.isclose(math.sin(w), math.sin(a), abs_tol=1e-12)
    assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-12)
    turns = (a - w) / (2.0 * math.pi)
    assert abs(turns - round(turns)) < 1e-12


def test_wrap_angle_ends_of_the_interval():
    # [-pi, pi): pi and -pi are both the one direction -pi; 3 pi / 2 is -pi / 2
    np.testing.assert_array_equal(wrap_angle([math.pi, -math.pi, 0.0]),
                                  [-math.pi, -math.pi, 0.0])
    assert math.isclose(float(wrap_angle(1.5 * math.pi)), -0.5 * math.pi)
    assert math.isclose(float(wrap_angle(-2.5 * math.pi)), -0.5 * math.pi)
