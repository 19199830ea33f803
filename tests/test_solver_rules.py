"""The table of solver rules (`auvctl.controller.solvers`) says what the scenario's schema
accepts: each (controller, solver, formulation, interface) combination validates exactly
when the table says it exists, and that is the documented rule: any solver through CVXPY,
the direct interface for DAQP on the condensed QPs of the proposed controller only."""

from __future__ import annotations

import itertools

import pytest

from auvctl.controller.solvers import (
    FORMULATIONS,
    INTERFACES,
    SOLVER_PRESETS,
    combination_exists,
    solves_directly,
)
from auvctl.errors import InputError
from auvctl.scenario import load_scenario

CONTROLLERS = ("velocity", "baseline")
NAMES = ("CLARABEL", "DAQP", "OSQP")


def _documented(controller: str, name: str, formulation: str, interface: str) -> bool:
    # the rule as docs/scenario.md and the [solver] docstrings state it, written out independently
    return interface == "cvxpy" or (controller, name, formulation) == (
        "velocity", "DAQP", "condensed")


@pytest.mark.parametrize(("controller", "name", "formulation", "interface"),
                         list(itertools.product(CONTROLLERS, NAMES, FORMULATIONS, INTERFACES)))
def test_the_schema_accepts_a_combination_exactly_when_the_table_lists_it(
        controller: str, name: str, formulation: str, interface: str) -> None:
    overrides = [f"controller.type={controller}", f"solver.name={name.lower()}",
                 f"solver.formulation={formulation}", f"solver.interface={interface}"]
    exists = combination_exists(name, formulation, interface, controller)
    assert exists == _documented(controller, name, formulation, interface)
    if exists:
        s = load_scenario("case2_test2", overrides).scenario
        assert (s.solver.name, s.solver.formulation, s.solver.interface) == (
            name, formulation, interface)
        return
    with pytest.raises(InputError) as err:
        load_scenario("case2_test2", overrides)
    assert [p.key for p in err.value.problems] == ["solver.interface"]


@pytest.mark.parametrize("preset", sorted(SOLVER_PRESETS))
def test_a_preset_sets_a_combination_that_exists_for_the_proposed_controller(
        preset: str) -> None:
    s = load_scenario("case2_test2", [f"solver.preset={preset}"]).scenario
    got = {"name": s.solver.name, "formulation": s.solver.formulation,
           "interface": s.solver.interface}
    assert got == SOLVER_PRESETS[preset]
    assert combination_exists(**got)


def test_the_baseline_under_the_fast_preset_does_not_solve_directly() -> None:
    # the preset is accepted for the baseline (a study may run both controllers with it);
    # its QP stays on the default solver through CVXPY
    s = load_scenario("case1_baseline", ["solver.preset=fast"]).scenario
    assert s.solver.interface == "direct"
    assert not solves_directly(s.controller.type, s.solver.interface)
    assert solves_directly("velocity", s.solver.interface)
