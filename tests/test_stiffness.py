"""The plant's RK4 sub-steps chosen from its stiffness (`auvctl.stiffness`,
`auvctl.run.plant_substeps`): a hand-checked rate and bound, the two Monte Carlo draws of
the robustness study whose plant diverged in its first interval, and the nominal plant unchanged."""

from __future__ import annotations

import math

import h5py
import numpy as np
import pytest

from auvctl.log import read_log, write_log
from auvctl.run import MAX_SUBSTEPS, build_run, run_scenario, scenario_substeps
from auvctl.scenario import load_scenario
from auvctl.stiffness import (
    RK4_RADIUS,
    SAFETY,
    jacobian,
    stable_substeps,
    stiffest_rate,
    velocity_envelope,
)
from auvctl.validation import validate
from auvctl.vehicle import Vehicle, VehicleFile, load_vehicle, scale_vehicle

#: the draws of the robustness study whose plant diverged at t = 0.1 s even at 20 sub-steps:
#: added mass x0.82-0.86 with inertia x0.73-0.83, M nearly singular (wave seed, scales)
DIVERGED = {
    998964815: {"added_mass": 0.864143141642, "damping": 0.763998524065,
                "inertia": 0.731987782373, "buoyancy": 0.997845290966},
    597715157: {"added_mass": 0.822229224314, "damping": 1.22393835001,
                "inertia": 0.83090086663, "buoyancy": 0.980004317451},
}


def _overrides(seed: int, scales: dict[str, float]) -> list[str]:
    return ["solver.preset=fast", f"simulation.seed={seed}",
            *(f"plant.scale.{k}={v!r}" for k, v in scales.items())]


def _rk4_factor(z: complex) -> float:
    return abs(1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24)


def test_the_rk4_radius_is_inside_the_stability_region_and_just_so():
    for angle in np.linspace(math.pi / 2, math.pi, 181):
        assert _rk4_factor(RK4_RADIUS * 0.999 * np.exp(1j * angle)) < 1.0
    # at 123 deg the region's edge is there: a little further out is unstable
    assert _rk4_factor(RK4_RADIUS * 1.002 * np.exp(1j * math.radians(122.7))) > 1.0


def _decoupled(vehicle):
    """The Naminow-D with CG = CB = origin, neutral buoyancy and no cross terms: a diagonal
    M and D, and no restoring force."""
    data = vehicle.spec.model_dump()
    rb = data["rigid_body"]
    rb["r_g"], rb["r_b"], rb["B"] = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], rb["W"]
    for key in ("Y_rdot", "Z_qdot", "M_wdot", "N_vdot"):
        data["added_mass"][key] = 0.0
    for key in ("Y_rr", "Z_qq", "M_ww", "N_vv"):
        data["damping"][key] = 0.0
    return Vehicle.from_spec(validate(VehicleFile, data, "decoupled"))


def test_a_known_heave_rate_and_its_substeps_by_hand(vehicle):
    # decoupled vehicle at nu = (0, 0, w, 0, 0, 0): the heave column of the velocity
    # Jacobian is the damping's alone (the Coriolis terms there carry u, v, p, q, all 0),
    # and no restoring couples eta back, so lambda = 2 Z_ww |w| / (m - Z_wdot) exactly
    v = _decoupled(vehicle)
    w = 0.8
    x = np.zeros(12)
    x[8] = w
    J = jacobian(v, x)
    m33 = v.M[2, 2]
    lam = 2 * -574.0 * w / (197.8 + 230.0)
    assert m33 == pytest.approx(427.8)
    assert J[8, 8] == pytest.approx(lam, rel=1e-9)
    assert np.any(np.isclose(np.linalg.eigvals(J), lam, rtol=1e-9))
    # |lambda| = 2.147 1/s: Ts = 2 s needs ceil(2 * 2.147 * SAFETY / RK4_RADIUS) = 4 steps
    rate = abs(lam)
    n = stable_substeps(rate, 2.0)
    assert n == math.ceil(2.0 * rate * SAFETY / RK4_RADIUS) == 4
    assert abs(lam) * 2.0 / n <= RK4_RADIUS / SAFETY
    # and RK4 on x' = lambda x decays at that step, while a count SAFETY times smaller
    # (rounded down) leaves the real-axis limit 2.785 behind and grows
    assert _rk4_factor(lam * 2.0 / n) < 1.0
    assert _rk4_factor(lam * 2.0 / (n // 2)) < 1.0 < _rk4_factor(lam * 2.0 / 1)


def test_the_envelope_is_each_dofs_terminal_speed(vehicle):
    F = np.array([600.0, 600.0, 600.0, 300.0, 300.0, 300.0])
    env = velocity_envelope(vehicle, F)
    np.testing.assert_allclose(env, np.sqrt(F / [12.7, 574.0, 574.0, 0.63, 4127.0, 4127.0]))


def test_the_nominal_plant_keeps_its_configured_substeps_bit_for_bit(tmp_path):
    # the model's own plant: the configured count, even a coarse one (the scenario's
    # author chose it), and the log says so
    for n in (10, 1):
        loaded = load_scenario("case2_test1", [f"simulation.substeps={n}"])
        assert scenario_substeps(loaded) == n
    # the shipped vehicle is not stiff: a [plant] of it would need 5 at Ts = 0.1 s
    model = load_vehicle()
    loaded = load_scenario("case1_spiral")
    from auvctl.run import force_bound

    rate = stiffest_rate(model, force_bound(loaded.scenario, model))
    assert 40.0 < rate < 70.0 and stable_substeps(rate, 0.1) == 5
    # a mild [plant] draw keeps the configured 10 (raised only when stability needs it)
    mild = load_scenario("case1_spiral", ["plant.scale.damping=0.9",
                                          "plant.scale.added_mass=1.1"])
    assert scenario_substeps(mild) == 10
    res = run_scenario(load_scenario("case2_test1", ["simulation.duration=1"]))
    assert res.metadata["substeps"] == 10
    path = write_log(res, tmp_path / "nominal.h5")
    with h5py.File(path) as f:
        assert int(f.attrs["substeps"]) == 10
    assert read_log(path).metadata["substeps"] == 10


@pytest.mark.parametrize("seed", list(DIVERGED))
def test_the_plant_of_the_draws_that_diverged_gets_enough_substeps(seed):
    scales = DIVERGED[seed]
    loaded = load_scenario("case1_spiral", _overrides(seed, scales))
    model = load_vehicle()
    plant = scale_vehicle(model, scales)
    # nearly singular M: its smallest eigenvalue is 0.06-0.6 (the model's is 7.1)
    assert np.linalg.eigvalsh(plant.M).min() < 0.6
    n = scenario_substeps(loaded)
    assert 300 <= n <= MAX_SUBSTEPS  # far above the 20 the study ran them at
    assert n == stable_substeps(stiffest_rate(plant, _bound(loaded, plant)), 0.1)


def _bound(loaded, plant):
    from auvctl.run import force_bound

    return force_bound(loaded.scenario, plant)


@pytest.mark.closed_loop
@pytest.mark.parametrize("seed", list(DIVERGED))
def test_the_draws_that_diverged_integrate_finitely_for_seconds(seed, tmp_path):
    loaded = load_scenario("case1_spiral", [*_overrides(seed, DIVERGED[seed]),
                                            "simulation.duration=3"])
    run = build_run(loaded)
    res = run_scenario(loaded, run=run)
    assert res.complete, res.stop_reason
    assert np.all(np.isfinite(res.nu)) and np.all(np.abs(res.nu) < 10.0)
    assert res.metadata["substeps"] == run.substeps > 20
    path = write_log(res, tmp_path / "draw.h5")
    assert read_log(path).metadata["substeps"] == run.substeps


def test_a_plant_too_stiff_to_simulate_is_refused_naming_the_plant():
    # inertia and added mass scaled to just above the boundary of physical plants
    lo, hi = 0.70, 1.30  # M indefinite at (0.75, 0.7), definite at (0.75, 1.3)
    model = load_vehicle()
    for _ in range(40):
        mid = (lo + hi) / 2
        try:
            scale_vehicle(model, {"added_mass": 0.75, "inertia": mid})
            hi = mid
        except Exception:
            lo = mid
    loaded = load_scenario("case1_spiral", ["plant.scale.added_mass=0.75",
                                            f"plant.scale.inertia={hi!r}"])
    from auvctl.errors import InputError

    with pytest.raises(InputError, match=r"plant: the plant is too stiff .* more than"):
        scenario_substeps(loaded)
