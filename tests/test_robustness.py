"""Robustness: bad input gets one clear message, faults never lose a run, runs are
reproducible.

Every check goes through the real parts: the CLI (Typer's CliRunner, or a real
``python -m auvctl`` process where a signal or a second interpreter matters), real TOML
files in ``tmp_path``, real HDF5 logs, real Clarabel solves. Fault injection wraps the
controller's `CvxpySolve` (its ``solve`` attribute) so that the QP solver raises, reports
infeasible or returns NaN on chosen steps; everything else stays real.
"""

from __future__ import annotations

import copy
import math
import os
import signal
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
import tomli_w
from cli_helpers import invoke

import auvctl.run
from auvctl.errors import InputError
from auvctl.scenario import load_scenario, scenario_from_text
from auvctl.vehicle import DATA_DIR

DELETE = object()  # marker: remove the key


def assert_user_error(result, *words: str, code: int = 2) -> None:
    """Exit ``code``, no traceback, an ``error:`` line on stderr with every word in it."""
    assert result.exit_code == code, result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), (
        repr(result.exception))
    assert "Traceback" not in result.output
    assert any(line.startswith("error:") for line in result.stderr.splitlines()), result.stderr
    for w in words:
        assert w in result.stderr, (w, result.stderr)


def resolved(name: str) -> dict:
    """A shipped scenario with every default written out (what a log stores)."""
    return tomllib.loads(load_scenario(name).text)


def set_key(data: dict, key: str, value: Any) -> dict:
    """A copy of ``data`` with the dotted ``key`` (``a.b[2]`` indexes a list) set."""
    out = copy.deepcopy(data)
    parts = key.replace("[", ".[").split(".")
    node: Any = out
    for p in parts[:-1]:
        node = node[int(p[1:-1])] if p.startswith("[") else node.setdefault(p, {})
    last = parts[-1]
    if last.startswith("["):
        node[int(last[1:-1])] = value
    elif value is DELETE:
        del node[last]
    else:
        node[last] = value
    return out


def write_toml(path: Path, data: dict) -> Path:
    path.write_text(tomli_w.dumps(data))
    return path


def problem_lines(stderr: str) -> list[str]:
    """The ``  - key: message`` lines of a multi-problem error."""
    return [line for line in stderr.splitlines() if line.startswith("  - ")]


# ---------------------------------------------------------------------------------------
# 1. validation


@pytest.mark.parametrize("command", ["validate", "simulate"])
def test_three_independent_problems_in_one_file_are_three_lines(tmp_path, command):
    data = resolved("case2_test1")
    data = set_key(data, "simulation.Ts", -0.1)  # out of range
    data = set_key(data, "controller.Nu", data["controller"]["N"] + 5)  # Nu > N
    data = set_key(data, "disturbance.waves.enabled", "yes")  # a string, not a boolean
    path = write_toml(tmp_path / "three.toml", data)
    result = invoke(command, path, "-o", tmp_path / "run.h5") if command == "simulate" else (
        invoke(command, path))
    assert_user_error(result, str(path), "3 problems")
    lines = problem_lines(result.stderr)
    assert len(lines) == 3, result.stderr
    for line, key in zip(lines, ("simulation.Ts", "controller.Nu", "disturbance.waves.enabled"),
                         strict=True):
        assert line.startswith(f"  - {key}: "), (key, result.stderr)
    assert not (tmp_path / "run.h5").exists()


BAD_VALUES = [
    # (dotted key, value, words in the message)
    ("simulation.Ts", 0.0, "greater than 0"),
    ("simulation.Ts", -1.0, "greater than 0"),
    ("simulation.duration", 0.0, "greater than 0"),
    ("simulation.duration", -5.0, "greater than 0"),
    ("simulation.substeps", 0, "greater than 0"),
    ("simulation.seed", -1, "greater than or equal to 0"),
    ("controller.N", 1, "greater than or equal to 2"),
    ("controller.N", 100_000, "less than or equal to 1000"),  # would take minutes to compile
    ("controller.Nu", 0, "greater than 0"),
    ("controller.Nu", 21, "must not exceed N = 20"),
    ("limits.tau_max[0]", 0.0, "greater than 0"),
    ("limits.tau_max[5]", -300.0, "greater than 0"),
    ("limits.velocity_max[2]", 0.0, "greater than 0"),
    ("limits.theta_max", math.pi / 2, "less than 1.57"),
    ("limits.theta_max", 2.0, "less than 1.57"),
    ("limits.theta_max", 0.0, "greater than 0"),
    ("controller.Q1", -1.0, "must not be negative"),
    ("controller.Q2", [1.0, 1.0, 1.0, 1.0, 1.0, -1.0], "must not be negative"),
    ("controller.R", 0.0, "positive definite"),
    ("controller.R", [1.0, 1.0, 1.0, 1.0, 1.0, 0.0], "positive definite"),
    ("controller.P", -2.0, "positive definite"),
    ("controller.P", [[1.0 if i == j else (0.5 if abs(i - j) == 1 else 0.0) for j in range(6)]
                      for i in range(5)] + [[0.0, 0.0, 0.0, 0.0, 0.5, -1.0]],
     "positive definite"),
    ("controller.R", [[1.0, 0.5, 0, 0, 0, 0], [0, 1.0, 0, 0, 0, 0], [0, 0, 1.0, 0, 0, 0],
                      [0, 0, 0, 1.0, 0, 0], [0, 0, 0, 0, 1.0, 0], [0, 0, 0, 0, 0, 1.0]],
     "symmetric"),
    ("workspace.x", [5.0, 1.0], "empty interval"),
    ("workspace.y", -1.0, "must not be negative"),
    ("disturbance.waves.d_max", -1.0, "greater than or equal to 0"),
    ("disturbance.waves.xi", 0.0, "greater than 0"),
    ("solver.governor_margin", 0.5, "less than 0.5"),
    ("reference.speed", 0.0, "greater than 0"),
    ("initial.eta[4]", 1.6, "pi/2"),
    ("initial.eta[4]", -math.pi / 2, "pi/2"),
    ("simulation.duration", 1e9, "steps"),
    ("simulation.duration", 1e300, "steps"),  # with Ts = 1e-300 below: the ratio overflows
]


@pytest.mark.parametrize(("key", "value", "words"), BAD_VALUES,
                         ids=[f"{k}={v!r:.12}" for k, v, _ in BAD_VALUES])
def test_out_of_range_value_names_file_and_key(tmp_path, key, value, words):
    data = set_key(resolved("case2_test2"), key, value)
    if value == 1e300:
        data = set_key(data, "simulation.Ts", 1e-300)
    path = write_toml(tmp_path / "bad.toml", data)
    result = invoke("validate", path)
    # the dotted key up to the list index (initial.eta[4] is reported as initial.eta)
    shown = key if not key.startswith("initial.eta") else "initial.eta"
    assert_user_error(result, str(path), f"{shown}: ", words)
    assert result.stdout == ""


WRONG_TYPES = [
    ("simulation.Ts", "0.1", "valid number"),  # a string, even one that reads as a number
    ("controller.N", 5.0, "valid integer"),  # a horizon is a count of steps
    ("controller.N", 5.5, "valid integer"),
    ("disturbance.waves.enabled", "yes", "valid boolean"),
    ("disturbance.current.enabled", 1, "valid boolean"),
    ("initial.eta", [0.0, 0.0], "at least 6 items"),
    ("reference.points", "corner", "valid list"),
    ("controller.type", "fancy", "'velocity', 'baseline' or 'pid'"),
    ("solver.formulation", 3, "'sparse' or 'condensed'"),
    ("controller.R", [1.0, 2.0], "at least 6 items"),
    ("simulation", 5, "valid dictionary"),
]


@pytest.mark.parametrize(("key", "value", "words"), WRONG_TYPES,
                         ids=[f"{k}={v!r:.12}" for k, v, _ in WRONG_TYPES])
def test_wrong_type_is_one_problem_at_its_key(tmp_path, key, value, words):
    path = write_toml(tmp_path / "bad.toml", set_key(resolved("case2_test2"), key, value))
    with pytest.raises(InputError) as info:
        load_scenario(path)
    assert [p.key for p in info.value.problems] == [key], str(info.value)
    assert words in str(info.value)
    assert_user_error(invoke("validate", path), str(path), key)


@pytest.mark.parametrize("key", ["reference", "reference.type", "reference.points",
                                 "reference.docking.pose"])
def test_missing_required_key(tmp_path, key):
    data = resolved("case1_spiral") if "docking" in key else resolved("case2_test1")
    path = write_toml(tmp_path / "missing.toml", set_key(data, key, DELETE))
    result = invoke("validate", path)
    shown = "reference" if key == "reference.type" else key  # the discriminator's table
    assert_user_error(result, str(path), shown)
    assert "missing" in result.stderr or "tag" in result.stderr


def _numeric_leaves(node: Any, prefix: str = "") -> list[tuple[str, Any]]:
    out = []
    if isinstance(node, dict):
        for k, v in node.items():
            out += _numeric_leaves(v, f"{prefix}.{k}" if prefix else k)
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _numeric_leaves(v, f"{prefix}[{i}]")
    elif isinstance(node, (int, float)) and not isinstance(node, bool):
        out.append((prefix, node))
    return out


def _scenarios_with_every_section() -> list[tuple[str, dict]]:
    spiral = resolved("case1_spiral")  # spiral reference with docking
    box = set_key(resolved("case2_test2"), "workspace.z", [-50.0, 5.0])  # waypoints, a box
    box = set_key(box, "controller.R", [[0.05 if i == j else 0.0 for j in range(6)]
                                        for i in range(6)])  # a full matrix
    return [("case1_spiral", spiral), ("case2_test2", box)]


@pytest.mark.parametrize(("name", "data"), _scenarios_with_every_section(),
                         ids=["spiral-docking", "waypoints-box-matrix"])
def test_nan_and_inf_literals_anywhere_name_their_key(name, data):
    leaves = _numeric_leaves(data)
    assert len(leaves) > 60  # every number of the resolved scenario, vectors elementwise
    literals = (math.nan, math.inf, -math.inf)
    for i, (key, original) in enumerate(leaves):
        text = tomli_w.dumps(set_key(data, key, literals[i % 3]))
        assert "nan" in text or "inf" in text  # a TOML literal, as a user would type it
        with pytest.raises(InputError) as info:
            scenario_from_text(text, "x.toml")
        assert [p.key for p in info.value.problems] == [key], str(info.value)
        if isinstance(original, float):
            assert "finite" in info.value.problems[0].message, str(info.value)


def test_workspace_excluding_the_start_warns_and_the_run_continues(tmp_path):
    path = tmp_path / "ws.h5"
    result = invoke("simulate", "case2_test2", "--set", "workspace.x=[1.0, 16.0]",
                    "--set", "simulation.duration=0.3", "-o", path, "--quiet")
    assert result.exit_code == 0, result.output
    assert "warning:" in result.stderr and "initial position" in result.stderr
    assert "workspace" in result.stderr
    with h5py.File(path) as f:
        assert bool(f.attrs["complete"]) and f["time"].shape == (4,)
        # the governor keeps r(k) inside the box although the vehicle starts outside it
        assert np.all(f["reference/reachable"][:, 0] >= 1.0 - 1e-6)


def _vehicle_text(**edits: str) -> str:
    text = (DATA_DIR / "naminow_d.toml").read_text()
    for key, value in edits.items():
        lines = [f"{key} = {value}" if line.split("=")[0].strip() == key else line
                 for line in text.splitlines()]
        assert lines != text.splitlines(), key
        text = "\n".join(lines) + "\n"
    return text


@pytest.mark.parametrize("command", ["validate", "simulate"])
def test_vehicle_whose_mass_matrix_is_not_positive_definite(tmp_path, command):
    vehicle = tmp_path / "heavy_cg.toml"
    # CG 100 m aft of the origin: m |r_g|^2 swamps I_yy, so M has a negative eigenvalue
    vehicle.write_text(_vehicle_text(r_g="[-100.0, 0.0, 0.0]"))
    result = invoke(command, "case2_test1", "--set", f'vehicle="{vehicle}"',
                    *(["-o", tmp_path / "run.h5"] if command == "simulate" else []))
    assert_user_error(result, str(vehicle), "rigid_body", "positive definite")
    assert not (tmp_path / "run.h5").exists()


def test_vehicle_file_problems_are_all_reported_at_once(tmp_path):
    vehicle = tmp_path / "broken.toml"
    vehicle.write_text(_vehicle_text(m="-1.0", I_xx="nan", X_uu='"a lot"'))
    result = invoke("validate", "case2_test1", "--set", f'vehicle="{vehicle}"')
    assert_user_error(result, str(vehicle), "3 problems")
    keys = sorted(line.split(":")[0][4:] for line in problem_lines(result.stderr))
    assert keys == ["damping.X_uu", "rigid_body.I_xx", "rigid_body.m"]


def test_every_number_of_the_vehicle_file_must_be_finite(tmp_path):
    from auvctl.vehicle import load_vehicle

    data = tomllib.loads((DATA_DIR / "naminow_d.toml").read_text())
    leaves = _numeric_leaves(data)
    # 6 scalars + 2 vectors in rigid_body, 10 + 10 coefficients, and hull_radius
    assert len(leaves) == 33
    path = tmp_path / "v.toml"
    for i, (key, _) in enumerate(leaves):
        write_toml(path, set_key(data, key, (math.inf, math.nan)[i % 2]))
        with pytest.raises(InputError) as info:
            load_vehicle(path)
        assert [p.key for p in info.value.problems] == [key], str(info.value)


def _installed_qp_solvers() -> set[str]:
    import cvxpy as cp

    return set(cp.installed_solvers())


def test_unknown_solver_is_an_error_listing_the_installed_ones(tmp_path):
    result = invoke("validate", "case2_test1", "--set", "solver.name=NOSUCHSOLVER")
    assert_user_error(result, "solver.name", "NOSUCHSOLVER", "CLARABEL", "OSQP")
    # and simulate refuses before the run, instead of failing every step
    path = tmp_path / "run.h5"
    result = invoke("simulate", "case2_test1", "--set", "solver.name=NOSUCHSOLVER",
                    "-o", path)
    assert_user_error(result, "solver.name")
    assert not path.exists()


def test_an_installed_solver_that_cannot_solve_a_qp_is_refused():
    # SciPy's solver is installed with CVXPY, but takes linear programs only
    assert "SCIPY" in _installed_qp_solvers()
    result = invoke("validate", "case2_test1", "--set", "solver.name=SCIPY")
    assert_user_error(result, "solver.name", "SCIPY", "CLARABEL")


def test_solver_name_is_not_case_sensitive():
    s = load_scenario("case2_test1", ["solver.name=osqp"]).scenario
    assert s.solver.name == "OSQP"


def test_option_the_solver_rejects_is_an_error_naming_solver_options(tmp_path):
    path = tmp_path / "run.h5"
    result = invoke("simulate", "case2_test1", "--set", "solver.options.no_such_setting=1",
                    "--set", "simulation.duration=0.2", "-o", path)
    assert_user_error(result, "solver.options", "no_such_setting")
    assert not path.exists()
    # a real setting passes
    result = invoke("validate", "case2_test1", "--set", "solver.options.max_iter=50")
    assert result.exit_code == 0, result.output


def test_toml_syntax_error_gives_line_and_column_for_both_commands(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n\n[simulation]\nTs = 0.1\nduration = 3 s\n')
    for command in ("validate", "simulate"):
        result = invoke(command, bad)
        assert_user_error(result, str(bad), "line 5", "column 14")


def test_every_solver_the_check_accepts_runs_the_controller():
    from auvctl.controller.solve import qp_solvers
    from auvctl.run import run_scenario

    accepted = qp_solvers()
    assert "CLARABEL" in accepted and "SCIPY" not in accepted
    for name in accepted:
        loaded = load_scenario("case2_test1", ["simulation.duration=0.3", f"solver.name={name}",
                                               "controller.N=5", "controller.Nu=2",
                                               'solver.formulation="condensed"'])
        res = run_scenario(loaded)
        assert res.complete, name
        assert np.all(np.abs(res.tau_unclipped)
                      <= np.array(loaded.scenario.limits.tau_max) * (1 + 1e-6)), name
        assert np.count_nonzero(res.solver["mpc"]["status"] == 0) >= 1, name  # OPTIMAL


# ---------------------------------------------------------------------------------------
# 2. files


@pytest.fixture(scope="module")
def good_log(tmp_path_factory) -> Path:
    """A short real run written by ``auvctl simulate``."""
    path = tmp_path_factory.mktemp("good") / "run.h5"
    result = invoke("simulate", "case2_test2", "--set", "simulation.duration=0.5", "--seed", "4",
                    "-o", path, "--quiet")
    assert result.exit_code == 0, result.output
    return path


def _copy_and(src: Path, dst: Path, edit) -> Path:
    dst.write_bytes(src.read_bytes())
    with h5py.File(dst, "a") as f:
        edit(f)
    return dst


def _set_attr(name: str, value: Any):
    def edit(f):
        f.attrs[name] = value
    return edit


def _del(name: str):
    def edit(f):
        if name in f.attrs:
            del f.attrs[name]
        else:
            del f[name]
    return edit


def _shorten(name: str):
    def edit(f):
        data = f[name][()][:-2]
        del f[name]
        f[name] = data
    return edit


BAD_LOGS = {
    # name: (how to make it from a good log, words in the message)
    "missing": (lambda good, p: p, "not found"),
    "folder": (lambda good, p: (p.mkdir(), p)[1], "folder"),
    "empty": (lambda good, p: (p.write_bytes(b""), p)[1], "not an HDF5 file"),
    "text": (lambda good, p: (p.write_text("time,x\n0,1\n"), p)[1], "not an HDF5 file"),
    "truncated": (lambda good, p: (p.write_bytes(good.read_bytes()[: good.stat().st_size // 2]),
                                   p)[1], "truncated"),
    "signature-only": (lambda good, p: (p.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 64), p)[1],
                       "damaged"),
    "other-program": (lambda good, p: _other_program(p), "not an auvctl log"),
    "future-schema": (lambda good, p: _copy_and(good, p, _set_attr("schema_version", 99)),
                      "schema version 99"),
    "no-schema": (lambda good, p: _copy_and(good, p, _del("schema_version")), "schema_version"),
    "no-dataset": (lambda good, p: _copy_and(good, p, _del("input/tau")), "/input/tau"),
    "short-dataset": (lambda good, p: _copy_and(good, p, _shorten("state/eta")), "rows"),
    "no-stop-reason": (lambda good, p: _copy_and(good, p, _del("stop_reason")), "stop_reason"),
    "stored-scenario-not-toml": (lambda good, p: _copy_and(good, p, _set_attr(
        "scenario", "name = = 3")), "stored scenario"),
    "stored-scenario-invalid": (lambda good, p: _copy_and(good, p, _set_attr(
        "scenario", 'colour = "red"\n[reference]\ntype = "spiral"\n')), "colour"),
}


def _other_program(p: Path) -> Path:
    with h5py.File(p, "w") as f:  # e.g. a NetCDF-4 file of some other tool
        f.attrs["Conventions"] = "CF-1.8"
        f["time"] = np.arange(5.0)
    return p


@pytest.mark.parametrize("command", ["plot", "simulate --from"])
@pytest.mark.parametrize("kind", list(BAD_LOGS))
def test_bad_log_is_a_clear_error_for_plot_and_rerun(good_log, tmp_path, kind, command):
    make, words = BAD_LOGS[kind]
    bad = make(good_log, tmp_path / f"{kind}.h5")
    args = (["plot", bad, "-o", tmp_path / "figs"] if command == "plot"
            else ["simulate", "--from", bad, "-o", tmp_path / "again.h5"])
    result = invoke(*args)
    assert_user_error(result, str(bad), words)
    assert not (tmp_path / "figs").exists() and not (tmp_path / "again.h5").exists()


def _fail_dataset_writes(monkeypatch, after: int, exc: BaseException) -> list[str]:
    """Make the ``after``-th h5py dataset creation raise ``exc`` (a disk filling up)."""
    made: list[str] = []
    real = h5py.Group.create_dataset

    def create_dataset(self, name, *args, **kwargs):
        if len(made) == after:
            raise exc
        made.append(name)
        return real(self, name, *args, **kwargs)

    monkeypatch.setattr(h5py.Group, "create_dataset", create_dataset)
    return made


@pytest.mark.parametrize(("exc", "code", "words"), [
    (OSError(28, "No space left on device"), 2, "cannot write the log"),
    (KeyboardInterrupt(), 130, "unchanged"),
], ids=["disk-full", "ctrl-c"])
def test_a_failed_log_write_leaves_the_old_log_intact_and_no_temp_file(
        good_log, tmp_path, monkeypatch, exc, code, words):
    target = tmp_path / "run.h5"
    target.write_bytes(good_log.read_bytes())
    before = target.read_bytes()
    made = _fail_dataset_writes(monkeypatch, after=6, exc=exc)
    result = invoke("simulate", "case2_test1", "--set", "simulation.duration=0.2", "-o", target,
                    "--quiet")
    assert len(made) == 6  # the new log was half written when the write failed
    assert_user_error(result, str(target), words, code=code)
    assert target.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.h5"]  # no temporary file
    monkeypatch.undo()
    from auvctl.log import read_log

    assert read_log(target).metadata["seed"] == 4  # still the old, readable log


@pytest.mark.parametrize("command", ["validate", "simulate"])
@pytest.mark.parametrize("kind", ["missing", "folder", "latin-1", "vehicle-missing",
                                  "vehicle-folder", "vehicle-syntax"])
def test_missing_or_unreadable_scenario_and_vehicle_files(tmp_path, kind, command):
    scenario = tmp_path / "s.toml"
    vehicle = tmp_path / "v.toml"
    data = resolved("case2_test1")
    if kind == "folder":
        scenario.mkdir()
    elif kind == "latin-1":
        scenario.write_bytes('name = "caf\xe9"\n'.encode("latin-1"))
    elif kind.startswith("vehicle"):
        write_toml(scenario, set_key(data, "vehicle", str(vehicle)))
        if kind == "vehicle-folder":
            vehicle.mkdir()
        elif kind == "vehicle-syntax":
            vehicle.write_text("[rigid_body]\nm = \n")
    culprit = vehicle if kind.startswith("vehicle") else scenario
    words = {"missing": "not found", "folder": "folder", "latin-1": "cannot be read",
             "vehicle-missing": "not found", "vehicle-folder": "folder",
             "vehicle-syntax": "line 2"}[kind]
    extra = ["-o", tmp_path / "run.h5"] if command == "simulate" else []
    assert_user_error(invoke(command, scenario, *extra), str(culprit), words)
    assert not (tmp_path / "run.h5").exists()


# ---------------------------------------------------------------------------------------
# 3. solver faults


class FaultySolve:
    """The controller's real `CvxpySolve`, with faults of the QP solver on chosen steps.

    ``faults[qp][k]`` is what the solver does on step ``k`` for the QP named ``qp``:
    ``"raise"`` (the solver call raises; the exception types alternate between CVXPY's
    ``SolverError`` and numpy's numerical errors: what a failing solve raises; any other
    exception is a bug and must propagate), ``"infeasible"`` (the
    solver reports the QP infeasible and gives no values) or ``"nan"`` (it reports success
    but the values are NaN). The fault is injected inside ``problem.solve``, so the
    wrapped `CvxpySolve` sees it exactly as it would see a real solver's.
    """

    RAISES = ("SolverError", np.linalg.LinAlgError, ArithmeticError)

    def __init__(self, inner, faults: dict[str, dict[int, str]]):
        self.inner, self.faults = inner, faults
        self.k = 0
        self.names: dict[int, str] = {}  # id(problem) -> QP name
        self.injected: list[tuple[int, str, str]] = []

    def __getattr__(self, name: str) -> Any:  # solver, options... of the real one
        return getattr(self.inner, name)

    def __call__(self, problem, variables, options=None):
        import cvxpy as cp

        qp = self.names[id(problem)]
        mode = self.faults.get(qp, {}).get(self.k)
        if mode is None:
            return self.inner(problem, variables, options)
        self.injected.append((self.k, qp, mode))
        real = problem.solve

        def faulty(*args, **kwargs):
            if mode == "raise":
                kind = self.RAISES[len(self.injected) % len(self.RAISES)]
                raise (cp.error.SolverError if kind == "SolverError" else kind)("injected")
            if mode == "infeasible":
                for v in problem.variables():
                    v.save_value(None)
                problem._status, problem._value = cp.INFEASIBLE, math.inf
                return math.inf
            out = real(*args, **kwargs)  # "nan": solved, then the values are garbage
            for v in variables:
                v.save_value(np.full(v.shape, np.nan))
            return out

        problem.solve = faulty  # an instance attribute shadows the method for this call
        try:
            return self.inner(problem, variables, options)
        finally:
            del problem.solve


def with_faults(controller, faults: dict[str, dict[int, str]]) -> FaultySolve:
    """Replace ``controller.solve`` by a `FaultySolve` that knows the step ``k``."""
    solve = FaultySolve(controller.solve, faults)
    solve.names[id(controller.mpc.problem)] = "mpc"
    if hasattr(controller, "governor"):
        solve.names[id(controller.governor.problem)] = "governor"
    controller.solve = solve
    step = controller.step

    def counted(k, *args):
        solve.k = k
        return step(k, *args)

    controller.step = counted
    return solve


def faulty_run(overrides: list[str], faults: dict[str, dict[int, str]]):
    from auvctl.controller import build_controller
    from auvctl.run import build_reference, run_scenario
    from auvctl.vehicle import load_vehicle

    loaded = load_scenario("case2_test1", ["simulation.duration=3", *overrides])
    s = loaded.scenario
    ctrl = build_controller(s, load_vehicle(s.vehicle), build_reference(s))
    solve = with_faults(ctrl, faults)
    return loaded, run_scenario(loaded, controller=ctrl), solve


def _expected_kinds(mpc_steps: set[int], both_steps: set[int], nu: int, n: int) -> list[int]:
    """The fallback of (22) per step, by Algorithm 1's chain (docs/qps.md), from the schedule
    alone: the governor's plan when only (22) fails; when both fail the previous plan
    shifted (Nu - 1 increments are left of it), then the input held."""
    from auvctl.controller.base import Fallback

    kinds, shifted = [], 0
    for k in range(n):
        if k in both_steps:
            shifted += 1
            kinds.append(Fallback.SHIFTED_PLAN if shifted < nu else Fallback.HOLD)
        elif k in mpc_steps:
            kinds.append(Fallback.GOVERNOR_PLAN)
            shifted = 0  # the governor's plan is stored as the new plan
        else:
            kinds.append(Fallback.NONE)
            shifted = 0
    return [int(x) for x in kinds]


def _assert_inputs_within_bounds(loaded, res) -> None:
    tau_max = np.asarray(loaded.scenario.limits.tau_max)
    assert np.all(np.isfinite(res.tau))
    assert np.all(np.abs(res.tau_unclipped) <= tau_max * (1 + 1e-6))  # as planned


SCHEDULES = {
    # name: (steps where only (22) fails, steps where both QPs fail, modes cycled over steps)
    "every-7th-mpc-raises": (set(range(3, 31, 7)), set(), ("raise",)),
    "every-7th-both-nan-or-infeasible": (set(), set(range(2, 31, 7)), ("nan", "infeasible")),
    "ten-in-a-row-mpc": (set(range(5, 15)), set(), ("infeasible", "nan", "raise")),
    "ten-in-a-row-both": (set(), set(range(5, 15)), ("raise", "nan", "infeasible")),
}


@pytest.mark.parametrize("skip", ["true", "false"], ids=["skip-governor", "governor-first"])
@pytest.mark.parametrize("name", list(SCHEDULES))
def test_solver_faults_fall_back_keep_inputs_in_bounds_and_are_logged(name, skip, tmp_path):
    from auvctl.controller.base import Fallback, SolveStatus
    from auvctl.log import read_log, write_log

    mpc_steps, both_steps, modes = SCHEDULES[name]
    nu = 4
    faults: dict[str, dict[int, str]] = {"mpc": {}, "governor": {}}
    for i, k in enumerate(sorted(mpc_steps | both_steps)):
        faults["mpc"][k] = modes[i % len(modes)]
        if k in both_steps:
            faults["governor"][k] = modes[(i + 1) % len(modes)]
    loaded, res, solve = faulty_run([f"controller.Nu={nu}", f"solver.skip_governor={skip}"],
                                    faults)
    assert res.complete and res.n == 31, res.stop_reason
    assert {k for k, _, _ in solve.injected} == mpc_steps | both_steps  # they did happen
    _assert_inputs_within_bounds(loaded, res)

    kinds = _expected_kinds(mpc_steps, both_steps, nu, res.n)
    np.testing.assert_array_equal(res.solver["mpc"]["fallback"], kinds)
    gov = np.where(np.isin(np.arange(res.n), sorted(both_steps)),
                   int(Fallback.PREVIOUS_REFERENCE), int(Fallback.NONE))
    np.testing.assert_array_equal(res.solver["governor"]["fallback"], gov)
    for k in sorted(mpc_steps | both_steps):  # what the solver did is the recorded status
        expected = (SolveStatus.INFEASIBLE if faults["mpc"][k] == "infeasible"
                    else SolveStatus.ERROR)
        assert res.solver["mpc"]["status"][k] == expected, k
    held = np.asarray(kinds) == int(Fallback.HOLD)
    np.testing.assert_array_equal(res.degraded, held)
    for k in np.flatnonzero(held):  # "hold": tau(k) = tau(k-1)
        np.testing.assert_array_equal(res.tau[k], res.tau[k - 1])
    assert res.fallback_count() == {"mpc": int(np.count_nonzero(kinds)),
                                    "governor": len(both_steps), "mpc_trial": 0}

    back = read_log(write_log(res, tmp_path / "faults.h5"))
    with h5py.File(tmp_path / "faults.h5") as f:
        np.testing.assert_array_equal(f["solver/mpc/fallback"][()], kinds)
        np.testing.assert_array_equal(f["state/degraded"][()], held)
    assert back.fallback_count() == res.fallback_count()


def test_baseline_controller_shifts_then_holds_through_ten_failed_steps():
    from auvctl.controller.base import Fallback

    faults = {"mpc": {k: ("raise", "nan", "infeasible")[k % 3] for k in range(5, 15)}}
    loaded, res, _ = faulty_run(["controller.type=baseline", "controller.Nu=3"], faults)
    assert res.complete and res.n == 31
    _assert_inputs_within_bounds(loaded, res)
    kinds = res.solver["mpc"]["fallback"]
    expected = [0] * 5 + [int(Fallback.SHIFTED_PLAN)] * 2 + [int(Fallback.HOLD)] * 8 + [0] * 16
    np.testing.assert_array_equal(kinds, expected)
    np.testing.assert_array_equal(res.degraded, np.asarray(expected) == int(Fallback.HOLD))


@pytest.mark.parametrize("quiet", [False, True], ids=["summary", "quiet"])
def test_cli_summary_reports_fallbacks_and_a_degraded_run(tmp_path, monkeypatch, quiet):
    from auvctl.controller import build_controller

    both = {k: ("raise", "nan", "infeasible")[k % 3] for k in range(5, 15)}  # ten in a row
    faults = {"mpc": {**both, 20: "raise", 27: "nan"}, "governor": dict(both)}

    def faulty_controller(s, vehicle, reference):
        ctrl = build_controller(s, vehicle, reference)
        with_faults(ctrl, faults)
        return ctrl

    monkeypatch.setattr(auvctl.run, "build_controller", faulty_controller)
    path = tmp_path / "faults.h5"
    result = invoke("simulate", "case2_test1", "--set", "simulation.duration=3",
                    "--set", "controller.Nu=4", "-o", path, *(["--quiet"] if quiet else []))
    assert result.exit_code == 0, result.output  # the run completed
    # Nu - 1 = 3 shifted increments, then 7 steps held; steps 20 and 27 use the governor plan
    # fallback steps count once however many QPs fell back on them
    assert "solver fallbacks on 12 of 31 steps (governor 10, mpc 12;" in result.stderr
    assert "degraded run: on 7 of 31 steps" in result.stderr
    if not quiet:
        rows = {line.split("│")[1].strip(): line.split("│")[2].strip()
                for line in result.stdout.splitlines() if line.count("│") >= 3}
        assert rows["fallback steps, all QPs"] == "12"  # the governor's 10 are mpc steps too
        assert rows["fallback steps, mpc"] == "12"
        assert rows["degraded steps (input held)"] == "7"
    with h5py.File(path) as f:
        assert np.count_nonzero(f["solver/mpc/fallback"][()]) == 12
        assert np.count_nonzero(f["solver/governor/fallback"][()]) == 10
        assert np.count_nonzero(f["state/degraded"][()]) == 7
        tau = f["input/tau"][()]
    assert np.all(np.abs(tau) <= np.array([600.0, 600, 600, 300, 300, 300]))


# ---------------------------------------------------------------------------------------
# 4. plant faults: runs that really diverge, through the CLI
#
# RK4 is stable for h * |lambda| below about 2.79. The quadratic pitch and yaw damping of
# the Naminow-D, M_|q|q = N_|r|r = -4127 N m s^2 against I + added inertia of about 300
# kg m^2, linearises to lambda = -2 * 4127 / 300 * |q| ~ -27 |q| 1/s, so a coarse sub-step
# (a large Ts with few substeps, a plausible user mistake) leaves the stability region as
# soon as the vehicle turns: the simulated state grows without bound.

DIVERGING = {
    # no sub-steps at Ts = 0.3 s: pitch oscillates with a growing amplitude to pi/2
    "theta": (["simulation.Ts=0.3", "simulation.substeps=1", "simulation.duration=30"],
              "|theta| reached pi/2"),
    # h = 1/3 s while yawing at 1 rad/s: h |lambda| ~ 9, the state overflows in one step
    "non-finite": (["simulation.Ts=1.0", "simulation.substeps=3", "simulation.duration=30",
                    "initial.nu=[0.0, 0.0, 0.0, 0.0, 0.0, 1.0]"], "non-finite state"),
}


@pytest.mark.parametrize("kind", list(DIVERGING))
def test_a_diverging_run_stops_with_its_reason_and_writes_the_partial_log(tmp_path, kind):
    overrides, reason = DIVERGING[kind]
    path = tmp_path / "diverged.h5"
    args = [a for o in [*overrides, "controller.N=6", "controller.Nu=3"] for a in ("--set", o)]
    result = invoke("simulate", "case2_test1", *args, "-o", path)
    assert_user_error(result, "stopped early", reason, str(path), code=1)
    with h5py.File(path) as f:
        assert bool(f.attrs["complete"]) is False
        stop = f.attrs["stop_reason"]
        n = f["time"].shape[0]
        eta = f["state/eta"][()]
        time = f["time"][()]
        assert all(f[name].shape[0] == n for name in ("state/nu", "input/tau",
                                                      "solver/mpc/fallback", "state/degraded"))
    assert stop.startswith(reason)
    Ts = float(overrides[0].split("=")[1])
    assert n < round(30 / Ts) + 1  # it did stop early
    assert f"t = {n * Ts:.3f} s" in stop  # the state at t_n, the first row not logged
    np.testing.assert_allclose(time, Ts * np.arange(n), atol=1e-9)
    # every logged row is a state the run really had: finite, below the singularity
    assert np.all(np.isfinite(eta)) and np.all(np.abs(eta[:, 4]) < math.pi / 2)
    assert f"({n} rows, complete = false)" in result.stderr
    if kind == "theta":
        assert n > 3  # it ran for a while before it diverged


# ---------------------------------------------------------------------------------------
# 5. interruption (Ctrl-C during simulate: tests/test_cli.py sends SIGINT to a real run;
# during the log write: test_a_failed_log_write_... above)

#: two 2-s runs, then two 300-s runs (seconds each): the Ctrl-C comes after the first run,
#: while the long ones run, however fast the machine (runs of one length all finished
#: before it once the solves got faster)
SWEEP_ARGS = ["sweep", "case2_test1", "--param", "simulation.duration", "--values", "2,300",
              "--seeds", "2", "--workers", "2", "--set", "controller.N=8"]


def _sigint_default() -> None:
    """In the child, before exec: Ctrl-C as a user's terminal delivers it. A test run in the
    background of a non-interactive shell inherits SIGINT ignored, and so would the sweep
    (its runs then all finished and it exited 0: the test failed that way)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_ctrl_c_on_a_real_cli_sweep_keeps_finished_runs_and_the_same_command_resumes(tmp_path):
    import psutil

    from auvctl.log import read_log

    out = tmp_path / "sweep"
    env = {k: v for k, v in os.environ.items() if k != "COLUMNS"}
    proc = subprocess.Popen([sys.executable, "-m", "auvctl", *SWEEP_ARGS, "-o", str(out)],
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env, start_new_session=True,
                            preexec_fn=_sigint_default)
    seen: list[str] = []
    try:
        assert proc.stderr is not None
        for line in proc.stderr:  # "  1/4 R=0.05_seed0: done" once the first run finished
            seen.append(line)
            if line.strip().startswith("1/4 "):
                break
        assert seen and seen[-1].strip().startswith("1/4 "), "".join(seen)
        children = psutil.Process(proc.pid).children(recursive=True)
        assert children  # the worker processes
        os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal does
        _, rest = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:  # the test failed: leave no processes behind
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    stderr = "".join(seen) + rest
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr
    assert "sweep interrupted" in stderr and "resumes" in stderr
    _, alive = psutil.wait_procs(children, timeout=20)
    assert [p for p in alive if p.status() != psutil.STATUS_ZOMBIE] == []  # workers stopped
    kept = sorted((out / "runs").glob("*.h5"))
    assert 1 <= len(kept) < 4
    assert all(read_log(p).complete for p in kept)  # only finished runs, no partial ones
    assert list((out / "runs").glob(".*.tmp")) == []
    before = {p.name: p.read_bytes() for p in kept}

    result = invoke(*SWEEP_ARGS, "-o", out)  # the identical command again
    assert result.exit_code == 0, result.output
    assert f"{len(kept)} run(s) reused" in result.stdout
    logs = sorted((out / "runs").glob("*.h5"))
    assert len(logs) == 4 and all(read_log(p).complete for p in logs)
    for name, data in before.items():  # the finished runs were kept, not run again
        assert (out / "runs" / name).read_bytes() == data


# ---------------------------------------------------------------------------------------
# 6. reproducibility

#: datasets that hold wall-clock times, and root attributes that say when or how a log
#: was made: all that may differ between two runs of the same scenario and seed
TIMING = {"solver/governor/solve_time", "solver/mpc/solve_time", "solver/step_time"}

REPRO = ["case2_test2", "--set", "simulation.duration=4", "--set", "workspace.x=0.5",
         "--set", "controller.N=8", "--seed", "11"]  # waves on, governor active (the box)


def _datasets(path: Path) -> dict[str, tuple[np.ndarray, dict]]:
    out: dict[str, tuple[np.ndarray, dict]] = {}
    with h5py.File(path) as f:
        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                attrs = {k: v for k, v in obj.attrs.items() if k not in ("DIMENSION_LIST",
                                                                         "REFERENCE_LIST")}
                out[name] = (obj[()], attrs)
        f.visititems(visit)
        out["/"] = (np.array(0), dict(f.attrs))
    return out


def _assert_same_run(a: Path, b: Path, skip_attrs: set[str]) -> None:
    da, db = _datasets(a), _datasets(b)
    assert set(da) == set(db)
    assert len(da) > 20  # every dataset of docs/log.md, not a handful
    for name in sorted(set(da) - TIMING - {"/"}):
        np.testing.assert_array_equal(db[name][0], da[name][0], err_msg=name)
        assert db[name][0].dtype == da[name][0].dtype, name
        assert set(db[name][1]) == set(da[name][1]), name
    ra, rb = da["/"][1], db["/"][1]
    assert set(ra) == set(rb)
    for key in sorted(set(ra) - skip_attrs - {"created"}):
        np.testing.assert_array_equal(rb[key], ra[key], err_msg=key)


def test_same_scenario_overrides_and_seed_give_identical_logs_and_from_reproduces(tmp_path):
    first, second, rerun, other = (tmp_path / f"{n}.h5" for n in ("a", "b", "rerun", "other"))
    assert invoke("simulate", *REPRO, "-o", first, "--quiet").exit_code == 0
    # the second run in another interpreter, with another hash seed
    env = {**os.environ, "PYTHONHASHSEED": "12345"}
    proc = subprocess.run([sys.executable, "-m", "auvctl", "simulate", *REPRO, "-o",
                           str(second), "--quiet"], cwd=tmp_path, capture_output=True,
                          text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr
    # `source` is provenance: the other interpreter, started elsewhere, may resolve the
    # shipped name to the installed package's copy of the same file
    _assert_same_run(first, second, skip_attrs={"source"})
    with h5py.File(first) as f:  # the comparison covered both QPs and the random waves
        assert np.any(f["solver/governor/status"][()] == 0)
        assert np.any(f["solver/mpc/status"][()] == 0)
        assert np.ptp(f["disturbance/tau_wave"][()]) > 0

    result = invoke("simulate", "--from", first, "-o", rerun, "--quiet")
    assert result.exit_code == 0, result.output
    # a re-run has its own provenance: the log it came from, no further overrides
    _assert_same_run(first, rerun, skip_attrs={"source", "overrides"})
    with h5py.File(rerun) as f:
        assert f.attrs["source"] == str(first) and len(f.attrs["overrides"]) == 0

    # and the comparison can fail: another seed gives other waves and another run
    assert invoke("simulate", *REPRO[:-1], "12", "-o", other, "--quiet").exit_code == 0
    with pytest.raises(AssertionError):
        _assert_same_run(first, other, skip_attrs={"seed", "overrides", "scenario"})


class FailsAt:
    """A stand-in controller that raises ``exc`` at step ``at`` and holds zero before."""

    qp_names = ("mpc",)
    horizon = 2

    def __init__(self, at: int, exc: BaseException):
        self.at, self.exc = at, exc

    def step(self, k, t, x, x_prev, tau_prev):
        from auvctl.controller.base import ControlStep

        if k == self.at:
            raise self.exc
        return ControlStep(tau=np.zeros(6), desired=np.zeros(6), reachable=np.zeros(6))


@pytest.mark.parametrize("exc", [np.linalg.LinAlgError("Matrix is not positive definite"),
                                 ValueError("math domain error"),
                                 ZeroDivisionError("float division by zero")],
                         ids=["LinAlgError", "ValueError", "ZeroDivisionError"])
def test_a_controller_that_fails_numerically_stops_the_run_cleanly(exc, tmp_path, monkeypatch):
    monkeypatch.setattr(auvctl.run, "build_controller", lambda s, v, r: FailsAt(3, exc))
    path = tmp_path / "failed.h5"
    result = invoke("simulate", "case2_test1", "--set", "simulation.duration=1", "-o", path)
    assert_user_error(result, "stopped early", "controller failed at t = 0.300 s",
                      type(exc).__name__, str(exc), code=1)
    with h5py.File(path) as f:  # rows 0..2; row 3 had a state but no input
        assert f["time"].shape == (3,) and not bool(f.attrs["complete"])
        assert f.attrs["stop_reason"].startswith("controller failed at t = 0.300 s")


def test_a_programming_error_in_the_controller_is_not_hidden():
    from auvctl.run import run_scenario

    loaded = load_scenario("case2_test1", ["simulation.duration=1"])
    with pytest.raises(TypeError, match="a bug"):
        run_scenario(loaded, controller=FailsAt(2, TypeError("a bug")))


#: found by tests/test_properties.py: RK4 at h = 0.49 s diverges (w ~ -54 m/s, q ~ 75
#: rad/s at step 4); the condensed governor's Hessian, ~1e26 there, is numerically
#: indefinite, and its Cholesky factorisation raised where the sparse form copes; such a
#: failure now counts as a failed solve and the fallbacks take over
DIVERGING_CONDENSED = {
    "name": "diverging", "simulation": {"Ts": 0.486968, "duration": 1.947872, "substeps": 1},
    "reference": {"type": "spiral", "radius": 1.0, "omega": 0.0, "climb_rate": 0.0,
                  "t_end": 1.0},
    "controller": {"N": 6, "Nu": 1, "Q1": 1.0, "Q2": 1.0, "R": 1.0, "P": 1.0},
    "limits": {"tau_max": [100.0, 100.0, 31.6228, 100.0, 1000.0, 100.0],
               "velocity_max": [1.0, 1.0, 1.0], "theta_max": 1.0},
    "disturbance": {"current": {"enabled": False}, "waves": {"enabled": False}},
    "solver": {"formulation": "condensed", "skip_governor": False},
}


def test_the_condensed_failure_on_a_diverging_state_falls_back_through_the_cli(tmp_path):
    scenario = write_toml(tmp_path / "diverging.toml", DIVERGING_CONDENSED)
    path = tmp_path / "diverging.h5"
    result = invoke("simulate", scenario, "-o", path, "--quiet")
    assert result.exit_code == 0, result.output
    with h5py.File(path) as f:
        assert bool(f.attrs["complete"]) and f["time"].shape == (5,)
        assert np.any(f["solver/governor/status"][:] == 3)  # SolveStatus.ERROR


def test_condensed_copes_with_a_diverging_state_as_the_sparse_form_does():
    from auvctl.run import run_scenario

    sparse = set_key(DIVERGING_CONDENSED, "solver.formulation", "sparse")
    for data in (sparse, DIVERGING_CONDENSED):
        res = run_scenario(scenario_from_text(tomli_w.dumps(data)))
        assert res.complete, (data["solver"]["formulation"], res.stop_reason)


def test_a_sweep_reruns_a_damaged_or_partial_log_instead_of_reusing_it(tmp_path, monkeypatch):
    import auvctl.study
    import auvctl.sweep
    from auvctl.log import read_log, write_log

    def in_process(tasks, workers):  # the reuse logic is under test, not the processes
        yield from (auvctl.study.execute_task(t) for t in tasks)

    monkeypatch.setattr(auvctl.study, "_run_local", in_process)
    args = dict(scenario="case2_test1", param="R", values=["0.05", "0.5"], seeds=1,
                overrides=["simulation.duration=0.3", "controller.N=6", "controller.Nu=3"],
                outdir=tmp_path)
    first = auvctl.sweep.run_sweep(**args)
    assert [r.status for r in first.rows] == ["done", "done"]
    truncated, partial = (Path(r.log) for r in first.rows)
    truncated.write_bytes(truncated.read_bytes()[:2000])  # a copy that was cut off
    cut = read_log(partial)
    cut.truncate(2)
    cut.complete, cut.stop_reason = False, "interrupted at t = 0.200 s"
    write_log(cut, partial)  # the same scenario, stopped early

    again = auvctl.sweep.run_sweep(**args)
    assert again.skipped == 0
    assert [r.status for r in again.rows] == ["done", "done"]
    for log in (truncated, partial):
        back = read_log(log)
        assert back.complete and back.n == 4
