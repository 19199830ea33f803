"""The study engine: many runs of a scenario, planned, run in parallel and collected.

A study is one mechanism with a pluggable planner:

- a **planner** (`Planner`) validates every run before any starts and describes each as a
  `RunTask` (the overrides it applies, its varied keys, seed, variant and log path): a grid
  of values of one key (`auvctl.sweep.plan_sweep`) or random draws of several
  (`auvctl.montecarlo.plan_draws`);
- one **runner**, `run_study`: local processes (`concurrent.futures.ProcessPoolExecutor`,
  forkserver) or an existing Dask distributed cluster. Each run writes its own HDF5 log
  ``<outdir>/runs/<stem>.h5``; a run whose log is complete and stores the same resolved
  scenario is reused, not re-run, so an interrupted study resumes where it stopped; a run
  that fails is reported and the others finish;
- one **collector**: a `RunRow` per run with its metrics, ``summary.csv`` (`write_csv`),
  and the panels the planners' figures share (`metric_panels`, `save_png`).

The worker processes inherit the environment of the parent: the command line sizes the
BLAS thread pools to one thread before numpy loads, so each worker runs on one core.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import math
import multiprocessing
import os
import signal
import warnings
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import tomli_w

from auvctl.errors import AuvctlError, InputError, Problem
from auvctl.files import atomic_write
from auvctl.log import read_log, write_log
from auvctl.metrics import label, summarize, unit
from auvctl.run import run_scenario, scenario_substeps
from auvctl.scenario import LoadedScenario, Scenario, key_steps, load_scenario
from auvctl.vehicle import load_vehicle

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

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

#: run statuses of `RunRow.status`; ``"rejected"``: the planner could not build the run
#: (`RunTask.rejected`: a Monte Carlo draw that is no physical plant), never simulated
DONE, REUSED, FAILED, REJECTED = "done", "reused", "failed", "rejected"


@dataclass(frozen=True, kw_only=True)
class RunFields:
    """What a task and its row both say of a run: the keys the planner set, the seed, the
    draw, the variant and the log."""

    varied: tuple[tuple[str, Any, str], ...] = ()
    """``(dotted key, parsed value, TOML text)`` of each key the planner set, in order."""
    seed: int = 0
    """The run's ``simulation.seed``."""
    seed_index: int = 0
    """Which of a grid point's seeds (``seed = base + seed_index``)."""
    draw: int = 0
    """Index of the grid point or random draw; the variants of one draw share it."""
    variant: str = ""
    """Label of the variant the run belongs to (a Monte Carlo ``--compare``), or ``""``."""
    log: str = ""
    """Absolute path of the run's HDF5 log."""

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

    @property
    def values(self) -> dict[str, Any]:
        """Each varied key to its parsed value."""
        return {k: v for k, v, _ in self.varied}

    @property
    def texts(self) -> dict[str, str]:
        """Each varied key to its TOML text."""
        return {k: t for k, _, t in self.varied}

    @property
    def stem(self) -> str:
        """The log's file name without ``.h5``: how messages name the run."""
        return Path(self.log).stem


@dataclass(frozen=True, kw_only=True)
class RunRow(RunFields):
    """The collector's row of one run: what was run, how it ended, its metrics."""

    status: str = DONE
    """`DONE`, `REUSED`, `FAILED` or `REJECTED`."""
    reason: str = ""
    """Why the run failed or was rejected, else ``""``."""
    metrics: dict[str, Any] = field(default_factory=dict)
    """The dict of `auvctl.metrics.summarize`; empty when the run produced none."""


ProgressCallback = Callable[[int, int, RunRow], None]


@dataclass(frozen=True, kw_only=True)
class RunTask(RunFields):
    """One run of a study: everything a worker needs (plain data, so it pickles)."""

    index: int
    """Position of the run in its study's plan."""
    scenario: str
    """Shipped scenario name, or absolute path, so that any worker finds it."""
    overrides: tuple[str, ...]
    """Every ``KEY=VALUE`` applied, in order (the study's, then the planner's)."""
    text: str
    """The resolved scenario TOML this run must reproduce."""
    rejected: str = ""
    """Why the planner could not build this run (a drawn plant that is not physical, say):
    the run is reported with status ``"rejected"`` and this reason, never simulated."""

    def row(self, status: str, reason: str = "", metrics: dict | None = None) -> RunRow:
        """The collector's row of this run, with its outcome."""
        run = {f.name: getattr(self, f.name) for f in dataclasses.fields(RunFields)}
        return RunRow(**run, status=status, reason=reason, metrics=metrics or {})

    @classmethod
    def planned(cls, *, index: int, loaded: LoadedScenario, source: str, log: Path,
                varied: Sequence[tuple[str, Any, str]], seed: int, seed_index: int = 0,
                variant: str = "", draw: int = 0) -> RunTask:
        """The task of a run a planner has validated (``loaded``), logging to ``log``."""
        return cls(index=index, varied=tuple(varied), seed=seed, seed_index=seed_index,
                   scenario=source, overrides=tuple(loaded.overrides), text=loaded.text,
                   log=str(log.resolve()), variant=variant, draw=draw)


class Planner(Protocol):
    """How a study chooses its runs (a grid of values, random draws).

    Called with the folder the logs go to, it validates every run (raising `InputError`
    with every problem before anything starts) and returns the tasks in order and the
    scenarios' warnings, each once.
    """

    def __call__(self, runs_dir: Path) -> tuple[list[RunTask], list[str]]: ...


# ---------------------------------------------------------------------------------------
# What the planners share: values as TOML text, the scenario as a worker names it, the
# plan's final checks


#: `scenario_value` of a key the resolved scenario has no value for
MISSING = object()


def scenario_value(scenario: Scenario, key: str) -> Any:
    """The value of a dotted key in a resolved scenario (JSON types), or `MISSING`; a
    part may index an array (``obstacles[0].radius``)."""
    node: Any = scenario.model_dump(mode="json")
    for step in (s for part in key.split(".") for s in key_steps(part)):
        if isinstance(step, int):
            if not isinstance(node, list) or step >= len(node):
                return MISSING
        elif not isinstance(node, dict) or step not in node:
            return MISSING
        node = node[step]
    return node


def nice_float(x: float) -> float:
    """``x`` rounded to 12 significant digits: ``0.05 * 0.25`` as 0.0125, not
    0.012500000000000001, so that its TOML text is short and exact."""
    return float(f"{x:.12g}")


def value_text(v: Any) -> str:
    """A value as TOML value text (strings are taken as already TOML text); tables, and
    arrays of them (a drawn obstacle layout), inline: ``[{shape = "cylinder", ...}]``."""
    if isinstance(v, str):
        return v.strip()
    if isinstance(v, dict) or (isinstance(v, (list, tuple))
                               and any(isinstance(x, dict) for x in v)):
        return _inline(v)
    if isinstance(v, np.generic):
        v = v.item()
    return tomli_w.dumps({"v": v}).split("=", 1)[1].strip()


def _inline(v: Any) -> str:
    """TOML value text on one line (tables and arrays inline)."""
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_inline(x)}" for k, x in v.items()) + "}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_inline(x) for x in v) + "]"
    if isinstance(v, np.generic):
        v = v.item()
    return tomli_w.dumps({"v": v}).split("=", 1)[1].strip()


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


# ---------------------------------------------------------------------------------------
# Running one task (in a worker process)


def _safe_summary(result: Any) -> dict:
    try:
        return summarize(result)
    except Exception:  # a run stopped after a step or two may have nothing to summarise
        return {}


def execute_task(task: RunTask) -> RunRow:
    """Run one task: simulate, write its log, summarise it.

    Never raises for a failure of the run itself: an exception, a run that stops early
    (diverged) or a scenario that no longer matches the plan comes back as a row with
    status ``"failed"`` and its reason.
    """
    if task.rejected:
        return task.row(REJECTED, task.rejected)
    try:
        loaded = load_scenario(task.scenario, task.overrides)
        if loaded.text != task.text:
            return task.row(FAILED, "the scenario file changed since the study was planned")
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


def reuse_task(task: RunTask) -> RunRow | None:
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


def _run_local(tasks: list[RunTask], workers: int) -> Iterator[RunRow]:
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


def _run_dask(tasks: list[RunTask], client: Any) -> Iterator[RunRow]:
    """Yield the rows of ``tasks`` as they finish, on the Dask cluster of ``client``."""
    from dask.distributed import as_completed

    futures: dict[Any, RunTask] = {}
    try:
        # pure=False: a rerun must run again, not fetch a result the cluster remembers
        futures = {client.submit(execute_task, t, pure=False,
                                 key=f"auvctl-study-{Path(t.log).stem}-{os.urandom(4).hex()}"): t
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
# The study: plan, reuse what is complete, run the rest


@dataclass
class StudyRuns:
    """The collected runs of a study.

    Attributes
    ----------
    rows : list of RunRow
        One per task, in plan order.
    failed : list of (str, str)
        ``(log path stem, reason)`` of every failed run.
    skipped : int
        Runs reused from a previous study instead of run again.
    warnings : list of str
        Scenario warnings, each once.
    """

    rows: list[RunRow]
    failed: list[tuple[str, str]]
    skipped: int
    warnings: list[str]


def run_study(
    planner: Planner,
    out: Path,
    *,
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
        rows, skipped = _collect(tasks, out / "runs", client=client, workers=workers,
                                 progress=progress)
    finally:
        if client is not None:
            with contextlib.suppress(Exception):
                client.close()
    failed = [(r.stem, r.reason) for r in rows if r.status == FAILED]
    return StudyRuns(rows=rows, failed=failed, skipped=skipped, warnings=notes)


def _collect(tasks: list[RunTask], runs_dir: Path, *, client: Any, workers: int | None,
             progress: ProgressCallback | None) -> tuple[list[RunRow], int]:
    """The rows of ``tasks`` in plan order (reused or run), and how many were reused."""
    runs_dir.mkdir(parents=True, exist_ok=True)

    rows: list[RunRow | None] = [None] * len(tasks)
    done = 0

    def record(row: RunRow, task: RunTask) -> None:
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
                record(row, by_log[row.log])
    return [r for r in rows if r is not None], skipped


# ---------------------------------------------------------------------------------------
# Outputs: summary.csv and the figures' panels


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


def is_number(v: Any) -> bool:
    """Whether ``v`` is a finite real number (a bool is not)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _cell(row: RunRow, name: str) -> Any:
    # "value" is written as given (TOML text); a varied key's column is its text too
    if name == "value":
        return row.value_text
    texts = row.texts
    if name in texts:
        return texts[name]
    return getattr(row, name)


def write_csv(rows: Sequence[RunRow], path: Path, fields: Sequence[str]) -> Path:
    """``summary.csv``: one row per run, the fixed ``fields`` then every metric column.

    A field is an attribute of `RunRow` (``param``, ``seed``, ``status``...) or a varied
    key (its TOML text); ``value`` is written as given. A metric named as a field (the
    summary's ``status`` of a run among obstacles) is the column ``summary.<name>``.
    """
    flat = [flatten_metrics(r.metrics) for r in rows]
    columns = list(dict.fromkeys(c for f in flat for c in f))
    with atomic_write(path) as tmp, open(tmp, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow([*fields, *(f"summary.{c}" if c in fields else c for c in columns)])
        for r, f in zip(rows, flat, strict=True):
            w.writerow([*(_cell(r, k) for k in fields), *(f.get(c, "") for c in columns)])
    return path


def metric_panels(n: int, *, sharex: bool = False) -> tuple[Figure, np.ndarray]:
    """A figure of ``n`` panels, three a row at most (4.4 x 3.1 in each), the cells past
    ``n`` hidden; its axes as a 2-D array (rows, columns)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    ncols = min(3, n)
    nrows = math.ceil(n / ncols)
    fig = Figure(figsize=(4.4 * ncols, 3.1 * nrows), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False, sharex=sharex)
    for ax in axes.ravel()[n:]:
        ax.set_visible(False)
    return fig, axes


def label_panel(ax: Axes, metric: str) -> None:
    """Title a metric's panel with its label, and its y axis with its name and unit."""
    u = unit(metric)
    ax.set_title(label(metric).strip(), fontsize=9)
    ax.set_ylabel(f"{metric} ({u})" if u else metric, fontsize=8)


def save_png(fig: Figure, path: Path) -> Path:
    """``fig`` written to ``path`` as a PNG at 120 dpi, atomically."""
    with atomic_write(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    return path
