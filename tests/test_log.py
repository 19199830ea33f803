"""HDF5 logs: the schema of docs/log.md, round trip, atomic writes and bad files."""

from __future__ import annotations

import datetime as dt
import math
import os
import shutil
import tomllib
from pathlib import Path

import h5py
import numpy as np
import pytest

import auvctl.log as log_module
from auvctl import __version__
from auvctl.controller.base import Fallback, SolveStatus
from auvctl.controller.settings import ControllerSettings
from auvctl.errors import InputError
from auvctl.log import SCHEMA_VERSION, read_log, read_log_summary, write_log
from auvctl.run import run_scenario
from auvctl.scenario import load_scenario, scenario_from_text
from auvctl.simulator import SOLVER_FIELDS

DURATION, TS = 2.0, 0.1
ROWS = round(DURATION / TS) + 1  # t_k = k Ts for k = 0..steps (docs/conventions.md#time)
OVERRIDES = [f"simulation.duration={DURATION}", "simulation.seed=7"]

SERIES_6 = {
    "state/eta": ("x", "y", "z", "phi", "theta", "psi"),
    "state/nu": ("u", "v", "w", "p", "q", "r"),
    "reference/desired": ("x", "y", "z", "phi", "theta", "psi"),
    "reference/reachable": ("x", "y", "z", "phi", "theta", "psi"),
    "input/tau": ("X", "Y", "Z", "K", "M", "N"),
    "input/tau_clipped": ("X", "Y", "Z", "K", "M", "N"),
    "disturbance/tau_wave": ("X", "Y", "Z", "K", "M", "N"),
    "disturbance/current_body": ("u", "v", "w", "p", "q", "r"),
}


@pytest.fixture(scope="module")
def run():
    """A short real closed-loop run of Case 2, Test 2 (with a workspace box)."""
    return run_scenario(load_scenario("case2_test2", OVERRIDES))


@pytest.fixture(scope="module")
def log_path(run, tmp_path_factory) -> Path:
    return write_log(run, tmp_path_factory.mktemp("log") / "run.h5")


def _time_series(f: h5py.File) -> list[str]:
    """Every dataset but the dimension scales."""
    names: list[str] = []
    f.visititems(lambda n, o: names.append(n)
                 if isinstance(o, h5py.Dataset) and not o.is_scale else None)
    return names


def _groups(f: h5py.File) -> list[str]:
    names = ["/"]
    f.visititems(lambda n, o: names.append(n) if isinstance(o, h5py.Group) else None)
    return names


def test_every_dataset_of_spec_7_with_its_shape(log_path, run):
    horizon = tomllib.loads(run.metadata["scenario"])["controller"]["N"]
    with h5py.File(log_path) as f:
        assert f["time"].shape == (ROWS,)
        for name in SERIES_6:
            assert f[name].shape == (ROWS, 6), name
        assert f["state/degraded"].shape == (ROWS,)
        assert f["prediction/dnu"].shape == (ROWS, horizon, 6)
        assert set(f["solver"]) == {"governor", "mpc", "mpc_trial", "step_time",
                                    "time"}  # time: a link
        for qp in ("governor", "mpc", "mpc_trial"):
            for key in (*SOLVER_FIELDS, "message"):
                assert f[f"solver/{qp}/{key}"].shape == (ROWS,)
        assert f["solver/step_time"].shape == (ROWS,)
        np.testing.assert_allclose(f["time"][()], TS * np.arange(ROWS), rtol=0, atol=1e-12)


def test_every_dataset_has_units_long_name_and_the_time_scale(log_path):
    with h5py.File(log_path) as f:
        assert f["time"].is_scale
        assert f["time"].attrs["units"] == "s"
        for name in _time_series(f):
            ds = f[name]
            assert ds.attrs["units"], name
            assert ds.attrs["long_name"], name
            assert len(ds.dims[0]) == 1 and ds.dims[0][0] == f["time"], name
        for name, columns in SERIES_6.items():
            assert tuple(f[name].attrs["columns"]) == columns
        # one unit per column, and the position/force columns carry the SI units
        assert f["state/eta"].attrs["units"].split(", ") == ["m"] * 3 + ["rad"] * 3
        assert f["input/tau"].attrs["units"].split(", ") == ["N"] * 3 + ["N m"] * 3
        assert f["solver/mpc/solve_time"].attrs["units"] == "s"


#: the dimensions of the datasets of docs/log.md, named independently of the writer's table
DIMS = {
    "state/eta": ("time", "dof"), "state/nu": ("time", "dof_nu"),
    "reference/desired": ("time", "dof"), "reference/reachable": ("time", "dof"),
    "input/tau": ("time", "dof_tau"), "disturbance/tau_wave": ("time", "dof_tau"),
    "disturbance/current_body": ("time", "dof_nu"), "state/degraded": ("time",),
    "prediction/dnu": ("time", "horizon", "dof_nu"), "solver/mpc/status": ("time",),
    "solver/step_time": ("time",),
}


def test_every_group_opens_in_xarray_with_named_labelled_dimensions(log_path, run):
    import xarray as xr  # the test extra has xarray and h5netcdf

    horizon = run.dnu.shape[1]
    labels = {"time": run.time, "dof": SERIES_6["state/eta"], "dof_nu": SERIES_6["state/nu"],
              "dof_tau": SERIES_6["input/tau"], "horizon": np.arange(1, horizon + 1)}
    with h5py.File(log_path) as f:
        groups = _groups(f)
        series = _time_series(f)
    assert {"/", "state", "reference", "input", "disturbance", "solver", "solver/mpc",
            "solver/governor", "prediction"} <= set(groups)
    opened: set[str] = set()
    for group in groups:
        with xr.open_dataset(log_path, engine="h5netcdf", group=group) as ds, \
                h5py.File(log_path) as f:
            for name, var in ds.data_vars.items():
                path = name if group == "/" else f"{group}/{name}"
                opened.add(path)
                if path in DIMS:
                    assert var.dims == DIMS[path], path
                for dim in var.dims:  # every axis is a coordinate with its labels
                    np.testing.assert_array_equal(ds[dim].values, labels[dim], err_msg=path)
                stored = f[path]  # text (the solver messages) as str, as xarray gives it
                stored = stored.asstr() if h5py.check_string_dtype(stored.dtype) else stored
                np.testing.assert_array_equal(var.values, stored[()], err_msg=path)
    assert opened == set(series)  # every dataset, in some group
    # a value picked by its labels is the one the run computed
    with xr.open_dataset(log_path, engine="h5netcdf", group="state") as ds:
        assert float(ds.eta.sel(time=0.5, dof="z")) == run.eta[5, 2]
    with xr.open_dataset(log_path, engine="h5netcdf", group="prediction") as ds:
        assert float(ds.dnu.sel(time=1.0, horizon=3, dof_nu="w")) == np.float32(run.dnu[10, 2, 2])
    with xr.open_dataset(log_path, engine="h5netcdf", group="solver/mpc") as ds:
        np.testing.assert_array_equal(ds.solve_time.values, run.solver["mpc"]["time"])


def _as_version_1(src: Path, dst: Path) -> None:
    """Rewrite a log in the layout of schema version 1 (the writer of auvctl 0.x before
    the dimension scales): the same datasets and attributes, ``/time`` the only scale
    (attached to axis 0 of every series), a QP's wall time in ``/solver/<qp>/time``."""
    dim_attrs = {"DIMENSION_LIST", "REFERENCE_LIST", "CLASS", "NAME"}
    with h5py.File(src) as f, h5py.File(dst, "w") as g:
        time = g.create_dataset("time", data=f["time"][()])
        time.attrs.update({k: v for k, v in f["time"].attrs.items() if k not in dim_attrs})
        time.make_scale("time")
        for name in _time_series(f):
            if name.endswith("/message") or name == "input/tau_clipped":
                continue  # schema 2 additions
            ds = f[name]
            old = name.replace("/solve_time", "/time")
            out = g.create_dataset(old, data=ds[()])
            out.attrs.update({k: v for k, v in ds.attrs.items() if k not in dim_attrs})
            out.dims[0].attach_scale(time)
            out.dims[0].label = "time"
        for name in _groups(f)[1:]:
            g.require_group(name).attrs.update(f[name].attrs)
        g.attrs.update(f.attrs)
        g.attrs["schema_version"] = 1


def test_a_version_1_log_is_still_read(log_path, run, tmp_path):
    v1 = tmp_path / "v1.h5"
    _as_version_1(log_path, v1)
    with h5py.File(v1) as f:
        assert "solver/mpc/time" in f and "dof" not in f
    back = read_log(v1)
    np.testing.assert_array_equal(back.eta, run.eta)
    np.testing.assert_array_equal(back.dnu, run.dnu)
    for qp in run.solver:
        for key in SOLVER_FIELDS:
            np.testing.assert_array_equal(back.solver[qp][key], run.solver[qp][key])
        assert all(m == "" for m in back.solver[qp]["message"])  # none in version 1
    assert back.tau_clipped is None  # not recorded: the planned input is the applied one
    np.testing.assert_array_equal(back.tau_unclipped, back.tau)


def test_status_and_fallback_codes_are_named_like_the_enums(log_path):
    with h5py.File(log_path) as f:
        for key, enum in (("status", SolveStatus), ("fallback", Fallback)):
            ds = f[f"solver/mpc/{key}"]
            names = dict(zip(ds.attrs["flag_values"].tolist(),
                             ds.attrs["flag_meanings"].split(), strict=True))
            assert names == {int(m): m.name for m in enum}


def test_prediction_is_chunked_and_compressed(log_path):
    with h5py.File(log_path) as f:
        ds = f["prediction/dnu"]
        assert ds.compression in ("gzip", "lzf")
        assert ds.chunks is not None


def test_root_attributes(log_path, run):
    with h5py.File(log_path) as f:
        a = f.attrs
        assert a["format"] == "auvctl-log"
        assert a["schema_version"] == SCHEMA_VERSION
        assert a["auvctl_version"] == __version__
        assert list(a["overrides"]) == OVERRIDES
        assert a["seed"] == 7
        assert a["controller"] == "velocity"
        assert bool(a["complete"]) is True
        assert a["stop_reason"] == ""
        created = dt.datetime.fromisoformat(a["created"])
        assert abs((dt.datetime.now(dt.UTC) - created).total_seconds()) < 3600
        # the stored scenario is the resolved one: overrides applied, defaults filled in
        stored = tomllib.loads(a["scenario"])
        assert stored["simulation"]["duration"] == DURATION
        assert stored["simulation"]["seed"] == 7
        assert stored["workspace"] == {"x": 16.0, "y": 25.0}
        # a default, not in the shipped file
        assert stored["controller"]["Nu"] == ControllerSettings().Nu


def test_read_log_gives_back_the_arrays_and_the_run_metadata(log_path, run):
    back = read_log(log_path)
    for name in ("time", "eta", "nu", "tau", "desired", "reachable", "tau_wave",
                 "current_body", "step_time", "degraded"):
        np.testing.assert_array_equal(getattr(back, name), getattr(run, name), err_msg=name)
    np.testing.assert_array_equal(back.dnu, run.dnu)
    assert set(back.solver) == set(run.solver)
    for qp in run.solver:
        for key in (*SOLVER_FIELDS, "message"):
            np.testing.assert_array_equal(back.solver[qp][key], run.solver[qp][key])
    np.testing.assert_array_equal(back.tau_clipped, run.tau_clipped)
    assert back.fallback_count() == run.fallback_count()
    for key, value in run.metadata.items():
        assert back.metadata[key] == value, key
    assert back.metadata["workspace"] == {"x": 16.0, "y": 25.0, "z": None}
    assert back.complete and back.metadata["complete"] and back.stop_reason == ""


def test_stored_scenario_text_reproduces_the_run(log_path, run):
    stored = read_log(log_path).metadata["scenario"]
    again = run_scenario(scenario_from_text(stored))
    np.testing.assert_array_equal(again.eta, run.eta)
    np.testing.assert_array_equal(again.tau, run.tau)
    np.testing.assert_array_equal(again.tau_wave, run.tau_wave)


def test_partial_run_round_trips_with_its_stop_reason(run, tmp_path):
    partial = read_log(write_log(run, tmp_path / "full.h5"))
    partial.truncate(5)
    partial.complete, partial.stop_reason = False, "|theta| reached pi/2 at t = 0.500 s"
    back = read_log(write_log(partial, tmp_path / "partial.h5"))
    assert back.n == 5 and not back.complete
    assert back.stop_reason == "|theta| reached pi/2 at t = 0.500 s"
    assert back.metadata["complete"] is False
    np.testing.assert_array_equal(back.eta, run.eta[:5])


def test_the_summary_reads_rows_scenario_and_step_times_without_the_schema(run, tmp_path):
    head = read_log_summary(write_log(run, tmp_path / "full.h5"))
    assert head.rows == ROWS and head.complete is True
    assert head.scenario == run.metadata["scenario"]
    np.testing.assert_array_equal(head.step_time, run.step_time)
    # a file of another writer: what it lacks is None, not an error (but /time)
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f["time"] = np.arange(3.0)
    other = read_log_summary(tmp_path / "other.h5")
    assert (other.rows, other.scenario, other.complete, other.step_time) == (3, None, None,
                                                                             None)
    with h5py.File(tmp_path / "none.h5", "w"):
        pass
    with pytest.raises(KeyError):
        read_log_summary(tmp_path / "none.h5")


def test_empty_run_and_no_overrides_round_trip(run, tmp_path):
    empty = read_log(write_log(run, tmp_path / "full.h5"))
    empty.truncate(0)
    empty.metadata["overrides"] = []
    empty.complete, empty.stop_reason = False, "interrupted at t = 0.000 s"
    back = read_log(write_log(empty, tmp_path / "empty.h5"))
    assert back.n == 0 and back.dnu.shape == (0, run.dnu.shape[1], 6)
    assert back.metadata["overrides"] == []


def test_failed_write_leaves_the_existing_file_untouched_and_no_temp_file(
    run, tmp_path, monkeypatch
):
    target = write_log(run, tmp_path / "run.h5")
    before = target.read_bytes()

    def broken(f, res):
        f.create_dataset("time", data=np.zeros(3))
        raise KeyboardInterrupt  # Ctrl-C in the middle of a write

    monkeypatch.setattr(log_module, "_write", broken)
    with pytest.raises(KeyboardInterrupt):
        write_log(run, target)
    assert target.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.h5"]
    read_log(target)  # still a good log


def test_unwritable_folder_is_a_clear_error(run, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(log_module.AuvctlError, match="cannot write the log"):
        write_log(run, blocker / "run.h5")


def _problem(path: Path) -> str:
    with pytest.raises(InputError) as info:
        read_log(path)
    assert info.value.source == str(path)
    return str(info.value)


def test_bad_files_are_input_errors_with_a_clear_message(log_path, tmp_path):
    assert "not found" in _problem(tmp_path / "missing.h5")
    assert "folder" in _problem(tmp_path)

    text = tmp_path / "notes.h5"
    text.write_text("x = 1\n")
    assert "not an HDF5 file" in _problem(text)

    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["data"] = np.arange(3)
    assert "not an auvctl log" in _problem(other)

    future = tmp_path / "future.h5"
    shutil.copy(log_path, future)
    with h5py.File(future, "a") as f:
        f.attrs["schema_version"] = SCHEMA_VERSION + 1
    assert f"schema version {SCHEMA_VERSION + 1}" in _problem(future)

    gutted = tmp_path / "gutted.h5"
    shutil.copy(log_path, gutted)
    with h5py.File(gutted, "a") as f:
        del f["state/nu"]
    assert "/state/nu is missing" in _problem(gutted)


@pytest.mark.parametrize("fraction", [0.05, 0.5, 0.99])
def test_truncated_log_is_an_input_error(log_path, tmp_path, fraction):
    data = log_path.read_bytes()
    cut = tmp_path / "cut.h5"
    cut.write_bytes(data[: math.floor(len(data) * fraction)])
    assert "truncated" in _problem(cut)


def test_log_gets_ordinary_file_permissions(log_path):
    umask = os.umask(0)
    os.umask(umask)
    assert log_path.stat().st_mode & 0o777 == 0o666 & ~umask


def test_messages_and_clip_amounts_are_kept_per_step(run, tmp_path):
    """Schema 2: /solver/<qp>/message (text, "" when nothing to say) and
    /input/tau_clipped are written per step and read back as they were."""
    res = run_scenario(load_scenario("case2_test2", OVERRIDES))
    res.solver["mpc"]["message"][3] = "SolverError: Solver 'CLARABEL' failed (π)"
    res.tau_clipped[4, 2] = -1e-4
    back = read_log(write_log(res, tmp_path / "m.h5"))
    assert back.solver["mpc"]["message"][3] == "SolverError: Solver 'CLARABEL' failed (π)"
    assert back.solver["mpc"]["message"][2] == ""
    assert back.tau_clipped[4, 2] == -1e-4
    np.testing.assert_array_equal(back.tau_unclipped, res.tau - res.tau_clipped)


# --- schema 2 (docs/log.md): measurements, estimates and the plant's root attributes ---------

OBSERVER_SERIES = {
    "measurement/eta": ("measured_eta", SERIES_6["state/eta"]),
    "measurement/nu": ("measured_nu", SERIES_6["state/nu"]),
    "estimate/eta": ("estimated_eta", SERIES_6["state/eta"]),
    "estimate/nu": ("estimated_nu", SERIES_6["state/nu"]),
}


class _HalfwayEstimator:
    """x_hat = (z + x_hat(k-1)) / 2: something that is neither z nor the truth."""

    def __init__(self):
        self.last = None

    def update(self, k, z, tau_prev):
        self.last = z if self.last is None else 0.5 * (z + self.last)
        return self.last


@pytest.fixture(scope="module")
def observed(tmp_path_factory):
    """A short run with S1 sensors, a plant scale and an estimator; its log."""
    from auvctl.run import build_run
    from auvctl.simulator import simulate

    overrides = [*OVERRIDES, "measurement.enabled=true", 'measurement.profile="S1"',
                 "plant.scale.damping=0.7"]
    meta = run_scenario(load_scenario("case2_test2", overrides)).metadata
    run = build_run(load_scenario("case2_test2", overrides))
    s = run.scenario
    res = simulate(run.plant, run.controller, np.zeros(12), s.simulation.Ts, s.simulation.steps,
                   s.simulation.substeps, sensor=run.sensor, estimator=_HalfwayEstimator())
    res.metadata = meta
    return res, write_log(res, tmp_path_factory.mktemp("log2") / "observed.h5")


def test_measurement_and_estimate_round_trip_with_units_columns_and_time(observed):
    res, path = observed
    with h5py.File(path) as f:
        for name, (field, columns) in OBSERVER_SERIES.items():
            ds = f[name]
            assert ds.shape == (ROWS, 6)
            assert tuple(ds.attrs["columns"]) == columns and ds.attrs["long_name"]
            assert ds.attrs["units"] == f["state/" + name.split("/")[1]].attrs["units"]
            assert ds.dims[0][0] == f["time"]
            np.testing.assert_array_equal(ds[()], getattr(res, field))
    back = read_log(path)
    for field, _ in OBSERVER_SERIES.values():
        np.testing.assert_array_equal(getattr(back, field), getattr(res, field))
    # /state is the truth, not what the controller was given
    np.testing.assert_array_equal(back.eta, res.eta)
    assert not np.array_equal(back.eta, back.measured_eta)


def test_root_attributes_record_plant_measurement_and_estimator(observed):
    import json

    _, path = observed
    with h5py.File(path) as f:
        a = f.attrs
        assert a["plant_vehicle"] == "Naminow-D" and a["plant_vehicle_file"] == "naminow_d"
        assert json.loads(a["plant_scale"]) == {"mass": 1.0, "inertia": 1.0,
                                                "added_mass": 1.0, "damping": 0.7,
                                                "buoyancy": 1.0}
        m = json.loads(a["measurement"])
        assert m["enabled"] is True and m["profile"] == "S1"
        assert json.loads(a["estimator"])["type"] == "none"  # the scenario's setting
    md = read_log(path).metadata
    assert json.loads(md["plant_scale"])["damping"] == 0.7


def test_logs_without_the_new_groups_have_none_and_version_1_logs_still_read(log_path,
                                                                            tmp_path):
    import json

    import tomli_w

    back = read_log(log_path)
    assert back.measured_eta is None and back.estimated_nu is None
    with h5py.File(log_path) as f:
        assert "measurement" not in f and "estimate" not in f
    old = tmp_path / "v1.h5"
    _as_version_1(log_path, old)
    with h5py.File(old, "r+") as f:  # and without schema 2's attributes and sections
        for key in ("plant_vehicle", "plant_vehicle_file", "plant_scale", "measurement",
                    "estimator"):
            del f.attrs[key]
        stored = tomllib.loads(f.attrs["scenario"])
        for section in ("measurement", "estimator", "plant"):
            stored.pop(section)
        f.attrs["scenario"] = tomli_w.dumps(stored)
    v1 = read_log(old)
    np.testing.assert_array_equal(v1.eta, back.eta)
    np.testing.assert_array_equal(v1.solver["mpc"]["time"], back.solver["mpc"]["time"])
    assert v1.metadata["plant_vehicle"] == "Naminow-D"
    assert json.loads(v1.metadata["plant_scale"]) == dict.fromkeys(
        ("mass", "inertia", "added_mass", "damping", "buoyancy"), 1.0)
    assert json.loads(v1.metadata["measurement"])["enabled"] is False


def test_measurement_and_estimate_groups_open_in_xarray_with_labelled_dimensions(observed):
    import xarray as xr

    res, path = observed
    for group, prefix in (("measurement", "measured"), ("estimate", "estimated")):
        with xr.open_dataset(path, engine="h5netcdf", group=group) as ds:
            assert ds.eta.dims == ("time", "dof") and ds.nu.dims == ("time", "dof_nu")
            assert float(ds.eta.sel(time=0.5, dof="z")) == getattr(res, f"{prefix}_eta")[5, 2]
