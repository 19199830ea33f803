"""Scenario files: the validated settings of one run (SPEC §6).

A scenario is a TOML file; every key is checked (unknown keys are errors), defaults are the
paper's (Table II, Section IV-A). Limits live here, vehicle numbers live in the vehicle file.
`load_scenario` accepts a path or the name of a shipped scenario, and ``--set``-style
overrides ``KEY=VALUE`` in TOML value syntax.
"""

from __future__ import annotations

import copy
import json
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import tomli_w
from pydantic import (
    Discriminator,
    Field,
    NonNegativeFloat,
    NonNegativeInt,
    PositiveFloat,
    PositiveInt,
    Tag,
    ValidationInfo,
    field_validator,
    model_validator,
)

from auvctl.environment import PAPER_WAVES, WaveParameters
from auvctl.errors import InputError, Problem
from auvctl.estimator.settings import EstimatorSettings
from auvctl.sensors import SENSOR_PROFILES
from auvctl.validation import KeyedValueError, StrictModel, parse_toml, read_toml, validate
from auvctl.vehicle import SCALED_KEYS, Vehicle, load_vehicle, scale_vehicle

Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Vec6 = Annotated[list[float], Field(min_length=6, max_length=6)]
PositiveVec3 = Annotated[list[PositiveFloat], Field(min_length=3, max_length=3)]
PositiveVec6 = Annotated[list[PositiveFloat], Field(min_length=6, max_length=6)]
NonNegativeVec6 = Annotated[list[NonNegativeFloat], Field(min_length=6, max_length=6)]


def _weight_form(value: Any) -> str:
    """Which form of `Weight` a value is written in, from its shape alone (a list of lists
    is a matrix), so that a bad entry is reported for that form only, at its index."""
    if isinstance(value, list):
        return "matrix" if value and all(isinstance(r, list) for r in value) else "diagonal"
    return "scalar"


#: A weight matrix: a scalar (times I), a diagonal of six entries, or a full 6x6 matrix.
Weight = Annotated[
    Annotated[float, Tag("scalar")]
    | Annotated[Vec6, Tag("diagonal")]
    | Annotated[list[Vec6], Field(min_length=6, max_length=6), Tag("matrix")],
    Discriminator(_weight_form),
]

PI_6 = math.pi / 6
#: most control steps in one run (a run's arrays are allocated before it starts)
MAX_STEPS = 1_000_000


def weight_matrix(w: Weight) -> np.ndarray:
    """A scenario weight as a 6x6 matrix."""
    a = np.asarray(w, dtype=float)
    if a.ndim == 0:
        return float(a) * np.eye(6)
    if a.ndim == 1:
        return np.diag(a)
    return 0.5 * (a + a.T)


def _check_weight(w: Weight, *, definite: bool) -> Weight:
    M = weight_matrix(w)
    a = np.asarray(w, dtype=float)
    if a.ndim == 2 and not np.allclose(a, a.T, atol=1e-9 * max(1.0, np.abs(a).max())):
        raise ValueError("weight matrix must be symmetric")
    eig = np.linalg.eigvalsh(M).min()
    if definite and eig <= 0:
        raise ValueError(f"weight must be positive definite (smallest eigenvalue {eig:.4g})")
    if not definite and eig < 0:
        raise ValueError(f"weight must not be negative (smallest eigenvalue {eig:.4g})")
    return w


class SimulationSettings(StrictModel):
    """Time settings of the run."""

    duration: PositiveFloat = 500.0
    """Simulated time, s."""
    Ts: PositiveFloat = 0.1
    """Control step, s."""
    substeps: PositiveInt = 10
    """RK4 steps per control interval (the wave model advances at the same sub-step)."""
    seed: NonNegativeInt = 0
    """Seed of the run's single random generator (numpy takes no negative seed)."""

    @property
    def steps(self) -> int:
        """Number of control intervals, ``round(duration / Ts)``."""
        return max(1, round(self.duration / self.Ts))

    @model_validator(mode="after")
    def _not_too_many_steps(self) -> SimulationSettings:
        # the run's arrays are allocated up front (the prediction alone is steps x N x 6)
        if not self.duration / self.Ts <= MAX_STEPS:  # also when the ratio overflows to inf
            raise KeyedValueError(
                "duration", f"duration / Ts = {self.duration / self.Ts:.4g} steps; at most "
                            f"{MAX_STEPS:,} steps are simulated in one run")
        return self


class InitialState(StrictModel):
    """Initial state; ``x(-1) = x(0)`` and ``tau(-1) = 0`` (SPEC §1)."""

    eta: Vec6 = [0.0] * 6
    """``[x, y, z, phi, theta, psi]`` in m and rad."""
    nu: Vec6 = [0.0] * 6
    """``[u, v, w, p, q, r]`` in m/s and rad/s."""

    @field_validator("eta")
    @classmethod
    def _pitch_below_pi_2(cls, eta: list[float]) -> list[float]:
        if abs(eta[4]) >= math.pi / 2:
            raise ValueError(f"theta = eta[4] = {eta[4]:g} rad: |theta| must be below pi/2, "
                             "where J(eta) is singular")
        return eta


class DockingSettings(StrictModel):
    """Docking transition, eqs. (18)-(19)."""

    pose: Vec6
    """Docking pose ``y_s^d``, m and rad."""
    speed: PositiveFloat = 0.15
    """Resultant transition speed ``U_s``, m/s."""


class SpiralReference(StrictModel):
    """Helix of eq. (26)."""

    type: Literal["spiral"]
    radius: PositiveFloat = 10.0
    """m"""
    omega: float = 0.03
    """rad/s"""
    climb_rate: float = -0.5
    """dz/dt in m/s (NED: negative climbs)."""
    t_end: PositiveFloat = 350.0
    """End of the spiral, s."""
    center: Vec3 = [0.0, 0.0, 0.0]
    """m"""
    attitude: Vec3 = [0.0, 0.0, PI_6]
    """``(phi, theta, psi)`` in rad."""
    docking: DockingSettings | None = None


class WaypointReference(StrictModel):
    """Straight lines through waypoints at constant speed, then the last point held."""

    type: Literal["waypoints"]
    points: Annotated[list[Vec3], Field(min_length=2)]
    """Waypoints in m (NED)."""
    speed: PositiveFloat = 0.25
    """Speed along the lines, m/s."""
    attitude: Vec3 = [0.0, 0.0, 0.0]
    """``(phi, theta, psi)`` in rad."""
    docking: DockingSettings | None = None

    @model_validator(mode="after")
    def _has_length(self) -> WaypointReference:
        if np.linalg.norm(np.diff(np.asarray(self.points), axis=0), axis=1).sum() <= 0:
            raise ValueError("waypoints must not all coincide")
        return self


ReferenceSettings = Annotated[SpiralReference | WaypointReference, Field(discriminator="type")]


class HoldMass(StrictModel):
    """Multipliers on the controller's vehicle for the mass matrix ``M_h`` of the input
    matrix ``B = [0; Ts M_h^-1]`` while the reference is constant (README, "Robustness");
    ``A(x)``, and ``B`` while the reference moves, keep the vehicle's ``M``. Each > 0,
    dimensionless; each scales the same vehicle-file keys as the `PlantScale` multiplier
    of its name."""

    mass: PositiveFloat = 1.0
    """``m`` and ``W`` together."""
    inertia: PositiveFloat = 1.0
    """``I_xx, I_yy, I_zz``."""
    added_mass: PositiveFloat = 1.0
    """Every added-mass derivative: all of ``M_A``."""

    @property
    def is_model(self) -> bool:
        """``M_h`` is the vehicle's ``M`` (the paper's controller)."""
        return self == HoldMass()

    def build_vehicle(self, model: Vehicle) -> Vehicle:
        """The vehicle whose ``M`` gives the hold's ``B``: ``model`` itself when every
        multiplier is 1.

        Raises
        ------
        InputError
            The scaled mass matrix is not positive definite.
        """
        return scale_vehicle(model, self.model_dump(),
                             f"{model.name} scaled by [controller.hold_mass]")


class ControllerSettings(StrictModel):
    """Controller settings; the defaults are the proposed controller's of Table II."""

    type: Literal["velocity", "baseline"] = "velocity"
    """``velocity`` (the paper's proposed controller) or ``baseline`` ("MPC [31]")."""
    N: Annotated[int, Field(ge=2, le=1000)] = 20
    """Prediction horizon, steps."""
    Nu: PositiveInt = 8
    """Control horizon, steps (``Nu <= N``); the input is held after it. The paper gives no
    value; 8 keeps the plant's velocities within 1.03x their bounds in Case 1's start-up
    (5 overshoots |w| by 10 %) at about the cost of 5, and lets y^d be reachable (the
    governor skipped) on ~80 % of Case 1's steps."""
    Q1: Weight = [2000.0, 2000.0, 2000.0, 1000.0, 1000.0, 1000.0]
    """Output weight while the reference moves (Algorithm 1)."""
    Q2: Weight = 1000.0
    """Output weight while the reference is constant (Algorithm 1)."""
    R: Weight = 0.05
    """Weight on the input increments."""
    P: Weight = 1.0
    """Weight of the reachable-reference problem (20)."""
    preview: bool = False
    """Reference preview: the stage cost of (22) compares ``y(k+j|k)`` with ``y^d(k+j)``
    and the governor (20) aims at ``y^d(k+N)`` (SPEC §8). False is the paper's formulation."""
    scheduling: Literal["frozen", "predicted"] = "frozen"
    """LPV matrices of the prediction: ``frozen`` at ``x(k)`` (eq. (16), the paper) or
    ``predicted`` along the previous plan shifted by one step (SPEC §8)."""
    scheduling_iterations: Annotated[int, Field(ge=1, le=10)] = 1
    """Passes of the ``predicted`` scheduling per step (each re-schedules along the last
    pass's plan and solves again)."""
    hold_mass: HoldMass = HoldMass()
    """The mass matrix of the input matrix ``B`` on the steps of a constant reference
    (Algorithm 1's ``Q2`` steps: the docked hold), as multipliers on the vehicle's
    (default: the vehicle's own, the paper's). Fewer kilograms in ``B`` make the hold
    correct less per step: gain margin against a plant lighter than the model. The
    proposed controller's, with frozen scheduling; the baseline ignores it."""

    @model_validator(mode="after")
    def _check(self) -> ControllerSettings:
        if self.Nu > self.N:
            raise KeyedValueError("Nu", f"Nu = {self.Nu} must not exceed N = {self.N}")
        return self

    @field_validator("Q1", "Q2", "R", "P")
    @classmethod
    def _weights(cls, w: Weight, info: ValidationInfo) -> Weight:
        # per field, so the error names controller.R and is reported with the others
        return _check_weight(w, definite=info.field_name in ("R", "P"))


class LimitSettings(StrictModel):
    """Input and state bounds (paper Section IV-A)."""

    tau_max: PositiveVec6 = [600.0, 600.0, 600.0, 300.0, 300.0, 300.0]
    """``|tau| <= tau_max``, N and N m."""
    velocity_max: PositiveVec3 = [1.5, 1.0, 0.5]
    """``|u|, |v|, |w|`` bounds, m/s."""
    theta_max: Annotated[float, Field(gt=0, lt=math.pi / 2)] = 1.0
    """``|theta|`` bound, rad (below pi/2, where J(eta) is singular)."""


#: A workspace extent: a half-width (``|x| <= a``) or ``[min, max]``, told apart by shape.
Interval = Annotated[
    Annotated[float, Tag("half-width")]
    | Annotated[list[float], Field(min_length=2, max_length=2), Tag("bounds")],
    Discriminator(lambda v: "bounds" if isinstance(v, list) else "half-width"),
]


class WorkspaceSettings(StrictModel):
    """Box the reachable reference ``r(k)`` must stay in: half-widths or ``[min, max]``, m."""

    x: Interval | None = None
    y: Interval | None = None
    z: Interval | None = None

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds on ``(x, y, z)``; ``-inf``/``inf`` where unbounded."""
        lo, hi = np.full(3, -np.inf), np.full(3, np.inf)
        for i, v in enumerate((self.x, self.y, self.z)):
            if v is None:
                continue
            if isinstance(v, list):
                lo[i], hi[i] = v
            else:
                lo[i], hi[i] = -abs(v), abs(v)
        return lo, hi

    @field_validator("x", "y", "z")
    @classmethod
    def _not_empty(cls, v: Interval | None) -> Interval | None:
        # per field, so the error names workspace.x
        if isinstance(v, list) and v[0] > v[1]:
            raise ValueError(f"empty interval [{v[0]}, {v[1]}]")
        if isinstance(v, float) and v < 0:
            raise ValueError("a half-width must not be negative")
        return v


def workspace_bounds(
    workspace: WorkspaceSettings | Mapping[str, Any] | None,
) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds on ``(x, y, z)``, m, of a workspace given as settings, as the
    dict a log's metadata holds (`WorkspaceSettings.model_dump`), or None (no box).

    Returns
    -------
    lo, hi : (3,) arrays
        ``-inf``/``inf`` where unbounded (everywhere for None).
    """
    if workspace is None:
        return np.full(3, -np.inf), np.full(3, np.inf)
    if not isinstance(workspace, WorkspaceSettings):
        workspace = WorkspaceSettings.model_validate(dict(workspace))
    return workspace.bounds()


class CurrentSettings(StrictModel):
    """Constant, irrotational ocean current."""

    enabled: bool = True
    velocity_ned: Vec3 = [0.2, 0.15, 0.1]
    """Earth-frame current ``v_c``, m/s."""


class WaveSettings(StrictModel):
    """Wave model, eqs. (10)-(11); the defaults are the paper's (`PAPER_WAVES`)."""

    enabled: bool = True
    independent: bool = PAPER_WAVES.independent
    """One signal for all six DoFs (the paper) or six independent signals."""
    xi: PositiveFloat = PAPER_WAVES.xi
    omega_e: PositiveFloat = PAPER_WAVES.omega_e
    """rad/s"""
    K_w: NonNegativeFloat = PAPER_WAVES.K_w
    sigma: NonNegativeFloat = PAPER_WAVES.sigma
    d_max: NonNegativeFloat = PAPER_WAVES.d_max
    """Bound of the Wiener bias, N and N m."""

    def parameters(self) -> WaveParameters:
        """The settings as the wave model takes them."""
        return WaveParameters(**self.model_dump(exclude={"enabled"}))


class DisturbanceSettings(StrictModel):
    """Ocean disturbances."""

    current: CurrentSettings = CurrentSettings()
    waves: WaveSettings = WaveSettings()


#: what each ``solver.preset`` sets: the fastest option that meets the closed-loop
#: acceptance figures (tests/test_closed_loop.py), the condensed QPs handed to DAQP
SOLVER_PRESETS: dict[str, dict[str, str]] = {
    "fast": {"name": "DAQP", "formulation": "condensed", "interface": "direct"},
}


class SolverSettings(StrictModel):
    """QP solver used by CVXPY for both problems."""

    preset: Literal["fast"] | None = None
    """``"fast"``: the fastest option (`SOLVER_PRESETS`); it sets ``name``,
    ``formulation`` and ``interface``, which may then only be given with the same values."""
    name: str = "CLARABEL"
    """Any installed CVXPY QP solver (``CLARABEL``, ``OSQP``, ``PIQP``, ...; see
    `auvctl.controller.solve.qp_solvers`), in any case."""
    options: dict[str, float | int | bool | str] = {}
    """Passed to the solver as keyword arguments; checked on a trivial QP before a run
    (`auvctl.controller.factory.check_solver`)."""
    formulation: Literal["sparse", "condensed"] = "sparse"
    """``sparse``: the stage-wise CVXPY problems that read like the paper; ``condensed``:
    the same QPs with the prediction eliminated (small dense QPs for active-set solvers)."""
    interface: Literal["cvxpy", "direct"] = "cvxpy"
    """``cvxpy``: every QP through CVXPY's compiled problem. ``direct``: the condensed QPs
    handed to DAQP without CVXPY (needs ``formulation = "condensed"``, ``name = "DAQP"``)."""
    skip_governor: bool = True
    """Skip the governor's QP when ``y^d(k)`` is reachable (exact; see VelocityFormMPC)."""
    governor_margin: Annotated[float, Field(ge=0, lt=0.5)] = 0.01
    """Fraction by which the governor (20) tightens the input, velocity and pitch bounds so
    that (22) keeps an interior around ``r(k)``."""

    @model_validator(mode="before")
    @classmethod
    def _apply_preset(cls, data: Any) -> Any:
        if not isinstance(data, dict) or data.get("preset") is None:
            return data
        preset = SOLVER_PRESETS.get(data["preset"]) if isinstance(data["preset"], str) else None
        if preset is None:
            return data  # the field's own check reports it
        for key, value in preset.items():
            given = data.get(key)
            if given is not None and (given.strip().upper() if key == "name" and
                                      isinstance(given, str) else given) != value:
                # an explicit key that contradicts the preset is an error, not overridden
                raise KeyedValueError(key, f"{given!r} contradicts preset = "
                                           f"{data['preset']!r}, which sets {key} = "
                                           f"{value!r}; give one of them")
        # whether DAQP is installed is asked with the other solver checks, before the run
        # (`auvctl.controller.factory.check_solver`)
        return {**data, **preset}

    @field_validator("name")
    @classmethod
    def _upper_case(cls, name: str) -> str:
        # whether the solver is installed and takes these options is asked when the run is
        # built (`auvctl.controller.factory.check_solver`): the schema does not load solvers
        return name.strip().upper()

    @model_validator(mode="after")
    def _direct_interface(self) -> SolverSettings:
        if self.interface == "direct" and (self.formulation != "condensed"
                                           or self.name != "DAQP"):
            raise KeyedValueError("interface", 'interface = "direct" needs formulation = '
                                  '"condensed" and name = "DAQP"')
        return self


# --- beyond the paper (SPEC §8): sensors and a plant that differs from the model --------


class MeasurementSettings(StrictModel):
    """Sensors between the plant and the controller (default off: the controller gets the
    true state). ``z = x + bias + noise_scale * noise_std * n``, ``n`` white, N(0, I)."""

    enabled: bool = False
    profile: Literal["S1"] | None = None
    """A reference sensor profile for the noise (`auvctl.sensors.SENSOR_PROFILES`), instead
    of ``noise_std_eta`` and ``noise_std_nu``."""
    noise_scale: NonNegativeFloat = 1.0
    """Multiplies the noise standard deviations (the profile's or the given ones), e.g.
    0.5 or 2 for half or twice S1. The bias is not scaled."""
    noise_std_eta: NonNegativeVec6 | None = None
    """Noise standard deviation of ``eta``, m, m, m, rad, rad, rad (default: none)."""
    noise_std_nu: NonNegativeVec6 | None = None
    """Noise standard deviation of ``nu``, m/s x3, rad/s x3 (default: none)."""
    bias_eta: Vec6 = [0.0] * 6
    """Constant bias of the measured ``eta``, m and rad."""
    bias_nu: Vec6 = [0.0] * 6
    """Constant bias of the measured ``nu``, m/s and rad/s."""

    @model_validator(mode="after")
    def _profile_or_values(self) -> MeasurementSettings:
        if self.profile is not None:
            for key in ("noise_std_eta", "noise_std_nu"):
                if getattr(self, key) is not None:
                    raise KeyedValueError(key, f"give either profile = {self.profile!r} or "
                                               "noise_std_eta / noise_std_nu, not both")
        return self

    def noise_std(self) -> np.ndarray:
        """Standard deviation per component of ``[eta; nu]`` (12,), with ``noise_scale``."""
        if self.profile is not None:
            eta, nu = SENSOR_PROFILES[self.profile]
        else:
            eta = self.noise_std_eta or [0.0] * 6
            nu = self.noise_std_nu or [0.0] * 6
        return self.noise_scale * np.concatenate((eta, nu)).astype(float)

    def bias(self) -> np.ndarray:
        """Constant bias per component of ``[eta; nu]`` (12,)."""
        return np.concatenate((self.bias_eta, self.bias_nu)).astype(float)


class PlantScale(StrictModel):
    """Multipliers on the plant's vehicle parameters (`auvctl.vehicle.SCALED_KEYS` says
    exactly which keys each touches); dimensionless, each > 0."""

    mass: PositiveFloat = 1.0
    """``m`` and ``W`` together (``W = m g``): mass terms of ``M_RB`` and the weight."""
    inertia: PositiveFloat = 1.0
    """``I_xx, I_yy, I_zz``."""
    added_mass: PositiveFloat = 1.0
    """Every added-mass derivative: all of ``M_A``."""
    damping: PositiveFloat = 1.0
    """Every quadratic damping derivative: all of ``D_coef``."""
    buoyancy: PositiveFloat = 1.0
    """``B`` alone (net buoyancy ``B - W`` and the restoring moments change)."""


class PlantSettings(StrictModel):
    """The simulated plant, when it differs from the controller's model (default: the
    scenario's ``vehicle`` unscaled, the paper's ideal case)."""

    vehicle: str | None = None
    """Shipped vehicle name or path to a vehicle TOML file for the plant (default: the
    scenario's ``vehicle``, which the controller always uses)."""
    scale: PlantScale = PlantScale()

    @property
    def is_model(self) -> bool:
        """The plant is the controller's vehicle unchanged."""
        return self.vehicle is None and self.scale == PlantScale()

    def build_vehicle(self, model_vehicle: str) -> Vehicle:
        """The plant's vehicle: ``vehicle`` (or ``model_vehicle``) times the scales.

        Raises
        ------
        InputError
            The vehicle file is bad, or the scaled vehicle is not valid.
        """
        base = load_vehicle(self.vehicle or model_vehicle)
        return scale_vehicle(base, self.scale.model_dump(), f"{base.name} scaled by [plant.scale]")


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
        if factor != 1.0 and SCALED_KEYS[name][0] in tables:
            return name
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
    """Sensor noise and bias (SPEC §8; default off)."""
    estimator: EstimatorSettings = EstimatorSettings()
    """State estimator between sensors and controller (SPEC §8; default none)."""
    plant: PlantSettings = PlantSettings()
    """The simulated plant when it differs from the model (SPEC §8; default the model)."""

    @model_validator(mode="after")
    def _plant_vehicle_valid(self) -> Scenario:
        # checked here, with the other keys, so a bad scale is exit 2 naming plant.scale.X
        if not self.plant.is_model:
            problem = _plant_problem(self.plant, self.vehicle)
            if problem is not None:
                raise KeyedValueError(f"plant.{problem[0]}", problem[1])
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
        if (self.controller.type == "baseline" and self.solver.interface == "direct"
                and self.solver.preset is None):
            raise KeyedValueError("solver.interface", 'interface = "direct" solves the '
                                  "proposed controller's condensed QPs; the baseline's QP "
                                  'goes through CVXPY (interface = "cvxpy")')
        return self

    def to_toml(self) -> str:
        """The resolved scenario (defaults filled in) as TOML text; loading it gives back an
        equal scenario."""
        return tomli_w.dumps(self.model_dump(mode="json", exclude_none=True))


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


def apply_overrides(data: dict[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    """Apply ``KEY=VALUE`` overrides to raw scenario data (a deep copy is returned)."""
    out = copy.deepcopy(data)
    for item in overrides:
        parts, value = parse_override(item)
        node = out
        for p in parts[:-1]:
            nxt = node.get(p)
            if nxt is None:
                nxt = node[p] = {}
            elif not isinstance(nxt, dict):
                raise InputError("--set", [Problem(".".join(parts), f"{p!r} is not a table")])
            node = nxt
        node[parts[-1]] = value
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
    """The log's root attributes of SPEC §8 for a run: the plant's vehicle (its name and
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
