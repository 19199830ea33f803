"""From a scenario to a finished run: build vehicle, environment, reference and controller,
then close the loop (the data flow of the package in one place)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from auvctl import __version__
from auvctl.controller.base import Controller
from auvctl.controller.factory import build_controller, check_solver
from auvctl.environment import WaveModel
from auvctl.errors import InputError, Problem
from auvctl.estimator.base import Estimator
from auvctl.faults import faults_from
from auvctl.jit import kernels_from
from auvctl.reference import Docking, Reference, Spiral, SpiralReference, Waypoints
from auvctl.scenario import LoadedScenario, Scenario, observer_metadata
from auvctl.sensors import MeasurementModel, measurement_rng
from auvctl.simulator import (
    COMPILE_AFTER,
    Plant,
    RowCallback,
    SimulationResult,
    StepCallback,
    simulate,
)
from auvctl.stiffness import WAVE_SIGMAS, restoring_bound, stable_substeps, stiffest_rate
from auvctl.vehicle import Vehicle, load_vehicle

#: most RK4 sub-steps per interval `plant_substeps` gives a plant (h = 5 us at Ts = 0.1 s,
#: some minutes of compiled plant per 500-s run); a plant that needs more is refused
MAX_SUBSTEPS = 20_000


def build_reference(s: Scenario) -> Reference:
    """The scenario's desired trajectory ``y^d(k)``."""
    ref = s.reference
    if isinstance(ref, SpiralReference):
        traj = Spiral(
            radius=ref.radius,
            omega=ref.omega,
            climb_rate=ref.climb_rate,
            t_end=ref.t_end,
            center=tuple(ref.center),
            attitude=tuple(ref.attitude),
        )
    else:
        traj = Waypoints(np.asarray(ref.points, dtype=float), ref.speed, tuple(ref.attitude))
    docking = None
    if ref.docking is not None:
        docking = Docking(np.asarray(ref.docking.pose, dtype=float), ref.docking.speed)
    return Reference(traj, s.simulation.Ts, docking)


def build_plant(s: Scenario, vehicle: Vehicle, substeps: int | None = None) -> Plant:
    """Vehicle plus current and waves; the waves' randomness from one generator seeded by
    ``simulation.seed`` (the sensors draw from a stream of their own, `build_sensor`).

    Parameters
    ----------
    s : Scenario
    vehicle : Vehicle
        The plant's vehicle (`plant_vehicle`), which may differ from the controller's.
    substeps : int, optional
        RK4 sub-steps per interval the plant is integrated with (`plant_substeps`; the
        waves advance at that sub-step); default ``simulation.substeps``.
    """
    n = s.simulation.substeps if substeps is None else int(substeps)
    w = s.disturbance.waves
    rng = np.random.default_rng(s.simulation.seed)
    h = s.simulation.Ts / n
    waves = WaveModel(w.parameters(), h, rng, enabled=w.enabled)
    c = s.disturbance.current
    current = np.asarray(c.velocity_ned, dtype=float) if c.enabled else None
    # the numpy path's head start is worth its import saving only for cheap intervals: a
    # plant of many sub-steps goes to the kernel (the same numbers) sooner
    compile_after = kernels_from(s.simulation.steps,
                                 min(COMPILE_AFTER, max(1, COMPILE_AFTER * 10 // n)))
    return Plant(vehicle, waves, current, compile_after=compile_after)


def force_bound(s: Scenario, vehicle: Vehicle) -> np.ndarray:
    """Largest generalised force on each DoF of the plant: ``limits.tau_max`` (for a
    vehicle with thrusters ``|T| max(|f_min|, |f_max|)``), plus the waves (the bias bound
    and `WAVE_SIGMAS` standard deviations of the filter) when on, plus the restoring
    forces' bound (N, N m)."""
    thr = vehicle.thrusters
    tau_max = (np.asarray(s.limits.tau_max, dtype=float) if thr is None
               else np.abs(thr.T) @ np.maximum(np.abs(thr.f_min), np.abs(thr.f_max)))
    F = tau_max + restoring_bound(vehicle)
    w = s.disturbance.waves
    if w.enabled:
        p = w.parameters()
        F = F + (p.d_max + WAVE_SIGMAS * p.stationary_std)
    return F


def plant_substeps(loaded: LoadedScenario, plant: Vehicle, model: Vehicle) -> int:
    """RK4 sub-steps per interval for the plant: ``simulation.substeps``, raised for a plant
    other than the model to what RK4's stability needs (`auvctl.stiffness`).

    The model's own plant keeps the configured count, whatever it is: the scenario's author
    chose it for that vehicle (every nominal run is as before, bit for bit, a deliberately
    coarse one included). A ``[plant]`` vehicle, drawn by a study say, can be far stiffer
    (a nearly singular ``M``); its count is at least ``stable_substeps`` of its stiffest
    rate over the velocity envelope, and the configured count stays a lower bound.

    Raises
    ------
    InputError
        The plant needs more than `MAX_SUBSTEPS` (key ``plant``).
    """
    s = loaded.scenario
    n = s.simulation.substeps
    if plant is model:
        return n
    rate = stiffest_rate(plant, force_bound(s, plant))
    need = stable_substeps(rate, s.simulation.Ts)
    if need > MAX_SUBSTEPS:
        eig = float(np.linalg.eigvalsh(plant.M).min())
        raise InputError(loaded.origin, [Problem(
            "plant", f"the plant is too stiff to simulate: its fastest mode, "
                     f"{rate:.4g} 1/s (M's smallest eigenvalue {eig:.3g}, nearly singular), "
                     f"needs {need} RK4 sub-steps per interval, more than {MAX_SUBSTEPS} (a "
                     f"smaller simulation.Ts needs proportionally fewer)")])
    return max(n, need)


def plant_vehicle(s: Scenario, vehicle: Vehicle) -> Vehicle:
    """The simulated plant's vehicle: ``vehicle`` (the controller's model) unless
    ``[plant]`` gives another file or scales (docs/scenario.md#plant)."""
    return vehicle if s.plant.is_model else s.plant.build_vehicle(s.vehicle)


def scenario_substeps(loaded: LoadedScenario) -> int:
    """`plant_substeps` of a loaded scenario (the sub-steps its run integrates with)."""
    s = loaded.scenario
    vehicle = load_vehicle(s.vehicle)
    return plant_substeps(loaded, plant_vehicle(s, vehicle), vehicle)


def build_sensor(s: Scenario) -> MeasurementModel | None:
    """The scenario's sensors, or None when ``measurement.enabled`` is false (the
    controller then gets the true state)."""
    m = s.measurement
    if not m.enabled:
        return None
    return MeasurementModel(m.noise_std(), m.bias(), measurement_rng(s.simulation.seed))


def build_estimator(s: Scenario, vehicle: Vehicle) -> Estimator | None:
    """The scenario's state estimator, or None for ``estimator.type = "none"``.

    Parameters
    ----------
    s : Scenario
    vehicle : Vehicle
        The controller's model (the estimator knows the model, not the plant).
    """
    if s.estimator.type == "none":
        return None
    if s.estimator.type == "ekf":
        from auvctl.estimator.ekf import ExtendedKalmanFilter  # numpy-heavy; only when used

        return ExtendedKalmanFilter.from_scenario(s, vehicle)
    raise ValueError(f"unknown estimator type {s.estimator.type!r}")  # pragma: no cover


@dataclass
class Run:
    """Everything built from one scenario, ready to simulate.

    ``vehicle`` is the controller's model; ``plant.vehicle`` the simulated one (the same
    object unless ``[plant]`` says otherwise).
    """

    loaded: LoadedScenario
    vehicle: Vehicle
    reference: Reference
    plant: Plant
    controller: Controller
    sensor: MeasurementModel | None = None
    estimator: Estimator | None = None
    substeps: int = 0
    """RK4 sub-steps per interval of the plant (`plant_substeps`); 0: the configured."""

    @property
    def scenario(self) -> Scenario:
        return self.loaded.scenario


def build_run(loaded: LoadedScenario, controller: Controller | None = None) -> Run:
    """Build the parts of a run; ``controller`` replaces the scenario's (tests, bench).

    Raises
    ------
    InputError
        The scenario's solver is not installed or rejects its options (`check_solver`).
    """
    s = loaded.scenario
    if controller is None:
        check_solver(s, loaded.origin)
    vehicle = load_vehicle(s.vehicle)
    reference = build_reference(s)
    pv = plant_vehicle(s, vehicle)
    check_plant_thrusters(loaded, pv, vehicle)
    substeps = plant_substeps(loaded, pv, vehicle)
    plant = build_plant(s, pv, substeps)
    if controller is None:
        controller = build_controller(s, vehicle, reference)
    check_known_faults(loaded, controller)
    return Run(loaded, vehicle, reference, plant, controller, build_sensor(s),
               build_estimator(s, vehicle), substeps)


def check_plant_thrusters(loaded: LoadedScenario, plant: Vehicle, model: Vehicle) -> None:
    """The plant takes the controller's input: both vehicles have thrusters, as many, or
    neither has.

    Raises
    ------
    InputError
        They differ (key ``plant.vehicle``).
    """
    count = [None if v.thrusters is None else v.thrusters.n for v in (plant, model)]
    if count[0] != count[1]:
        says = ["no thrusters" if c is None else f"{c} thrusters" for c in count]
        raise InputError(loaded.origin, [Problem(
            "plant.vehicle", f"the plant's vehicle has {says[0]}, the controller's model "
                             f"{says[1]}: the plant is driven by the controller's input")])


def check_known_faults(loaded: LoadedScenario, controller: Controller) -> None:
    """A fault the controller is to be told of needs a controller that can be
    (``set_input_bounds``, the Controller contract).

    Raises
    ------
    InputError
        A known fault and a controller without it (key ``faults[i].known``).
    """
    if getattr(controller, "set_input_bounds", None) is not None:
        return
    for i, f in enumerate(loaded.scenario.faults):
        if f.known:
            raise InputError(loaded.origin, [Problem(
                f"faults[{i}].known", f"the {type(controller).__name__} controller cannot "
                                      "be told of a fault (it has no set_input_bounds)")])


def limits_metadata(s: Scenario, vehicle: Vehicle) -> dict[str, Any]:
    """The scenario's ``[limits]`` as they apply to a run of the controller's model
    ``vehicle`` (the run's metadata, read by the metrics and the figures): for a vehicle
    with thrusters without ``tau_max``, which it does not take (their force bounds bound
    the input: the metadata's ``thrusters``, the log's ``/thrusters``)."""
    limits = s.limits.model_dump()
    if vehicle.thrusters is not None:
        del limits["tau_max"]
    return limits


def thruster_metadata(vehicle: Vehicle) -> dict[str, Any] | None:
    """The thruster table of a run's metadata (the log's ``/thrusters``): ``names``, ``T``
    (6 lists of n), ``f_min``, ``f_max`` (N) and ``time_constant`` (s); None without
    thrusters."""
    thr = vehicle.thrusters
    if thr is None:
        return None
    return {"names": list(thr.names), "T": thr.T.tolist(), "f_min": thr.f_min.tolist(),
            "f_max": thr.f_max.tolist(), "time_constant": thr.time_constant.tolist()}


def obstacle_metadata(s: Scenario, vehicle: Vehicle) -> dict[str, Any] | None:
    """The obstacles of a run's metadata (the log's ``/obstacles``, read by the metrics and
    the figures): ``obstacles`` (the ``[[obstacles]]`` tables as given), ``hull_radius``
    (the controller's vehicle's, m) and ``margin`` (m); None without obstacles."""
    if not s.obstacles:
        return None
    return {"obstacles": [o.model_dump() for o in s.obstacles],
            "hull_radius": float(vehicle.spec.hull_radius),
            "margin": float(s.avoidance.margin)}


def run_scenario(
    loaded: LoadedScenario,
    on_step: StepCallback | None = None,
    controller: Controller | None = None,
    run: Run | None = None,
    on_row: RowCallback | None = None,
) -> SimulationResult:
    """Simulate a loaded scenario.

    Parameters
    ----------
    loaded : LoadedScenario
    on_step : callable, optional
        Progress callback, see `auvctl.simulator.simulate`.
    controller : Controller, optional
        Use this controller instead of the scenario's.
    run : Run, optional
        Parts already built by `build_run` (the bench times them); ``controller`` is then
        ignored.
    on_row : callable, optional
        Called with each complete row (`auvctl.simulator.simulate`; the live view).

    Returns
    -------
    SimulationResult
        With ``metadata`` holding what the log's root attributes need.
    """
    if run is None:
        run = build_run(loaded, controller)
    s = run.scenario
    x0 = np.concatenate((s.initial.eta, s.initial.nu))
    substeps = run.substeps or s.simulation.substeps
    res = simulate(
        run.plant, run.controller, x0, s.simulation.Ts, s.simulation.steps,
        substeps, on_step, sensor=run.sensor, estimator=run.estimator,
        faults=faults_from(s.faults), on_row=on_row,
    )
    res.metadata = {
        "auvctl_version": __version__,
        "scenario": loaded.text,
        "scenario_name": s.name,
        "source": loaded.source,
        "overrides": list(loaded.overrides),
        "seed": s.simulation.seed,
        "controller": s.controller.type if controller is None else type(controller).__name__,
        "vehicle": run.vehicle.name,
        "Ts": s.simulation.Ts,
        "substeps": substeps,
        "limits": limits_metadata(s, run.vehicle),
        "workspace": None if s.workspace is None else s.workspace.model_dump(),
        "preview": bool(s.controller.preview) and s.controller.type == "velocity",
        "scheduling": s.controller.scheduling if s.controller.type == "velocity" else "",
        **observer_metadata(s, run.plant.vehicle.name),
        # the plant's thrusters (the command's tau = T F) and the faults: read by the
        # metrics and the figures; in the log as /thrusters and the stored scenario
        "thrusters": thruster_metadata(run.plant.vehicle),
        "faults": [f.model_dump() for f in s.faults],
        "obstacles": obstacle_metadata(s, run.vehicle),
    }
    return res

