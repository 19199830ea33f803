"""A plant that differs from the controller's model (docs/scenario.md#plant): which matrix
entries each multiplier changes (by hand from Table I), validation, and who gets which
vehicle."""

from __future__ import annotations

import numpy as np
import pytest
from cli_helpers import invoke, no_traceback

from auvctl.controller.base import ConstantInput
from auvctl.errors import InputError
from auvctl.run import build_run, run_scenario
from auvctl.scenario import load_scenario
from auvctl.vehicle import DATA_DIR, added_mass, scale_vehicle

# Table I (docs/vehicle.md), written out here as the independent reference
m, W, B, XB = 197.8, 1940.0, 1999.0, -1.378
IXX, IYY, IZZ = 5.8, 144.0, 114.0
SM, SI, SA, SD, SB = 1.1, 1.2, 1.3, 0.7, 1.02
SCALES = {"mass": SM, "inertia": SI, "added_mass": SA, "damping": SD, "buoyancy": SB}


def test_each_scale_changes_exactly_its_documented_entries(vehicle):
    v = scale_vehicle(vehicle, SCALES)
    M = v.M
    # rigid body: m (and the m S(r_g) couplings) by SM, I_b by SI; added mass by SA
    assert M[0, 0] == pytest.approx(SM * m + SA * 6.0)
    assert M[1, 1] == pytest.approx(SM * m + SA * 230.0)
    assert M[3, 3] == pytest.approx(SI * IXX + SA * 1.31)
    assert M[4, 4] == pytest.approx(SI * IYY + SA * 161.0)
    assert M[5, 5] == pytest.approx(SI * IZZ + SA * 161.0)
    # -m S(r_g) with r_g = (x_g, 0, 0): row Y / column r is m x_g, row Z / column q is
    # -m x_g; M_A adds -Y_rdot and -Z_qdot
    assert M[1, 5] == pytest.approx(SM * m * XB - SA * 28.3)
    assert M[2, 4] == pytest.approx(-SM * m * XB + SA * 28.3)
    assert M[5, 1] == pytest.approx(M[1, 5]) and M[4, 2] == pytest.approx(M[2, 4])
    # damping: every coefficient by SD, the sparsity unchanged
    np.testing.assert_allclose(v.D_coef, SD * vehicle.D_coef, rtol=1e-15)
    # restoring at rest, level: Z = -(W - B), M = x_g W - x_b B (r_g = r_b), mass scales W
    g = v.restoring(np.zeros(6))
    Ws, Bs = SM * W, SB * B
    np.testing.assert_allclose(g, [0, 0, -(Ws - Bs), 0, XB * (Ws - Bs), 0], atol=1e-9)
    # the unscaled vehicle is untouched (and the paper's g at rest is [0, 0, 59, 0, 81.3, 0])
    np.testing.assert_allclose(vehicle.restoring(np.zeros(6)), [0, 0, 59, 0, 81.302, 0],
                               atol=1e-9)


def test_scales_of_one_give_the_vehicle_itself(vehicle):
    assert scale_vehicle(vehicle, dict.fromkeys(SCALES, 1.0)) is vehicle


def test_the_issues_plant_goes_to_the_plant_and_the_model_to_the_controller():
    loaded = load_scenario("case1_spiral", ["plant.scale.added_mass=1.3",
                                            "plant.scale.damping=0.7",
                                            "plant.scale.buoyancy=1.02"])
    run = build_run(loaded)
    plant, model = run.plant.vehicle, run.vehicle
    # only M_A changed in M: by 30 % of itself
    np.testing.assert_allclose(plant.M - model.M, 0.3 * added_mass(model.spec.added_mass),
                               rtol=1e-12, atol=1e-12)
    assert plant.spec.rigid_body.B == pytest.approx(1.02 * B)
    assert model.spec.rigid_body.B == B  # the controller's model is the file's
    assert run.controller is not None


def test_plant_vehicle_file_replaces_the_plants_vehicle_only(tmp_path):
    vehicle_file = tmp_path / "heavy.toml"
    src = (DATA_DIR / "naminow_d.toml").read_text()
    vehicle_file.write_text(src.replace('name = "Naminow-D"', 'name = "Heavy"')
                            .replace("B = 1999.0", "B = 1900.0"))
    calm = ["simulation.duration=0.5", "disturbance.waves.enabled=false",
            "disturbance.current.enabled=false"]
    res = run_scenario(load_scenario("case2_test1", [*calm, f'plant.vehicle="{vehicle_file}"']),
                       controller=ConstantInput())
    assert res.metadata["plant_vehicle"] == "Heavy" and res.metadata["vehicle"] == "Naminow-D"
    # W - B = +40 N instead of -59 N: at rest and level the first step's acceleration is
    # M^-1 (-g) with g = [0, 0, -(W - B), 0, x_g (W - B), 0] (by hand, docs/conventions.md#plant)
    net = W - 1900.0
    g = np.array([0.0, 0.0, -net, 0.0, XB * net, 0.0])
    heavy = build_run(load_scenario("case2_test1", [*calm, f'plant.vehicle="{vehicle_file}"']))
    nominal = build_run(load_scenario("case2_test1", calm))
    accel = np.linalg.solve(nominal.vehicle.M, -g)
    zero = np.zeros(12)

    def derivative(plant):  # the plant's eq. (12) at rest, as it integrates it
        return plant.vehicle.state_derivative(zero, zero[:6], zero[:6], plant.current_ned,
                                              restoring=plant.restoring, damping=plant.damping)

    np.testing.assert_allclose(derivative(heavy.plant)[6:], accel, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(derivative(nominal.plant)[6:], accel * (W - B) / net,
                               rtol=1e-12, atol=1e-12)
    # the controller's model is the scenario's vehicle in both
    assert heavy.vehicle.spec == nominal.vehicle.spec and heavy.vehicle.name == "Naminow-D"
    assert not np.array_equal(res.eta, run_scenario(load_scenario("case2_test1", calm),
                                                    controller=ConstantInput()).eta)


def test_a_scale_that_makes_m_indefinite_names_the_scale():
    # x10 mass: the heave-pitch minor M33 M55 - M35^2 of M turns negative (by hand:
    # (1978 + 230)(144 + 161) - (1978 * 1.378 + 28.3)^2 < 0)
    assert (10 * m + 230) * (IYY + 161) - (10 * m * 1.378 + 28.3) ** 2 < 0
    with pytest.raises(InputError) as e:
        load_scenario("case1_spiral", ["plant.scale.mass=10"])
    (p,) = e.value.problems
    assert p.key == "plant.scale.mass" and "positive definite" in p.message


@pytest.mark.parametrize(("override", "key"), [
    ("plant.scale.damping=0", "plant.scale.damping"),
    ("plant.scale.buoyancy=-1.0", "plant.scale.buoyancy"),
    ("plant.scale.weight=1.0", "plant.scale.weight"),
    ('plant.vehicle="no_such_vehicle.toml"', "plant.vehicle"),
])
def test_bad_plant_settings_name_the_key(override, key):
    with pytest.raises(InputError) as e:
        load_scenario("case1_spiral", [override])
    assert [p.key for p in e.value.problems] == [key]


@pytest.mark.parametrize(("override", "key"), [
    ("measurement.noise_std_eta=[0.01,0.01,-0.01,0,0,0]", "measurement.noise_std_eta[2]"),
    ("plant.scale.damping=0", "plant.scale.damping"),
    ("estimator.type=kalman", "estimator.type"),
])
def test_cli_exits_2_naming_the_key(override, key):
    result = invoke("simulate", "case1_spiral", "--set", override, "-q")
    no_traceback(result)
    assert result.exit_code == 2
    assert key in result.output and "case1_spiral" in result.output


def test_the_compiled_plant_integrates_the_scaled_vehicle_as_the_numpy_model_does(vehicle):
    pytest.importorskip("numba")
    from auvctl.environment import WaveModel, WaveParameters
    from auvctl.simulator import Plant

    scaled = scale_vehicle(vehicle, SCALES)
    vc = np.array([0.2, 0.15, 0.1])

    def plant(v, compiled):
        w = WaveModel(WaveParameters(), 0.01, np.random.default_rng(5))
        return Plant(v, w, vc, compiled=compiled, compile_after=0)

    x = np.array([1.0, -2.0, 3.0, 0.1, -0.2, 0.3, 0.5, 0.1, -0.1, 0.05, 0.02, -0.03])
    tau = np.array([100.0, -50.0, 30.0, 5.0, -10.0, 8.0])
    a, b, c = plant(scaled, True), plant(scaled, False), plant(vehicle, True)
    xa, xb, xc = x, x, x
    for _ in range(5):
        xa, xb, xc = a.advance(xa, tau, 0.1, 10), b.advance(xb, tau, 0.1, 10), \
            c.advance(xc, tau, 0.1, 10)
    np.testing.assert_allclose(xa, xb, rtol=0, atol=1e-12)
    assert np.abs(xa - xc).max() > 1e-3  # the scales do reach the kernel
