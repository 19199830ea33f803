"""Scenario files: the validated settings of one run (docs/scenario.md).

A scenario is a TOML file; every key is checked (unknown keys are errors), defaults are the
paper's (Table II, Section IV-A). Limits live in the scenario, vehicle numbers live in the
vehicle file. `load_scenario` accepts a path or the name of a shipped scenario, and
``--set``-style overrides ``KEY=VALUE`` in TOML value syntax.

This module assembles the sections; each section's settings are defined beside the code
that reads them:

- ``[simulation]``, ``[initial]``, ``[plant]``: `auvctl.simulation`
- ``[disturbance]``: `auvctl.environment`
- ``[reference]``: `auvctl.reference`
- ``[controller]``, ``[limits]``, ``[workspace]``, ``[solver]``:
  `auvctl.controller.settings` (what solvers combine how: `auvctl.controller.solvers`)
- ``[measurement]``: `auvctl.sensors`
- ``[estimator]``: `auvctl.estimator.settings`
- ``[[faults]]``: `auvctl.faults`
- ``[[obstacles]]``, ``[avoidance]``: `auvctl.obstacles`

`Scenario` adds the checks that need several sections (the plant's and the hold's scaled
vehicles, the direct interface only for the proposed controller, faults that fit the
plant's thrusters and the run) or the vehicle file: a vehicle with thrusters takes
``controller.R`` in the size of its thrusters, its bounds replace ``[limits] tau_max``, and
only the proposed controller drives its thrusters.
"""

from __future__ import annotations

import copy
import json
import re
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w
from pydantic import Field, ModelWrapValidatorHandler, model_validator

from auvctl.controller.settings import (
    THRUSTER_COUNT,
    ControllerSettings,
    LimitSettings,
    SolverSettings,
    WorkspaceSettings,
)
from auvctl.controller.solvers import keeps_default_solver
from auvctl.environment import DisturbanceSettings
from auvctl.errors import InputError, Problem
from auvctl.estimator.settings import EstimatorSettings
from auvctl.faults import FaultSettings, check_faults
from auvctl.obstacles import AvoidanceSettings, ObstacleSettings, check_obstacle_poses
from auvctl.reference import ReferenceSettings
from auvctl.sensors import MeasurementSettings
from auvctl.simulation import InitialState, PlantSettings, SimulationSettings
from auvctl.validation import KeyedValueError, StrictModel, parse_toml, read_toml, validate
from auvctl.vehicle import SCALED_KEYS, load_vehicle


def _plant_problem(plant: PlantSettings, model_vehicle: str) -> tuple[str, str] | None:
    """``(key, message)`` of why the plant's vehicle cannot be built, or None."""
    try:
        plant.build_vehicle(model_vehicle)
    except OSError as exc:  # e.g. a file name too long for the file system
        return "vehicle", f"cannot read the vehicle file: {exc.strerror or exc}"
    except InputError as exc:
        name = _scale_at_fault(plant.scale.model_dump(), exc)
        if name is None:
            return "vehicle", str(exc)
        return f"scale.{name}", "; ".join(p.message for p in exc.problems)
    return None


def _scale_at_fault(scales: dict[str, float], exc: InputError) -> str | None:
    """The multiplier (a key of `SCALED_KEYS`) that touches the vehicle-file table a scaled
    vehicle's error names, or None when no multiplier other than 1 does."""
    tables = {p.key.split(".")[0] for p in exc.problems}
    for name, factor in scales.items():
        if factor != 1.0 and any(table in tables for table, _ in SCALED_KEYS[name]):
            return name
    return None


def thruster_count(vehicle: Any) -> int | None:
    """The number of thrusters of a scenario's ``vehicle`` (a name or a path; 0: none), or
    None when its file cannot be read (that error is reported where the run loads the
    vehicle)."""
    if not isinstance(vehicle, str):
        return None
    try:
        thrusters = load_vehicle(vehicle).thrusters
    except (InputError, OSError):
        return None
    return 0 if thrusters is None else thrusters.n


def _thruster_problem(s: Scenario, data: dict[str, Any], n: int) -> tuple[str, str] | None:
    """``(key, message)`` of a setting that a vehicle with ``n`` thrusters does not take
    (``data``: the raw scenario), or None."""
    limits = data.get("limits")
    if isinstance(limits, dict) and "tau_max" in limits:
        return "limits.tau_max", (f"the vehicle has {n} thrusters: their force bounds "
                                  "(f_min, f_max in its file) bound the input, not tau_max")
    if s.controller.type == "baseline":
        return "controller.type", ('the baseline ("MPC [31]") drives tau directly; a vehicle '
                                   'with thrusters needs controller.type = "velocity" (or '
                                   '"pid")')
    return None


class Scenario(StrictModel):
    """One run: vehicle, environment, reference, controller and simulation settings."""

    name: str = "scenario"
    description: str = ""
    vehicle: str = "naminow_d"
    """Shipped vehicle name or path to a vehicle TOML file."""
    simulation: SimulationSettings = SimulationSettings()
    initial: InitialState = InitialState()
    reference: ReferenceSettings
    controller: ControllerSettings = ControllerSettings()
    limits: LimitSettings = LimitSettings()
    workspace: WorkspaceSettings | None = None
    disturbance: DisturbanceSettings = DisturbanceSettings()
    solver: SolverSettings = SolverSettings()
    measurement: MeasurementSettings = MeasurementSettings()
    """Sensor noise and bias (docs/scenario.md#measurement; default off)."""
    estimator: EstimatorSettings = EstimatorSettings()
    """State estimator between sensors and controller (default none)."""
    plant: PlantSettings = PlantSettings()
    """The simulated plant when it differs from the model (default the model)."""
    faults: list[FaultSettings] = Field(default_factory=list)
    """Thruster faults, ``[[faults]]`` (docs/scenario.md#faults; default none)."""
    obstacles: list[ObstacleSettings] = Field(default_factory=list)
    """Fixed and moving obstacles, ``[[obstacles]]`` (docs/obstacles.md; default none)."""
    avoidance: AvoidanceSettings = AvoidanceSettings()
    """How the QPs keep clear of the obstacles (read only when there are some)."""

    @model_validator(mode="wrap")
    @classmethod
    def _inputs_of_the_vehicle(cls, data: Any,
                               handler: ModelWrapValidatorHandler[Scenario]) -> Scenario:
        # the vehicle file decides what the controller's input is: tau, or the forces of
        # its thrusters (`THRUSTER_COUNT` sizes controller.R while the fields validate)
        n = thruster_count(data.get("vehicle", "naminow_d")) if isinstance(data, dict) else None
        token = THRUSTER_COUNT.set(n or None)
        try:
            s = handler(data)
        finally:
            THRUSTER_COUNT.reset(token)
        if n:
            problem = _thruster_problem(s, data, n)
            if problem is not None:
                raise KeyedValueError(*problem)
        elif n == 0 and s.controller.allocation_weight is not None:
            raise KeyedValueError("controller.allocation_weight",
                                  "only for a vehicle with thrusters (this one has none)")
        return s

    @model_validator(mode="after")
    def _plant_vehicle_valid(self) -> Scenario:
        # checked here, with the other keys, so a bad scale is exit 2 naming plant.scale.X
        if not self.plant.is_model:
            problem = _plant_problem(self.plant, self.vehicle)
            if problem is not None:
                raise KeyedValueError(f"plant.{problem[0]}", problem[1])
        return self

    @model_validator(mode="after")
    def _faults_fit_the_plant(self) -> Scenario:
        if not self.faults:
            return self
        try:
            plant = (load_vehicle(self.vehicle) if self.plant.is_model
                     else self.plant.build_vehicle(self.vehicle))
        except (InputError, OSError):
            return self  # the vehicle's own error, reported where the run loads it
        sim = self.simulation
        check_faults(self.faults, plant.thrusters, plant.name, sim.steps * sim.Ts)
        return self

    @model_validator(mode="after")
    def _obstacles_clear_of_the_poses(self) -> Scenario:
        if not self.obstacles:
            return self
        if self.controller.type != "velocity":
            raise KeyedValueError("controller.type", 'obstacles are avoided by the '
                                  'proposed controller only (type = "velocity")')
        try:
            hull = load_vehicle(self.vehicle).spec.hull_radius
        except (InputError, OSError):
            return self  # the vehicle's own error, reported where the run loads it
        if hull is None:
            raise KeyedValueError("obstacles", f"the vehicle file {self.vehicle!r} gives no "
                                  "hull_radius (m): the size kept clear of obstacles")
        sim = self.simulation
        check_obstacle_poses(self.obstacles, np.asarray(self.initial.eta[:3]),
                             goal_position(self.reference), hull, self.avoidance.margin,
                             sim.steps * sim.Ts)
        return self

    @model_validator(mode="after")
    def _hold_mass_valid(self) -> Scenario:
        hold = self.controller.hold_mass
        if hold.is_model:
            return self
        key = "controller.hold_mass." + next(k for k, v in hold.model_dump().items() if v != 1)
        if self.controller.type == "velocity" and self.controller.scheduling != "frozen":
            # the predicted schedule's stage matrices keep the B they were built with
            raise KeyedValueError(key, 'needs controller.scheduling = "frozen"')
        try:
            model = load_vehicle(self.vehicle)
        except (InputError, OSError):
            return self  # the vehicle's own error, reported where the run loads it
        try:
            hold.build_vehicle(model)
        except InputError as exc:
            name = _scale_at_fault(hold.model_dump(), exc)
            raise KeyedValueError(f"controller.hold_mass.{name}" if name else key,
                                  "; ".join(p.message for p in exc.problems)) from None
        return self

    @model_validator(mode="after")
    def _direct_interface_is_the_proposed_controllers(self) -> Scenario:
        # the direct interface hands the proposed controller's condensed QPs to DAQP; the
        # baseline has only its sparse CVXPY problem (the fast preset leaves it on Clarabel)
        if (self.solver.preset is None
                and keeps_default_solver(self.controller.type, self.solver.interface)):
            raise KeyedValueError("solver.interface", 'interface = "direct" solves the '
                                  "proposed controller's condensed QPs; the baseline's QP "
                                  'goes through CVXPY (interface = "cvxpy")')
        return self

    def to_toml(self) -> str:
        """The resolved scenario (defaults filled in) as TOML text; loading it gives back an
        equal scenario. (A vehicle with thrusters takes no ``limits.tau_max``: not written.)"""
        exclude = {"limits": {"tau_max"}} if thruster_count(self.vehicle) else None
        data = self.model_dump(mode="json", exclude_none=True, exclude=exclude)
        if not data["faults"]:  # a scenario without faults reads as it did before them
            del data["faults"]
        if not data["obstacles"]:  # nor one without obstacles
            del data["obstacles"]
            if self.avoidance == AvoidanceSettings():
                del data["avoidance"]
        return tomli_w.dumps(data)


def goal_position(reference: Any) -> np.ndarray | None:
    """The position the vehicle comes to rest at: the docking pose's, else a waypoint
    reference's last point (held), else None (a spiral without docking)."""
    if reference.docking is not None:
        return np.asarray(reference.docking.pose[:3], dtype=float)
    if reference.type == "waypoints":
        return np.asarray(reference.points[-1], dtype=float)
    return None


@dataclass
class LoadedScenario:
    """A scenario with where it came from.

    Attributes
    ----------
    scenario : Scenario
    source : str
        Path or name it was loaded from.
    overrides : list of str
        The ``KEY=VALUE`` overrides applied, in order.
    warnings : list of str
        Things that are allowed but probably not meant (e.g. a workspace that excludes the
        initial position).
    """

    scenario: Scenario
    source: str
    overrides: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    @property
    def text(self) -> str:
        return self.scenario.to_toml()

    @property
    def origin(self) -> str:
        """Where the settings came from, as messages name it: the source, and whether
        ``--set`` overrides were applied on top."""
        return _origin(self.source, self.overrides)


def _origin(source: str, overrides: Sequence[str]) -> str:
    return source + (" (with --set)" if overrides else "")


def scenario_dir() -> Path:
    """Folder of the shipped scenarios (package data, or the repository's ``scenarios/``)."""
    packaged = Path(str(resources.files("auvctl"))) / "scenarios"
    if packaged.is_dir():
        return packaged
    return Path(__file__).resolve().parent.parent / "scenarios"


def shipped_scenarios() -> list[str]:
    """Names of the shipped scenarios."""
    return sorted(p.stem for p in scenario_dir().glob("*.toml"))


def resolve_scenario_path(name_or_path: str | Path) -> Path:
    """A path as given if it exists or looks like a file, else a shipped scenario by name."""
    p = Path(name_or_path)
    if p.exists() or p.suffix == ".toml" or len(p.parts) > 1:
        return p
    return scenario_dir() / f"{p.name}.toml"


def parse_override(item: str) -> tuple[list[str], Any]:
    """Parse ``KEY=VALUE`` (TOML value syntax; a bare word is taken as a string).

    Returns
    -------
    keys : list of str
        The dotted key split into its parts.
    value : any
    """
    if "=" not in item:
        raise InputError("--set", [Problem(item, "expected KEY=VALUE")])
    key, raw = item.split("=", 1)
    key, raw = key.strip(), raw.strip()
    parts = key.split(".")
    if not key or any(not p.strip() for p in parts):
        raise InputError("--set", [Problem(item, "empty key")])
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        if raw and all(c.isalnum() or c in "_-./" for c in raw):
            value = raw  # bare word, e.g. controller.type=baseline
        else:
            raise InputError("--set", [Problem(key, f"cannot parse value {raw!r}")]) from None
    return parts, value


#: a key part with list indices, ``obstacles[0]`` or ``center[1]``
_INDEXED = re.compile(r"^(?P<name>[^\[\]]+)(?P<index>(?:\[\d+\])+)$")


def key_steps(part: str) -> list[str | int]:
    """A key part as the names and list indices it steps through: ``obstacles[0]`` as
    ``["obstacles", 0]``."""
    m = _INDEXED.match(part)
    if m is None:
        return [part]
    return [m["name"], *(int(i) for i in re.findall(r"\d+", m["index"]))]


def apply_overrides(data: dict[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    """Apply ``KEY=VALUE`` overrides to raw scenario data (a deep copy is returned).

    A key part may index an array (of tables): ``obstacles[0].radius=1.0`` sets the first
    ``[[obstacles]]`` table's radius, ``obstacles[0].center[1]=2.0`` an entry of its
    centre; the index must exist."""
    out = copy.deepcopy(data)
    for item in overrides:
        parts, value = parse_override(item)
        steps = [s for p in parts for s in key_steps(p)]
        node: Any = out
        for i, step in enumerate(steps):
            last = i == len(steps) - 1
            if isinstance(step, int):
                if not isinstance(node, list) or step >= len(node):
                    size = len(node) if isinstance(node, list) else 0
                    raise InputError("--set", [Problem(".".join(parts), f"index {step} is "
                                                       f"past the array's {size} entries")])
            elif not isinstance(node, dict):
                raise InputError("--set", [Problem(".".join(parts),
                                                   f"{steps[i - 1]!r} is not a table")])
            elif not last and node.get(step) is None:
                node[step] = [] if isinstance(steps[i + 1], int) else {}
            if last:
                node[step] = value
            else:
                node = node[step]
    return out


def _scenario_warnings(s: Scenario) -> list[str]:
    out = []
    if s.workspace is not None:
        lo, hi = s.workspace.bounds()
        p0 = np.asarray(s.initial.eta[:3])
        if np.any(p0 < lo) or np.any(p0 > hi):
            out.append(
                "workspace: the initial position lies outside the workspace box; while "
                "the box is out of reach within the horizon the governor's QP (20) is "
                "infeasible and a recovery QP moves the reference toward the box (logged "
                "as governor fallbacks, WORKSPACE_RECOVERY)"
            )
    return out


def scenario_from_dict(
    data: dict[str, Any], source: str, overrides: Sequence[str] = ()
) -> LoadedScenario:
    """Validate raw scenario data (with overrides) into a `LoadedScenario`."""
    data = apply_overrides(data, overrides)
    scenario = validate(Scenario, data, _origin(source, overrides))
    return LoadedScenario(scenario, source, list(overrides), _scenario_warnings(scenario))


def load_scenario(name_or_path: str | Path, overrides: Sequence[str] = ()) -> LoadedScenario:
    """Load, override and validate a scenario.

    Parameters
    ----------
    name_or_path : str or Path
        A TOML file, or the name of a shipped scenario (``case1_spiral``).
    overrides : sequence of str
        ``KEY=VALUE`` items, dotted keys, TOML values (``controller.R=0.5``).

    Returns
    -------
    LoadedScenario

    Raises
    ------
    InputError
        Missing file, syntax error, unknown key, wrong type or out-of-range value; every
        problem with its key path.
    """
    path = resolve_scenario_path(name_or_path)
    if not path.exists():
        known = ", ".join(shipped_scenarios())
        raise InputError(str(path), [Problem("", f"scenario not found (shipped: {known})")])
    return scenario_from_dict(read_toml(path), str(path), overrides)


def scenario_from_text(text: str, source: str = "<scenario>") -> LoadedScenario:
    """Validate a scenario given as TOML text (e.g. the copy stored in a log)."""
    return scenario_from_dict(parse_toml(text, source), source)


def observer_metadata(s: Scenario, plant_name: str) -> dict[str, str]:
    """The log's schema-2 root attributes of a run: the plant's vehicle (its name and
    file) and scales, the measurement and estimator settings (JSON text).

    Parameters
    ----------
    s : Scenario
    plant_name : str
        Name of the plant's vehicle (from its file).
    """
    return {
        "plant_vehicle": plant_name,
        "plant_vehicle_file": s.plant.vehicle or s.vehicle,
        "plant_scale": json.dumps(s.plant.scale.model_dump()),
        "measurement": json.dumps(s.measurement.model_dump(mode="json")),
        "estimator": json.dumps(s.estimator.model_dump(mode="json")),
    }
