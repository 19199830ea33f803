"""The configurations under test: solvers, formulations and interfaces, and which of their
combinations exist.

Which solver settings go together is the controllers' table of solver rules
(`auvctl.controller.solvers`), read here by `Variant.is_valid` and `bench_variants`; which
solvers are installed comes from `auvctl.controller.solve` (loaded by `resolve_solvers`
only, with CVXPY).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from auvctl.controller.solvers import (
    DEFAULT_FORMULATION,
    DEFAULT_INTERFACE,
    DEFAULT_SOLVER,
    FORMULATIONS,
    INTERFACES,
    combination_exists,
)
from auvctl.errors import InputError, Problem
from auvctl.scenario import LoadedScenario, Scenario

#: the path every other option is compared with (docs/speed.md: Clarabel, sparse, CVXPY)
REFERENCE_SOLVER, REFERENCE_FORMULATION = DEFAULT_SOLVER, DEFAULT_FORMULATION


@dataclass(frozen=True)
class Variant:
    """One configuration under test: a solver, a formulation of the two QPs and the
    interface to the solver (``solver.interface``: through CVXPY, or ``direct``)."""

    solver: str
    formulation: str
    interface: str = "cvxpy"

    @property
    def label(self) -> str:
        """The name shown in the tables and the report: ``SOLVER/formulation``, with
        ``/interface`` appended when it is not CVXPY (e.g. ``DAQP/condensed/direct``)."""
        tail = "" if self.interface == "cvxpy" else f"/{self.interface}"
        return f"{self.solver}/{self.formulation}{tail}"

    @property
    def is_reference(self) -> bool:
        """Whether this is the path every other variant is compared with (Clarabel,
        sparse, through CVXPY)."""
        return (self.solver, self.formulation, self.interface) == (
            REFERENCE_SOLVER, REFERENCE_FORMULATION, DEFAULT_INTERFACE)

    @property
    def is_valid(self) -> bool:
        """The combination exists for the proposed controller (the direct interface for
        DAQP on the condensed QPs only: `auvctl.controller.solvers`)."""
        return combination_exists(self.solver, self.formulation, self.interface)


@dataclass(frozen=True)
class Skipped:
    """A requested solver left out, and why (``not installed``, or installed but not a
    solver of QPs)."""

    solver: str
    reason: str


def resolve_solvers(names: Sequence[str]) -> tuple[list[str], list[Skipped]]:
    """Split requested solver names into the usable ones and the skipped ones.

    Parameters
    ----------
    names : sequence of str
        CVXPY solver names, any case; duplicates are dropped.

    Returns
    -------
    usable : list of str
        Upper-case names of installed solvers that take a QP, in the order asked.
    skipped : list of Skipped
        Known solvers that are not installed or do not take QPs.

    Raises
    ------
    InputError
        A name CVXPY does not know at all (most likely a typo), or no name given.
    """
    # CVXPY loads here, with the first question about solvers: the report and its
    # tables, which import this module, stay without it
    from auvctl.controller.solve import UNKNOWN_SOLVER, qp_solvers, why_not_qp_solver

    wanted = list(dict.fromkeys(n.strip().upper() for n in names if n.strip()))
    if not wanted:
        raise InputError("--solvers", [Problem("", "no solver given")])
    why = {n: why_not_qp_solver(n) for n in wanted}
    unknown = [n for n in wanted if why[n] == UNKNOWN_SOLVER]
    if unknown:
        raise InputError("--solvers", [
            Problem(n, f"{UNKNOWN_SOLVER} (installed QP solvers: "
                       f"{', '.join(qp_solvers())})") for n in unknown])
    usable = [n for n in wanted if why[n] is None]
    skipped = [Skipped(n, reason) for n, reason in why.items() if reason is not None]
    return usable, skipped


def bench_variants(solvers: Sequence[str], formulations: Sequence[str],
                   interfaces: Sequence[str] = ("cvxpy",)) -> list[Variant]:
    """The reference (Clarabel, sparse, through CVXPY) first, then every requested
    combination that exists (a direct interface only for DAQP on the condensed QPs).

    Raises
    ------
    InputError
        An unknown formulation or interface, or a direct interface asked for none of the
        requested solvers and formulations.
    """
    for f in formulations:
        if f not in FORMULATIONS:
            raise InputError("--formulation", [Problem(f, "expected sparse, condensed or both")])
    for i in interfaces:
        if i not in INTERFACES:
            raise InputError("--interface", [Problem(i, "expected cvxpy, direct or both")])
    out = [Variant(REFERENCE_SOLVER, REFERENCE_FORMULATION)]
    asked = [Variant(s, f, i) for f in formulations for s in solvers for i in interfaces]
    valid = [v for v in asked if v.is_valid]
    if "direct" in interfaces and not any(v.interface == "direct" for v in valid):
        raise InputError("--interface", [Problem("direct", "the direct interface exists for "
                                                 "--solvers daqp --formulation condensed only")])
    for v in valid:
        if v not in out:
            out.append(v)
    return out


def runnable_variants(loaded: LoadedScenario, variants: Sequence[Variant]
                      ) -> tuple[list[Variant], list[Skipped]]:
    """The variants whose scenario validates (the scenario's text with its ``[solver]``
    as `variant_scenario` sets it), and the others as `Skipped` (named by their label)
    with the first of their problems: e.g. the sparse QPs of a scenario with obstacles
    while only the condensed ones carry them."""
    from auvctl.scenario import scenario_from_dict
    from auvctl.validation import parse_toml

    keep, skipped = [], []
    for v in variants:
        data = parse_toml(loaded.text, loaded.source)
        solver = {k: val for k, val in data.get("solver", {}).items() if k != "preset"}
        if v.solver != loaded.scenario.solver.name.upper():
            solver.pop("options", None)
        data["solver"] = {**solver, "name": v.solver, "formulation": v.formulation,
                          "interface": v.interface}
        try:
            scenario_from_dict(data, loaded.source)
        except InputError as exc:
            p = exc.problems[0]
            skipped.append(Skipped(v.label, f"{p.key}: {p.message}" if p.key else p.message))
            continue
        keep.append(v)
    return keep, skipped


def variant_scenario(s: Scenario, v: Variant) -> Scenario:
    """``s`` with its solver, formulation and interface replaced by ``v``'s.

    The scenario's ``[solver.options]`` belong to its own solver, so they are kept only
    when ``v`` uses that solver; other settings (``skip_governor``, ``governor_margin``)
    are kept.
    """
    same = v.solver == s.solver.name.upper()
    solver = s.solver.model_copy(update={
        "preset": None,  # the variant says what to run
        "name": v.solver,
        "formulation": v.formulation,
        "interface": v.interface,
        "options": dict(s.solver.options) if same else {},
    })
    return s.model_copy(update={"solver": solver})
