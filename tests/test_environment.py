"""Ocean disturbances: the wave model's statistics, its bias, its randomness, and
the body-frame current."""

from __future__ import annotations

import math

import numpy as np
import pytest

from auvctl.environment import WaveModel, WaveParameters, current_body, wave_transition
from auvctl.kinematics import rotation_zyx

PAPER = WaveParameters()  # xi = 0.2573, omega_e = 0.8, K_w = 1.5, sigma = 0.15, d_max = 100


def _run(wm: WaveModel, steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Advance ``steps`` times; returns z1, z2 and d, each (steps, n_signals)."""
    n = wm.n_signals
    z1, z2, d = np.empty((steps, n)), np.empty((steps, n)), np.empty((steps, n))
    for i in range(steps):
        wm.advance()
        z1[i], z2[i], d[i] = wm.z[0], wm.z[1], wm.d
    return z1, z2, d


def test_stationary_std_formula_by_hand():
    # K_w sigma / sqrt(4 xi omega_e) = 0.225 / sqrt(0.823 36)
    assert PAPER.stationary_std == pytest.approx(0.225 / math.sqrt(4 * 0.2573 * 0.8), rel=1e-12)
    assert PAPER.stationary_std == pytest.approx(0.24796, abs=1e-5)


@pytest.mark.parametrize(("h", "horizon"), [(0.01, 1000.0), (0.1, 4000.0)])
def test_filter_output_std_matches_theory_for_any_step(h, horizon):
    # 6 independent signals over `horizon` s: ~6 * horizon / (2 / (xi omega_e)) = ~1200+
    # correlation times, so the sample std is within ~2 % of the truth; the test allows 10 %
    params = WaveParameters(independent=True)
    wm = WaveModel(params, h, np.random.default_rng(2024))
    assert wm.n_signals == 6
    z1, z2, _ = _run(wm, round(horizon / h))
    burn_in = round(30.0 / h)  # the filter starts at rest; its time constant is ~5 s
    std_z2 = z2[burn_in:].std()
    assert std_z2 == pytest.approx(params.stationary_std, rel=0.10)
    # and the position-like state: var(z1) = var(z2) / omega_e^2 for this filter
    assert z1[burn_in:].std() == pytest.approx(params.stationary_std / params.omega_e, rel=0.10)
    # the signals are not copies of each other (a shared signal has correlation 1; with
    # ~100 correlation times per signal the sample correlation of independent ones is ~0.1)
    corr = np.corrcoef(z2[burn_in:].T)
    assert np.abs(corr[np.triu_indices(6, 1)]).max() < 0.5


def test_exact_discretisation_keeps_the_stationary_covariance():
    # Lyapunov check of the discrete step: P = Phi P Phi^T + L L^T with the continuous
    # stationary covariance P = diag(s^2 / omega_e^2, s^2), for a small and a large step
    s2 = PAPER.stationary_std**2
    P = np.diag([s2 / PAPER.omega_e**2, s2])
    for h in (0.001, 0.01, 0.1, 1.0):
        Phi, L = wave_transition(PAPER, h)
        np.testing.assert_allclose(Phi @ P @ Phi.T + L @ L.T, P, rtol=1e-9, atol=1e-14)


def test_bias_is_clipped_to_d_max():
    d_max = 0.5  # a standard Wiener process leaves [-0.5, 0.5] within seconds
    wm = WaveModel(WaveParameters(d_max=d_max, independent=True), 0.1, np.random.default_rng(3))
    _, _, d = _run(wm, 5000)
    assert np.abs(d).max() <= d_max
    # the clip is hit, at both ends
    assert d.max() == d_max and d.min() == -d_max
    # the force is z2 + d
    np.testing.assert_array_equal(wm.force(), wm.z[1] + wm.d)


def test_bias_is_a_standard_wiener_process():
    # unclipped, the increments over h are N(0, h): their std is sqrt(h)
    h = 0.1
    wm = WaveModel(WaveParameters(d_max=1e9, independent=True), h, np.random.default_rng(4))
    _, _, d = _run(wm, 20000)
    inc = np.diff(d, axis=0)
    assert inc.std() == pytest.approx(math.sqrt(h), rel=0.02)
    assert abs(inc.mean()) < 5 * math.sqrt(h) / math.sqrt(inc.size)


def test_one_shared_signal_by_default():
    wm = WaveModel(PAPER, 0.01, np.random.default_rng(5))
    assert wm.n_signals == 1
    _run(wm, 100)
    f = wm.force()
    assert f.shape == (6,) and np.all(f == f[0]) and f[0] != 0


def test_same_seed_same_forces_bit_for_bit():
    def forces(seed: int, independent: bool) -> np.ndarray:
        wm = WaveModel(WaveParameters(independent=independent), 0.01,
                       np.random.default_rng(seed))
        out = np.empty((500, 6))
        for i in range(500):
            wm.advance()
            out[i] = wm.force()
        return out

    for independent in (False, True):
        a, b, c = forces(11, independent), forces(11, independent), forces(12, independent)
        np.testing.assert_array_equal(a, b)
        assert not np.array_equal(a, c)
        assert np.abs(a - c).max() > 1e-3


def test_disabled_waves_draw_nothing_and_give_zero():
    rng = np.random.default_rng(6)
    before = rng.bit_generator.state
    wm = WaveModel(PAPER, 0.01, rng, enabled=False)
    for _ in range(100):
        wm.advance()
        np.testing.assert_array_equal(wm.force(), np.zeros(6))
    assert rng.bit_generator.state == before
    # the generator is untouched, so what follows is what an unused generator gives
    assert rng.standard_normal() == np.random.default_rng(6).standard_normal()


def test_current_in_the_body_frame():
    vc = np.array([0.2, 0.15, 0.1])
    # heading east: north current is from the port side (-v), east current is ahead (+u)
    eta = np.array([0, 0, 0, 0, 0, math.pi / 2])
    np.testing.assert_allclose(current_body(eta, vc), [0.15, -0.2, 0.1, 0, 0, 0], atol=1e-15)
    # any attitude: the body-frame current has the same speed and maps back to v_c
    eta = np.array([5.0, 1.0, 2.0, 0.3, -0.7, 2.5])
    nc = current_body(eta, vc)
    assert np.linalg.norm(nc[:3]) == pytest.approx(np.linalg.norm(vc), rel=1e-14)
    np.testing.assert_allclose(rotation_zyx(0.3, -0.7, 2.5) @ nc[:3], vc, atol=1e-15)
    assert not nc[3:].any()
