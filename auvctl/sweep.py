"""The parameter sweep: a grid of values of one scenario key, each run with one or more
seeds, planned for and run by the study engine (`auvctl.study`).

`run_sweep` resolves the parameter (``R`` -> ``controller.R``), builds the grid
(`plan_sweep`), runs it (`auvctl.study.run_study`), writes ``summary.csv`` and plots each
metric against the parameter with the spread across seeds (`write_plot`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from auvctl.controller.factory import check_solver
from auvctl.errors import InputError, Problem
from auvctl.files import safe_name
from auvctl.scenario import LoadedScenario, Scenario, load_scenario, parse_override
from auvctl.study import (
    FAILED,
    MISSING,
    SHORT_NAMES,
    ProgressCallback,
    RunRow,
    RunTask,
    finish_plan,
    flatten_metrics,
    is_number,
    label_panel,
    metric_panels,
    nice_float,
    run_study,
    save_png,
    scenario_value,
    value_text,
    worker_source,
    write_csv,
)

if TYPE_CHECKING:
    from matplotlib.axes import Axes

#: multiples of the scenario's value that make the default grid of a real parameter
FLOAT_GRID = (0.25, 0.5, 1.0, 2.0, 4.0)
#: multiples for an integer parameter of 4 or more (below that, value - 2 .. value + 2)
INT_GRID = (0.5, 0.75, 1.0, 1.5, 2.0)

#: the fixed columns of a sweep's ``summary.csv``, before the metrics
CSV_FIELDS = ("param", "value", "seed", "seed_index", "status", "reason", "log")


@dataclass
class SweepResult:
    """Outcome of a sweep.

    Attributes
    ----------
    param : str
        The scenario key swept (``controller.R``).
    rows : list of RunRow
        One per run, in (value, seed) order: ``value`` (the parsed value), ``value_text``
        (as given, TOML syntax), ``seed``, ``seed_index``, ``status`` (``"done"``,
        ``"reused"`` or ``"failed"``), ``reason`` (why it failed, else ``""``), ``log``
        (path of its HDF5 log) and ``metrics`` (the dict of `auvctl.metrics.summarize`;
        empty when the run produced none).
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
    rows: list[RunRow]
    csv_path: Path
    plot_path: Path | None
    failed: list[tuple[str, str]] = field(default_factory=list)
    skipped: int = 0
    warnings: list[str] = field(default_factory=list)

    @property
    def total(self) -> int:
        """Number of runs in the sweep."""
        return len(self.rows)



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


def _lookup(scenario: Scenario, key: str) -> Any:
    value = scenario_value(scenario, key)
    if value is MISSING:
        raise InputError("--param", [Problem(key, "not a key of the scenario, or it has "
                                                  "no value to build a grid around; "
                                                  "give the values")])
    return value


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
    return [repr(nice_float(v * f)) for f in FLOAT_GRID]


def _slug(name: str, text: str, seed: int) -> str:
    return f"{name}={safe_name(text)}_seed{seed}"


def plan_sweep(
    scenario: str,
    key: str,
    *,
    values: Sequence[Any] | None,
    seeds: int,
    overrides: Sequence[str],
    runs_dir: Path,
) -> tuple[list[RunTask], list[str]]:
    """Validate every run of a sweep and describe it as a `RunTask`.

    Parameters
    ----------
    scenario : str
        Scenario file or shipped name.
    key : str
        The dotted key swept (`resolve_param`).
    values : sequence or None
        The values (TOML text or Python values); None: `default_grid`, the values the
        schema rejects left out.
    seeds : int
        Runs per value, seeds ``base + i``.
    overrides : sequence of str
        ``KEY=VALUE`` applied to every run before the swept value.
    runs_dir : Path
        Folder of the logs, ``<name>=<value>_seed<seed>.h5``.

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
        (RunTask.planned(index=index, loaded=loaded, source=source,
                         log=runs_dir / f"{_slug(name, text, s)}.h5",
                         varied=[(key, value, text)], seed=s, seed_index=i,
                         draw=index // seeds), loaded)
        for index, (value, text, s, i, loaded) in enumerate(runs)
    ])


# ---------------------------------------------------------------------------------------
# The plot


#: the metrics `write_plot` draws, one panel each (those no run has a number for are left out)
PLOT_METRICS = (
    "rms_error", "rms_error_steady", "docking_error_x", "docking_error_y", "docking_error_z",
    "violation_tau_force", "violation_tau_moment", "violation_velocity",
    "violation_workspace", "fallbacks", "step_time_median",
    # a vehicle with thrusters (auvctl.metrics.thruster_metrics)
    "violation_thrust", "thrust_saturated", "thrust_energy",
    # a run with obstacles (auvctl.metrics.obstacle_metrics)
    "clearance_min", "time_in_margin", "stall_time", "path_length_extra",
)


def plot_columns(rows: Sequence[RunRow]) -> list[str]:
    """The `PLOT_METRICS` for which some run has a finite number."""
    have = {k for r in rows for k, v in flatten_metrics(r.metrics).items() if is_number(v)}
    return [k for k in PLOT_METRICS if k in have]


def _x_positions(rows: Sequence[RunRow]) -> tuple[list[str], dict[str, float], bool]:
    """The swept values' texts in plan order, each one's position on the x axis (the value
    when all are numbers, else its index) and whether the axis is logarithmic (positive
    values spanning a decade or more)."""
    order = list(dict.fromkeys(r.value_text for r in rows))
    values = {r.value_text: r.value for r in rows}
    numeric = all(is_number(values[t]) for t in order)
    xs = {t: (float(values[t]) if numeric else i) for i, t in enumerate(order)}
    positive = numeric and all(xs[t] > 0 for t in order)
    logx = positive and max(xs.values()) / min(xs.values()) >= 10
    return order, xs, logx


def _draw_spread(ax: Axes, ok: Sequence[RunRow], flat: dict[int, dict[str, Any]], col: str,
                 order: Sequence[str], xs: dict[str, float]) -> None:
    """Median over the seeds of ``col`` at each value, min to max as error bars."""
    x, med, lo, hi = [], [], [], []
    for t in order:
        ys = [flat[id(r)].get(col) for r in ok if r.value_text == t]
        ys = [float(y) for y in ys if is_number(y)]
        if ys:
            x.append(xs[t])
            med.append(float(np.median(ys)))
            lo.append(min(ys))
            hi.append(max(ys))
    if x:
        med_a = np.asarray(med)
        yerr = np.vstack((med_a - np.asarray(lo), np.asarray(hi) - med_a))
        ax.errorbar(x, med, yerr=yerr, marker="o", ms=4, capsize=3, lw=1.2)


def write_plot(rows: Sequence[RunRow], key: str, path: Path,
               columns: Sequence[str] | None = None) -> Path | None:
    """Each metric against the parameter: median over seeds, min-max spread as error bars.

    Returns
    -------
    Path or None
        None when no run has metrics to plot.
    """
    from matplotlib.ticker import NullFormatter

    ok = [r for r in rows if r.status != FAILED and r.metrics]
    cols = list(columns) if columns is not None else plot_columns(ok)
    if not ok or not cols:
        return None
    order, xs, logx = _x_positions(rows)
    fig, axes = metric_panels(len(cols), sharex=True)
    ncols = axes.shape[1]
    flat = {id(r): flatten_metrics(r.metrics) for r in ok}
    for ax, col in zip(axes.ravel(), cols, strict=False):
        _draw_spread(ax, ok, flat, col, order, xs)
        label_panel(ax, col)
        ax.grid(True, alpha=0.3)
        if logx:
            ax.set_xscale("log")
    # the ticks once every panel has its scale: the panels share the x axis, and a scale
    # set later would reset the ticks of those before
    for i, ax in enumerate(axes.ravel()[:len(cols)]):
        # one tick per swept value, labelled as given (log-scale minor labels clutter)
        ax.set_xticks([xs[t] for t in order], order)
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.tick_params(axis="x", labelsize=8)
        if i + ncols >= len(cols):  # lowest panel of its column
            ax.xaxis.set_tick_params(labelbottom=True)
            ax.set_xlabel(key)
    seeds = len({r.seed_index for r in rows})
    n_failed = sum(r.status == FAILED for r in rows)
    fig.suptitle(f"sweep of {key}: median over {seeds} seed(s), bars min to max"
                 + (f"; {n_failed} run(s) failed, left out" if n_failed else ""), fontsize=10)
    return save_png(fig, path)


# ---------------------------------------------------------------------------------------
# The sweep


def run_sweep(
    scenario: str = "case1_spiral",
    param: str = "R",
    values: Sequence[Any] | None = None,
    *,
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
    out = Path(outdir) if outdir is not None else default_outdir(param)

    def planner(runs_dir: Path) -> tuple[list[RunTask], list[str]]:
        return plan_sweep(scenario, key, values=values, seeds=seeds, overrides=overrides,
                          runs_dir=runs_dir)

    runs = run_study(planner, out, workers=workers, scheduler=scheduler, progress=progress)
    csv_path = write_csv(runs.rows, out / "summary.csv", CSV_FIELDS)
    plot_path = write_plot(runs.rows, key, out / f"sweep_{safe_name(param, tagged=False)}.png")
    return SweepResult(param=key, rows=runs.rows, csv_path=csv_path, plot_path=plot_path,
                       failed=runs.failed, skipped=runs.skipped, warnings=runs.warnings)


def default_outdir(param: str) -> Path:
    """``outputs/sweep-<param>``, the parameter as given (``R`` or ``controller.R``)."""
    return Path("outputs") / f"sweep-{param}"
