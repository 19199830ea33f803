"""HDF5 run logs (docs/log.md): `write_log` a `SimulationResult`, `read_log` it back.

A log is one HDF5 file per run. Every dataset carries ``units`` and ``long_name``; the
(n, 6) datasets carry ``columns``. Every axis of every dataset has a named HDF5 dimension
scale (netCDF-4's dimensions): ``/time``, the columns (``/dof`` = x..psi, ``/dof_nu`` =
u..r, ``/dof_tau`` = X..N, as labels) and ``/horizon`` (j = 1..N of ``/prediction/dnu``),
hard-linked into each group that uses them, so each group opens on its own with named,
labelled dimensions: ``xarray.open_dataset(path, engine="h5netcdf", group="state")``. The root
attributes ``format = "auvctl-log"`` and ``schema_version`` let `read_log` recognise its
own files and refuse others with a clear message.

Schema versions: 1 had the time scale only (a column axis without one, which xarray
refuses) and kept a solve's wall time in ``/solver/<qp>/time``; 2 adds the scales and
names that dataset ``solve_time`` (``time`` is the dimension); 2 also adds
``/input/tau_clipped`` (what the clip of a solver-tolerance overshoot of ``tau_max`` added),
``/solver/<qp>/message`` (why a solve's answer was not used as is; ``""`` when there is
nothing to say) and (docs/log.md#versions) the optional ``/measurement/{eta,nu}`` and
``/estimate/{eta,nu}`` (written when the run had sensors or an estimator) and the root
attributes ``plant_vehicle``, ``plant_vehicle_file``, ``plant_scale``, ``measurement`` and
``estimator`` (JSON text). A run of a vehicle with thrusters adds, optional as those are,
``/input/thrust``, ``/input/thrust_clipped`` and ``/input/thrust_actual`` on a ``thruster``
dimension (labels ``T1..Tn``), the thruster table ``/thrusters`` and the run's events
``/events`` (thruster faults; the vehicle stuck at an obstacle and free again) on an
``event`` dimension: a log without thrusters is the same as before them, and an older
reader of version 2 reads the rest of one with them. A run with obstacles adds, as
optional, ``/obstacles``: the obstacles as given (on an ``obstacle`` dimension), the hull
radius and margin as attributes, and the avoidance's series per step (on a ``slot``
dimension). `read_log` reads both versions.

Writing is atomic: the log is written to a temporary file in the destination folder and
renamed over the destination only once it is complete, so an existing log of the same name
is never damaged by a failed or interrupted write.
"""

from __future__ import annotations

import datetime as _dt
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import h5py
import numpy as np

from auvctl import __version__
from auvctl.controller.base import Fallback, SolveStatus
from auvctl.errors import AuvctlError, InputError, Problem
from auvctl.files import atomic_write
from auvctl.kinematics import ETA_COLUMNS, NU_COLUMNS, TAU_COLUMNS
from auvctl.simulator import (
    OBSTACLE_FIELDS,
    SOLVER_FIELDS,
    SOLVER_MESSAGE,
    Event,
    SimulationResult,
)

if TYPE_CHECKING:
    from auvctl.scenario import LoadedScenario

#: value of the root attribute ``format`` of every auvctl log
LOG_FORMAT = "auvctl-log"
#: schema of the logs this version writes; `read_log` reads versions up to this one
SCHEMA_VERSION = 2

ETA_UNITS = "m, m, m, rad, rad, rad"
NU_UNITS = "m/s, m/s, m/s, rad/s, rad/s, rad/s"
TAU_UNITS = "N, N, N, N m, N m, N m"

# path -> (SimulationResult field, columns, units, long_name) of the (n, 6) series
_SERIES: dict[str, tuple[str, tuple[str, ...], str, str]] = {
    "state/eta": ("eta", ETA_COLUMNS, ETA_UNITS, "position and orientation eta(k), NED"),
    "state/nu": ("nu", NU_COLUMNS, NU_UNITS, "body-fixed velocity nu(k)"),
    "reference/desired": ("desired", ETA_COLUMNS, ETA_UNITS, "desired output y^d(k)"),
    "reference/reachable": ("reachable", ETA_COLUMNS, ETA_UNITS,
                            "reachable reference r(k) tracked by the MPC"),
    "input/tau": ("tau", TAU_COLUMNS, TAU_UNITS,
                  "input tau(k), held on [t_k, t_k+1)"),
    "disturbance/tau_wave": ("tau_wave", TAU_COLUMNS, TAU_UNITS, "wave force at t_k"),
    "disturbance/current_body": ("current_body", NU_COLUMNS, NU_UNITS,
                                 "ocean current in the body frame nu_c at t_k"),
}

# the same for the optional series (schema 2), written when the run has them
_OBSERVER_SERIES: dict[str, tuple[str, tuple[str, ...], str, str]] = {
    "measurement/eta": ("measured_eta", ETA_COLUMNS, ETA_UNITS,
                        "measured eta z(k) given to the estimator or controller"),
    "measurement/nu": ("measured_nu", NU_COLUMNS, NU_UNITS,
                       "measured nu z(k) given to the estimator or controller"),
    "estimate/eta": ("estimated_eta", ETA_COLUMNS, ETA_UNITS,
                     "estimated eta x_hat(k) given to the controller"),
    "estimate/nu": ("estimated_nu", NU_COLUMNS, NU_UNITS,
                    "estimated nu x_hat(k) given to the controller"),
}

#: root attributes of schema 2 (JSON text but ``plant_vehicle*``), from the run's metadata;
#: a version-1 log gets them from its stored scenario
_OBSERVER_ATTRS = ("plant_vehicle", "plant_vehicle_file", "plant_scale", "measurement",
                   "estimator")

#: the labelled axes of a log: dimension -> (labels, long_name). A dataset described with
#: ``columns`` equal to one of these label sets gets that dimension on its last axis
#: (`_attach_dimensions`): a new kind of column is declared here, once.
COLUMN_DIMENSIONS: dict[str, tuple[tuple[str, ...], str]] = {
    "dof": (ETA_COLUMNS, "component of eta: position and orientation, NED"),
    "dof_nu": (NU_COLUMNS, "component of nu: body-fixed linear and angular velocity"),
    "dof_tau": (TAU_COLUMNS, "component of tau: body-fixed force and moment"),
    # a run with obstacles only (scales are made on first use: other logs have neither)
    "position": (("x", "y", "z"), "component of a position or velocity, NED"),
    "z_end": (("z_top", "z_bottom"), "end of a cylinder's depth span, NED"),
}
# the middle axis of the (n, N, 6) prediction
HORIZON = "horizon"
#: the thrusters' axis (optional): labels ``T1..Tn`` of the run's vehicle
THRUSTER = "thruster"
THRUSTER_LONG_NAME = "thruster, numbered T1..Tn as the vehicle file lists them"
#: the axis of ``/events`` (optional), numbered from 1 in the order of the run
EVENT = "event"
#: the obstacles' axis (optional): their index in ``[[obstacles]]``, from 0 (as the slots
#: name them)
OBSTACLE = "obstacle"
#: the slots of the obstacle rows' block (optional), numbered from 1
SLOT = "slot"
#: the numbered dimensions: name -> (first number, long_name); units "1"
_NUMBERED: dict[str, tuple[int, str]] = {
    HORIZON: (1, "prediction step j of Delta nu(k+j|k)"),
    EVENT: (1, "event number, in the order of the run"),
    OBSTACLE: (0, "obstacle, its index in [[obstacles]] (from 0)"),
    SLOT: (1, "slot of the obstacle rows' block"),
}

# path -> (SimulationResult field, long_name) of the optional (n, m) thruster series
_THRUST_SERIES: dict[str, tuple[str, str]] = {
    "input/thrust": ("thrust", "thruster force command F(k), held on [t_k, t_k+1); "
                               "tau(k) = T F(k)"),
    "input/thrust_clipped": ("thrust_clipped", "added to F(k) by the controller's clip to "
                                               "its thruster bounds: thrust - "
                                               "thrust_clipped is the planned command"),
    "input/thrust_actual": ("thrust_actual", "the plant's actual thruster forces at t_k "
                                             "(after the lags and that step's faults)"),
}
# the thruster table (with the thruster series): metadata key -> (dataset, units, long_name)
_THRUSTER_TABLE: dict[str, tuple[str, str, str]] = {
    "T": ("thrusters/allocation", "1, 1, 1, m, m, m",
          "allocation matrix T, tau = T F: column i = [d_i; r_i x d_i]"),
    "f_min": ("thrusters/f_min", "N", "lower force bound of the vehicle file"),
    "f_max": ("thrusters/f_max", "N", "upper force bound of the vehicle file"),
    "time_constant": ("thrusters/time_constant", "s", "first-order lag of the force "
                                                      "(0: none)"),
}
# the events (optional): Event field -> (dataset, units, long_name)
_EVENTS: dict[str, tuple[str, str, str]] = {
    "time": ("events/t", "s", "t_k of the step the event took effect at"),
    "kind": ("events/kind", "1", "what it is"),  # the kinds of the log follow (`_write_events`)
    "text": ("events/text", "1", "what happened"),
}
# the obstacles as given (optional): ObstacleSettings key -> (units, long_name), in
# /obstacles/<key>
_OBSTACLE_TABLE: dict[str, tuple[str, str]] = {
    "shape": ("1", "sphere or cylinder (vertical: its axis along NED z)"),
    "center": ("m", "centre at t = 0, NED, as given (a cylinder's axis [x, y]: z NaN "
                    "when not given, unused)"),
    "radius": ("m", "radius"),
    "velocity": ("m/s", "constant velocity, NED"),
    "z_range": ("m", "[z_top, z_bottom] a cylinder spans at t = 0 (-inf, inf: not given, "
                     "every depth)"),
}
# the obstacle series (optional): path -> (SimulationResult field, units, long_name)
_OBSTACLE_SERIES: dict[str, tuple[str, str, str]] = {
    "obstacles/slots": ("obstacle_slots", "1", "the obstacle of each slot of the rows' "
                                               "block (its index; -1: unused slot)"),
    "obstacles/active_rows": ("obstacle_active_rows", "1", "rows of the slot holding with "
                                                           "equality in the applied plan"),
    "obstacles/slack": ("obstacle_slack", "m", "the MPC's slack of the slot"),
    "obstacles/aim": ("obstacle_aim", "m", "the position the governor aimed at, NED"),
    "obstacles/stuck": ("obstacle_stuck", "1", "the controller's stuck flag"),
}
assert tuple(f for f, *_ in _OBSTACLE_SERIES.values()) == OBSTACLE_FIELDS
#: the dimensions of the datasets whose axes are not (time, the dimension of ``columns``)
_FIXED_DIMENSIONS: dict[str, tuple[str, ...]] = {
    "thrusters/allocation": ("dof_tau", THRUSTER),
    **{path: (THRUSTER,) for key, (path, *_) in _THRUSTER_TABLE.items() if key != "T"},
    **{path: (EVENT,) for path, *_ in _EVENTS.values()},
    "obstacles/shape": (OBSTACLE,),
    "obstacles/center": (OBSTACLE, "position"),
    "obstacles/radius": (OBSTACLE,),
    "obstacles/velocity": (OBSTACLE, "position"),
    "obstacles/z_range": (OBSTACLE, "z_end"),
    **{f"obstacles/{key}": ("time", SLOT) for key in ("slots", "active_rows", "slack")},
}

# per-QP field -> (units, long_name)
_SOLVER: dict[str, tuple[str, str]] = {
    "status": ("1", "solve status"),
    "fallback": ("1", "fallback used instead of the solver's answer"),
    "time": ("s", "wall time of the solve call (with a re-solve's, see message)"),
    "iterations": ("1", "solver iterations (-1: unknown or not solved; with a re-solve's)"),
    "objective": ("1", "optimal objective (NaN: not solved)"),
}
_CODES = {"status": SolveStatus, "fallback": Fallback}


def _solver_dataset(key: str, version: int = SCHEMA_VERSION) -> str:
    """Name of the dataset of per-QP field ``key`` in a log of schema ``version``: from
    version 2 the wall time is ``solve_time``, as ``time`` names the dimension."""
    return "solve_time" if key == "time" and version >= 2 else key

_ROOT_ATTRS = ("auvctl_version", "scenario", "overrides", "seed", "controller", "created",
               "complete", "stop_reason")


def _set_flags(ds: h5py.Dataset, enum: type) -> None:
    # CF convention for coded values: flag_values[i] means flag_meanings.split()[i]
    ds.attrs["flag_values"] = np.array([int(m) for m in enum], dtype=ds.dtype)
    ds.attrs["flag_meanings"] = " ".join(m.name for m in enum)


def _describe(ds: h5py.Dataset, units: str, long_name: str,
              columns: tuple[str, ...] | None = None) -> None:
    ds.attrs["units"] = units
    ds.attrs["long_name"] = long_name
    if columns is not None:
        ds.attrs["columns"] = list(columns)


def _scale(f: h5py.File, name: str, data: np.ndarray, units: str | None,
           long_name: str) -> h5py.Dataset:
    """The root dimension scale ``name``, made on first use."""
    if name in f:
        return f[name]
    ds = f.create_dataset(name, data=data)
    if units is not None:
        ds.attrs["units"] = units
    ds.attrs["long_name"] = long_name
    ds.make_scale(name)
    return ds


def _dimensions(ds: h5py.Dataset, column_dims: dict[str, tuple[tuple[str, ...], str]]
                ) -> tuple[str, ...]:
    """The dimensions of a logged dataset: those of `_FIXED_DIMENSIONS`, else time, then
    ``horizon`` for a prediction, then the dimension its ``columns`` name
    (``column_dims``: `COLUMN_DIMENSIONS` and the log's thrusters)."""
    fixed = _FIXED_DIMENSIONS.get(ds.name.lstrip("/"))
    if fixed is not None:
        return fixed
    dims = ["time"]
    if ds.ndim == 3:
        dims.append(HORIZON)
    if ds.ndim >= 2:
        columns = tuple(str(c) for c in ds.attrs.get("columns", ()))
        dim = next((d for d, (labels, _) in column_dims.items() if labels == columns),
                   None)
        if dim is None:  # a writer's bug: xarray would refuse the whole group
            raise ValueError(f"{ds.name}: columns {columns} are not in COLUMN_DIMENSIONS")
        dims.append(dim)
    if len(dims) != ds.ndim:
        raise ValueError(f"{ds.name}: no dimensions known for shape {ds.shape}")
    return tuple(dims)


def _attach_dimensions(f: h5py.File, thrusters: tuple[str, ...] = ()) -> None:
    """Give every axis of every dataset its dimension scale, each axis labelled by its
    dimension's name. The scales are root datasets (``/time``, ``/dof``, ...), hard-linked
    into each group that uses them: one copy of the data, and a group opened alone (xarray's
    ``group=``) still has its coordinates. ``thrusters``: the labels of the ``thruster``
    dimension (none: the log has no thrusters)."""
    column_dims = dict(COLUMN_DIMENSIONS)
    if thrusters:
        column_dims[THRUSTER] = (tuple(thrusters), THRUSTER_LONG_NAME)
    datasets: list[h5py.Dataset] = []
    f.visititems(lambda _, o: datasets.append(o)
                 if isinstance(o, h5py.Dataset) and not o.is_scale else None)
    for ds in datasets:
        group = ds.parent
        for axis, dim in enumerate(_dimensions(ds, column_dims)):
            if dim == "time":
                scale = f["time"]
            elif dim in _NUMBERED:
                first, long_name = _NUMBERED[dim]
                scale = _scale(f, dim, np.arange(first, first + ds.shape[axis]), "1",
                               long_name)
            else:
                labels, long_name = column_dims[dim]
                scale = _scale(f, dim, np.array(labels, dtype=h5py.string_dtype()), None,
                               long_name)
            if dim not in group:
                group[dim] = scale  # a hard link, not a copy
            elif group[dim] != scale:
                raise ValueError(f"{group[dim].name}: a dataset has the name of dimension "
                                 f"{dim!r}")
            ds.dims[axis].attach_scale(scale)
            ds.dims[axis].label = dim


def _write_series(f: h5py.File, res: SimulationResult) -> None:
    """``/time`` (the time scale) and the (n, 6) series, the optional ones when the run
    has them, ``/input/tau_clipped`` and ``/state/degraded``."""
    time = f.create_dataset("time", data=np.asarray(res.time, dtype=float))
    _describe(time, "s", "time t_k = k Ts")
    time.make_scale("time")

    for path, (name, columns, units, long_name) in _SERIES.items():
        ds = f.create_dataset(path, data=np.asarray(getattr(res, name), dtype=float))
        _describe(ds, units, long_name, columns)
    for path, (name, columns, units, long_name) in _OBSERVER_SERIES.items():
        if getattr(res, name) is not None:
            ds = f.create_dataset(path, data=np.asarray(getattr(res, name), dtype=float))
            _describe(ds, units, long_name, columns)

    # schema 2: what the clip of a solver-tolerance overshoot of tau_max added
    clipped = res.tau_clipped if res.tau_clipped is not None else np.zeros((res.n, 6))
    ds = f.create_dataset("input/tau_clipped", data=np.asarray(clipped, dtype=float))
    _describe(ds, TAU_UNITS, "added to tau(k) by the clip to |tau| <= tau_max (at most "
              "1e-6 tau_max): tau - tau_clipped is the planned input", TAU_COLUMNS)

    ds = f.create_dataset("state/degraded", data=np.asarray(res.degraded, dtype=bool))
    _describe(ds, "1", "no plan left: the previous input was held")


def _thruster_names(res: SimulationResult) -> tuple[str, ...]:
    """``T1..Tn`` of a run with thrusters (the metadata's table), ``()`` without."""
    if res.thrust is None:
        return ()
    table = res.metadata.get("thrusters")
    if not table:
        raise ValueError("result.metadata has no 'thrusters' table for its thrust series; "
                         "use auvctl.run.run_scenario")
    return tuple(str(n) for n in table["names"])


def _write_thrusters(f: h5py.File, res: SimulationResult) -> None:
    """The (n, m) thruster series with the thruster table, and the events (each only when
    the run has them)."""
    names = _thruster_names(res)
    if names:
        for path, (name, long_name) in _THRUST_SERIES.items():
            ds = f.create_dataset(path, data=np.asarray(getattr(res, name), dtype=float))
            _describe(ds, "N", long_name, names)
        table = res.metadata["thrusters"]
        for key, (path, units, long_name) in _THRUSTER_TABLE.items():
            ds = f.create_dataset(path, data=np.asarray(table[key], dtype=float))
            _describe(ds, units, long_name)
        f["thrusters"].attrs["long_name"] = "the plant's thrusters, as its vehicle file says"
    _write_events(f, res.events)


def _write_events(f: h5py.File, events: Sequence[Event]) -> None:
    """``/events``, when there are some; ``kind``'s long_name lists the kinds present."""
    if not events:
        return
    for key, (path, units, long_name) in _EVENTS.items():
        values = [getattr(e, key) for e in events]
        if key == "time":
            ds = f.create_dataset(path, data=np.asarray(values, dtype=float))
        else:
            ds = f.create_dataset(path, data=np.array(values, dtype=object),
                                  dtype=h5py.string_dtype())
        if key == "kind":
            long_name += f" ({', '.join(dict.fromkeys(values))})"
        _describe(ds, units, long_name)


def _write_obstacles(f: h5py.File, res: SimulationResult) -> None:
    """``/obstacles`` of a run with obstacles (``metadata["obstacles"]``, `auvctl.run.
    obstacle_metadata`): the tables as given, ``hull_radius`` and ``margin`` (m) as the
    group's attributes, and the series per step when the controller reported them."""
    meta = res.metadata.get("obstacles")
    if not meta:
        return
    table = meta["obstacles"]
    g = f.create_group("obstacles")
    g.attrs["long_name"] = "the obstacles and what the controller did about them"
    g.attrs["hull_radius"] = float(meta["hull_radius"])
    g.attrs["margin"] = float(meta["margin"])
    for key, (units, long_name) in _OBSTACLE_TABLE.items():
        if key == "shape":
            ds = g.create_dataset(key, data=np.array([o[key] for o in table], dtype=object),
                                  dtype=h5py.string_dtype())
        else:
            ds = g.create_dataset(key, data=np.array([_padded(o, key) for o in table]))
        _describe(ds, units, long_name)
    for path, (name, units, long_name) in _OBSTACLE_SERIES.items():
        if getattr(res, name) is not None:
            ds = f.create_dataset(path, data=np.asarray(getattr(res, name)))
            _describe(ds, units, long_name, ("x", "y", "z") if name == "obstacle_aim"
                      else None)


def _padded(o: dict[str, Any], key: str) -> float | list[float]:
    """An obstacle table's entry as a fixed-width row: a centre of 3 (NaN for a missing z),
    a z_range of 2 (-inf, inf when not given)."""
    v = o[key]
    if key == "center":
        return [*map(float, v), *[math.nan] * (3 - len(v))]
    if key == "z_range":
        return [-math.inf, math.inf] if v is None else [float(x) for x in v]
    return [float(x) for x in v] if isinstance(v, list) else float(v)


def _write_solver(f: h5py.File, res: SimulationResult) -> None:
    """``/solver/<qp>/...`` per QP and ``/solver/step_time``."""
    n = res.n
    solver = f.require_group("solver")
    for qp, fields in res.solver.items():
        g = solver.create_group(qp)
        g.attrs["long_name"] = f"quadratic program {qp!r}"
        for key in SOLVER_FIELDS:
            ds = g.create_dataset(_solver_dataset(key), data=np.asarray(fields[key]))
            _describe(ds, *_SOLVER[key])
            if key in _CODES:
                _set_flags(ds, _CODES[key])
        # schema 2: why a solve's answer was not used as is ("" when there is nothing)
        text = fields.get(SOLVER_MESSAGE, np.full(n, "", dtype=object))
        ds = g.create_dataset(SOLVER_MESSAGE, data=np.array([str(t) for t in text], dtype=object),
                              dtype=h5py.string_dtype())
        _describe(ds, "1", "solver's or check's message (empty: nothing to report)")
    ds = solver.create_dataset("step_time", data=np.asarray(res.step_time, dtype=float))
    _describe(ds, "s", "controller wall time per step")


def _write_prediction(f: h5py.File, res: SimulationResult) -> None:
    """``/prediction/dnu``, the (n, N, 6) predicted increments, compressed."""
    n = res.n
    dnu = np.asarray(res.dnu, dtype=np.float32)
    horizon = dnu.shape[1] if dnu.ndim == 3 else 0
    # chunks of a few hundred steps; gzip rather than lzf so any HDF5 tool can read it
    chunks = (max(1, min(n, 256)), max(1, horizon), 6)
    ds = f.create_dataset(
        "prediction/dnu", data=dnu.reshape(n, horizon, 6), chunks=chunks,
        # at least 1 wide, so that a controller with no prediction (horizon 0) has a chunk
        maxshape=(None, max(1, horizon), 6), compression="gzip", compression_opts=4, shuffle=True,
    )
    _describe(ds, NU_UNITS, "predicted velocity increments Delta nu(k+j|k), j = 1..N",
              NU_COLUMNS)


def _write_attributes(f: h5py.File, res: SimulationResult) -> None:
    """The root attributes: format, schema, the run's metadata and how it ended."""
    meta = res.metadata
    a = f.attrs
    a["format"] = LOG_FORMAT
    a["schema_version"] = SCHEMA_VERSION
    a["auvctl_version"] = str(meta.get("auvctl_version", __version__))
    a["scenario"] = str(meta["scenario"])
    a["scenario_name"] = str(meta.get("scenario_name", ""))
    a["source"] = str(meta.get("source", ""))
    a["overrides"] = np.array([str(o) for o in meta.get("overrides", [])],
                              dtype=h5py.string_dtype())
    a["seed"] = int(meta.get("seed", 0))
    a["controller"] = str(meta.get("controller", ""))
    a["vehicle"] = str(meta.get("vehicle", ""))
    # schema 2: the proposed controller's formulation beyond the paper (controller.preview,
    # controller.scheduling); absent in version-1 logs, read as the paper's
    a["preview"] = bool(meta.get("preview", False))
    a["scheduling"] = str(meta.get("scheduling", ""))
    # RK4 sub-steps per interval the plant was integrated with: simulation.substeps, or
    # more for a stiff [plant] (auvctl.run.plant_substeps); absent before: the configured
    if "substeps" in meta:
        a["substeps"] = int(meta["substeps"])
    a["created"] = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    a["complete"] = bool(res.complete)
    a["stop_reason"] = str(res.stop_reason)
    for key in _OBSERVER_ATTRS:
        if key in meta:
            a[key] = str(meta[key])


def _write(f: h5py.File, res: SimulationResult) -> None:
    _write_series(f, res)
    _write_thrusters(f, res)
    _write_obstacles(f, res)
    _write_solver(f, res)
    _write_prediction(f, res)
    _attach_dimensions(f, _thruster_names(res))
    _write_attributes(f, res)


def write_log(result: SimulationResult, path: str | Path) -> Path:
    """Write a run to an HDF5 log, atomically.

    Parameters
    ----------
    result : SimulationResult
        A run, with ``metadata`` as filled by `auvctl.run.run_scenario` (at least the
        resolved ``scenario`` TOML text).
    path : str or Path
        Destination; its folder is created if missing. An existing file of that name is
        replaced only once the new log is complete.

    Returns
    -------
    Path
        The log written.

    Raises
    ------
    AuvctlError
        The destination cannot be written (folder not writable, disk full...).
    """
    if "scenario" not in result.metadata:
        raise ValueError("result.metadata has no 'scenario' text; use auvctl.run.run_scenario")
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(path) as tmp, h5py.File(tmp, "w") as f:
            _write(f, result)
    except OSError as exc:
        raise AuvctlError(f"{path}: cannot write the log: {exc.strerror or exc}") from None
    return path


def _bad(path: Path, message: str) -> InputError:
    return InputError(str(path), [Problem("", message)])


def _text(v: Any) -> str:
    return v.decode("utf-8") if isinstance(v, bytes) else str(v)


def _read(f: h5py.File, path: Path) -> SimulationResult:
    a = f.attrs
    if a.get("format") is None or _text(a["format"]) != LOG_FORMAT:
        raise _bad(path, "not an auvctl log (an HDF5 file without format = 'auvctl-log')")
    if "schema_version" not in a:
        raise _bad(path, "damaged log: the root attribute schema_version is missing")
    version = int(a["schema_version"])
    if not 1 <= version <= SCHEMA_VERSION:
        raise _bad(path, f"log schema version {version} is not one this auvctl "
                         f"{__version__} reads (1..{SCHEMA_VERSION}); upgrade auvctl")
    missing = [k for k in _ROOT_ATTRS if k not in a]
    if missing:
        raise _bad(path, f"incomplete log: root attributes missing: {', '.join(missing)}")

    def get(name: str) -> np.ndarray:
        if name not in f or not isinstance(f[name], h5py.Dataset):
            raise _bad(path, f"incomplete log: dataset /{name} is missing")
        return f[name][()]

    time = np.asarray(get("time"), dtype=float)
    n = len(time)
    arrays = {field: get(p) for p, (field, *_rest) in _SERIES.items()}
    # a series of a group that is there must be complete; the group itself is optional
    arrays |= {field: get(p) for p, (field, *_rest) in _OBSERVER_SERIES.items()
               if p.split("/")[0] in f}
    solver: dict[str, dict[str, np.ndarray]] = {}
    if "solver" not in f:
        raise _bad(path, "incomplete log: group /solver is missing")
    for qp, g in f["solver"].items():
        if isinstance(g, h5py.Group):
            solver[qp] = {key: get(f"solver/{qp}/{_solver_dataset(key, version)}")
                          for key in SOLVER_FIELDS}
            if SOLVER_MESSAGE in g:  # schema 2
                msg = g[SOLVER_MESSAGE].asstr()[()]
                solver[qp][SOLVER_MESSAGE] = np.array(msg, dtype=object)
            else:
                solver[qp][SOLVER_MESSAGE] = np.full(n, "", dtype=object)
    step_time = get("solver/step_time")
    dnu = get("prediction/dnu")
    degraded = np.asarray(get("state/degraded"), dtype=bool)
    tau_clipped = (np.asarray(get("input/tau_clipped"), dtype=float)
                   if "input/tau_clipped" in f else None)  # schema 2
    # the thruster series are there together or not at all (a vehicle without thrusters)
    thrust = ({field: np.asarray(get(p), dtype=float) for p, (field, _) in _THRUST_SERIES.items()}
              if "input/thrust" in f else {})
    # the obstacle series are there together, or not at all (no obstacles, or no step
    # reported them)
    obstacles = ({field: get(p) for p, (field, *_rest) in _OBSTACLE_SERIES.items()}
                 if "obstacles/slots" in f else {})

    _check_rows(path, n, [*arrays.items(), ("step_time", step_time), ("dnu", dnu),
                          ("degraded", degraded), *thrust.items(), *obstacles.items(),
                          *([("tau_clipped", tau_clipped)] if tau_clipped is not None
                            else [])], solver)
    res = SimulationResult(
        time=time, **{k: np.asarray(v, dtype=float) for k, v in arrays.items()},
        step_time=np.asarray(step_time, dtype=float), solver=solver, dnu=dnu,
        degraded=degraded, tau_clipped=tau_clipped, complete=bool(a["complete"]),
        stop_reason=_text(a["stop_reason"]), **thrust, events=_read_events(f),
        **_obstacle_series(obstacles),
    )
    res.metadata = _metadata(a, path, thrusters=bool(thrust))
    res.metadata["thrusters"] = _read_thruster_table(f, path) if thrust else None
    res.metadata["obstacles"] = _read_obstacle_table(f, path)
    return res


def _check_rows(path: Path, n: int, series: list[tuple[str, np.ndarray]],
                solver: dict[str, dict[str, np.ndarray]]) -> None:
    """Every series has ``n`` rows (those of ``/time``), every solver record shape (n,)."""
    for name, arr in series:
        if arr.shape[:1] != (n,):
            raise _bad(path, f"damaged log: {name} has {arr.shape[:1]} rows, /time has {n}")
    for qp, d in solver.items():
        for key, arr in d.items():
            if arr.shape != (n,):
                raise _bad(path, f"damaged log: solver/{qp}/{key} has shape {arr.shape}, "
                                 f"expected ({n},)")


def _obstacle_series(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The obstacle series read back with the dtypes `SimulationResult.allocate_obstacles`
    gives them."""
    if not arrays:
        return {}
    out = {k: np.asarray(v, dtype=np.int32) for k, v in arrays.items()
           if k in ("obstacle_slots", "obstacle_active_rows")}
    out["obstacle_slack"] = np.asarray(arrays["obstacle_slack"], dtype=float)
    out["obstacle_aim"] = np.asarray(arrays["obstacle_aim"], dtype=float)
    out["obstacle_stuck"] = np.asarray(arrays["obstacle_stuck"], dtype=bool)
    return out


def _read_obstacle_table(f: h5py.File, path: Path) -> dict[str, Any] | None:
    """The metadata's obstacles (`auvctl.run.obstacle_metadata`) from ``/obstacles``; None
    when the log has none."""
    if "obstacles" not in f:
        return None
    g = f["obstacles"]
    missing = [k for k in _OBSTACLE_TABLE if k not in g]
    missing += [k for k in ("hull_radius", "margin") if k not in g.attrs]
    if missing:
        raise _bad(path, f"incomplete log: /obstacles lacks {', '.join(missing)}")
    shapes = list(g["shape"].asstr()[()])
    columns = {k: np.asarray(g[k][()], dtype=float) for k in _OBSTACLE_TABLE if k != "shape"}
    table = []
    for i, shape in enumerate(shapes):
        center = columns["center"][i]
        z = columns["z_range"][i]
        table.append({
            "shape": shape,
            "center": [float(c) for c in center if not math.isnan(c)],
            "radius": float(columns["radius"][i]),
            "velocity": columns["velocity"][i].tolist(),
            "z_range": None if np.all(np.isinf(z)) else z.tolist(),
        })
    return {"obstacles": table, "hull_radius": float(g.attrs["hull_radius"]),
            "margin": float(g.attrs["margin"])}


def _read_thruster_table(f: h5py.File, path: Path) -> dict[str, Any]:
    """The metadata's thruster table (`auvctl.run.thruster_metadata`) from ``/thrusters``
    and the labels of the ``thruster`` dimension."""
    if THRUSTER not in f:
        raise _bad(path, f"incomplete log: dataset /{THRUSTER} is missing")
    table: dict[str, Any] = {"names": [_text(v) for v in f[THRUSTER][()]]}
    for key, (name, *_rest) in _THRUSTER_TABLE.items():
        if name not in f:
            raise _bad(path, f"incomplete log: dataset /{name} is missing")
        table[key] = np.asarray(f[name][()], dtype=float).tolist()
    return table


def _read_events(f: h5py.File) -> list[Event]:
    """``/events`` (none when the group is absent)."""
    if "events" not in f:
        return []
    time, kind, text = (f[p] for p, *_ in _EVENTS.values())
    return [Event(float(t), k, x) for t, k, x in
            zip(time[()], kind.asstr()[()], text.asstr()[()], strict=True)]


def _observer_metadata(a: h5py.AttributeManager, s: Any) -> dict[str, Any]:
    """The schema-2 root attributes, from the stored scenario ``s`` when the log has none
    (version 1: the plant was the model, no sensors, no estimator)."""
    out = {key: _text(a[key]) for key in _OBSERVER_ATTRS if key in a}
    if len(out) < len(_OBSERVER_ATTRS):
        from auvctl.scenario import observer_metadata
        from auvctl.vehicle import load_vehicle

        try:
            name = load_vehicle(s.plant.vehicle or s.vehicle).name
        except InputError:  # a log read on a machine without its vehicle file
            name = s.plant.vehicle or s.vehicle
        out = {**observer_metadata(s, name), **out}
    return out


def _metadata(a: h5py.AttributeManager, path: Path, thrusters: bool = False) -> dict[str, Any]:
    # imported here: scenario pulls in pydantic models the writer does not need
    from auvctl.scenario import scenario_from_text

    text = _text(a["scenario"])
    s = scenario_from_text(text, f"{path} (stored scenario)").scenario
    overrides = a["overrides"]
    return {
        "auvctl_version": _text(a["auvctl_version"]),
        "scenario": text,
        "scenario_name": s.name,
        "source": _text(a.get("source", str(path))),
        "overrides": [_text(o) for o in np.atleast_1d(overrides)] if np.size(overrides) else [],
        "seed": int(a["seed"]),
        "controller": _text(a["controller"]),
        "vehicle": _text(a.get("vehicle", s.vehicle)),
        "preview": bool(a.get("preview", False)),
        "scheduling": _text(a.get("scheduling", "")),
        "Ts": s.simulation.Ts,
        "substeps": int(a.get("substeps", s.simulation.substeps)),
        # no tau_max applies to a vehicle with thrusters (auvctl.run.limits_metadata)
        "limits": s.limits.model_dump(exclude={"tau_max"} if thrusters else None),
        "workspace": None if s.workspace is None else s.workspace.model_dump(),
        "complete": bool(a["complete"]),
        "stop_reason": _text(a["stop_reason"]),
        "created": _text(a["created"]),
        **_observer_metadata(a, s),
        "faults": [f.model_dump() for f in s.faults],
    }


def read_log(path: str | Path) -> SimulationResult:
    """Read an auvctl log back into named arrays.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    SimulationResult
        With ``metadata`` as `auvctl.run.run_scenario` fills it (``limits``,
        ``workspace``, ``Ts`` and ``scenario_name`` from the stored scenario), plus
        ``complete``, ``stop_reason`` and ``created``.

    Raises
    ------
    InputError
        The file is missing, not HDF5, not an auvctl log, truncated or damaged, or of a
        schema version this auvctl does not know.
    """
    path = Path(path)
    if not path.exists():
        raise _bad(path, "log file not found")
    if path.is_dir():
        raise _bad(path, "is a folder, not a log file")
    if not h5py.is_hdf5(path):
        raise _bad(path, "not an HDF5 file (an auvctl log is written by `auvctl simulate`)")
    try:
        with h5py.File(path, "r") as f:
            return _read(f, path)
    except InputError:
        raise
    except (OSError, KeyError, ValueError, TypeError, RuntimeError) as exc:
        # h5py reports truncation and damage as OSError/KeyError with HDF5's own wording
        if "truncated file" in str(exc):
            raise _bad(path, "truncated: the file is shorter than its HDF5 header says "
                             "(a copy or write was cut off)") from None
        raise _bad(path, f"cannot be read, the file is damaged (HDF5 says: {exc})") from None


@dataclass(frozen=True)
class LogSummary:
    """What a quick look at a log tells (`read_log_summary`).

    Attributes
    ----------
    scenario : str or None
        The stored scenario's TOML text (None: the attribute is missing).
    rows : int
        Rows of ``/time``.
    complete : bool or None
        The root attribute ``complete`` (None: missing).
    step_time : (rows,) array or None
        ``/solver/step_time``, the controller's wall time per step, s (None: missing).
    """

    scenario: str | None
    rows: int
    complete: bool | None
    step_time: np.ndarray | None


def read_log_summary(path: str | Path) -> LogSummary:
    """A few figures of a log, read without `read_log`'s checks of the schema: quick, and
    they read a log another auvctl version wrote (the bench's replay cache, the log of a
    ``simulate`` child process).

    Raises
    ------
    OSError, KeyError, ValueError, TypeError
        As h5py does: the file cannot be read or has no ``/time``.
    """
    with h5py.File(path, "r") as f:
        a = f.attrs
        scenario = _text(a["scenario"]) if "scenario" in a else None
        rows = len(f["time"])
        complete = bool(a["complete"]) if "complete" in a else None
        step = f.get("solver/step_time")
        step_time = None if step is None else np.asarray(step[()], dtype=float)
    return LogSummary(scenario, rows, complete, step_time)


def scenario_from_log(path: str | Path, overrides: Sequence[str] = ()) -> LoadedScenario:
    """The scenario stored in a log, with further ``KEY=VALUE`` overrides on top; its
    ``source`` is the log (for ``auvctl simulate --from`` and ``auvctl bench --from-log``).

    Raises
    ------
    InputError
        The log cannot be read, or its stored scenario is not valid.
    """
    from auvctl.scenario import scenario_from_dict
    from auvctl.validation import parse_toml

    text = read_log(path).metadata["scenario"]
    source = f"{path} (stored scenario)"
    loaded = scenario_from_dict(parse_toml(text, source), source, overrides)
    loaded.source = str(path)
    return loaded


def load_scenario_or_log(scenario: str | Path | None, overrides: Sequence[str] = (),
                         from_log: str | Path | None = None) -> LoadedScenario:
    """The `LoadedScenario` of a scenario file or shipped name, or the one stored in the
    log ``from_log`` when given (`scenario_from_log`; ``scenario`` is then not read);
    ``overrides`` (``KEY=VALUE``) apply on top.

    Raises
    ------
    InputError
        The scenario or log cannot be read, or does not validate.
    ValueError
        Neither a scenario nor a log is given.
    """
    if from_log is not None:
        return scenario_from_log(from_log, overrides)
    if scenario is None:
        raise ValueError("give a scenario or a log to read one from")
    from auvctl.scenario import load_scenario

    return load_scenario(scenario, overrides)
