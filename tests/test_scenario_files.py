"""Scenario files (docs/scenario.md): the shipped scenarios, strict keys, round trips, overrides."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from auvctl.controller.settings import weight_matrix
from auvctl.errors import InputError
from auvctl.scenario import (
    load_scenario,
    scenario_dir,
    scenario_from_text,
    shipped_scenarios,
)

#: the scenarios the package ships, written out (the tests below run on what it finds)
SHIPPED = ("bluerov2_spiral", "bluerov2_station", "bluerov2_thruster_fault", "case1_baseline",
           "case1_obstacles", "case1_preview", "case1_sensors", "case1_spiral", "case2_moving",
           "case2_test1", "case2_test2")


def _write(tmp_path: Path, data: dict) -> Path:
    p = tmp_path / "scenario.toml"
    p.write_text(tomli_w.dumps(data))
    return p


def _data(name: str) -> dict:
    return tomllib.loads((scenario_dir() / f"{name}.toml").read_text())


def _one_problem(err: InputError, key: str) -> None:
    assert len(err.problems) == 1, str(err)
    assert err.problems[0].key == key, str(err)
    assert key in str(err)


def test_the_shipped_scenarios_ship():
    assert shipped_scenarios() == sorted(SHIPPED)


@pytest.mark.parametrize("name", shipped_scenarios())
def test_shipped_scenario_loads_by_name_and_by_path(name):
    by_name = load_scenario(name)
    by_path = load_scenario(scenario_dir() / f"{name}.toml")
    by_str = load_scenario(str(scenario_dir() / f"{name}.toml"))
    assert by_name.scenario == by_path.scenario == by_str.scenario
    assert by_name.scenario.name == name
    assert by_name.warnings == []


def test_case1_is_the_paper_case():
    s = load_scenario("case1_spiral").scenario
    assert (s.simulation.duration, s.simulation.Ts) == (500.0, 0.1)
    assert s.initial.eta == [2, 8, 0, 0, 0, 0] and s.initial.nu == [0] * 6
    r = s.reference
    assert (r.type, r.radius, r.omega, r.climb_rate, r.t_end) == ("spiral", 10, 0.03, -0.5, 350)
    assert r.attitude == pytest.approx([0, 0, math.pi / 6])
    assert r.docking.pose == pytest.approx([-9, -12, -175, 0, 0, math.pi / 6])
    assert r.docking.speed == 0.15
    assert s.controller.type == "velocity"
    assert s.disturbance.current.enabled and s.disturbance.waves.enabled
    assert s.disturbance.current.velocity_ned == [0.2, 0.15, 0.1]
    assert load_scenario("case1_baseline").scenario.controller.type == "baseline"


def test_case2_tests_are_the_spec_cases():
    t1, t2 = load_scenario("case2_test1").scenario, load_scenario("case2_test2").scenario
    for s in (t1, t2):
        assert s.simulation.duration == 300.0 and s.initial.eta == [0] * 6
        assert s.reference.points == [[0, 0, 0], [20, 15, 0], [20, 30, 0]]
        assert s.reference.speed == 0.25 and s.reference.attitude == [0, 0, 0]
    assert t1.workspace is None
    lo, hi = t2.workspace.bounds()
    np.testing.assert_array_equal(lo[:2], [-16, -25])
    np.testing.assert_array_equal(hi[:2], [16, 25])
    assert np.isinf(lo[2]) and np.isinf(hi[2])


@pytest.mark.parametrize(
    ("where", "key"),
    [
        ((), "bogus"),
        (("controller",), "controller.Qx"),
        (("disturbance", "waves"), "disturbance.waves.amplitude"),
        (("reference",), "reference.colour"),
        (("reference", "docking"), "reference.docking.angle"),
    ],
)
def test_unknown_keys_are_rejected_with_their_dotted_key(tmp_path, where, key):
    data = _data("case1_spiral")
    node = data
    for part in where:
        node = node[part]
    node[key.rsplit(".", 1)[-1]] = 1
    path = _write(tmp_path, data)
    with pytest.raises(InputError) as info:
        load_scenario(path)
    _one_problem(info.value, key)
    assert info.value.problems[0].message == "unknown key"
    assert str(path) in str(info.value)


def test_every_problem_is_reported_at_once(tmp_path):
    data = _data("case2_test1")
    data["controller"]["N"] = 1
    data["simulation"]["Ts"] = -0.1
    data["disturbance"]["waves"]["enabled"] = "sometimes"
    with pytest.raises(InputError) as info:
        load_scenario(_write(tmp_path, data))
    keys = [p.key for p in info.value.problems]
    assert sorted(keys) == ["controller.N", "disturbance.waves.enabled", "simulation.Ts"]


def test_missing_scenario_names_the_shipped_ones(tmp_path):
    with pytest.raises(InputError) as info:
        load_scenario("no_such_case")
    assert "case1_spiral" in str(info.value)
    with pytest.raises(InputError):
        load_scenario(tmp_path / "missing.toml")


@pytest.mark.parametrize("name", shipped_scenarios())
def test_to_toml_round_trips_to_an_equal_scenario(tmp_path, name):
    s = load_scenario(name).scenario
    text = s.to_toml()
    assert scenario_from_text(text).scenario == s
    # and through a file, with every default written out
    p = tmp_path / "resolved.toml"
    p.write_text(text)
    again = load_scenario(p).scenario
    assert again == s and again.to_toml() == text
    assert tomllib.loads(text)["simulation"]["substeps"] == s.simulation.substeps


def test_round_trip_keeps_overrides():
    s = load_scenario("case2_test2", ["controller.R=0.5", "workspace.x=[-3.0, 16.0]"]).scenario
    assert scenario_from_text(s.to_toml()).scenario == s


def test_overrides_apply():
    base = load_scenario("case1_spiral").scenario
    loaded = load_scenario("case1_spiral", ["controller.R=0.5", "disturbance.waves.enabled=false",
                                            "controller.type=baseline"])
    s = loaded.scenario
    assert s.controller.R == 0.5
    np.testing.assert_array_equal(weight_matrix(s.controller.R), 0.5 * np.eye(6))
    assert s.disturbance.waves.enabled is False
    assert s.controller.type == "baseline"
    assert loaded.overrides == ["controller.R=0.5", "disturbance.waves.enabled=false",
                                "controller.type=baseline"]
    # nothing else changed
    assert s.model_copy(update={"controller": base.controller,
                                "disturbance": base.disturbance}) == base
    # later overrides win; TOML arrays work
    s = load_scenario("case2_test1", ["controller.R=0.5", "controller.R=[1, 2, 3, 4, 5, 6]"])
    np.testing.assert_array_equal(weight_matrix(s.scenario.controller.R), np.diag([1.0, 2, 3, 4,
                                                                                  5, 6]))


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("controller.R=-0.5", "controller.R"),  # R must be positive definite
        ("controller.R=0", "controller.R"),
        ('controller.R="abc"', "controller.R"),
        ("controller.type=fancy", "controller.type"),
        ("controller.N=1", "controller.N"),
        ("disturbance.waves.enabled=maybe", "disturbance.waves.enabled"),
        ("simulation.Ts=0", "simulation.Ts"),
        ("controller.Rr=1", "controller.Rr"),
        ("reference.radius=-10", "reference.radius"),
        ("limits.theta_max=2.0", "limits.theta_max"),
    ],
)
def test_bad_override_is_an_input_error_naming_the_key(override, key):
    with pytest.raises(InputError) as info:
        load_scenario("case1_spiral", [override])
    _one_problem(info.value, key)
    assert "--set" in str(info.value) and "case1_spiral" in str(info.value)


def test_malformed_override():
    with pytest.raises(InputError) as info:
        load_scenario("case1_spiral", ["controller.R"])
    assert "KEY=VALUE" in str(info.value)


def test_case1_preview_is_case1_with_preview_on():
    """The preview scenario differs from the paper's Case 1 in name, description and
    controller.preview only."""
    base = load_scenario("case1_spiral").scenario.model_dump()
    prev = load_scenario("case1_preview").scenario.model_dump()
    assert prev["controller"].pop("preview") is True and base["controller"].pop("preview") is False
    for d in (base, prev):
        del d["name"], d["description"]
    assert prev == base
