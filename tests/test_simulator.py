"""The closed-loop simulator (docs/conventions.md): RK4 accuracy and invariants, drift with the
current, the controller's view of time, clean early stops, reproducible runs."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from auvctl.controller.base import ConstantInput, ControlStep, SolveRecord, SolveStatus
from auvctl.environment import WaveModel, WaveParameters
from auvctl.kinematics import rotation_zyx
from auvctl.run import run_scenario
from auvctl.scenario import load_scenario
from auvctl.simulator import Plant, SimulationResult, simulate

VC = np.array([0.2, 0.15, 0.1])  # the paper's current, m/s
NU_SPIN = np.array([0.5, 0.2, -0.1, 0.3, -0.2, 0.25])  # translating and rotating, so C acts

ROW_FIELDS = ("time", "eta", "nu", "tau", "desired", "reachable", "tau_wave", "current_body",
              "step_time", "dnu", "degraded")


def _waves(seed: int = 0, h: float = 0.01, enabled: bool = True, **kw) -> WaveModel:
    return WaveModel(WaveParameters(**kw), h, np.random.default_rng(seed), enabled=enabled)


def _kinetic(vehicle, nu: np.ndarray) -> np.ndarray:
    return 0.5 * np.einsum("ki,ij,kj->k", nu, vehicle.M, nu)


def _earth_velocity(res: SimulationResult) -> np.ndarray:
    return np.array([rotation_zyx(*e[3:]) @ n[:3] for e, n in zip(res.eta, res.nu, strict=True)])


def _assert_rows_consistent(res: SimulationResult) -> None:
    n = res.n
    for name in ROW_FIELDS:
        assert len(getattr(res, name)) == n, name
    for qp, fields in res.solver.items():
        for key, arr in fields.items():
            assert len(arr) == n, f"solver.{qp}.{key}"
    assert np.all(np.isfinite(res.eta)) and np.all(np.isfinite(res.nu))
    assert np.all(np.isfinite(res.time))


# --- the integrator ----------------------------------------------------------------------

def test_rk4_conserves_kinetic_energy_without_damping_and_restoring(vehicle, no_waves):
    # tau = 0, D = 0, g = 0, no current: M nu' = -C(nu) nu with C skew, so 1/2 nu^T M nu is
    # a constant of the motion (while the Coriolis terms trade it between the DoFs)
    plant = Plant(vehicle, no_waves, None, restoring=False, damping=False)
    x0 = np.concatenate((np.zeros(6), NU_SPIN))
    res = simulate(plant, ConstantInput(), x0, Ts=0.1, steps=1000, substeps=10)
    assert res.complete and res.time[-1] == pytest.approx(100.0)
    E = _kinetic(vehicle, res.nu)
    assert np.abs(E / E[0] - 1).max() < 1e-6
    # the test is not trivial: the velocities change a lot
    assert np.ptp(res.nu, axis=0).min() > 0.5


def test_rk4_conserves_kinetic_plus_potential_energy_with_restoring(vehicle, no_waves):
    # with g on, weight W at r_g and buoyancy B at r_b are conservative: in NED (z down)
    # U = -W z_g + B z_b with z_g, z_b the earth-frame depths of r_g and r_b
    rb = vehicle.spec.rigid_body
    plant = Plant(vehicle, no_waves, None, restoring=True, damping=False)
    x0 = np.concatenate(([0, 0, 0, 0.2, -0.3, 1.0], NU_SPIN))
    res = simulate(plant, ConstantInput(), x0, Ts=0.1, steps=200, substeps=10)
    depth = lambda r: np.array([e[2] + (rotation_zyx(*e[3:]) @ r)[2] for e in res.eta])  # noqa: E731
    T = _kinetic(vehicle, res.nu)
    U = -rb.W * depth(rb.r_g) + rb.B * depth(rb.r_b)
    assert np.ptp(T) > 1000.0  # buoyancy does a lot of work over 20 s
    assert np.abs((T + U) - (T[0] + U[0])).max() < 1e-6 * T.max()


def test_rk4_matches_an_adaptive_integrator_at_fourth_order(vehicle, no_waves):
    # one second (10 control steps) of the full plant with current and a constant input,
    # against scipy's DOP853 at tight tolerances; halving the sub-step must cut the error
    # by ~2^4 (the |nu| nu damping is not smooth where a velocity crosses zero, as v does
    # here, which is why the default sub-step's error is ~3e-7 and not smaller)
    plant = Plant(vehicle, no_waves, VC)
    tau = np.array([300.0, -100.0, 50.0, 5.0, -30.0, 40.0])
    x0 = np.concatenate(([1.0, 2.0, 3.0, 0.1, -0.2, 0.5], NU_SPIN))
    errors = []
    for substeps in (10, 20):
        res = simulate(plant, ConstantInput(tau), x0, Ts=0.1, steps=10, substeps=substeps)
        ref = solve_ivp(lambda t, x: vehicle.state_derivative(x, tau, None, VC), (0.0, 1.0),
                        x0, method="DOP853", rtol=1e-12, atol=1e-12, t_eval=res.time)
        errors.append(np.abs(res.x - ref.y.T).max())
    assert errors[0] < 1e-6
    assert errors[1] < errors[0] / 8


# --- drift with the water ------------------------------------------------------------------

def test_vehicle_aligned_with_the_current_drifts_by_the_quadratic_drag_law(vehicle, no_waves):
    # Point the body x-axis along v_c: then J1^T v_c = [|v_c|, 0, 0] and the motion is pure
    # surge, M11 u_r' = X_|u|u |u_r| u_r, with the closed-form solution
    # u_r(t) = u_r(0) / (1 + k |u_r(0)| t),  k = -X_|u|u / (m - X_udot) = 12.7 / 203.8.
    # A sign error in the current or J1 in place of J1^T breaks this. (Pure surge is
    # directionally unstable, the Munk moment: rounding-level sway grows ~e^(0.37 t) and
    # leaves 1e-9 after ~50 s, so the check stops at 40 s.)
    speed = float(np.linalg.norm(VC))
    psi, theta = math.atan2(VC[1], VC[0]), -math.asin(VC[2] / speed)
    np.testing.assert_allclose(rotation_zyx(0, theta, psi).T @ VC, [speed, 0, 0], atol=1e-15)
    plant = Plant(vehicle, no_waves, VC, restoring=False, damping=True)
    x0 = np.array([0, 0, 0, 0, theta, psi, 0, 0, 0, 0, 0, 0], dtype=float)
    res = simulate(plant, ConstantInput(), x0, Ts=0.5, steps=80, substeps=5)
    k = 12.7 / 203.8
    u_exact = speed - speed / (1 + k * speed * res.time)
    np.testing.assert_allclose(res.nu[:, 0], u_exact, rtol=0, atol=1e-10)
    assert np.abs(res.nu[:, 1:]).max() < 1e-8
    # the earth-frame velocity is along v_c and approaches it as 1 / (1 + k |v_c| t)
    v = _earth_velocity(res)
    np.testing.assert_allclose(np.cross(v, VC), 0.0, atol=1e-9)
    err = np.linalg.norm(v - VC, axis=1)
    np.testing.assert_allclose(err, speed / (1 + k * speed * res.time), rtol=1e-8)
    assert np.all(np.diff(err) < 0)


def test_vehicle_at_rest_comes_to_drift_with_the_water(vehicle, no_waves):
    # Level, heading north, at rest in the paper's current: tau = 0, no waves, g off.
    # The Munk moments start a slow rotation (roll has almost no damping, K_|p|p = -0.63),
    # which keeps the drift from being exact (after 2000 s the velocity error is ~8 % of
    # |v_c| and decays slowly), so the bounds are loose; a sign error in the current or
    # J1 in place of J1^T would give a very different velocity.
    plant = Plant(vehicle, no_waves, VC, restoring=False, damping=True)
    res = simulate(plant, ConstantInput(), np.zeros(12), Ts=1.0, steps=2000, substeps=4)
    assert res.complete
    v = _earth_velocity(res)
    err = np.linalg.norm(v - VC, axis=1)
    speed = float(np.linalg.norm(VC))
    assert err[0] == pytest.approx(speed)
    assert err[-1] < 0.15 * speed
    half = res.n // 2
    mean_velocity = (res.eta[-1, :3] - res.eta[half, :3]) / (res.time[-1] - res.time[half])
    assert np.linalg.norm(mean_velocity - VC) < 0.15 * speed


# --- what the controller sees (docs/conventions.md#time) ----------------------------------------

class Recorder:
    """A controller that records what it is given and returns a different input each step."""

    qp_names = ("qp",)
    horizon = 3

    def __init__(self, bad_at: int | None = None, bad_value: float = math.nan):
        self.calls: list[tuple[int, float, np.ndarray, np.ndarray, np.ndarray]] = []
        self.taus: list[np.ndarray] = []
        self.bad_at, self.bad_value = bad_at, bad_value

    def step(self, k, t, x, x_prev, tau_prev) -> ControlStep:
        self.calls.append((k, t, x.copy(), x_prev.copy(), tau_prev.copy()))
        tau = np.array([80 * math.sin(k), 20.0 + k, -5.0 * k, 1.0, -2.0 * math.cos(k), 3.0])
        if k == self.bad_at:
            tau[2] = self.bad_value
        self.taus.append(tau.copy())
        rec = SolveRecord(status=SolveStatus.OPTIMAL, time=1e-3, iterations=k, objective=0.5 * k)
        return ControlStep(tau=tau, desired=np.full(6, float(k)), reachable=np.full(6, -1.0 * k),
                           solves={"qp": rec}, dnu=np.full((3, 6), float(k)),
                           degraded=(k % 3 == 0))


def test_controller_gets_x_k_x_k_minus_1_and_tau_k_minus_1(vehicle):
    Ts, substeps, steps = 0.1, 10, 30
    x0 = np.concatenate(([1.0, -2.0, 0.5, 0.05, -0.1, 0.3], [0.2, 0.0, 0.1, 0.0, 0.02, -0.01]))
    ctrl = Recorder()
    plant = Plant(vehicle, _waves(seed=7, h=Ts / substeps), VC)
    res = simulate(plant, ctrl, x0, Ts, steps, substeps)
    assert res.complete and res.stop_reason == "" and res.n == steps + 1
    assert len(ctrl.calls) == steps + 1  # the last row's input is computed, not applied
    _assert_rows_consistent(res)

    # initial history: x(-1) = x(0), tau(-1) = 0
    k0, t0, x, x_prev, tau_prev = ctrl.calls[0]
    assert (k0, t0) == (0, 0.0)
    np.testing.assert_array_equal(x, x0)
    np.testing.assert_array_equal(x_prev, x0)
    np.testing.assert_array_equal(tau_prev, np.zeros(6))

    # a second, identical plant replays the run: x(k+1) = advance(x(k), tau(k)) bit for bit,
    # which also checks that the waves advance only inside the plant, at the sub-step
    replay = Plant(vehicle, _waves(seed=7, h=Ts / substeps), VC)
    for k, (kk, t, x, x_prev, tau_prev) in enumerate(ctrl.calls):
        assert kk == k and t == k * Ts and res.time[k] == k * Ts
        np.testing.assert_array_equal(x, np.concatenate((res.eta[k], res.nu[k])))
        if k > 0:
            np.testing.assert_array_equal(x_prev, ctrl.calls[k - 1][2])
            np.testing.assert_array_equal(tau_prev, ctrl.taus[k - 1])
        np.testing.assert_array_equal(res.tau[k], ctrl.taus[k])
        np.testing.assert_array_equal(res.tau_wave[k], replay.waves.force())
        np.testing.assert_allclose(
            res.current_body[k], [*(rotation_zyx(*x[3:6]).T @ VC), 0, 0, 0], atol=1e-15
        )
        if k < steps:
            x_next = replay.advance(x, ctrl.taus[k], Ts, substeps)
            np.testing.assert_array_equal(x_next, ctrl.calls[k + 1][2])
    assert np.any(res.tau_wave != 0)  # the waves were on

    # the waves advance once per sub-step: row k's wave force is that of a lone wave model
    # (same seed) advanced k * substeps times
    lone = _waves(seed=7, h=Ts / substeps)
    for k in range(steps + 1):
        np.testing.assert_array_equal(res.tau_wave[k], lone.force())
        for _ in range(substeps):
            lone.advance()

    # the per-step diagnostics land in row k
    ks = np.arange(steps + 1)
    np.testing.assert_array_equal(res.desired, np.repeat(ks[:, None], 6, axis=1))
    np.testing.assert_array_equal(res.reachable, -np.repeat(ks[:, None], 6, axis=1))
    np.testing.assert_array_equal(res.solver["qp"]["iterations"], ks)
    np.testing.assert_array_equal(res.solver["qp"]["objective"], 0.5 * ks)
    np.testing.assert_array_equal(res.solver["qp"]["status"], int(SolveStatus.OPTIMAL))
    np.testing.assert_array_equal(res.dnu[:, 0, 0], ks)
    np.testing.assert_array_equal(res.degraded, ks % 3 == 0)


def test_zero_order_hold_between_steps(vehicle, no_waves):
    # tau(k) held on [t_k, t_k+1): one control step with 10 sub-steps equals ten control
    # steps of Ts/10 with the same input
    plant = Plant(vehicle, no_waves, VC)
    tau = np.array([200.0, 50.0, -80.0, 2.0, 10.0, -15.0])
    x0 = np.concatenate((np.zeros(6), NU_SPIN))
    coarse = simulate(plant, ConstantInput(tau), x0, Ts=1.0, steps=1, substeps=10)
    fine = simulate(plant, ConstantInput(tau), x0, Ts=0.1, steps=10, substeps=1)
    np.testing.assert_allclose(coarse.x[-1], fine.x[-1], rtol=0, atol=1e-12)


# --- clean early stops ---------------------------------------------------------------------

@pytest.mark.parametrize("bad", [math.inf, math.nan])
def test_non_finite_input_stops_the_run_cleanly(vehicle, bad):
    Ts, bad_at = 0.1, 5
    ctrl = Recorder(bad_at=bad_at, bad_value=bad)
    plant = Plant(vehicle, _waves(seed=1, h=0.01), VC)
    res = simulate(plant, ctrl, np.zeros(12), Ts, steps=50, substeps=10)
    assert res.complete is False
    assert "non-finite" in res.stop_reason and f"t = {(bad_at + 1) * Ts:.3f} s" in res.stop_reason
    # rows 0..5: the state at t_5 was fine, the input computed from it was not
    assert res.n == bad_at + 1
    _assert_rows_consistent(res)
    assert not np.isfinite(res.tau[-1]).all() and np.isfinite(res.tau[:-1]).all()
    assert res.dnu.shape == (bad_at + 1, 3, 6)


def test_non_finite_on_the_first_step(vehicle, no_waves):
    res = simulate(Plant(vehicle, no_waves), ConstantInput([math.inf, 0, 0, 0, 0, 0]),
                   np.zeros(12), Ts=0.1, steps=10)
    assert not res.complete and res.n == 1 and "non-finite" in res.stop_reason
    _assert_rows_consistent(res)


def test_pitch_reaching_pi_over_2_stops_the_run_cleanly(vehicle, no_waves):
    # a constant 2000 N m pitch moment, no waves, no current: the motion stays in the
    # vertical plane (phi = psi = 0, theta' = q), q settles near sqrt(1919 / 4127) ~ 0.7
    # rad/s, and theta passes pi/2 after ~2.3 s
    Ts = 0.1
    plant = Plant(vehicle, no_waves, None)
    res = simulate(plant, ConstantInput([0, 0, 0, 0, 2000.0, 0]), np.zeros(12), Ts, steps=300)
    assert res.complete is False
    assert "theta" in res.stop_reason and "pi/2" in res.stop_reason
    assert f"t = {res.n * Ts:.3f} s" in res.stop_reason
    assert 1.5 < res.n * Ts < 4.0
    _assert_rows_consistent(res)
    theta = res.eta[:, 4]
    assert np.all(np.abs(theta) < math.pi / 2)
    assert theta[-1] > math.pi / 2 - 0.1  # one step (~0.07 rad) short of the singularity
    assert np.all(np.diff(theta) > 0)
    np.testing.assert_array_equal(res.eta[:, [3, 5]], 0.0)


# --- reproducibility -----------------------------------------------------------------------

def test_same_scenario_and_seed_give_a_bit_identical_run():
    def run(seed: int) -> SimulationResult:
        loaded = load_scenario("case2_test1", ["simulation.duration=3", f"simulation.seed={seed}"])
        return run_scenario(loaded, controller=ConstantInput([100.0, 50, -20, 0, 5, -5]))

    a, b, c = run(3), run(3), run(4)
    for name in ("eta", "nu", "tau_wave", "current_body"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(a.tau_wave, c.tau_wave)
    assert not np.array_equal(a.eta, c.eta)
    assert a.metadata["seed"] == 3 and c.metadata["seed"] == 4
