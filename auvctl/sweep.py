"""Studies of many runs of a scenario, and the parameter sweep, one of them.

A study is one mechanism with a pluggable planner:

- a **planner** (`Planner`) validates every run before any starts and describes each as a
  `RunTask` (the overrides it applies, its varied keys, seed, variant and log path): a grid
  of values of one key (`plan_sweep`, here) or random draws of several
  (`auvctl.montecarlo.plan_draws`);
- one **runner**, `run_study`: local processes (`concurrent.futures.ProcessPoolExecutor`,
  forkserver) or an existing Dask distributed cluster. Each run writes its own HDF5 log
  ``<outdir>/runs/<stem>.h5``; a run whose log is complete and stores the same resolved
  scenario is reused, not re-run, so an interrupted study resumes where it stopped; a run
  that fails is reported and the others finish;
- one **collector**: a row per run with its metrics (`RunTask.row`), ``summary.csv``
  (`write_csv`).

`run_sweep` resolves the parameter (``R`` -> ``controller.R``), builds the grid, runs it
and plots each metric against the parameter with the spread across seeds.
"""

from __future__ import annotations

import contextlib
import csv
import math
import multiprocessing
import os
import re
import signal
import warnings
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from hashlib import sha1
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import tomli_w

from auvctl.controller.factory import check_solver
from auvctl.errors import AuvctlError, InputError, Problem
from auvctl.files import atomic_write
from auvctl.log import read_log, write_log
from auvctl.metrics import label, summarize, unit
from auvctl.run import run_scenario, scenario_substeps
from auvctl.scenario import LoadedScenario, Scenario, load_scenario, parse_override
from auvctl.vehicle import load_vehicle

#: short parameter names and the scenario keys they stand for
SHORT_NAMES: dict[str, str] = {
    **{k: f"controller.{k}" for k in ("N", "Nu", "R", "Q1", "Q2", "P")},
    **{k: f"simulation.{k}" for k in ("Ts", "substeps", "duration", "seed")},
    **{k: f"limits.{k}" for k in ("tau_max", "theta_max", "velocity_max")},
    **{k: f"disturbance.waves.{k}" for k in ("d_max", "sigma", "K_w", "xi", "omega_e")},
    "controller": "controller.type",
    "solver": "solver.name",
    "current": "disturbance.current.velocity_ned",
    "U_s": "reference.docking.speed",
    "vehicle": "vehicle",
    # the plant's multipliers (a Monte Carlo study's usual keys); "mass" stays a dotted key
    **{k: f"plant.scale.{k}" for k in ("added_mass", "damping", "inertia", "buoyancy")},
}

#: multiples of the scenario's value that make the default grid of a real parameter
FLOAT_GRID = (0.25, 0.5, 1.0, 2.0, 4.0)
#: multiples for an integer parameter of 4 or more (below that, value - 2 .. value + 2)
INT_GRID = (0.5, 0.75, 1.0, 1.5, 2.0)

#: run statuses in `SweepResult.rows`; ``"rejected"``: the planner could not build the run
#: (`RunTask.rejected`: a Monte Carlo draw that is no physical plant), never simulated
DONE, REUSED, FAILED, REJECTED = "done", "reused", "failed", "rejected"

ProgressCallback = Callable[[int, int, dict[str, Any]], None]


@dataclass
class SweepResult:
    """Outcome of a sweep.

    Attributes
    ----------
    param : str
        The scenario key swept (``controller.R``).
    rows : list of dict
        One per run, in (value, seed) order, with keys ``param``, ``value`` (the parsed
        value), ``value_text`` (as given, TOML syntax), ``seed``, ``seed_index``,
        ``status`` (``"done"``, ``"reused"`` or ``"failed"``), ``reason`` (why it failed,
        else ``""``), ``log`` (path of its HDF5 log) and ``metrics`` (the dict of
        `auvctl.metrics.summarize`; empty when the run produced none).
    csv_path : Path
        ``<outdir>/summary.csv``, one row per run, metrics flattened to columns.
    plot_path : Path or None
        ``<outdir>/sweep_<param>.png``; None when no run produced metrics.
    failed : list of (str, str)
        ``(log path stem, reason)`` of every failed run.
    skipped : int
        Runs reused from a previous sweep instead of run again.
    warnings : list of str
        Scenario warnings (allowed but probably not meant), each once.
    """

    param: str
    rows: list[dict[str, Any]]
    csv_path: Path
    plot_path: Path | None
    failed: list[tuple[str, str]] = field(default_factory=list)
    skipped: int = 0
    warnings: list[str] = field(default_factory=list)

    @property
    def total(self) -> int:
        """Number of runs in the sweep."""
        return len(self.rows)


@dataclass(frozen=True)
class RunTask:
    """One run of a study: everything a worker needs (plain data, so it pickles)."""

    index: int
    """Position of the run in its study's plan."""
    varied: tuple[tuple[str, Any, str], ...]
    """``(dotted key, parsed value, TOML text)`` of each key the planner set, in order."""
    seed: int
    """The run's ``simulation.seed``."""
    seed_index: int
    scenario: str
    """Shipped scenario name, or absolute path, so that any worker finds it."""
    overrides: tuple[str, ...]
    """Every ``KEY=VALUE`` applied, in order (the study's, then the planner's)."""
    text: str
    """The resolved scenario TOML this run must reproduce."""
    log: str
    variant: str = ""
    """Label of the variant the run belongs to (a Monte Carlo ``--compare``), or ``""``."""
    draw: int = 0
    """Index of the grid point or random draw; the variants of one draw share it."""
    rejected: str = ""
    """Why the planner could not build this run (a drawn plant that is not physical, say):
    the run is reported with status ``"rejected"`` and this reason, never simulated."""

    @property
    def param(self) -> str:
        """The first (in a sweep, the only) varied key."""
        return self.varied[0][0]

    @property
    def value(self) -> Any:
        """The parsed value of `param`."""
        return self.varied[0][1]

    @property
    def value_text(self) -> str:
        """The value of `param` as TOML text, as given."""
        return self.varied[0][2]

    def row(self, status: str, reason: str = "", metrics: dict | None = None) -> dict:
        """The collector's row of this run.

        Keys: ``param``, ``value``, ``value_text`` (of the first varied key), ``values``
        and ``texts`` (each varied key to its value and TOML text), ``draw``,
        ``variant``, ``seed``, ``seed_index``, ``status``, ``reason``, ``log`` and
        ``metrics``.
        """
        return {
            "param": self.param, "value": self.value, "value_text": self.value_text,
            "values": {k: v for k, v, _ in self.varied},
            "texts": {k: t for k, _, t in self.varied},
            "draw": self.draw, "variant": self.variant,
            "seed": self.seed, "seed_index": self.seed_index, "status": status,
            "reason": reason, "log": self.log, "metrics": metrics or {},
        }

    @classmethod
    def planned(cls, index: int, loaded: LoadedScenario, source: str, log: Path,
                varied: Sequence[tuple[str, Any, str]], seed: int, seed_index: int = 0,
                variant: str = "", draw: int = 0) -> RunTask:
        """The task of a run a planner has validated (``loaded``), logging to ``log``."""
        return cls(index, tuple(varied), seed, seed_index, source, tuple(loaded.overrides),
                   loaded.text, str(log.resolve()), variant, draw)


class Planner(Protocol):
    """How a study chooses its runs (a grid of values, random draws).

    Called with the folder the logs go to, it validates every run (raising `InputError`
    with every problem before anything starts) and returns the tasks in order and the
    scenarios' warnings, each once.
    """

    def __call__(self, runs_dir: Path) -> tuple[list[RunTask], list[str]]: ...


# ---------------------------------------------------------------------------------------
# Planning: parameter, grid, validated runs


def resolve_param(param: str) -> str:
    """The scenario key a parameter name stands for.

    Parameters
    ----------
    param : str
        A short name (``R``, ``Ts``, ``d_max``, see `SHORT_NAMES`) or a dotted key
        (``controller.R``), used as is.

    Returns
    -------
    str
        Dotted key.

    Raises
    ------
    InputError
        An unknown short name.
    """
    param = param.strip()
    if "." in param:
        return param
    if param in SHORT_NAMES:
        return SHORT_NAMES[param]
    names = ", ".join(SHORT_NAMES)
    raise InputError("--param", [Problem(param, f"unknown parameter; short names are {names}, "
                                                "or give a dotted key such as controller.R")])


#: `scenario_value` of a key the resolved scenario has no value for
MISSING = object()


def scenario_value(scenario: Scenario, key: str) -> Any:
    """The value of a dotted key in a resolved scenario (JSON types), or `MISSING`."""
    node: Any = scenario.model_dump(mode="json")
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return MISSING
        node = node[part]
    return node


def _lookup(scenario: Scenario, key: str) -> Any:
    value = scenario_value(scenario, key)
    if value is MISSING:
        raise InputError("--param", [Problem(key, "not a key of the scenario, or it has "
                                                  "no value to build a grid around; "
                                                  "give the values")])
    return value


def _nice(x: float) -> float:
    # 12 significant digits: 0.05 * 0.25 gives 0.0125, not 0.012500000000000001
    return float(f"{x:.12g}")


def default_grid(scenario: Scenario, key: str) -> list[str]:
    """Candidate values around the scenario's value of ``key``, as TOML text.

    A real value ``v`` gives ``v * FLOAT_GRID``; an integer ``n >= 4`` gives the rounded
    ``n * INT_GRID``, a smaller one ``n - 2 .. n + 2`` (not below 1 if ``n >= 1``).
    Candidates the schema rejects are dropped by `plan_sweep`.

    Raises
    ------
    InputError
        The value is not a scalar number (a vector, a string, a boolean) or is zero.
    """
    v = _lookup(scenario, key)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise InputError("--param", [Problem(key, f"is not a scalar number ({v!r}); a grid "
                                                  "needs one, so give the values")])
    if isinstance(v, int):
        if key == "simulation.seed":
            return [str(v + d) for d in range(5)]
        if abs(v) >= 4:
            cand = [round(v * f) for f in INT_GRID]
        else:
            cand = [v + d for d in range(-2, 3)]
            cand = [c for c in cand if c >= 1] if v >= 1 else cand
        return [str(c) for c in dict.fromkeys(cand)]
    if v == 0.0:
        raise InputError("--param", [Problem(key, "is 0, so no grid can be built around "
                                                  "it; give the values")])
    return [repr(_nice(v * f)) for f in FLOAT_GRID]


def value_text(v: Any) -> str:
    """A value as TOML value text (strings are taken as already TOML text)."""
    if isinstance(v, str):
        return v.strip()
    if isinstance(v, np.generic):
        v = v.item()
    return tomli_w.dumps({"v": v}).split("=", 1)[1].strip()


def safe_name(text: str) -> str:
    """``text`` usable in a file name: other characters become ``_``, plus a short hash of
    ``text`` when any did (two values that sanitise alike stay apart)."""
    safe = re.sub(r"[^A-Za-z0-9._+-]", "_", text)
    if safe != text:
        safe += "-" + sha1(text.encode()).hexdigest()[:6]
    return safe


def _slug(name: str, text: str, seed: int) -> str:
    return f"{name}={safe_name(text)}_seed{seed}"


def worker_source(scenario: str) -> str:
    """The scenario as a worker must name it: a relative path made absolute, so that it
    still resolves in a worker started in another folder; a shipped name as it is."""
    p = Path(scenario)
    return str(p.resolve()) if p.exists() else scenario


def finish_plan(planned: Sequence[tuple[RunTask, LoadedScenario | None]]
                ) -> tuple[list[RunTask], list[str]]:
    """The checks every plan gets once its runs are validated; its tasks and warnings
    (``None`` in place of a scenario: a run the planner rejected, `RunTask.rejected`).

    Raises
    ------
    InputError
        A vehicle file that does not load (a user error now, not N failed runs).
    """
    built = [loaded for _, loaded in planned if loaded is not None]
    for vehicle in dict.fromkeys(loaded.scenario.vehicle for loaded in built):
        load_vehicle(vehicle)
    notes = list(dict.fromkeys(w for loaded in built for w in loaded.warnings))
    return [task for task, _ in planned], notes


def plan_sweep(
    scenario: str,
    key: str,
    values: Sequence[Any] | None,
    seeds: int,
    overrides: Sequence[str],
    runs_dir: Path,
) -> tuple[list[RunTask], list[str]]:
    """Validate every run of a sweep and describe it as a `RunTask`.

    Returns
    -------
    tasks : list of RunTask
        In (value, seed) order.
    warnings : list of str
        The scenarios' warnings, each once.

    Raises
    ------
    InputError
        Bad overrides, a value the schema or the solver check rejects (every one is
        listed), a vehicle file that does not load, no values left, or ``seeds < 1``.
    """
    if seeds < 1:
        raise InputError("--seeds", [Problem("", f"must be at least 1 (got {seeds})")])
    base = load_scenario(scenario, overrides)
    if not key.startswith("solver."):  # else the swept value decides; each run is checked
        check_solver(base.scenario, base.origin)
    if key == "simulation.seed" and seeds > 1:
        raise InputError("--seeds", [Problem("", "the swept parameter is the seed itself; "
                                                 "use --seeds 1")])
    given = values is not None
    texts = [value_text(v) for v in values] if given else default_grid(base.scenario, key)
    base_seed = base.scenario.simulation.seed
    name = key.rsplit(".", 1)[-1]
    source = worker_source(scenario)

    problems: list[Problem] = []
    runs: list[tuple[Any, str, int, int, LoadedScenario]] = []
    seen: set[str] = set()
    for text in texts:
        try:
            _, value = parse_override(f"{key}={text}")
        except InputError as exc:
            problems += exc.problems
            continue
        canon = value_text(value)
        if canon in seen:  # the same value twice is one run
            continue
        seen.add(canon)
        for i in range(seeds):
            s = value if key == "simulation.seed" else base_seed + i
            extra = [f"{key}={text}"] + ([] if key == "simulation.seed" else
                                         [f"simulation.seed={s}"])
            try:
                loaded = load_scenario(scenario, [*overrides, *extra])
                check_solver(loaded.scenario, loaded.origin)
            except InputError as exc:
                if given:
                    problems += [Problem(p.key or key, f"{p.message} (sweep value {text})")
                                 for p in exc.problems]
                break  # a default-grid value the schema rejects is left out
            runs.append((value, text, s, i, loaded))
    if problems:
        raise InputError(f"{base.source} (sweep of {key})", problems)
    if not runs:
        raise InputError("--param", [Problem(key, "no valid value in the default grid "
                                                  f"{', '.join(texts)}; give the values")])
    return finish_plan([
        (RunTask.planned(index, loaded, source, runs_dir / f"{_slug(name, text, s)}.h5",
                         [(key, value, text)], s, i, draw=index // seeds), loaded)
        for index, (value, text, s, i, loaded) in enumerate(runs)
    ])


# ---------------------------------------------------------------------------------------
# Running one task (in a worker process)


def _safe_summary(result: Any) -> dict:
    try:
        return summarize(result)
    except Exception:  # a run stopped after a step or two may have nothing to summarise
        return {}


def execute_task(task: RunTask) -> dict[str, Any]:
    """Run one task: simulate, write its log, summarise it.

    Never raises for a failure of the run itself: an exception, a run that stops early
    (diverged) or a scenario that no longer matches the plan comes back as a row with
    status ``"failed"`` and its reason.

    Returns
    -------
    dict
        A row of `SweepResult.rows`.
    """
    if task.rejected:
        return task.row(REJECTED, task.rejected)
    try:
        loaded = load_scenario(task.scenario, task.overrides)
        if loaded.text != task.text:
            return task.row(FAILED, "the scenario file changed since the sweep was planned")
        with warnings.catch_warnings():
            # solver accuracy warnings would flood the terminal; every step's solver
            # status is in the log
            warnings.simplefilter("ignore")
            result = run_scenario(loaded)
        write_log(result, task.log)
    except Exception as exc:
        return task.row(FAILED, f"{type(exc).__name__}: {exc}")
    metrics = _safe_summary(result)
    if not result.complete:
        return task.row(FAILED, f"run incomplete: {result.stop_reason}", metrics)
    return task.row(DONE, "", metrics)


def reuse_task(task: RunTask) -> dict[str, Any] | None:
    """The row of a run already complete on disk, or None if it must run.

    Complete means: the log reads back, says ``complete = True``, and stores exactly the
    resolved scenario this run would simulate, integrated with the sub-steps this version
    would choose (`auvctl.run.plant_substeps`). Its metrics are recomputed from the log.
    """
    path = Path(task.log)
    if not path.is_file():
        return None
    try:
        result = read_log(path)
    except AuvctlError:
        return None
    if not result.complete or result.metadata.get("scenario") != task.text:
        return None
    # a log written before the plant's sub-steps were chosen from its stiffness (or with
    # another choice) is not the run this version would simulate
    try:
        substeps = scenario_substeps(load_scenario(task.scenario, task.overrides))
    except AuvctlError:
        return None
    if result.metadata.get("substeps") != substeps:
        return None
    return task.row(REUSED, "", _safe_summary(result))


def _ignore_sigint() -> None:
    # Ctrl-C goes to the whole process group; the parent alone decides what stops
    signal.signal(signal.SIGINT, signal.SIG_IGN)


# ---------------------------------------------------------------------------------------
# Backends: local processes and Dask


def _start_context() -> multiprocessing.context.BaseContext:
    # never fork: the parent may hold threads (rich, dask, BLAS) that fork would break
    method = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
    return multiprocessing.get_context(method)


def _run_local(tasks: list[RunTask], workers: int) -> Iterator[dict[str, Any]]:
    """Yield the rows of ``tasks`` as they finish, on a pool of local processes."""
    pool = ProcessPoolExecutor(max_workers=max(1, min(workers, len(tasks))),
                               mp_context=_start_context(), initializer=_ignore_sigint)
    futures: dict[Future, RunTask] = {}
    try:
        futures = {pool.submit(execute_task, t): t for t in tasks}
        pending = set(futures)
        while pending:
            # a bounded wait keeps the main thread responsive to Ctrl-C
            done, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
            for fut in done:
                try:
                    yield fut.result()
                except Exception as exc:  # the worker process died (killed, out of memory)
                    yield futures[fut].row(FAILED, f"worker process failed: {exc!r}")
    except BaseException:
        _stop_pool(pool, futures)
        raise
    pool.shutdown(wait=True)


def _stop_pool(pool: ProcessPoolExecutor, futures: dict[Future, RunTask]) -> None:
    """Cancel queued runs and stop the running ones now."""
    for fut in futures:
        fut.cancel()
    # ProcessPoolExecutor has no public way to stop running workers before Python 3.14
    procs = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        with contextlib.suppress(Exception):
            p.terminate()
    for p in procs:
        with contextlib.suppress(Exception):
            p.join(timeout=5)
    for t in futures.values():  # a worker killed inside write_log leaves its temporary file
        log = Path(t.log)
        for tmp in log.parent.glob(f".{log.name}.*.tmp"):
            with contextlib.suppress(OSError):
                tmp.unlink()


#: how long to try reaching a Dask scheduler before it is reported unreachable
DASK_CONNECT_TIMEOUT = "10s"


def _connect_dask(scheduler: str) -> Any:
    try:
        from dask.distributed import Client
    except ImportError:
        raise InputError("--scheduler", [Problem("", "needs dask.distributed, which is not "
                                                     "installed: pip install "
                                                     "'auvctl[distributed]'")]) from None
    try:
        return Client(scheduler, timeout=DASK_CONNECT_TIMEOUT)
    except (OSError, TimeoutError, ValueError) as exc:
        raise InputError("--scheduler", [Problem(scheduler, "cannot connect to the Dask "
                                                            f"scheduler: {exc}")]) from None


def _run_dask(tasks: list[RunTask], client: Any) -> Iterator[dict[str, Any]]:
    """Yield the rows of ``tasks`` as they finish, on the Dask cluster of ``client``."""
    from dask.distributed import as_completed

    futures: dict[Any, RunTask] = {}
    try:
        # pure=False: a rerun must run again, not fetch a result the cluster remembers
        futures = {client.submit(execute_task, t, pure=False,
                                 key=f"auvctl-sweep-{Path(t.log).stem}-{os.urandom(4).hex()}"): t
                   for t in tasks}
        for fut in as_completed(list(futures)):
            try:
                yield fut.result()
            except Exception as exc:  # the task was lost (worker died, cluster gone)
                yield futures[fut].row(FAILED, f"dask task failed: {exc!r}")
    except BaseException:
        # running tasks cannot be interrupted; they finish (and write complete logs)
        with contextlib.suppress(Exception):
            client.cancel(list(futures), force=True)
        raise


# ---------------------------------------------------------------------------------------
# Outputs: CSV and plot


def flatten_metrics(metrics: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested metrics as flat columns: ``{"a": {"x": 1}}`` -> ``{"a.x": 1}``, sequences
    as ``a[0]``, ``a[1]``..."""
    out: dict[str, Any] = {}
    for k, v in metrics.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten_metrics(v, f"{name}."))
        elif isinstance(v, (list, tuple, np.ndarray)):
            for i, item in enumerate(np.asarray(v).ravel().tolist()):
                out[f"{name}[{i}]"] = item
        else:
            out[name] = v.item() if isinstance(v, np.generic) else v
    return out


#: the fixed columns of a sweep's ``summary.csv``, before the metrics
CSV_FIELDS = ("param", "value", "seed", "seed_index", "status", "reason", "log")


def _cell(row: dict[str, Any], name: str) -> Any:
    # "value" is written as given (TOML text); a varied key's column is its text too
    if name == "value":
        return row["value_text"]
    if name in row.get("texts", {}):
        return row["texts"][name]
    return row[name]


def write_csv(rows: list[dict[str, Any]], path: Path,
              fields: Sequence[str] = CSV_FIELDS) -> Path:
    """``summary.csv``: one row per run, the fixed ``fields`` then every metric column.

    A field is a key of the rows of `RunTask.row`, or a varied key (its TOML text);
    ``value`` is written as given.
    """
    flat = [flatten_metrics(r["metrics"]) for r in rows]
    columns = list(dict.fromkeys(c for f in flat for c in f))
    with atomic_write(path) as tmp, open(tmp, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow([*fields, *columns])
        for r, f in zip(rows, flat, strict=True):
            w.writerow([*(_cell(r, k) for k in fields), *(f.get(c, "") for c in columns)])
    return path


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


#: the metrics `write_plot` draws, one panel each (those no run has a number for are left out)
PLOT_METRICS = (
    "rms_error", "rms_error_steady", "docking_error_x", "docking_error_y", "docking_error_z",
    "violation_tau_force", "violation_tau_moment", "violation_velocity",
    "violation_workspace", "fallbacks", "step_time_median",
)


def plot_columns(rows: list[dict[str, Any]]) -> list[str]:
    """The `PLOT_METRICS` for which some run has a finite number."""
    have = {k for r in rows for k, v in flatten_metrics(r["metrics"]).items() if _is_number(v)}
    return [k for k in PLOT_METRICS if k in have]


def write_plot(rows: list[dict[str, Any]], key: str, path: Path,
               columns: Sequence[str] | None = None) -> Path | None:
    """Each metric against the parameter: median over seeds, min-max spread as error bars.

    Returns
    -------
    Path or None
        None when no run has metrics to plot.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import NullFormatter

    ok = [r for r in rows if r["status"] != FAILED and r["metrics"]]
    cols = list(columns) if columns is not None else plot_columns(ok)
    if not ok or not cols:
        return None
    order = list(dict.fromkeys(r["value_text"] for r in rows))
    values = {r["value_text"]: r["value"] for r in rows}
    numeric = all(_is_number(values[t]) for t in order)
    xs = {t: (float(values[t]) if numeric else i) for i, t in enumerate(order)}
    positive = numeric and all(xs[t] > 0 for t in order)
    logx = positive and max(xs.values()) / min(xs.values()) >= 10

    ncols = min(3, len(cols))
    nrows = math.ceil(len(cols) / ncols)
    fig = Figure(figsize=(4.4 * ncols, 3.1 * nrows), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False, sharex=True)
    flat = {id(r): flatten_metrics(r["metrics"]) for r in ok}
    for ax, col in zip(axes.ravel(), cols, strict=False):
        x, med, lo, hi = [], [], [], []
        for t in order:
            ys = [flat[id(r)].get(col) for r in ok if r["value_text"] == t]
            ys = [float(y) for y in ys if _is_number(y)]
            if ys:
                x.append(xs[t])
                med.append(float(np.median(ys)))
                lo.append(min(ys))
                hi.append(max(ys))
        if x:
            med_a = np.asarray(med)
            yerr = np.vstack((med_a - np.asarray(lo), np.asarray(hi) - med_a))
            ax.errorbar(x, med, yerr=yerr, marker="o", ms=4, capsize=3, lw=1.2)
        u = unit(col)
        ax.set_title(label(col).strip(), fontsize=9)
        ax.set_ylabel(f"{col} ({u})" if u else col, fontsize=8)
        ax.grid(True, alpha=0.3)
        if logx:
            ax.set_xscale("log")
    for ax in axes.ravel()[len(cols):]:
        ax.set_visible(False)
    for i, ax in enumerate(axes.ravel()[:len(cols)]):
        # one tick per swept value, labelled as given (log-scale minor labels clutter)
        ax.set_xticks([xs[t] for t in order], order)
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.tick_params(axis="x", labelsize=8)
        if i + ncols >= len(cols):  # lowest panel of its column
            ax.xaxis.set_tick_params(labelbottom=True)
            ax.set_xlabel(key)
    seeds = len({r["seed_index"] for r in rows})
    n_failed = sum(r["status"] == FAILED for r in rows)
    fig.suptitle(f"sweep of {key}: median over {seeds} seed(s), bars min to max"
                 + (f"; {n_failed} run(s) failed, left out" if n_failed else ""), fontsize=10)
    with atomic_write(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    return path


# ---------------------------------------------------------------------------------------
# The study: plan, reuse what is complete, run the rest


@dataclass
class StudyRuns:
    """The collected runs of a study.

    Attributes
    ----------
    rows : list of dict
        One per task, in plan order (`RunTask.row`).
    failed : list of (str, str)
        ``(log path stem, reason)`` of every failed run.
    skipped : int
        Runs reused from a previous study instead of run again.
    warnings : list of str
        Scenario warnings, each once.
    """

    rows: list[dict[str, Any]]
    failed: list[tuple[str, str]]
    skipped: int
    warnings: list[str]


def run_study(
    planner: Planner,
    out: Path,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: ProgressCallback | None = None,
) -> StudyRuns:
    """Plan a study, then reuse its complete runs and run the others in parallel.

    Parameters
    ----------
    planner : Planner
        Validates and describes the runs, given ``out / "runs"``.
    out : Path
        Output folder; the logs go to ``out / "runs"`` (created only once the plan is
        valid and the scheduler reached).
    workers : int, optional
        Local worker processes (default: the core count). Ignored with ``scheduler``.
    scheduler : str, optional
        Address of a running Dask scheduler (``tcp://127.0.0.1:8786``).
    progress : callable, optional
        ``progress(done, total, row)`` after each run (reused ones included).

    Returns
    -------
    StudyRuns

    Raises
    ------
    InputError
        ``workers < 1``, a plan that does not validate, an unreachable scheduler or dask
        not installed.
    KeyboardInterrupt
        On Ctrl-C: queued runs are cancelled, running ones stopped, finished logs kept.
    """
    if workers is not None and workers < 1:
        raise InputError("--workers", [Problem("", f"must be at least 1 (got {workers})")])
    tasks, notes = planner(out / "runs")
    # connect first: a bad address is a user error before any file is touched
    client = _connect_dask(scheduler) if scheduler is not None else None
    try:
        rows, skipped = _collect(tasks, out / "runs", client, workers, progress)
    finally:
        if client is not None:
            with contextlib.suppress(Exception):
                client.close()
    failed = [(Path(r["log"]).stem, r["reason"]) for r in rows if r["status"] == FAILED]
    return StudyRuns(rows, failed, skipped, notes)


def _collect(tasks: list[RunTask], runs_dir: Path, client: Any, workers: int | None,
             progress: ProgressCallback | None) -> tuple[list[dict[str, Any]], int]:
    """The rows of ``tasks`` in plan order (reused or run), and how many were reused."""
    runs_dir.mkdir(parents=True, exist_ok=True)

    rows: list[dict[str, Any] | None] = [None] * len(tasks)
    done = 0

    def record(row: dict[str, Any], task: RunTask) -> None:
        nonlocal done
        rows[task.index] = row
        done += 1
        if progress is not None:
            progress(done, len(tasks), row)

    todo = []
    skipped = 0
    for t in tasks:
        if t.rejected:  # nothing to run: its row is the planner's verdict
            record(t.row(REJECTED, t.rejected), t)
            continue
        row = reuse_task(t)
        if row is None:
            todo.append(t)
        else:
            record(row, t)
            skipped += 1
    if todo:
        by_log = {t.log: t for t in todo}
        stream = (_run_dask(todo, client) if client is not None
                  else _run_local(todo, workers or os.cpu_count() or 1))
        # closing: a Ctrl-C in the progress callback still stops the workers, at once
        with contextlib.closing(stream):
            for row in stream:
                record(row, by_log[row["log"]])
    return [r for r in rows if r is not None], skipped


# ---------------------------------------------------------------------------------------
# The sweep


def run_sweep(
    scenario: str = "case1_spiral",
    param: str = "R",
    values: Sequence[Any] | None = None,
    seeds: int = 1,
    workers: int | None = None,
    scheduler: str | None = None,
    overrides: Sequence[str] = (),
    outdir: str | Path | None = None,
    progress: ProgressCallback | None = None,
) -> SweepResult:
    """Run a scenario for each value of one parameter and each seed, in parallel.

    Parameters
    ----------
    scenario : str
        Scenario file or shipped name.
    param : str
        Short name (``R``, see `SHORT_NAMES`) or dotted key (``controller.R``).
    values : sequence, optional
        Values in TOML value syntax (``"0.05"``, ``"[1, 2, 3]"``) or Python numbers.
        Default: a grid around the scenario's value (`default_grid`), values the schema
        rejects left out.
    seeds : int
        Runs per value, with ``simulation.seed = base + i`` for ``i < seeds`` (``base``:
        the scenario's seed after ``overrides``).
    workers : int, optional
        Local worker processes (default: the core count). Ignored with ``scheduler``.
    scheduler : str, optional
        Address of a running Dask scheduler (``tcp://127.0.0.1:8786``); needs the
        ``auvctl[distributed]`` extra. Workers must see the same files (``outdir``).
    overrides : sequence of str
        ``KEY=VALUE`` applied to every run before the swept value.
    outdir : str or Path, optional
        Output folder, default ``outputs/sweep-<param>``; logs go to ``<outdir>/runs``.
    progress : callable, optional
        ``progress(done, total, row)`` after each run (reused ones included).

    Returns
    -------
    SweepResult

    Raises
    ------
    InputError
        Unknown parameter, a bad value or override (every run is validated before any
        starts), an unreachable scheduler or dask not installed.
    KeyboardInterrupt
        On Ctrl-C: queued runs are cancelled, running ones stopped, finished logs kept;
        the same sweep again resumes.
    """
    key = resolve_param(param)
    out = Path(outdir) if outdir is not None else Path("outputs") / f"sweep-{param}"

    def planner(runs_dir: Path) -> tuple[list[RunTask], list[str]]:
        return plan_sweep(scenario, key, values, seeds, overrides, runs_dir)

    runs = run_study(planner, out, workers, scheduler, progress)
    csv_path = write_csv(runs.rows, out / "summary.csv")
    safe = re.sub(r"[^A-Za-z0-9._+-]", "_", param)
    plot_path = write_plot(runs.rows, key, out / f"sweep_{safe}.png")
    return SweepResult(key, runs.rows, csv_path, plot_path, runs.failed, runs.skipped,
                       runs.warnings)
