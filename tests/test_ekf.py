"""The extended Kalman filter (`auvctl.estimator.ekf`): its compiled model against the numpy
vehicle model, its recursion against hand-solved and second-formulation linear cases, no
bias under a constant disturbance, a consistent covariance under noise, and its settings."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.linalg import expm, solve_discrete_are

from auvctl.environment import WaveModel, WaveParameters
from auvctl.errors import InputError
from auvctl.estimator.ekf import ExtendedKalmanFilter
from auvctl.estimator.settings import (
    EXACT_SENSOR_STD_ETA,
    EXACT_SENSOR_STD_NU,
    EstimatorSettings,
)
from auvctl.scenario import load_scenario
from auvctl.simulator import Plant
from auvctl.validation import validate
from auvctl.vehicle import Vehicle, VehicleFile, load_vehicle

TS = 0.1
S1 = np.array([0.02, 0.02, 0.01, 0.0035, 0.0035, 0.0035,
               0.005, 0.005, 0.005, 0.002, 0.002, 0.002])  # sensor profile S1


def linear_vehicle(m: float = 100.0, inertia: float = 10.0) -> Vehicle:
    """A vehicle whose model is linear near rest: no damping, W = B with CG = CB = 0 (so
    g = 0), a diagonal M with the same mass along x, y, z (so C(nu) nu = 0 for pure
    translation); M = diag(m, m, m, I, I, I)."""
    spec = VehicleFile.model_validate({
        "name": "linear",
        "rigid_body": {"m": m / 2, "W": 1000.0, "B": 1000.0, "r_g": [0.0, 0.0, 0.0],
                       "r_b": [0.0, 0.0, 0.0], "I_xx": inertia / 2, "I_yy": inertia / 2,
                       "I_zz": inertia / 2},
        "added_mass": {"X_udot": -m / 2, "Y_vdot": -m / 2, "Z_wdot": -m / 2, "Y_rdot": 0.0,
                       "Z_qdot": 0.0, "M_wdot": 0.0, "N_vdot": 0.0, "K_pdot": -inertia / 2,
                       "M_qdot": -inertia / 2, "N_rdot": -inertia / 2},
        "damping": dict.fromkeys(("X_uu", "Y_vv", "Z_ww", "K_pp", "M_qq", "N_rr", "Y_rr",
                                  "Z_qq", "M_ww", "N_vv"), 0.0),
    })
    return Vehicle.from_spec(spec)


def make_filter(vehicle, process, measurement, initial_d=(10.0,) * 6, substeps=10):
    return ExtendedKalmanFilter(vehicle, TS, np.asarray(process, dtype=float),
                                np.asarray(measurement, dtype=float), np.asarray(initial_d))


# --- the compiled model is the vehicle's -------------------------------------------------


def random_states(rng, n=20):
    for _ in range(n):
        s = np.concatenate((rng.normal(0, 5, 3), rng.uniform(-math.pi, math.pi, 3) * [1, 0.4, 1],
                            rng.normal(0, 0.7, 6), rng.normal(0, 50, 6)))
        yield s, rng.normal(0, 100, 6)


def test_compiled_derivative_is_the_vehicle_model_with_the_disturbance_as_a_force(vehicle):
    f = make_filter(vehicle, np.ones(18), np.ones(12))
    for s, tau in random_states(np.random.default_rng(0)):
        out = f.derivative(s, tau)
        # the disturbance enters as the wave force does in eq. (12)
        expected = vehicle.state_derivative(s[:12], tau, tau_wave=s[12:])
        np.testing.assert_allclose(out[:12], expected, rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(out[12:], 0.0)


def test_analytic_jacobian_matches_central_differences_of_the_vehicle_model(vehicle):
    f = make_filter(vehicle, np.ones(18), np.ones(12))
    eps = 1e-6
    for s, tau in random_states(np.random.default_rng(1)):
        F = f.jacobian(s)
        F_fd = np.zeros((12, 18))
        for j in range(18):
            ds = np.zeros(18)
            ds[j] = eps
            hi, lo = s + ds, s - ds
            F_fd[:, j] = (vehicle.state_derivative(hi[:12], tau, tau_wave=hi[12:])
                          - vehicle.state_derivative(lo[:12], tau, tau_wave=lo[12:])) / (2 * eps)
        np.testing.assert_allclose(F[:12], F_fd, rtol=1e-6, atol=1e-6 * np.abs(F_fd).max())
        np.testing.assert_array_equal(F[12:], 0.0)


# --- linear cases ------------------------------------------------------------------------


def test_prediction_of_a_translating_vehicle_under_a_constant_force_is_the_parabola():
    """Without C, D, g and rotation the mean moves as eta = eta0 + R(psi)(nu0 t + a t^2/2),
    nu = nu0 + a t, a = d / m (hand solution; RK4 is exact on a quadratic)."""
    m = 100.0
    f = make_filter(linear_vehicle(m), np.zeros(18), np.ones(12))
    psi = 0.5
    eta0 = np.array([1.0, -2.0, 3.0, 0.0, 0.0, psi])
    nu0 = np.array([0.3, -0.1, 0.2, 0.0, 0.0, 0.0])
    d = np.array([20.0, -10.0, 5.0, 0.0, 0.0, 0.0])
    tau = np.array([5.0, 5.0, -5.0, 0.0, 0.0, 0.0])
    f.start(np.concatenate((eta0, nu0)))
    f.state[12:] = d
    f.predict(tau)
    a = (d[:3] + tau[:3]) / m
    c, s = math.cos(psi), math.sin(psi)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    np.testing.assert_allclose(f.state[:3], eta0[:3] + Rz @ (nu0[:3] * TS + a * TS**2 / 2),
                               rtol=0, atol=1e-13)
    np.testing.assert_allclose(f.state[6:9], nu0[:3] + a * TS, rtol=0, atol=1e-13)
    np.testing.assert_allclose(f.state[3:6], eta0[3:], atol=1e-15)
    np.testing.assert_allclose(f.state[12:], d, atol=0)


@pytest.mark.parametrize(("q", "r"), [(0.01, 0.02), (0.003, 0.05), (0.05, 0.01)])
def test_random_walk_plus_noise_reaches_the_hand_solved_steady_state(q, r):
    """eta_i(k) = eta_i(k-1) + w, w ~ N(0, q^2), measured with noise N(0, r^2) (nu known
    exactly, so the chain decouples): the Riccati recursion's fixed point solves
    P-^2 - q^2 P- - q^2 r^2 = 0, K = P- / (P- + r^2), P+ = K r^2."""
    f = make_filter(linear_vehicle(), [q] * 6 + [0.0] * 12, [r] * 6 + [1e-7] * 6,
                    initial_d=[0.0] * 6)
    f.update(0, np.zeros(12), np.zeros(6))
    for k in range(1, 400):
        f.update(k, np.zeros(12), np.zeros(6))
    q2, r2 = q * q, r * r
    p_minus = (q2 + math.sqrt(q2 * q2 + 4 * q2 * r2)) / 2
    gain = p_minus / (p_minus + r2)
    np.testing.assert_allclose(np.diag(f.covariance)[:6], gain * r2, rtol=1e-5)
    # the gain itself: a small innovation moves the estimate by K times it
    z = np.zeros(12)
    z[:6] = 1e-4
    x_hat = f.update(400, z, np.zeros(6))
    np.testing.assert_allclose(x_hat[:6], gain * 1e-4, rtol=1e-4)


def test_steady_state_covariance_at_rest_is_the_discrete_riccati_solution():
    """At rest the model is linear, s' = F s with F = [[0, I, 0], [0, 0, M^-1], [0, 0, 0]];
    the filter's covariance converges to the a-posteriori form of scipy's DARE solution
    with Phi = expm(F Ts) (a second formulation of the same Kalman filter)."""
    veh = linear_vehicle(m=150.0, inertia=12.0)
    process = np.array([1e-3] * 3 + [1e-4] * 3 + [2e-3] * 3 + [1e-3] * 3 + [0.5] * 3
                       + [0.2] * 3)
    meas = S1
    f = make_filter(veh, process, meas)
    z = np.zeros(12)
    f.update(0, z, np.zeros(6))
    for k in range(1, 1500):
        f.update(k, z, np.zeros(6))
    F = np.zeros((18, 18))
    F[:6, 6:12] = np.eye(6)
    F[6:12, 12:] = np.linalg.inv(np.diag([150.0] * 3 + [12.0] * 3))
    Phi = expm(F * TS)
    H = np.hstack((np.eye(12), np.zeros((12, 6))))
    Q, R = np.diag(process**2), np.diag(meas**2)
    P_minus = solve_discrete_are(Phi.T, H.T, Q, R)
    S = H @ P_minus @ H.T + R
    P_plus = P_minus - P_minus @ H.T @ np.linalg.solve(S, H @ P_minus)
    np.testing.assert_allclose(f.covariance, P_plus, rtol=1e-6, atol=1e-12)


def test_a_heading_measured_across_the_wrap_moves_the_estimate_by_the_short_way(vehicle):
    """A sensor that reports psi in [-pi, pi) while the vehicle turns past pi: the
    innovation is the wrapped difference, so the estimate moves as if no wrap happened."""
    z = np.zeros(12)
    z[5] = math.pi - 0.005
    unwrapped, wrapped = (make_filter(vehicle, np.zeros(18), S1) for _ in range(2))
    unwrapped.update(0, z, np.zeros(6))
    wrapped.update(0, z, np.zeros(6))
    z_true, z_wrapped = z.copy(), z.copy()
    z_true[5] = math.pi + 0.005
    z_wrapped[5] = math.pi + 0.005 - 2 * math.pi  # what a wrapping sensor reports
    hold = vehicle.restoring(z[:6])
    a = unwrapped.update(1, z_true, hold)
    b = wrapped.update(1, z_wrapped, hold)
    np.testing.assert_allclose(b, a, rtol=0, atol=1e-12)
    assert math.pi - 0.005 < b[5] < math.pi + 0.005


# --- the nonlinear filter on the plant ---------------------------------------------------


class ConstantForce(WaveModel):
    """A 'wave' that is a constant generalized force (N, N m), to push the plant with."""

    def __init__(self, force):
        super().__init__(WaveParameters(), TS / 10, np.random.default_rng(0), enabled=False)
        self._force = np.asarray(force, dtype=float)

    def force(self):
        return self._force.copy()


def closed_inputs(k: int) -> np.ndarray:
    """A varying input that keeps the vehicle moving and turning (N, N m)."""
    t = k * TS
    return np.array([80 * math.sin(0.2 * t), 40 * math.cos(0.15 * t), 60 * math.sin(0.1 * t),
                     0.5 * math.sin(0.3 * t), -81.3 + 10 * math.sin(0.1 * t),
                     8 * math.cos(0.2 * t)])


def run_filter_on_plant(vehicle, force, steps, noise_std, seed=0, process=None):
    """Simulate the plant (its own RK4, 10 sub-steps) pushed by ``force``, measure it with
    white noise of ``noise_std``, and run the filter; returns truth, estimates, NEES."""
    # the numpy path: it asks the "wave" model for its force each sub-step
    plant = Plant(vehicle, ConstantForce(force), compiled=False)
    if process is None:
        process = [1e-4] * 3 + [1e-5] * 3 + [2e-4] * 3 + [1e-4] * 3 + [0.5] * 3 + [0.2] * 3
    meas = np.maximum(noise_std, 1e-4)
    f = make_filter(vehicle, process, meas, initial_d=[50.0] * 3 + [20.0] * 3)
    rng = np.random.default_rng(seed)
    x = np.concatenate(([0.0, 0.0, 5.0, 0.0, 0.0, 0.3], np.zeros(6)))
    tau_prev = np.zeros(6)
    truth, est, nees = [], [], []
    for k in range(steps):
        z = x + noise_std * rng.standard_normal(12)
        f.update(k, z, tau_prev)
        e = f.state - np.concatenate((x, force))
        nees.append(e @ np.linalg.solve(f.covariance, e))
        truth.append(x.copy())
        est.append(f.state.copy())
        tau_prev = closed_inputs(k)
        x = plant.advance(x, tau_prev, TS, 10)
    return np.array(truth), np.array(est), np.array(nees)


FORCE = np.array([30.0, -20.0, 15.0, 2.0, -10.0, 5.0])


def test_no_bias_under_a_constant_disturbance_with_exact_measurements(vehicle):
    """Noise-free measurements of a plant pushed by a constant force the model does not
    know: the estimate converges to the truth and the disturbance state to the force."""
    truth, est, _ = run_filter_on_plant(vehicle, FORCE, 600, np.zeros(12))
    last = slice(-100, None)
    assert np.abs(truth[last, 3:6]).max() > 0.05  # the vehicle did turn and move
    np.testing.assert_allclose(est[last, :12], truth[last], rtol=0, atol=1e-6)
    np.testing.assert_allclose(est[last, 12:], np.broadcast_to(FORCE, (100, 6)),
                               rtol=0, atol=0.05)


def test_error_covariance_is_consistent_under_noise(vehicle):
    """NEES of the 18 states against the filter's covariance, S1 noise, several seeds. Its
    mean is 18 for a filter whose model matches; the filter's process noise is there for
    unmodelled forces this plant does not have, so the filter is somewhat pessimistic:
    the mean must lie in [18/4, 18 * 2] and the estimate beat the measurement."""
    means = []
    for seed in range(3):
        truth, est, nees = run_filter_on_plant(vehicle, FORCE, 500, S1, seed=seed)
        means.append(nees[100:].mean())
        est_err = np.abs(est[100:, :12] - truth[100:]).mean(axis=0)
        assert np.all(est_err < S1 * math.sqrt(2 / math.pi)), est_err  # mean |noise|
    assert 18 / 4 <= np.mean(means) <= 18 * 2, means


# --- settings ----------------------------------------------------------------------------


@pytest.mark.parametrize("key", ["process_std_eta", "process_std_nu", "process_std_disturbance",
                                 "initial_std_disturbance"])
def test_negative_covariance_is_an_error_naming_the_key(key):
    data = {"type": "ekf", key: [0.1, 0.1, -0.1, 0.1, 0.1, 0.1]}
    with pytest.raises(InputError) as info:
        validate(EstimatorSettings, data, "scenario.toml")
    assert [p.key for p in info.value.problems] == [f"{key}[2]"]


@pytest.mark.parametrize("key", ["measurement_std_eta", "measurement_std_nu"])
def test_measurement_std_must_be_positive(key):
    with pytest.raises(InputError) as info:
        validate(EstimatorSettings, {"type": "ekf", key: [0.1, 0.0, 0.1, 0.1, 0.1, 0.1]},
                 "scenario.toml")
    assert [p.key for p in info.value.problems] == [f"{key}[1]"]


# --- from a scenario ---------------------------------------------------------------------


def ekf_of(*overrides: str) -> ExtendedKalmanFilter:
    s = load_scenario("case1_spiral", ['estimator.type="ekf"', *overrides]).scenario
    return ExtendedKalmanFilter.from_scenario(s, load_vehicle(s.vehicle))


def test_measurement_covariance_defaults_to_the_sensor_noise():
    f = ekf_of("measurement.enabled=true", 'measurement.profile="S1"',
               "measurement.noise_scale=2.0")
    np.testing.assert_allclose(np.sqrt(f.R_diag), 2.0 * S1, rtol=1e-12)


def test_a_noise_free_sensor_component_gets_the_exact_sensor_floor():
    f = ekf_of("measurement.enabled=true", "measurement.noise_std_eta=[0.02, 0.02, 0, 0, 0, 0]",
               "measurement.noise_std_nu=[0.005, 0.005, 0.005, 0.002, 0.002, 0.002]")
    expected = np.concatenate(([0.02, 0.02], EXACT_SENSOR_STD_ETA[2:], S1[6:]))
    np.testing.assert_allclose(np.sqrt(f.R_diag), expected, rtol=1e-12)


def test_measurement_covariance_is_used_as_given_when_the_sensors_are_off():
    f = ekf_of("estimator.measurement_std_eta=[0.1, 0.1, 0.1, 0.01, 0.01, 0.01]")
    np.testing.assert_allclose(np.sqrt(f.R_diag[:6]), [0.1] * 3 + [0.01] * 3, rtol=1e-12)
    np.testing.assert_allclose(np.sqrt(f.R_diag[6:]), EXACT_SENSOR_STD_NU, rtol=1e-12)


def test_process_noise_and_substeps_come_from_the_settings():
    f = ekf_of("estimator.process_std_disturbance=[1, 2, 3, 4, 5, 6]", "estimator.substeps=4")
    np.testing.assert_allclose(np.sqrt(np.diag(f.Q)[12:]), [1, 2, 3, 4, 5, 6])
    assert f.substeps == 4
    assert f.Ts == 0.1


def test_negative_process_noise_in_a_scenario_names_the_dotted_key():
    with pytest.raises(InputError) as info:
        load_scenario("case1_spiral", ["estimator.process_std_nu=[0, 0, 0, -1e-3, 0, 0]"])
    assert [p.key for p in info.value.problems] == ["estimator.process_std_nu[3]"]
