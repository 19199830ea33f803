"""Whole runs: one in this process split into its parts (`run_shares`), and a full
``auvctl simulate`` in a subprocess (`simulate_subprocess`)."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from auvctl.bench.replay import shortened
from auvctl.bench.report import EstimatorStep, LogFigures, RunShares, SimulateRun
from auvctl.bench.stats import ms_stats
from auvctl.scenario import LoadedScenario


def run_shares(loaded: LoadedScenario, rows: int) -> RunShares:
    """One closed-loop run of ``rows`` rows in this process, split into its parts.

    Measured, as sums over the run: building the parts (vehicle, reference, plant,
    controller), the controller's steps (split into its QP solves, as the controller
    reports them, and the rest: LPV model, data, bookkeeping), the plant's intervals
    and writing the log; ``other`` is the measured total minus those (the simulator's
    own loop, recording the rows).

    Returns
    -------
    RunShares
        ``total_s``; ``seconds`` and ``shares`` (fractions of ``total_s``) of ``build``,
        ``controller_update``, ``controller_<qp>`` for each QP (the MPC's with its refused
        governor-skip trials, ``mpc_trial``), ``estimator`` (its updates, when the
        scenario has one), ``plant``, ``log`` and ``other``; ``plant_interval_ms`` (mean
        over the run); ``estimator_step_ms`` (median and p99 of the estimator's update,
        None without an estimator).
    """
    from auvctl.log import write_log
    from auvctl.run import build_run, run_scenario

    s = loaded.scenario
    loaded = shortened(loaded, rows)
    with tempfile.TemporaryDirectory(prefix="auvctl-bench-") as tmp:
        t0 = time.perf_counter()
        run = build_run(loaded)
        t_build = time.perf_counter() - t0
        res = run_scenario(loaded, run=run)
        t1 = time.perf_counter()
        write_log(res, Path(tmp) / "run.h5")
        t_log = time.perf_counter() - t1
        total = time.perf_counter() - t0
    controller = float(np.sum(res.step_time))
    qp_s: dict[str, float] = {}
    for qp, d in res.solver.items():
        part = "mpc" if qp == "mpc_trial" else qp  # the refused skip trial solved (22)
        qp_s[part] = qp_s.get(part, 0.0) + float(np.sum(d["time"]))
    seconds = {"build": t_build, "controller_update": controller - sum(qp_s.values()),
               **{f"controller_{qp}": v for qp, v in qp_s.items()},
               "plant": run.plant.advance_seconds, "log": t_log}
    est = res.estimator_time
    if est is not None:
        seconds["estimator"] = float(np.sum(est))
    seconds["other"] = total - sum(seconds.values())
    intervals = max(run.plant.advance_calls, 1)
    return RunShares(
        rows=res.n,
        solver=s.solver.model_dump(mode="json"),
        total_s=total,
        seconds=seconds,
        shares={k: v / total for k, v in seconds.items()},
        plant_interval_ms=1e3 * run.plant.advance_seconds / intervals,
        estimator_step_ms=None if est is None else EstimatorStep(
            median=1e3 * float(np.median(est)), p99=1e3 * float(np.percentile(est, 99))),
    )


def _wait_child(cmd: list[str], d: Path) -> tuple[int, float, float]:
    """Run ``cmd`` with its output in ``d/stdout`` and ``d/stderr``; its exit code, wall
    time (s) and peak memory (MB)."""
    with open(d / "stdout", "wb") as so, open(d / "stderr", "wb") as se:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=so, stderr=se)
        try:
            _, status, usage = os.wait4(proc.pid, 0)
        except BaseException:
            proc.kill()
            os.wait4(proc.pid, 0)
            proc.returncode = -9
            raise
        wall = time.perf_counter() - t0
    code = os.waitstatus_to_exitcode(status)
    proc.returncode = code  # reaped by wait4; Popen must not wait again
    # ru_maxrss is in KiB on Linux
    return code, wall, usage.ru_maxrss * 1024 / 1e6


def simulate_subprocess(loaded: LoadedScenario) -> SimulateRun:
    """Run ``auvctl simulate`` of the scenario in a child process and measure it.

    The resolved scenario text is written to a temporary file so the child runs exactly
    the benchmarked scenario (overrides included). Peak memory is the child's own
    ``ru_maxrss`` from `os.wait4` (the same figure ``getrusage(RUSAGE_CHILDREN)`` gives
    after it exits, but not mixed with other children of this process).

    Returns
    -------
    SimulateRun
        ``command``, ``exit_code``, ``wall_s``, ``peak_rss_mb``, ``error`` (the end of
        the child's stderr when it failed, else None) and the figures of its log
        (`LogFigures`: rows, complete, simulated time, real-time factor, size, summed and
        per-step controller time of the closed loop).
    """
    with tempfile.TemporaryDirectory(prefix="auvctl-bench-") as tmp:
        d = Path(tmp)
        toml = d / "scenario.toml"
        toml.write_text(loaded.text)
        log = d / "run.h5"
        cmd = [sys.executable, "-m", "auvctl", "simulate", str(toml), "--quiet", "-o", str(log)]
        code, wall, peak_mb = _wait_child(cmd, d)
        stderr = (d / "stderr").read_text(errors="replace")
        out = SimulateRun(
            command=f"{Path(sys.executable).name} -m auvctl simulate "
                    f"<{loaded.scenario.name}> --quiet -o <tmp>.h5",
            exit_code=code, wall_s=wall, peak_rss_mb=peak_mb, error=None)
        if not log.exists():
            out.error = stderr.strip()[-2000:] or f"exit code {code}, no log written"
            return out
        try:
            out.log = _log_figures(log, loaded.scenario.simulation.Ts, wall)
        except (OSError, KeyError, ValueError) as exc:
            # the replay figures must not be lost to a log this version cannot read
            out.error = f"cannot read the child's log: {exc}"
            return out
        if code != 0:
            out.error = stderr.strip()[-2000:]
    return out


def _log_figures(log: Path, Ts: float, wall: float) -> LogFigures:
    """Rows, simulated time, real-time factor, size and closed-loop step times of a log
    (`auvctl.log.read_log_summary`: the child may run a newer auvctl than this process)."""
    from auvctl.log import read_log_summary

    head = read_log_summary(log)
    if head.step_time is None:
        raise KeyError("solver/step_time")
    simulated = (head.rows - 1) * Ts
    return LogFigures(
        rows=head.rows,
        complete=bool(head.complete),  # absent: not complete
        simulated_s=simulated,
        real_time_factor=simulated / wall if wall > 0 else None,
        log_mb=log.stat().st_size / 1e6,
        controller_s=float(np.sum(head.step_time)),
        step_ms=ms_stats(head.step_time[1:]),
    )
