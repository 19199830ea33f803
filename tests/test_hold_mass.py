"""The hold's mass matrix (``[controller.hold_mass]``, docs/robustness.md): on the steps of
a constant reference the input matrix is ``B = [0; Ts M_h^-1]`` with a scaled mass matrix,
checked by hand from Table I in the QPs every solver path solves; the moving reference
keeps the paper's ``B``; validation; and the hold it makes stable on a plant whose sway-yaw
mode is lighter than the model's (Monte Carlo draw 35 of docs/robustness.md)."""

from __future__ import annotations

import numpy as np
import pytest
from cli_helpers import invoke, no_traceback

from auvctl.controller.lpv import lpv_model
from auvctl.errors import InputError
from auvctl.run import build_run, run_scenario
from auvctl.scenario import load_scenario, scenario_from_dict

# Table I (docs/vehicle.md), the independent reference: rigid body and the added-mass entries of
# the sway-yaw block
m, XG, IZZ = 197.8, -1.378, 114.0
Y_VDOT, N_RDOT, Y_RDOT = 230.0, 161.0, 28.3
SA = 0.9
HOLD = [f"controller.hold_mass.added_mass={SA}"]
FAST = ["solver.preset=fast"]
# Case 2 Test 1's reference moves until 160 s (25 m + 15 m at 0.25 m/s), then holds
MOVING, HOLDING = 10, 2000


def test_hold_mass_is_table_one_with_the_added_mass_scaled():
    run = build_run(load_scenario("case1_spiral", [*HOLD, *FAST]))
    Mh = run.controller.hold_model.M
    # sway-yaw block by hand: M_RB's m and m x_g, M_A's -Y_vdot, -N_rdot, -Y_rdot
    assert Mh[1, 1] == pytest.approx(m + SA * Y_VDOT)
    assert Mh[5, 5] == pytest.approx(IZZ + SA * N_RDOT)
    assert Mh[1, 5] == pytest.approx(m * XG - SA * Y_RDOT)
    # the model (A(x), the estimator) and the plant keep the file's M
    assert run.vehicle.M[1, 1] == pytest.approx(m + Y_VDOT)
    assert run.plant.vehicle is run.vehicle


def test_multipliers_of_one_are_the_papers_controller():
    run = build_run(load_scenario("case1_spiral", ["controller.hold_mass.mass=1.0"]))
    assert run.controller.hold_model is None


def _first_prediction(overrides: list[str], k: int):
    """One controller step of Case 2 Test 1 at step ``k`` from a moving state: the
    predicted Delta nu(k+1|k), and what A_d Delta nu(k) + Ts M^-1 Delta tau(k|k) gives
    for the vehicle's M and for the hold's."""
    run = build_run(load_scenario("case2_test1", overrides))
    Mh = run.controller.hold_model.M  # Table I's, by hand: the first test
    x_prev = np.array([20.0, 30.0, 0.0, 0.0, 0.0, 0.0, 0.3, 0.05, 0.0, 0.0, 0.0, 0.02])
    x = x_prev + np.concatenate((0.1 * x_prev[6:], [0.01, 0.002, 0.0, 0.0, 0.0, 0.003]))
    tau_prev = np.array([20.0, 5.0, -59.0, 0.0, -81.0, 3.0])
    out = run.controller.step(k, 0.1 * k, x, x_prev, tau_prev)
    dtau = np.asarray(out.tau) - tau_prev
    model = lpv_model(run.vehicle, x, 0.1)
    free = model.Ad @ (x - x_prev)[6:]
    return out.dnu[0], free + 0.1 * run.vehicle.M_inv @ dtau, free + 0.1 * np.linalg.solve(
        Mh, dtau)


@pytest.mark.parametrize("path", [[], ["solver.formulation=condensed"], FAST],
                         ids=["sparse-clarabel", "condensed-clarabel", "fast"])
def test_the_hold_predicts_with_the_hold_mass_and_tracking_with_the_vehicles(path):
    dnu, with_M, with_Mh = _first_prediction([*HOLD, *path], HOLDING)
    np.testing.assert_allclose(dnu, with_Mh, atol=1e-6)
    assert np.abs(dnu - with_M).max() > 1e-4  # and it is not the vehicle's B
    dnu, with_M, with_Mh = _first_prediction([*HOLD, *path], MOVING)
    np.testing.assert_allclose(dnu, with_M, atol=1e-6)
    assert np.abs(dnu - with_Mh).max() > 1e-4


def test_while_the_reference_moves_the_run_is_the_papers_bit_for_bit():
    short = ["simulation.duration=5", *FAST]  # the reference moves for 160 s
    paper = run_scenario(load_scenario("case2_test1", short))
    hold = run_scenario(load_scenario("case2_test1", [*short, *HOLD]))
    np.testing.assert_array_equal(hold.tau, paper.tau)
    np.testing.assert_array_equal(hold.eta, paper.eta)


def test_the_baseline_ignores_the_hold_mass():
    def tau(overrides):
        run = build_run(load_scenario("case2_test1", ["controller.type=baseline",
                                                      *overrides]))
        x = np.array([20.0, 30.0, 0.0, 0.0, 0.0, 0.0, 0.03, 0.0, 0.0, 0.0, 0.0, 0.0])
        return run.controller.step(HOLDING, 200.0, x, x, np.zeros(6)).tau

    np.testing.assert_array_equal(tau(HOLD), tau([]))


def test_a_hold_mass_that_is_not_positive_definite_names_its_key():
    # x0.1 added mass: the sway-yaw minor of M_h, (m + 0.1 Y_vdot)(I_zz + 0.1 N_rdot) -
    # (m x_g - 0.1 Y_rdot)^2, is negative (by hand), so M_h is not positive definite
    assert (m + 0.1 * Y_VDOT) * (IZZ + 0.1 * N_RDOT) - (m * XG - 0.1 * Y_RDOT) ** 2 < 0
    with pytest.raises(InputError) as e:
        load_scenario("case1_spiral", ["controller.hold_mass.added_mass=0.1", *FAST])
    (p,) = e.value.problems
    assert p.key == "controller.hold_mass.added_mass" and "positive definite" in p.message


@pytest.mark.parametrize(("overrides", "key", "words"), [
    (["controller.hold_mass.added_mass=0", *FAST], "controller.hold_mass.added_mass",
     "greater than 0"),
    (["controller.hold_mass.inertia=-1.0", *FAST], "controller.hold_mass.inertia",
     "greater than 0"),
    (["controller.hold_mass.damping=0.9", *FAST], "controller.hold_mass.damping",
     "unknown key"),  # damping is not in B
    (["controller.hold_mass.added_mass=0.1", *FAST], "controller.hold_mass.added_mass",
     "positive definite"),
    ([*HOLD, *FAST, "controller.scheduling=predicted"], "controller.hold_mass.added_mass",
     "frozen"),
])
def test_bad_hold_mass_exits_2_naming_the_key(overrides, key, words):
    args = [a for o in overrides for a in ("--set", o)]
    result = invoke("simulate", "case1_spiral", *args, "-q")
    no_traceback(result)
    assert result.exit_code == 2
    assert key in result.output and "case1_spiral" in result.output and words in result.output


# Monte Carlo draw 35's plant (docs/robustness.md): its sway-yaw mode is 3.8 times lighter
# than the model's; no waves or current, a constant reference, 20 mrad of yaw to start
LIGHT_PLANT_HOLD = {
    "name": "hold_on_a_light_plant",
    "simulation": {"duration": 50.0},
    "initial": {"eta": [0.0, 0.0, 0.0, 0.0, 0.0, 0.02]},
    "reference": {"type": "waypoints", "points": [[0.0, 0.0, 0.0], [0.05, 0.0, 0.0]]},
    "disturbance": {"current": {"enabled": False}, "waves": {"enabled": False}},
    "plant": {"scale": {"added_mass": 0.780715258166, "inertia": 1.07039886791,
                        "damping": 1.04544905796, "buoyancy": 0.987581338416}},
}


@pytest.mark.closed_loop
def test_the_hold_mass_makes_the_hold_stable_on_a_lighter_plant():
    def last_20_s(overrides):
        res = run_scenario(scenario_from_dict(LIGHT_PLANT_HOLD, "hold", [*overrides, *FAST]))
        tail = res.eta[res.time >= res.time[-1] - 20.0]
        return np.abs(tail[:, 5]).mean(), np.abs(tail[:, 1]).max()  # yaw, sway (y)

    # the paper's B: the docked loop is unstable on this plant and settles into the
    # 0.3-Hz sway-yaw orbit of about 10 mrad (docs/robustness.md), twice the 5-mrad docking bound
    psi, y = last_20_s([])
    assert psi > 0.005 and y > 0.001
    # the hold's B with 10 % less added mass: the yaw decays (to rounding) and so does y
    psi, y = last_20_s(HOLD)
    assert psi < 1e-6 and y < 1e-6
