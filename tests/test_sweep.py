"""Sweeps: local processes and a real Dask LocalCluster, reuse of finished runs, failed runs,
parameter names and grids, and Ctrl-C with resume.

Every run is tiny (2 s of simulated time, 20 control steps) so the whole file stays short.
"""

from __future__ import annotations

import csv
import math
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import tomllib
from typing import get_args

import numpy as np
import psutil
import pytest
from pydantic import BaseModel
from study_helpers import physics, same_metrics

import auvctl.study as study_module
from auvctl.errors import InputError
from auvctl.log import read_log
from auvctl.metrics import summarize
from auvctl.run import run_scenario
from auvctl.scenario import Scenario, load_scenario
from auvctl.study import FAILED, REUSED, SHORT_NAMES, RunRow
from auvctl.sweep import (
    CSV_FIELDS,
    default_grid,
    plan_sweep,
    resolve_param,
    run_sweep,
)

SCENARIO = "case2_test1"
SHORT = ["simulation.duration=2"]
VALUES = ["0.05", "0.5"]
SEEDS = 2


def _models(annotation) -> list[type[BaseModel]]:
    """The pydantic models inside an annotation (``X | None``, unions of references)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    return [m for a in get_args(annotation) for m in _models(a)]


def _has_key(model: type[BaseModel], parts: list[str]) -> bool:
    field = model.model_fields.get(parts[0])
    if field is None:
        return False
    return len(parts) == 1 or any(_has_key(m, parts[1:]) for m in _models(field.annotation))


def _by_run(rows: list[RunRow]) -> dict[tuple[str, int], RunRow]:
    return {(r.value_text, r.seed): r for r in rows}


@pytest.fixture(scope="module")
def local(tmp_path_factory):
    """The reference sweep: R in {0.05, 0.5}, two seeds, two local worker processes."""
    out = tmp_path_factory.mktemp("sweep-local")
    calls: list[tuple[int, int, str]] = []
    res = run_sweep(SCENARIO, "R", VALUES, seeds=SEEDS, workers=2, overrides=SHORT,
                    outdir=out, progress=lambda d, t, row: calls.append((d, t, row.status)))
    return res, out, calls


def test_local_sweep_writes_one_log_per_value_and_seed(local):
    res, out, calls = local
    assert res.param == "controller.R"
    assert res.failed == [] and res.skipped == 0
    logs = sorted((out / "runs").glob("*.h5"))
    assert len(logs) == len(VALUES) * SEEDS == len(res.rows)
    # each log stores the scenario it claims: the swept value and seed base + i
    base_seed = load_scenario(SCENARIO).scenario.simulation.seed
    seen = set()
    for row in res.rows:
        run = read_log(row.log)
        stored = tomllib.loads(run.metadata["scenario"])
        assert run.complete
        assert stored["controller"]["R"] == float(row.value_text)
        assert stored["simulation"]["seed"] == base_seed + row.seed_index == row.seed
        assert stored["simulation"]["duration"] == 2.0
        assert run.n == 21  # 2 s at Ts = 0.1: t_k for k = 0..20
        seen.add((row.value_text, row.seed))
    assert seen == {(v, base_seed + i) for v in VALUES for i in range(SEEDS)}
    # progress after every run, counting up to the total
    assert [c[:2] for c in calls] == [(i, 4) for i in range(1, 5)]


# the controller warns about inaccurate solves; the sweep's workers silence it, this direct
# run does not
@pytest.mark.filterwarnings("ignore:Solution may be inaccurate")
def test_sweep_run_equals_the_same_run_made_directly(local):
    # a second path to the same numbers: load and run in this process, no sweep machinery
    res, _, _ = local
    row = _by_run(res.rows)[("0.5", 1)]
    direct = run_scenario(load_scenario(SCENARIO, [*SHORT, "controller.R=0.5",
                                                   "simulation.seed=1"]))
    logged = read_log(row.log)
    np.testing.assert_array_equal(logged.eta, direct.eta)
    np.testing.assert_array_equal(logged.tau, direct.tau)
    assert same_metrics(physics(row.metrics), physics(summarize(direct)))


def test_csv_has_one_row_per_run_with_metrics_of_its_log(local):
    res, out, _ = local
    assert res.csv_path == out / "summary.csv"
    with open(res.csv_path, newline="") as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == 4
    assert list(table[0])[: len(CSV_FIELDS)] == list(CSV_FIELDS)
    for line in table:
        assert line["param"] == "controller.R" and line["status"] == "done"
        # recomputed from the log file itself, not from the sweep's row
        expected = summarize(read_log(line["log"]))
        assert float(line["value"]) == tomllib.loads(
            read_log(line["log"]).metadata["scenario"])["controller"]["R"]
        for key in ("rms_error", "docking_error_x", "fallbacks", "violation_tau_force"):
            assert float(line[key]) == pytest.approx(float(expected[key]), rel=1e-15)


def test_plot_is_a_png_with_one_panel_per_metric(local):
    import matplotlib.image

    res, out, _ = local
    assert res.plot_path == out / "sweep_R.png"
    assert res.plot_path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = matplotlib.image.imread(res.plot_path)
    assert img.shape[0] > 300 and img.shape[1] > 300
    assert img[..., :3].std() > 0.05  # something is drawn, not a blank canvas


def test_rerun_reuses_every_finished_run_without_running_it(local, tmp_path):
    res, out, _ = local
    copy = tmp_path / "again"
    shutil.copytree(out, copy)
    mtimes = {p.name: p.stat().st_mtime_ns for p in (copy / "runs").glob("*.h5")}
    again = run_sweep(SCENARIO, "R", VALUES, seeds=SEEDS, workers=2, overrides=SHORT,
                      outdir=copy)
    assert again.skipped == again.total == 4
    assert {r.status for r in again.rows} == {REUSED}
    # no log was rewritten: no run executed
    assert {p.name: p.stat().st_mtime_ns for p in (copy / "runs").glob("*.h5")} == mtimes
    first = _by_run(res.rows)
    for r in again.rows:
        assert same_metrics(r.metrics, first[(r.value_text, r.seed)].metrics)


def test_resume_runs_only_what_is_missing_or_different(local, tmp_path):
    _, out, _ = local
    copy = tmp_path / "resume"
    shutil.copytree(out, copy)
    missing = copy / "runs" / "R=0.5_seed1.h5"
    missing.unlink()
    res = run_sweep(SCENARIO, "R", VALUES, seeds=SEEDS, workers=1, overrides=SHORT,
                    outdir=copy)
    assert res.skipped == 3
    assert [r.status for r in res.rows if r.log == str(missing)] == ["done"]
    assert read_log(missing).complete
    # a different scenario (another duration) under the same log names is not reused
    other = run_sweep(SCENARIO, "R", ["0.05"], seeds=1, workers=1,
                      overrides=["simulation.duration=1"], outdir=copy)
    assert other.skipped == 0 and other.rows[0].status == "done"
    assert read_log(other.rows[0].log).n == 11


@pytest.fixture(scope="module")
def dask_cluster():
    distributed = pytest.importorskip("dask.distributed")
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                       host="127.0.0.1", dashboard_address=None)
    yield cluster
    cluster.close()


def test_dask_cluster_gives_the_same_metrics_as_local_processes(local, dask_cluster,
                                                                tmp_path):
    res, _, _ = local
    on_dask = run_sweep(SCENARIO, "R", VALUES, seeds=SEEDS, overrides=SHORT,
                        outdir=tmp_path / "dask", scheduler=dask_cluster.scheduler_address)
    assert on_dask.failed == [] and on_dask.skipped == 0
    assert len(list((tmp_path / "dask" / "runs").glob("*.h5"))) == 4
    first = _by_run(res.rows)
    for r in on_dask.rows:
        assert r.status == "done"
        ref = first[(r.value_text, r.seed)]
        # same seed, same scenario: bit-identical physics on another executor
        assert same_metrics(physics(r.metrics), physics(ref.metrics))
        np.testing.assert_array_equal(read_log(r.log).eta, read_log(ref.log).eta)
    # the two seeds differ (the waves are random), so the check above is not vacuous
    a, b = first[("0.05", 0)].metrics, first[("0.05", 1)].metrics
    assert a["rms_error"] != b["rms_error"]


def test_unreachable_scheduler_is_a_user_error(tmp_path, monkeypatch):
    pytest.importorskip("dask.distributed")
    monkeypatch.setattr(study_module, "DASK_CONNECT_TIMEOUT", "1s")  # give up sooner
    # a port nobody listens on: bind one, then close it
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(InputError, match="cannot connect"):
        run_sweep(SCENARIO, "R", ["0.05"], overrides=SHORT, outdir=tmp_path / "x",
                  scheduler=f"tcp://127.0.0.1:{port}")
    assert not (tmp_path / "x").exists()


def test_failed_runs_are_reported_and_the_others_complete(tmp_path):
    out = tmp_path / "fail"
    # Ts = 5 s with a single RK4 step per interval passes validation, but the explicit
    # integrator is unstable at that step and the pitch diverges on the first interval.
    # Ts = 0.2: the log path is taken by a folder, so write_log raises inside the worker.
    blocked = out / "runs" / "Ts=0.2_seed0.h5"
    blocked.mkdir(parents=True)
    overrides = [*SHORT, "simulation.substeps=1"]
    res = run_sweep(SCENARIO, "Ts", ["0.1", "5.0", "0.2"], workers=2, overrides=overrides,
                    outdir=out)
    status = {r.value_text: r for r in res.rows}
    assert status["0.1"].status == "done" and read_log(status["0.1"].log).complete
    assert status["5.0"].status == FAILED and "theta" in status["5.0"].reason
    assert status["0.2"].status == FAILED and "cannot write" in status["0.2"].reason
    assert sorted(name for name, _ in res.failed) == ["Ts=0.2_seed0", "Ts=5.0_seed0"]
    # the diverged run keeps its partial log, marked incomplete
    partial = read_log(status["5.0"].log)
    assert not partial.complete and "pi/2" in partial.stop_reason
    with open(res.csv_path, newline="") as fh:
        assert [line["status"] for line in csv.DictReader(fh)] == ["done", FAILED, FAILED]
    # a rerun reuses the good run and tries the failed ones again
    again = run_sweep(SCENARIO, "Ts", ["0.1", "5.0", "0.2"], workers=2, overrides=overrides,
                      outdir=out)
    assert again.skipped == 1 and len(again.failed) == 2


def test_short_names_resolve_to_keys_of_the_scenario_schema():
    assert resolve_param("R") == "controller.R"
    assert resolve_param("Ts") == "simulation.Ts"
    assert resolve_param("d_max") == "disturbance.waves.d_max"
    assert resolve_param("theta_max") == "limits.theta_max"
    assert resolve_param("controller.Nu") == "controller.Nu"  # dotted keys as they are
    # every short name names a real field of the schema
    for key in SHORT_NAMES.values():
        assert _has_key(Scenario, key.split(".")), key


def test_unknown_names_and_bad_values_are_input_errors_before_any_run(tmp_path):
    out = tmp_path / "never"
    with pytest.raises(InputError) as err:
        run_sweep(SCENARIO, "Rr", ["1"], overrides=SHORT, outdir=out)
    assert "Rr" in str(err.value) and "unknown parameter" in str(err.value)
    with pytest.raises(InputError, match=r"controller\.RR.*unknown key"):
        run_sweep(SCENARIO, "controller.RR", ["1"], overrides=SHORT, outdir=out)
    # R must be positive definite: both bad values are listed, none runs
    with pytest.raises(InputError) as err:
        run_sweep(SCENARIO, "R", ["0.05", "-1", "0"], overrides=SHORT, outdir=out)
    msg = str(err.value)
    assert "controller.R" in msg and "-1" in msg and "value 0)" in msg
    with pytest.raises(InputError, match="seeds"):
        run_sweep(SCENARIO, "R", ["0.05"], seeds=0, overrides=SHORT, outdir=out)
    with pytest.raises(InputError, match="scalar"):
        run_sweep(SCENARIO, "tau_max", None, overrides=SHORT, outdir=out)
    # the solver check too: a value no installed solver takes, or a setting it rejects
    with pytest.raises(InputError) as err:
        run_sweep(SCENARIO, "solver.name", ["CLARABEL", "NOSUCH"], overrides=SHORT,
                  outdir=out)
    assert "solver.name" in str(err.value) and "(sweep value NOSUCH)" in str(err.value)
    with pytest.raises(InputError, match=r"solver\.options.*no_such_setting"):
        run_sweep(SCENARIO, "R", ["0.05"], overrides=[*SHORT, "solver.options.no_such_setting=1"],
                  outdir=out)
    assert not out.exists()  # nothing was launched or written


def test_default_grids_around_the_scenario_value(tmp_path):
    s = load_scenario(SCENARIO).scenario
    # R = 0.05 (Table II) times 0.25, 0.5, 1, 2, 4
    assert [float(v) for v in default_grid(s, "controller.R")] == [0.0125, 0.025, 0.05, 0.1,
                                                                   0.2]
    # N = 20: a small integer grid around it
    assert default_grid(s, "controller.N") == ["10", "15", "20", "30", "40"]
    # theta_max = 1 rad: 2 and 4 rad are not below pi/2 and are left out of the runs
    tasks, _ = plan_sweep(SCENARIO, "limits.theta_max", values=None, seeds=1, overrides=SHORT,
                          runs_dir=tmp_path)
    assert [t.value for t in tasks] == [0.25, 0.5, 1.0]
    assert all(t.value < math.pi / 2 for t in tasks)


# ---------------------------------------------------------------------------------------
# Ctrl-C: a real subprocess, SIGINT to its whole process group


#: the interrupted sweep: two 2-s runs, then two 300-s runs (seconds each), so that its
#: Ctrl-C, sent after the first run, comes while the long ones run (runs of one length all
#: finished before it once the solves got faster)
INTERRUPTED = ("case2_test1", "simulation.duration", ["2", "300"])
SWEEP_SCRIPT = textwrap.dedent(f"""
    import sys
    from auvctl.sweep import run_sweep
    INTERRUPTED = {INTERRUPTED!r}

    def progress(done, total, row):
        print("DONE", done, total, flush=True)

    if __name__ == "__main__":  # the worker processes import this module again
        try:
            run_sweep(*INTERRUPTED, seeds=2, workers=2, outdir=sys.argv[1],
                      progress=progress)
        except KeyboardInterrupt:
            print("INTERRUPTED", flush=True)
            sys.exit(130)
        print("FINISHED", flush=True)
""")


def _sigint_default() -> None:
    """In the child, before exec: Ctrl-C as a user's terminal delivers it. A test run in the
    background of a non-interactive shell inherits SIGINT ignored, and so would the sweep
    (its runs then all finished and it exited 0: the test failed that way)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_ctrl_c_keeps_finished_runs_stops_workers_and_resumes(tmp_path):
    out = tmp_path / "interrupted"
    script = tmp_path / "sweep_script.py"
    script.write_text(SWEEP_SCRIPT)
    proc = subprocess.Popen([sys.executable, str(script), str(out)], stdout=subprocess.PIPE,
                            text=True, start_new_session=True, cwd=tmp_path,
                            preexec_fn=_sigint_default)
    try:
        line = proc.stdout.readline()  # the first run has finished
        assert line.startswith("DONE 1 4"), line
        children = psutil.Process(proc.pid).children(recursive=True)
        assert children  # the worker processes (and the fork server)
        os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does
        rest, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:  # the test failed: do not leave this sweep's processes
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130 and "INTERRUPTED" in rest
    # the workers are gone, not left running in the background
    _, alive = psutil.wait_procs(children, timeout=20)
    assert [p for p in alive if p.status() != psutil.STATUS_ZOMBIE] == []
    logs = sorted((out / "runs").glob("*.h5"))
    kept = len(logs)
    assert 1 <= kept < 4  # runs 3 and 4 start only after the first finishes
    assert all(read_log(p).complete for p in logs)  # every kept log is a finished run
    assert list((out / "runs").glob(".*.tmp")) == []  # no partial files
    res = run_sweep(*INTERRUPTED, seeds=2, workers=2, outdir=out)
    assert res.skipped == kept and res.failed == []
    assert len(list((out / "runs").glob("*.h5"))) == 4
