"""The measurement model ([measurement]): noise statistics, its own random
stream (the waves do not change when it is switched on), the S1 profile, validation."""

from __future__ import annotations

import numpy as np
import pytest

from auvctl.controller.base import ConstantInput
from auvctl.errors import InputError
from auvctl.run import build_run, build_sensor, run_scenario
from auvctl.scenario import load_scenario
from auvctl.sensors import SENSOR_PROFILES, MeasurementModel, measurement_rng
from auvctl.simulator import simulate

STD = np.array([0.02, 0.03, 0.01, 0.004, 0.002, 0.006, 0.005, 0.004, 0.003, 0.002, 0.001,
                0.003])
BIAS = np.array([0.1, -0.2, 0.05, 0.0, 0.01, -0.02, 0.0, 0.0, 0.01, 0.0, -0.001, 0.0])


def _noise_overrides(std=STD, bias=BIAS) -> list[str]:
    def vec(a):
        return "[" + ", ".join(repr(float(v)) for v in a) + "]"

    return ["measurement.enabled=true",
            f"measurement.noise_std_eta={vec(std[:6])}", f"measurement.noise_std_nu={vec(std[6:])}",
            f"measurement.bias_eta={vec(bias[:6])}", f"measurement.bias_nu={vec(bias[6:])}"]


def test_sample_std_and_mean_of_the_error_are_the_settings():
    n = 20000
    sensor = MeasurementModel(STD, BIAS, measurement_rng(3))
    x = np.linspace(-1.0, 1.0, 12)
    err = np.array([sensor.measure(x) for _ in range(n)]) - x
    # the sample std of n normals is within 3 % of sigma with overwhelming probability
    # (its relative standard error is 1/sqrt(2n) = 0.5 %); the mean within 5 standard errors
    np.testing.assert_allclose(err.std(axis=0, ddof=1), STD, rtol=0.03)
    assert np.all(np.abs(err.mean(axis=0) - BIAS) <= 5 * STD / np.sqrt(n))
    # white: no correlation between consecutive samples (|rho| ~ 1/sqrt(n) = 0.007)
    e = (err - BIAS) / STD
    rho = np.mean(e[1:] * e[:-1], axis=0)
    assert np.all(np.abs(rho) < 0.04)


def test_in_a_run_the_logged_measurement_is_the_true_state_plus_the_noise():
    # a constant-input run of 1500 steps (one RK4 step each: cheap), no waves
    loaded = load_scenario("case2_test1", ["simulation.duration=150", "simulation.substeps=1",
                                           "disturbance.waves.enabled=false",
                                           *_noise_overrides()])
    run = build_run(loaded, ConstantInput([20.0, 0, 0, 0, 0, 0]))
    res = simulate(run.plant, run.controller, np.zeros(12), 0.1, 1500, 1, sensor=run.sensor)
    z = np.hstack((res.measured_eta, res.measured_nu))
    err = z - res.x
    n = len(err)
    np.testing.assert_allclose(err.std(axis=0, ddof=1), STD, rtol=4.5 / np.sqrt(2 * n))
    assert np.all(np.abs(err.mean(axis=0) - BIAS) <= 5 * STD / np.sqrt(n))
    assert res.estimated_eta is None  # no estimator: the controller got z itself


def test_switching_noise_on_leaves_the_wave_realisation_unchanged():
    base = ["simulation.duration=1.0", "simulation.seed=7"]
    off = run_scenario(load_scenario("case1_spiral", base))
    on = run_scenario(load_scenario("case1_spiral", [*base, "measurement.enabled=true",
                                                      'measurement.profile="S1"']))
    # waves are open loop: the same force at every row, bit for bit
    np.testing.assert_array_equal(on.tau_wave, off.tau_wave)
    # ... while the controller did see something else
    assert not np.array_equal(on.tau, off.tau)
    assert on.measured_eta is not None and off.measured_eta is None
    # and the seed does drive the sensors: another seed, another noise
    other = MeasurementModel(np.ones(12), np.zeros(12), measurement_rng(8))
    same = MeasurementModel(np.ones(12), np.zeros(12), measurement_rng(7))
    wave_rng = np.random.default_rng(7)
    a = same.measure(np.zeros(12))
    assert not np.array_equal(a, other.measure(np.zeros(12)))
    assert not np.array_equal(a, wave_rng.standard_normal(12))  # not the waves' stream


def test_profile_s1_with_a_scale_is_s1_times_the_scale():
    eta, nu = SENSOR_PROFILES["S1"]
    # the S1 numbers of docs/scenario.md#measurement
    assert eta == (0.02, 0.02, 0.01, 0.0035, 0.0035, 0.0035)
    assert nu == (0.005, 0.005, 0.005, 0.002, 0.002, 0.002)
    s = load_scenario("case1_spiral", ["measurement.enabled=true", 'measurement.profile="S1"',
                                       "measurement.noise_scale=0.5"]).scenario
    np.testing.assert_allclose(build_sensor(s).noise_std, 0.5 * np.concatenate((eta, nu)))
    assert build_sensor(load_scenario("case1_spiral").scenario) is None  # default off


@pytest.mark.parametrize(("override", "key"), [
    ("measurement.noise_std_eta=[0.01, 0.01, -0.01, 0, 0, 0]", "measurement.noise_std_eta[2]"),
    ("measurement.noise_std_nu=[0, 0, 0, 0, 0, -1e-3]", "measurement.noise_std_nu[5]"),
    ("measurement.noise_scale=-1", "measurement.noise_scale"),
    ('measurement.profile="S9"', "measurement.profile"),
    ("measurement.bias_eta=[0, 0]", "measurement.bias_eta"),
    ("measurement.rate=10", "measurement.rate"),
])
def test_bad_measurement_settings_name_the_key(override, key):
    with pytest.raises(InputError) as e:
        load_scenario("case1_spiral", [override])
    assert [p.key for p in e.value.problems] == [key]


def test_profile_and_explicit_noise_together_is_an_error():
    with pytest.raises(InputError) as e:
        load_scenario("case1_spiral", ['measurement.profile="S1"',
                                       "measurement.noise_std_eta=[0, 0, 0, 0, 0, 0]"])
    assert [p.key for p in e.value.problems] == ["measurement.noise_std_eta"]
