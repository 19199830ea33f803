"""The loop between plant, sensors, estimator and controller: who gets what at
step k, the true state in the record, and the paper's cases unchanged without the new
sections."""

from __future__ import annotations

import sys
import types

import numpy as np
import pytest

from auvctl.controller.base import ConstantInput, ControlStep
from auvctl.errors import InputError
from auvctl.run import build_estimator, build_run, run_scenario
from auvctl.scenario import load_scenario
from auvctl.simulator import simulate

SHORT = ["simulation.duration=3"]  # 30 control steps


class EchoEstimator:
    """Returns the measurement plus a known offset and records its calls."""

    def __init__(self, offset: np.ndarray | float = 0.0):
        self.offset = offset
        self.calls: list[tuple[int, np.ndarray, np.ndarray]] = []

    def update(self, k, z, tau_prev):
        self.calls.append((k, np.array(z), np.array(tau_prev)))
        return z + self.offset


class RampController(ConstantInput):
    """tau(k) = (k + 1) * tau, and a record of what it was given."""

    def __init__(self, tau):
        super().__init__(tau)
        self.seen: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def step(self, k, t, x, x_prev, tau_prev) -> ControlStep:
        self.seen.append((np.array(x), np.array(x_prev), np.array(tau_prev)))
        return ControlStep(tau=(k + 1) * self.tau, desired=np.zeros(6), reachable=np.zeros(6))


def test_estimator_gets_z_k_and_tau_k_minus_1_and_the_controller_the_estimates():
    loaded = load_scenario("case2_test1", ["simulation.duration=1", "measurement.enabled=true",
                                           'measurement.profile="S1"'])
    controller = RampController([10.0, 0, 0, 0, 0, 1.0])
    run = build_run(loaded, controller)
    offset = np.arange(12) * 1e-3
    est = EchoEstimator(offset)
    res = simulate(run.plant, controller, np.zeros(12), 0.1, 10, 10, sensor=run.sensor,
                   estimator=est)
    z = np.hstack((res.measured_eta, res.measured_nu))
    x_hat = np.hstack((res.estimated_eta, res.estimated_nu))
    assert [c[0] for c in est.calls] == list(range(11))
    for k, zk, tau_prev in est.calls:
        np.testing.assert_array_equal(zk, z[k])
        np.testing.assert_array_equal(tau_prev, res.tau[k - 1] if k else np.zeros(6))
    np.testing.assert_allclose(x_hat, z + offset, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(res.x_given, x_hat)  # what a replay feeds the controller
    for k, (x, x_prev, tau_prev) in enumerate(controller.seen):
        np.testing.assert_array_equal(x, x_hat[k])
        np.testing.assert_array_equal(x_prev, x_hat[max(k - 1, 0)])  # x_hat(-1) = x_hat(0)
        np.testing.assert_array_equal(tau_prev, res.tau[k - 1] if k else np.zeros(6))
    # the record's state is the plant's: noise-free, and moved by the ramp of inputs
    assert res.eta[0].tolist() == [0.0] * 6 and res.nu[-1, 0] > 0
    assert np.all(z != res.x)


def test_plant_ignores_the_sensors_with_a_constant_input():
    # same input, same plant: noise on the controller's view changes nothing real
    base = ["simulation.duration=1", "simulation.seed=4"]
    quiet = run_scenario(load_scenario("case2_test1", base), controller=ConstantInput([50.0] * 6))
    noisy = run_scenario(load_scenario("case2_test1", [*base, "measurement.enabled=true",
                                                        'measurement.profile="S1"']),
                         controller=ConstantInput([50.0] * 6))
    np.testing.assert_array_equal(noisy.eta, quiet.eta)
    np.testing.assert_array_equal(noisy.nu, quiet.nu)
    assert not np.allclose(noisy.measured_eta, quiet.eta, rtol=0, atol=1e-4)


def _reference_loop(loaded):
    """The loop without sensors or estimator: the controller is given the plant's x(k) and
    x(k-1) directly (x(-1) = x(0), tau(-1) = 0)."""
    run = build_run(loaded)
    s = run.scenario
    Ts, sub = s.simulation.Ts, s.simulation.substeps
    x = np.concatenate((s.initial.eta, s.initial.nu))
    x_prev, tau_prev = x.copy(), np.zeros(6)
    rows = []
    for k in range(s.simulation.steps + 1):
        wave = run.plant.waves.force()
        out = run.controller.step(k, k * Ts, x, x_prev, tau_prev)
        rows.append((x.copy(), np.array(out.tau), wave, np.array(out.reachable)))
        if k == s.simulation.steps:
            break
        x_next = run.plant.advance(x, np.asarray(out.tau, dtype=float), Ts, sub)
        x_prev, x, tau_prev = x, x_next, np.asarray(out.tau, dtype=float)
    return [np.array(a) for a in zip(*rows, strict=True)]


def test_without_the_new_sections_case2_is_bit_for_bit_the_papers_loop():
    absent = run_scenario(load_scenario("case2_test2", SHORT))
    explicit = run_scenario(load_scenario("case2_test2", [
        *SHORT, "measurement.enabled=false", 'estimator.type="none"',
        "plant.scale.mass=1.0", "plant.scale.inertia=1.0", "plant.scale.added_mass=1.0",
        "plant.scale.damping=1.0", "plant.scale.buoyancy=1.0", 'plant.vehicle="naminow_d"',
    ]))
    x, tau, wave, reach = _reference_loop(load_scenario("case2_test2", SHORT))
    for res in (absent, explicit):
        assert res.complete
        np.testing.assert_array_equal(res.x, x)
        np.testing.assert_array_equal(res.tau, tau)
        np.testing.assert_array_equal(res.tau_wave, wave)
        np.testing.assert_array_equal(res.reachable, reach)
        assert res.measured_eta is None and res.estimated_eta is None
    # and an estimator that returns the measurement changes nothing either
    echo = run_scenario(load_scenario("case2_test2", SHORT))  # fresh controller and plant
    run = build_run(load_scenario("case2_test2", SHORT))
    s = run.scenario
    with_echo = simulate(run.plant, run.controller, np.zeros(12), s.simulation.Ts,
                         s.simulation.steps, s.simulation.substeps, estimator=EchoEstimator())
    np.testing.assert_array_equal(with_echo.tau, echo.tau)
    np.testing.assert_array_equal(with_echo.estimated_eta, echo.eta)


def test_build_estimator_none_and_ekf_gets_the_controllers_vehicle(monkeypatch):
    s = load_scenario("case1_spiral", ["plant.scale.damping=0.7"]).scenario
    run = build_run(load_scenario("case1_spiral", ["plant.scale.damping=0.7"]),
                    ConstantInput())
    assert build_estimator(s, run.vehicle) is None and run.estimator is None
    # the EKF is imported only when asked for; a stand-in module records its arguments
    got = {}

    class FakeEKF:
        @classmethod
        def from_scenario(cls, scenario, vehicle):
            got.update(scenario=scenario, vehicle=vehicle)
            return EchoEstimator()

    fake = types.ModuleType("auvctl.estimator.ekf")
    fake.ExtendedKalmanFilter = FakeEKF
    monkeypatch.setitem(sys.modules, "auvctl.estimator.ekf", fake)
    loaded = load_scenario("case1_spiral", ["plant.scale.damping=0.7", 'estimator.type="ekf"'])
    run = build_run(loaded, ConstantInput())
    assert isinstance(run.estimator, EchoEstimator)
    assert got["vehicle"] is run.vehicle  # the model, not the plant
    assert run.plant.vehicle is not run.vehicle
    np.testing.assert_allclose(run.plant.vehicle.D_coef, 0.7 * run.vehicle.D_coef)


def test_unknown_estimator_type_names_the_key():
    with pytest.raises(InputError) as e:
        load_scenario("case1_spiral", ['estimator.type="kalman"'])
    assert [p.key for p in e.value.problems] == ["estimator.type"]


class NaNAt(ConstantInput):
    """A controller whose input turns NaN at step ``bad``."""

    def __init__(self, bad: int):
        super().__init__()
        self.bad = bad

    def step(self, k, t, x, x_prev, tau_prev) -> ControlStep:
        tau = np.full(6, np.nan) if k == self.bad else np.zeros(6)
        return ControlStep(tau=tau, desired=np.zeros(6), reachable=np.zeros(6))


def test_an_early_stop_keeps_the_measured_and_estimated_rows_with_the_others():
    loaded = load_scenario("case2_test1", ["simulation.duration=1", "measurement.enabled=true",
                                           'measurement.profile="S1"'])
    run = build_run(loaded, NaNAt(3))
    res = simulate(run.plant, run.controller, np.zeros(12), 0.1, 10, 2, sensor=run.sensor,
                   estimator=EchoEstimator())
    assert not res.complete and "non-finite" in res.stop_reason
    assert res.n == 4
    for name in ("measured_eta", "measured_nu", "estimated_eta", "estimated_nu"):
        assert getattr(res, name).shape == (4, 6), name
    assert np.all(np.isfinite(res.measured_eta))


class FailingEstimator(EchoEstimator):
    def update(self, k, z, tau_prev):
        if k == 2:
            raise np.linalg.LinAlgError("singular innovation covariance")
        return super().update(k, z, tau_prev)


def test_an_estimator_that_fails_numerically_ends_the_run_cleanly():
    run = build_run(load_scenario("case2_test1", ["simulation.duration=1"]), ConstantInput())
    res = simulate(run.plant, run.controller, np.zeros(12), 0.1, 10, 2,
                   estimator=FailingEstimator())
    assert not res.complete and res.stop_reason.startswith("estimator failed at t = 0.200 s")
    assert res.n == 2 and res.estimated_eta.shape == (2, 6)
