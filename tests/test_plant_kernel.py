"""The compiled plant (`auvctl.plant_kernel`) against its numpy path (`Plant.advance` with
``compiled=False``, the same `auvctl.dynamics.rk4_interval` in CPython) and against a plain
numpy RK4 written here with the matrices of `Vehicle`, and the batched wave forces against
`WaveModel.force`/`advance` step by step."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
from cli_helpers import fresh_python

from auvctl import plant_kernel
from auvctl.environment import WaveModel, WaveParameters
from auvctl.plant_kernel import interval_kernel
from auvctl.simulator import COMPILE_AFTER, Plant

pytest.importorskip("numba")


def numpy_rk4_advance(plant, x, tau, Ts, substeps):
    """A plain numpy RK4 of eq. (12), written with the 6x6 matrices of Appendix A
    (``J(eta)``, ``C(nu_r)``, ``D(nu_r)``, ``g(eta)``, ``M^-1``): a second writing of the
    model. Same sub-steps, held input and wave forces as `Plant.advance` (it advances
    ``plant.waves``)."""
    from auvctl.environment import current_body
    from auvctl.kinematics import kinematics_matrix

    veh, vc = plant.vehicle, plant.current_ned

    def f(x, tw):
        eta, nu = x[:6], x[6:]
        nu_r = nu - current_body(eta, vc) if vc is not None else nu
        rhs = tau + tw - veh.coriolis(nu_r) @ nu_r
        if plant.damping:
            rhs = rhs - veh.damping(nu_r) @ nu_r
        if plant.restoring:
            rhs = rhs - veh.restoring(eta)
        return np.concatenate((kinematics_matrix(eta) @ nu, veh.M_inv @ rhs))

    h = Ts / substeps
    for _ in range(substeps):
        tw = plant.waves.force()
        k1 = f(x, tw)
        k2 = f(x + 0.5 * h * k1, tw)
        k3 = f(x + 0.5 * h * k2, tw)
        k4 = f(x + h * k3, tw)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        plant.waves.advance()
    return x


def _plant(vehicle, compiled, seed, waves, independent, current, restoring, damping):
    w = WaveModel(WaveParameters(independent=independent), 0.01, np.random.default_rng(seed),
                  enabled=waves)
    return Plant(vehicle, w, current, restoring, damping, compiled=compiled, compile_after=0)


def test_the_kernel_is_compiled_here():
    assert interval_kernel() is not None


@pytest.mark.parametrize("waves", [False, True])
@pytest.mark.parametrize("independent", [False, True])
@pytest.mark.parametrize("switches", [(True, True), (False, True), (True, False),
                                      (False, False)])
def test_kernel_matches_the_numpy_model_across_states_inputs_and_switches(
        vehicle, waves, independent, switches):
    restoring, damping = switches
    rng = np.random.default_rng(hash((waves, independent, switches)) % 2**32)
    worst = 0.0
    for trial in range(12):
        current = None if trial % 2 else rng.normal(0.0, 0.3, 3)
        a = _plant(vehicle, True, trial, waves, independent, current, restoring, damping)
        b = _plant(vehicle, False, trial, waves, independent, current, restoring, damping)
        x = np.concatenate((rng.normal(0, 5, 3), rng.normal(0, 0.6, 3), rng.normal(0, 1, 6)))
        tau = rng.normal(0.0, 100.0, 6)
        for _ in range(4):
            xa, xb = a.advance(x, tau, 0.1, 10), b.advance(x, tau, 0.1, 10)
            scale = max(1.0, float(np.abs(xb).max()))
            worst = max(worst, float(np.abs(xa - xb).max()) / scale)
            # the wave states stay in step too (the force logged at t_k comes from them)
            np.testing.assert_array_equal(a.waves.z, b.waves.z)
            np.testing.assert_array_equal(a.waves.d, b.waves.d)
            x = xb
        assert np.all(np.isfinite(x))
    assert worst <= 1e-12
    # in fact the same arithmetic in the same order: the same bits
    assert worst == 0.0


def test_the_numpy_path_is_eq_12_written_with_matrices(vehicle):
    # the reference itself against a second writing with the Appendix A matrices, waves
    # and current on and off
    rng = np.random.default_rng(4)
    for trial in range(8):
        current = rng.normal(0, 0.3, 3) if trial % 2 else None
        restoring, damping, waves = bool(trial % 3), bool(trial % 4), trial < 4
        p = _plant(vehicle, False, trial, waves, False, current, restoring, damping)
        q = _plant(vehicle, False, trial, waves, False, current, restoring, damping)
        x = np.concatenate((rng.normal(0, 5, 3), rng.normal(0, 0.6, 3), rng.normal(0, 1, 6)))
        tau = rng.normal(0.0, 100.0, 6)
        got = p.advance(x, tau, 0.1, 10)
        ref = numpy_rk4_advance(q, x, tau, 0.1, 10)
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * max(1, np.abs(ref).max()))


@pytest.mark.parametrize("independent", [False, True])
def test_batched_wave_forces_are_the_step_by_step_ones_bit_for_bit(independent):
    # small d_max so that the clipping branch is taken as well
    for d_max in (100.0, 0.05):
        p = WaveParameters(independent=independent, d_max=d_max)
        a = WaveModel(p, 0.01, np.random.default_rng(11))
        b = WaveModel(p, 0.01, np.random.default_rng(11))
        for _ in range(30):
            fa = a.forces(10)
            fb = []
            for _ in range(10):
                fb.append(b.force())
                b.advance()
            np.testing.assert_array_equal(fa, np.array(fb))
        assert np.abs(b.d).max() <= d_max
        # the generators were used identically: the next numbers agree
        assert a.rng.standard_normal() == b.rng.standard_normal()


def test_the_environment_variable_selects_the_numpy_plant(vehicle, monkeypatch):
    monkeypatch.setenv("AUVCTL_PLANT", "numpy")
    assert interval_kernel() is None
    p = _plant(vehicle, True, 0, True, False, None, True, True)
    q = _plant(vehicle, False, 0, True, False, None, True, True)
    x = np.zeros(12)
    np.testing.assert_array_equal(p.advance(x, np.ones(6), 0.1, 10),
                                  q.advance(x, np.ones(6), 0.1, 10))


def test_a_case1_run_is_bit_for_bit_the_numpy_plants(tmp_path):
    # two real processes of the paper's Case 1 (shortened, but past the switch to the
    # compiled plant after COMPILE_AFTER intervals), compiled and numpy plant: the logged
    # states and inputs are the same bits
    from auvctl.log import read_log

    logs = {}
    for mode in ("numba", "numpy"):
        out = tmp_path / f"{mode}.h5"
        env = dict(os.environ, AUVCTL_PLANT=mode)
        subprocess.run([sys.executable, "-m", "auvctl", "simulate", "case1_spiral", "--quiet",
                        "--set", f"simulation.duration={(COMPILE_AFTER + 150) / 10}",
                        "-o", str(out)],
                       check=True, env=env, capture_output=True)
        res = read_log(out)
        logs[mode] = {k: getattr(res, k) for k in ("eta", "nu", "tau", "tau_wave", "dnu")}
    for k in logs["numpy"]:
        np.testing.assert_array_equal(logs["numba"][k], logs["numpy"][k], err_msg=k)


def test_no_writable_cache_folder_falls_back_to_an_in_memory_compile(tmp_path):
    # numba raises RuntimeError at decoration when it finds no cache folder it can write;
    # the kernel is then compiled without a cache, and the plant still runs
    code = (
        "import numba, numpy as np\n"
        "orig = numba.njit\n"
        "def njit(*a, cache=False, **k):\n"
        "    if cache: raise RuntimeError('cannot cache function: no locator available')\n"
        "    return orig(*a, **k)\n"
        "numba.njit = njit\n"
        "from auvctl.plant_kernel import interval_kernel\n"
        "k = interval_kernel()\n"
        "assert k is not None\n"
        "from auvctl.vehicle import load_vehicle\n"
        "from auvctl.environment import WaveModel, WaveParameters\n"
        "from auvctl.simulator import Plant\n"
        "w = WaveModel(WaveParameters(), 0.01, np.random.default_rng(0))\n"
        "p = Plant(load_vehicle(), w, compile_after=0)\n"
        "print(p.advance(np.zeros(12), np.ones(6), 0.1, 10)[6])\n"
    )
    assert np.isfinite(float(fresh_python(code).strip()))


def test_a_short_run_never_imports_numba(tmp_path):
    # below COMPILE_AFTER intervals the plant stays on the numpy path (the same numbers), so
    # a short run pays neither numba's import nor the kernel's load or compile
    code = (
        "import sys\n"
        "from auvctl.run import run_scenario\n"
        "from auvctl.scenario import load_scenario\n"
        f"res = run_scenario(load_scenario('case1_spiral', ['simulation.duration="
        f"{(COMPILE_AFTER - 1) / 10}']))\n"
        "assert res.complete\n"
        "print('numba' in sys.modules)\n"
    )
    assert fresh_python(code).strip() == "False"


def test_the_plant_switches_to_the_kernel_after_compile_after_intervals(vehicle, monkeypatch):
    used = []  # per interval: was the compiled kernel passed in
    advance = plant_kernel.advance

    def recording(kernel, *args):
        used.append(kernel is not None)
        return advance(kernel, *args)

    monkeypatch.setattr(plant_kernel, "advance", recording)
    p = _plant(vehicle, True, 0, True, False, None, True, True)
    p.compile_after = 3
    q = _plant(vehicle, False, 0, True, False, None, True, True)
    x = y = np.zeros(12)
    for _ in range(6):
        x, y = p.advance(x, np.ones(6), 0.1, 10), q.advance(y, np.ones(6), 0.1, 10)
        np.testing.assert_array_equal(x, y)
    # p and q alternate: p on numpy for 3 intervals, then compiled; q on numpy throughout
    assert used[0::2] == [False] * 3 + [True] * 3 and not any(used[1::2])
