"""The ``auvctl`` command line: simulate, validate, plot, sweep, montecarlo and bench.

Exit codes: 0 success; 1 a run stopped early (diverged) or a sweep or montecarlo run
failed; 2 a user error (bad scenario, missing or bad file, bad option), reported as one
message without a traceback; 130 interrupted by Ctrl-C (the partial log is kept).
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import time
import warnings
from collections import Counter
from collections.abc import Callable, Iterator
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer
from rich import box
from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    Progress,
    TaskProgressColumn,
    TextColumn,
    TimeRemainingColumn,
)
from rich.table import Table

from auvctl import __version__
from auvctl.errors import AuvctlError

#: exit codes (also in the module docstring and the README)
EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130



def _paragraphs(*texts: str) -> str:
    # rich help keeps single newlines, so each paragraph is one string
    return "\n\n".join(texts)


app = typer.Typer(
    name="auvctl",
    help=_paragraphs(
        "Simulate the Naminow-D AUV under the velocity-form LPV-MPC, plot the paper's "
        "figures, sweep parameters and run Monte Carlo robustness studies.",
        "Exit codes: 0 success; 1 a run diverged or a sweep or montecarlo run failed; 2 bad "
        "input (one message, no traceback); 130 interrupted (partial results kept).",
    ),
    no_args_is_help=True,
    add_completion=False,
    rich_markup_mode="rich",
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)

out = Console(highlight=False)
# messages are never wrapped: a path or key split over two lines cannot be copied
err = Console(stderr=True, highlight=False, soft_wrap=True)

FastOption = Annotated[
    bool,
    typer.Option("--fast", help="The fastest solver option that meets the acceptance "
                 "figures (same as --set solver.preset=fast: DAQP on the condensed QPs, "
                 "directly; needs auvctl\\[solvers])."),
]


def with_fast(overrides: list[str] | None, fast: bool) -> list[str]:
    """The ``--set`` overrides, with ``solver.preset=fast`` first when ``--fast`` is given
    (first: an explicit ``--set solver.preset=...`` decides)."""
    return (["solver.preset=fast"] if fast else []) + list(overrides or [])


# ---------------------------------------------------------------------------------------
# shared helpers


@contextlib.contextmanager
def user_errors() -> Iterator[None]:
    """Turn an `AuvctlError` into one message on stderr and exit code 2."""
    try:
        yield
    except AuvctlError as exc:
        fail(str(exc))


def fail(message: str, code: int = EXIT_USAGE) -> None:
    """Print ``error: message`` in red on stderr and exit with ``code``."""
    err.print(f"[bold red]error:[/] {escape(message)}")
    raise typer.Exit(code)


def warn(message: str) -> None:
    """Print a warning in yellow on stderr."""
    err.print(f"[yellow]warning: {escape(message)}[/]")


def split_list(text: str) -> list[str]:
    """Split ``a,b,[c,d]`` at the commas outside brackets and quotes: ``a``, ``b``,
    ``[c,d]`` (so vector values can be given to ``--values``)."""
    items, depth, quote, cur = [], 0, "", []
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            items.append("".join(cur).strip())
            cur = []
            continue
        cur.append(ch)
    items.append("".join(cur).strip())
    return [i for i in items if i]


def _version(value: bool) -> None:
    if value:
        out.print(f"auvctl {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool,
        typer.Option("--version", callback=_version, is_eager=True,
                     help="Print the version and exit."),
    ] = False,
) -> None:
    """Options of ``auvctl`` itself (``--version``)."""


#: the study commands' parallelism (sweep, montecarlo)
WorkersOption = Annotated[
    int | None,
    typer.Option("--workers", "-w", min=1, help="Local worker processes. "
                 "Default: the core count.", show_default=False),
]
SchedulerOption = Annotated[
    str | None,
    typer.Option("--scheduler", help="Address of a running Dask scheduler "
                 "(needs auvctl\\[distributed]).", show_default=False),
]

SetOption = Annotated[
    list[str] | None,
    typer.Option("--set", "-s", metavar="KEY=VALUE",
                 help="Override a scenario key (dotted key, TOML value), repeatable: "
                      "--set controller.R=0.5 --set disturbance.waves.enabled=false"),
]


# ---------------------------------------------------------------------------------------
# simulate


class _Reporter:
    """Progress of a run: a live rich bar on a terminal, a line every 10 % otherwise."""

    def __init__(self, name: str, steps: int, Ts: float, quiet: bool):
        self.steps, self.Ts, self.quiet = steps, Ts, quiet
        self.duration = steps * Ts
        self.live = err.is_terminal and not quiet
        self.t0 = time.perf_counter()
        self.last = 0.0
        self.next_line = 0.0  # the first line says the control loop has started
        self.progress: Progress | None = None
        if self.live:
            self.progress = Progress(
                TextColumn("[bold]{task.description}"),
                BarColumn(),
                TaskProgressColumn(),
                TextColumn("t = {task.fields[t]:.1f} / {task.fields[duration]:g} s"),
                TextColumn("{task.fields[rate]:.0f} steps/s"),
                TextColumn("ETA"),
                TimeRemainingColumn(),
                TextColumn("solve {task.fields[solve]:.1f} ms"),
                console=err,
            )
            self.task = self.progress.add_task(name, total=steps + 1, t=0.0,
                                               duration=self.duration, rate=0.0, solve=0.0)

    def __enter__(self) -> _Reporter:
        self.t0 = time.perf_counter()
        if self.progress is not None:
            self.progress.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.progress is not None:
            self.progress.stop()

    def __call__(self, k: int, n: int, t: float, step: Any, seconds: float) -> None:
        if self.quiet:
            return
        now = time.perf_counter()
        done = k + 1
        rate = done / max(now - self.t0, 1e-9)
        solve_ms = 1e3 * sum(rec.time for rec in step.solves.values())
        if self.progress is not None:
            # redrawing costs time; ~20 updates a second are enough to read
            if now - self.last >= 0.05 or done == n:
                self.last = now
                self.progress.update(self.task, completed=done, t=t, rate=rate,
                                     solve=solve_ms)
        elif done / n >= self.next_line or done == n:
            self.next_line += 0.1
            eta = (n - done) / rate
            err.print(f"  t = {t:.1f} / {self.duration:g} s  {100 * done / n:3.0f} %  "
                      f"{rate:.0f} steps/s  ETA {eta:.0f} s  solve {solve_ms:.1f} ms")


def _print_summary(result: Any, log: Path) -> None:
    from auvctl.metrics import summarize, summary_rows

    table = Table(title=f"{result.metadata.get('scenario_name', '')}: summary",
                  title_justify="left")
    table.add_column("metric")
    table.add_column("value", justify="right")
    table.add_column("unit")
    for label, value, unit in summary_rows(summarize(result)):
        table.add_row(escape(label), value, unit)
    out.print(table)
    out.print(f"log written to [bold]{escape(str(log))}[/]", soft_wrap=True)


def _check_writable(path: Path) -> None:
    """Fail now, not after a long run, when the log cannot be written."""
    folder = path.parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        fail(f"{folder}: cannot create the output folder ({exc.strerror or exc})")
    if not os.access(folder, os.W_OK):
        fail(f"{folder}: the output folder is not writable")
    if path.is_dir():
        fail(f"{path}: is a folder; give a file name for the log")


def _output_path(output: Path | None, name: str, from_log: Path | None) -> Path:
    if output is not None and output.is_dir():
        return output / f"{name}.h5"
    if output is not None:
        return output
    path = Path("outputs") / f"{name}.h5"
    if from_log is not None and path.resolve() == from_log.resolve():
        path = path.with_name(f"{name}-rerun.h5")  # never overwrite the log being re-run
    return path


LATEST = "run.h5"


def _link_latest(path: Path) -> None:
    """Point ``outputs/run.h5`` at the newest default log, so that ``auvctl plot
    outputs/run.h5`` shows the last simulation whatever its scenario."""
    latest = path.with_name(LATEST)
    if latest.resolve() == path.resolve():
        return
    tmp = latest.with_name(f".{LATEST}.{os.getpid()}.tmp")
    try:
        tmp.unlink(missing_ok=True)
        os.symlink(path.name, tmp)
        os.replace(tmp, latest)
    except OSError:  # no symlinks here (some file systems): keep the logs, skip the link
        tmp.unlink(missing_ok=True)


def _load(scenario: str | None, overrides: list[str], from_log: Path | None) -> Any:
    from auvctl.scenario import load_scenario

    if from_log is not None:
        from auvctl.log import scenario_from_log

        return scenario_from_log(from_log, overrides)
    return load_scenario(str(scenario), overrides)


@app.command(
    help=_paragraphs(
        "Simulate one scenario, print a summary and write the HDF5 log.",
        "Exit code 0 when the run completes; 1 when it stops early (diverged: the partial "
        "log is still written, with complete = false); 2 on bad input; 130 on Ctrl-C "
        "(the partial log is kept).",
    ),
    epilog="[bold]Examples[/]\n\n"
    "auvctl simulate case2_test2\n\n"
    "auvctl simulate scenarios/case1_spiral.toml -o outputs/spiral.h5\n\n"
    "auvctl simulate case1_spiral --set controller.type=baseline --set controller.R=0.5\n\n"
    "auvctl simulate case2_test1 --set simulation.duration=30 --seed 3 --quiet\n\n"
    "auvctl simulate --from outputs/case2_test2.h5   (re-run a log's stored scenario)",
)
def simulate(
    scenario: Annotated[
        str | None,
        typer.Argument(metavar="SCENARIO",
                       help="Scenario TOML file, or the name of a shipped scenario "
                            "(case1_spiral, case1_baseline, case1_preview, case2_test1, "
                            "case2_test2).",
                       show_default=False),
    ] = None,
    set_: SetOption = None,
    output: Annotated[
        Path | None,
        typer.Option("--output", "-o", help="Log file to write (a folder: "
                     "<folder>/<scenario name>.h5). Default: outputs/<scenario name>.h5, "
                     "with outputs/run.h5 pointing at the newest.",
                     show_default=False),
    ] = None,
    seed: Annotated[
        int | None,
        typer.Option("--seed", help="Seed of the wave disturbance (same as "
                     "--set simulation.seed=N).", show_default=False),
    ] = None,
    from_log: Annotated[
        Path | None,
        typer.Option("--from", help="Re-run the scenario stored in this log (further "
                     "--set apply on top).", show_default=False),
    ] = None,
    quiet: Annotated[
        bool, typer.Option("--quiet", "-q", help="No progress bar and no summary table.")
    ] = False,
    fast: FastOption = False,
) -> None:
    """Simulate one scenario, print a summary and write the HDF5 log."""
    if (scenario is None) == (from_log is None):
        raise typer.BadParameter("give a SCENARIO or --from LOG.h5 (one of them)",
                                 param_hint="SCENARIO")
    overrides = with_fast(set_, fast) + ([f"simulation.seed={seed}"] if seed is not None
                                         else [])
    with user_errors():
        from auvctl.controller.factory import check_solver
        from auvctl.log import write_log
        from auvctl.run import run_scenario

        loaded = _load(scenario, overrides, from_log)
        check_solver(loaded.scenario, loaded.origin)  # before the run, not on every step
        for w in loaded.warnings:
            warn(f"{loaded.source}: {w}")
        s = loaded.scenario
        path = _output_path(output, s.name, from_log)
        _check_writable(path)
        if not quiet:
            err.print(f"simulating [bold]{escape(s.name)}[/] ({s.controller.type} "
                      f"controller, {s.simulation.duration:g} s, {s.simulation.steps} steps)")
        try:
            with warnings.catch_warnings(record=True) as caught, \
                    _Reporter(s.name, s.simulation.steps, s.simulation.Ts, quiet) as report:
                warnings.simplefilter("always")
                result = run_scenario(loaded, on_step=report)
        except KeyboardInterrupt:
            fail("interrupted before the first step; no log written", EXIT_INTERRUPTED)
        _report_warnings(caught)
        try:
            write_log(result, path)
        except KeyboardInterrupt:
            fail(f"interrupted while writing the log; {path} was not written "
                 "(an existing file of that name is unchanged)", EXIT_INTERRUPTED)
        if output is None:
            _link_latest(path)
    if result.stop_reason.startswith("interrupted"):
        err.print(f"[yellow]{escape(result.stop_reason)}: partial log "
                  f"({result.n} rows, complete = false) written to {escape(str(path))}[/]")
        raise typer.Exit(EXIT_INTERRUPTED)
    if not quiet:
        used = result.metadata.get("substeps", s.simulation.substeps)
        if used != s.simulation.substeps:
            err.print(f"the plant was integrated with {used} RK4 sub-steps per interval "
                      f"(simulation.substeps = {s.simulation.substeps} is a lower bound; "
                      "its stiffness needs more)")
        _print_summary(result, path)
    _warn_solver_faults(result)
    if not result.complete:
        fail(f"the run stopped early: {result.stop_reason}; partial log ({result.n} rows, "
             f"complete = false) written to {path}", EXIT_FAILED)


def _warn_solver_faults(result: Any) -> None:
    """Say on stderr, also with --quiet, when solves were replaced by fallbacks and when
    the run was degraded (no plan left, the input held): the run completed, but not as
    the controller meant it to."""
    counts = {qp: c for qp, c in result.fallback_count().items() if c}
    if counts:
        each = ", ".join(f"{qp} {c}" for qp, c in counts.items())
        warn(f"solver fallbacks on {result.fallback_steps()} of {result.n} steps ({each}; "
             "see /solver/<qp>/fallback and /solver/<qp>/message in the log)")
    degraded = int(result.degraded.sum())
    if degraded:
        warn(f"degraded run: on {degraded} of {result.n} steps no plan was left and the "
             "previous input was held (see /state/degraded in the log)")


def _report_warnings(caught: list[warnings.WarningMessage]) -> None:
    # a solver warning may come every step: say each once, with its count
    counts = Counter(f"{w.category.__name__}: {w.message}" for w in caught)
    for msg, n in counts.items():
        warn(msg + (f" ({n} times)" if n > 1 else ""))


# ---------------------------------------------------------------------------------------
# validate


@app.command(
    help=_paragraphs(
        "Check a scenario and its vehicle file, listing every problem with its key path.",
        "Exit code 0 when valid (with a short summary), 2 when not.",
    ),
    epilog="[bold]Examples[/]\n\n"
    "auvctl validate scenarios/case1_spiral.toml\n\n"
    "auvctl validate case2_test2 --set controller.N=30 --set workspace.x=10",
)
def validate(
    scenario: Annotated[
        str, typer.Argument(metavar="SCENARIO", help="Scenario TOML file or shipped name.")
    ],
    set_: SetOption = None,
    fast: FastOption = False,
) -> None:
    """Check a scenario and its vehicle file."""
    with user_errors():
        from auvctl.controller.factory import check_solver
        from auvctl.scenario import load_scenario
        from auvctl.vehicle import load_vehicle

        loaded = load_scenario(scenario, with_fast(set_, fast))
        check_solver(loaded.scenario, loaded.origin)
        vehicle = load_vehicle(loaded.scenario.vehicle)
        from auvctl.run import scenario_substeps

        substeps = scenario_substeps(loaded)  # a [plant] may need more than configured
    for w in loaded.warnings:
        warn(f"{loaded.source}: {w}")
    s = loaded.scenario
    c, sim = s.controller, s.simulation
    ws = "none" if s.workspace is None else ", ".join(
        f"{a} in [{lo:g}, {hi:g}] m" for a, lo, hi in zip(("x", "y", "z"), *s.workspace.bounds(),
                                                          strict=True) if math.isfinite(hi))
    dist = s.disturbance
    table = Table(show_header=False, box=None, pad_edge=False)
    table.add_column(style="bold")
    table.add_column()
    for k, v in (
        ("scenario", f"{s.name} ({loaded.source})"),
        ("vehicle", vehicle.name),
        ("reference", s.reference.type + (", then docking" if s.reference.docking else "")),
        ("simulation", f"{sim.duration:g} s at Ts = {sim.Ts:g} s ({sim.steps} steps), "
                       f"{substeps} RK4 sub-steps"
                       + (f" (raised from {sim.substeps} for the plant's stiffness)"
                          if substeps != sim.substeps else "") + f", seed {sim.seed}"),
        ("controller", f"{c.type}, N = {c.N}, Nu = {c.Nu}"),
        ("solver", f"{s.solver.name}, {s.solver.formulation} QPs, through "
                   + ("CVXPY" if s.solver.interface == "cvxpy" else "DAQP directly")
                   + (f" (preset {s.solver.preset})" if s.solver.preset else "")),
        ("workspace", ws or "none"),
        ("disturbance", f"current {'on' if dist.current.enabled else 'off'}, "
                        f"waves {'on' if dist.waves.enabled else 'off'}"),
        ("overrides", ", ".join(loaded.overrides) or "none"),
    ):
        table.add_row(k, escape(v))
    out.print("[green]valid[/]")
    out.print(table)


# ---------------------------------------------------------------------------------------
# plot


class FigureFormat(StrEnum):
    png = "png"
    pdf = "pdf"
    svg = "svg"


def _instants(text: str | None) -> list[float] | None:
    if text is None:
        return None
    try:
        values = [float(v) for v in split_list(text)]
    except ValueError:
        raise typer.BadParameter(f"expected times in s separated by commas, got {text!r}",
                                 param_hint="--at") from None
    if not values or not all(math.isfinite(v) for v in values):
        raise typer.BadParameter(f"expected finite times in s, got {text!r}", param_hint="--at")
    return values


@app.command(
    help=_paragraphs(
        "Draw the paper's figures (Figs. 3-9) from one or more logs.",
        "Several logs overlay on the same axes (proposed against baseline, Test 1 against "
        "Test 2). Writes trajectory, errors, inputs, velocities, predicted Δν, profiles, "
        "xy-plane and wave figures.",
    ),
    epilog="[bold]Examples[/]\n\n"
    "auvctl plot outputs/case2_test2.h5\n\n"
    "auvctl plot outputs/case1_spiral.h5 outputs/case1_baseline.h5 -o figures/case1\n\n"
    "auvctl plot outputs/case1_spiral.h5 --at 349.8,350.2 --format pdf",
)
def plot(
    logs: Annotated[
        list[Path],
        typer.Argument(metavar="LOG", help="One or more logs; several overlay on the same "
                       "axes.", show_default=False),
    ],
    outdir: Annotated[
        Path | None,
        typer.Option("--output", "-o", help="Folder for the figures. Default: "
                     "<folder of the first log>/<its name>-figures.", show_default=False),
    ] = None,
    fmt: Annotated[FigureFormat, typer.Option("--format", "-f", help="File format.")] = (
        FigureFormat.png
    ),
    at: Annotated[
        str | None,
        typer.Option("--at", help="Instants of the predicted-Δν figure (Fig. 7), s, "
                     "comma separated: 349.8,350.2.", show_default=False),
    ] = None,
) -> None:
    """Draw the paper's figures (Figs. 3-9) from one or more logs."""
    instants = _instants(at)
    with user_errors():
        from auvctl.log import read_log

        results = [read_log(p) for p in logs]
        folder = outdir if outdir is not None else logs[0].parent / f"{logs[0].stem}-figures"
        from auvctl.plots import render_figures

        try:
            paths = render_figures(results, folder, fmt.value, instants)
        except ValueError as exc:  # e.g. an instant outside every run
            fail(str(exc))
        except OSError as exc:
            fail(f"{folder}: cannot write the figures ({exc.strerror or exc})")
    for r in results:
        if not r.complete:
            warn(f"{r.metadata.get('source', '')}: partial run ({r.stop_reason})")
    out.print(f"{len(paths)} figures written to [bold]{escape(str(folder))}[/]:",
              soft_wrap=True)
    for p in paths:
        out.print(f"  {escape(p.name)}")


# ---------------------------------------------------------------------------------------
# sweep

#: metrics shown in the sweep table (all of them are in the CSV), with short headers
SWEEP_COLUMNS = (
    ("rms_error", "RMS m"),
    ("rms_error_steady", "steady m"),
    ("docking_error_x", "dock x"),
    ("docking_error_y", "dock y"),
    ("docking_error_z", "dock z"),
    ("fallbacks", "fallbk"),
    ("step_time_median", "step ms"),
)
SWEEP_CAPTION = ("RMS: position error while tracking, m; steady: the same from 30 s to the "
                 "reference's end, m; dock: mean |error| over the final "
                 "30 s, m; fallbk: fallback steps; "
                 "step: median controller time, ms. Every metric (and the largest violation of "
                 "each bound) is in the CSV.")


def _fmt(v: Any) -> str:
    if v is None or v == "":
        return ""
    if isinstance(v, float):
        return "—" if math.isnan(v) else f"{v:.3g}"
    return str(v)


@app.command(
    help=_paragraphs(
        "Run a scenario for each value of one parameter (and each seed), in parallel.",
        "Each run writes its log to <output>/runs/; runs already complete there are "
        "reused, so an interrupted sweep resumes. Writes <output>/summary.csv and a plot "
        "of each metric against the parameter. Without SCENARIO it sweeps Case 1. Exit "
        "code 1 if some run failed (the others still run).",
    ),
    epilog="[bold]Examples[/]\n\n"
    "auvctl sweep --param R --values 0.01,0.05,0.5 --seeds 3 --workers 2\n\n"
    "auvctl sweep case2_test2 --param N --values 10,20,30 -o outputs/sweep-N\n\n"
    "auvctl sweep --param R --scheduler tcp://127.0.0.1:8786   (a running Dask cluster)\n\n"
    "auvctl sweep case2_test1 --param d_max --set simulation.duration=60   (default grid)",
)
def sweep(
    param: Annotated[
        str,
        typer.Option("--param", "-p", help="Parameter: a short name (R, N, Nu, Ts, d_max, "
                     "...) or a dotted key (controller.R).", show_default=False),
    ],
    scenario: Annotated[
        str, typer.Argument(metavar="SCENARIO", help="Scenario TOML file or shipped name.")
    ] = "case1_spiral",
    values: Annotated[
        str | None,
        typer.Option("--values", "-v", help="Values, comma separated, TOML syntax "
                     "(0.01,0.05,0.5 or [1,2,3],[2,2,2]). Default: a grid around the "
                     "scenario's value.", show_default=False),
    ] = None,
    seeds: Annotated[int, typer.Option("--seeds", min=1, help="Runs per value, with "
                                       "seeds base, base+1, ...")] = 1,
    workers: WorkersOption = None,
    scheduler: SchedulerOption = None,
    set_: SetOption = None,
    outdir: Annotated[
        Path | None,
        typer.Option("--output", "-o", help="Output folder. Default: "
                     "outputs/sweep-<param>.", show_default=False),
    ] = None,
    fast: FastOption = False,
) -> None:
    """Sweep one parameter of a scenario over values and seeds."""
    value_list = split_list(values) if values is not None else None
    if value_list is not None and not value_list:
        raise typer.BadParameter("no values given", param_hint="--values")
    with user_errors():
        from auvctl.sweep import run_sweep

        res = _run_study("sweep", outdir or Path("outputs") / f"sweep-{param}",
                         lambda on_run: run_sweep(
                             scenario=scenario, param=param, values=value_list, seeds=seeds,
                             workers=workers, scheduler=scheduler,
                             overrides=with_fast(set_, fast), outdir=outdir,
                             progress=on_run))
    for w in res.warnings:
        warn(w)
    _print_sweep(res)
    _fail_on_failed_runs(res)


def _run_study(name: str, where: Path, run: Callable[[Any], Any]) -> Any:
    """``run(on_run)`` under the study's progress bar; Ctrl-C ends the command (exit 130)
    saying where the finished runs are kept and that the same command resumes it."""
    progress, on_run = _study_progress(name)
    try:
        with progress:
            return run(on_run)
    except KeyboardInterrupt:
        fail(f"{name} interrupted; finished runs are kept in {where}/runs, and the same "
             "command resumes it", EXIT_INTERRUPTED)


def _fail_on_failed_runs(res: Any) -> None:
    """Each failed run of a study with its reason, then exit 1 (nothing when none failed)."""
    if res.failed:
        for stem, reason in res.failed:
            err.print(f"[red]failed:[/] {escape(stem)}: {escape(reason)}")
        fail(f"{len(res.failed)} of {len(res.rows)} runs failed", EXIT_FAILED)


def _study_progress(name: str) -> tuple[Progress, Any]:
    """A progress bar on stderr for a study of runs, and the callback that drives it
    (one line per run when stderr is not a terminal)."""
    progress = Progress(
        TextColumn(f"[bold]{name}"), BarColumn(),
        TextColumn("{task.completed}/{task.total} runs"),
        TimeRemainingColumn(), TextColumn("{task.fields[last]}"),
        console=err, disable=not err.is_terminal,
    )

    def on_run(done: int, total: int, row: dict) -> None:
        if progress.disable:
            err.print(f"  {done}/{total} {escape(Path(row['log']).stem)}: {row['status']}")
            return
        if not progress.tasks:
            progress.add_task(name, total=total, last="")
        progress.update(progress.tasks[0].id, completed=done,
                        last=escape(f"{Path(row['log']).stem}: {row['status']}"))

    return progress, on_run


def _print_sweep(res: Any) -> None:
    table = Table(title=f"sweep of {res.param}", title_justify="left", box=box.SIMPLE_HEAD,
                  caption=SWEEP_CAPTION, caption_justify="left", padding=(0, 1))
    table.add_column(res.param.rsplit(".", 1)[-1], justify="right", min_width=6)
    table.add_column("seed", justify="right", min_width=4)
    table.add_column("status", min_width=6)
    for _, head in SWEEP_COLUMNS:
        table.add_column(head, justify="right", max_width=8)
    style = {"done": "green", "reused": "cyan", "failed": "red"}
    for row in res.rows:
        m = row.get("metrics") or {}
        status = row["status"]
        table.add_row(escape(str(row["value_text"])), str(row["seed"]),
                      f"[{style.get(status, 'white')}]{status}[/]",
                      *(_fmt(m.get(k)) for k, _ in SWEEP_COLUMNS))
    # piped output need not fit the 80 columns rich assumes without a terminal
    wide = out if out.is_terminal else Console(file=out.file, width=132, highlight=False)
    wide.print(table)
    if res.skipped:
        out.print(f"{res.skipped} run(s) reused from a previous sweep")
    out.print(f"summary written to [bold]{escape(str(res.csv_path))}[/]", soft_wrap=True)
    if res.plot_path is not None:
        out.print(f"plot written to [bold]{escape(str(res.plot_path))}[/]", soft_wrap=True)


# ---------------------------------------------------------------------------------------
# montecarlo


@app.command(
    help=_paragraphs(
        "Run a scenario for random draws of some of its keys, and compare variants.",
        "Each --vary KEY=LO:HI key is drawn uniformly in [LO, HI] (an integer key in LO..HI) "
        "for each of --draws draws, reproducibly from --seed; --seeds-vary draws the wave "
        "seed too. With --compare KEY=VALUE every draw runs a second time with that "
        "override (the same plant and waves). Runs go to <output>/runs/ on local processes "
        "or a Dask cluster; runs already complete there are reused. Writes "
        "<output>/summary.csv (one row per run: drawn values, variant, every metric) and "
        "<output>/robustness.png (each metric's distribution per variant, with its "
        "acceptance bound), and prints the success rate (completed, docked within 0.01 m "
        "and 0.005 rad) with the median and worst of each metric. A draw of plant.* keys "
        "that is no physical vehicle (M = M_RB + M_A not positive definite) is not a test "
        "of the controller: it is reported (status 'rejected' in summary.csv, left out of "
        "the success rate) and replaced by the next draw of the same stream, so that "
        "--draws physical plants run; every physical draw keeps its index, values and log "
        "name. A [plant] gets the RK4 sub-steps its stiffness needs (simulation.substeps "
        "is a lower bound). Exit code 1 if some run failed (the others still run).",
    ),
    epilog="[bold]Examples[/]\n\n"
    "auvctl montecarlo case1_spiral --draws 100 --vary plant.scale.added_mass=0.7:1.3 "
    "--vary plant.scale.damping=0.7:1.3 --seeds-vary --compare controller.type=baseline\n\n"
    "auvctl montecarlo case2_test1 --draws 5 --vary sigma=0.5:2 --set simulation.duration=60",
)
def montecarlo(
    scenario: Annotated[
        str, typer.Argument(metavar="SCENARIO", help="Scenario TOML file or shipped name.")
    ] = "case1_spiral",
    draws: Annotated[int, typer.Option("--draws", "-n", help="Number of draws (of physical "
                                       "plants: unphysical ones are redrawn).")] = 10,
    vary: Annotated[
        list[str] | None,
        typer.Option("--vary", metavar="KEY=LO:HI", help="A scalar key (dotted, or a short "
                     "name such as R or sigma) drawn uniformly in [LO, HI]; repeatable.",
                     show_default=False),
    ] = None,
    seeds_vary: Annotated[bool, typer.Option("--seeds-vary", help="Draw the wave seed "
                                             "(simulation.seed) too.")] = False,
    compare: Annotated[
        list[str] | None,
        typer.Option("--compare", metavar="KEY=VALUE", help="Run every draw again with this "
                     "override (e.g. controller.type=baseline); repeatable, all together "
                     "make the second variant.", show_default=False),
    ] = None,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the draws (not the wave "
                                      "seed).")] = 0,
    workers: WorkersOption = None,
    scheduler: SchedulerOption = None,
    set_: SetOption = None,
    outdir: Annotated[
        Path | None,
        typer.Option("--output", "-o", help="Output folder. Default: "
                     "outputs/montecarlo-<scenario>.", show_default=False),
    ] = None,
    fast: FastOption = False,
) -> None:
    """Monte Carlo robustness study of a scenario."""
    with user_errors():
        from auvctl.montecarlo import default_outdir, run_montecarlo

        res = _run_study("montecarlo", outdir or default_outdir(scenario),
                         lambda on_run: run_montecarlo(
                             scenario=scenario, vary=list(vary or []), draws=draws,
                             seed=seed, seeds_vary=seeds_vary, compare=list(compare or []),
                             overrides=with_fast(set_, fast), workers=workers,
                             scheduler=scheduler, outdir=outdir, progress=on_run))
    for w in res.warnings:
        warn(w)
    _print_montecarlo(res)
    if res.rejected:
        k = len(res.rejected)
        out.print(f"{k} of {res.draws + k} draws were no physical vehicle (M not positive "
                  f"definite) and were redrawn: draw(s) "
                  f"{', '.join(str(d) for d, _ in res.rejected)}; rows with status "
                  "'rejected' in summary.csv", soft_wrap=True)
    _fail_on_failed_runs(res)


def _print_montecarlo(res: Any) -> None:
    from auvctl.metrics import label, unit

    table = Table(title=f"Monte Carlo: {res.draws} draw(s) of {', '.join(res.keys)}",
                  title_justify="left", box=box.SIMPLE_HEAD, padding=(0, 1),
                  caption="success: the run completed and docked within the bounds of "
                  "every docking error; median and worst over the completed runs",
                  caption_justify="left")
    table.add_column("metric")
    table.add_column("unit")
    table.add_column("bound", justify="right")
    for s in res.stats:
        table.add_column(f"{s.variant}\nmedian", justify="right")
        table.add_column("worst", justify="right")
    table.add_row("[bold]success[/]", "", "",
                  *(c for s in res.stats for c in (
                      f"[bold]{s.successes}/{s.runs}[/]", f"{100 * s.success_rate:.0f} %")))
    if any(s.failed for s in res.stats):
        table.add_row("failed or diverged", "", "",
                      *(c for s in res.stats for c in (str(s.failed), "")))
    for metric in res.stats[0].median:
        if all(math.isnan(s.median[metric]) for s in res.stats):
            continue
        bound = res.bounds.get(metric)
        cells = []
        for s in res.stats:
            worst = _fmt(s.worst[metric])
            over = bound is not None and s.worst[metric] > bound
            cells += [_fmt(s.median[metric]), f"[red]{worst}[/]" if over else worst]
        table.add_row(label(metric).strip(), unit(metric),
                      _fmt(bound) if bound is not None else "", *cells)
    wide = out if out.is_terminal else Console(file=out.file, width=160, highlight=False)
    wide.print(table)
    if res.skipped:
        out.print(f"{res.skipped} run(s) reused from a previous study")
    out.print(f"summary written to [bold]{escape(str(res.csv_path))}[/]", soft_wrap=True)
    if res.plot_path is not None:
        out.print(f"plot written to [bold]{escape(str(res.plot_path))}[/]", soft_wrap=True)


# ---------------------------------------------------------------------------------------
# bench


class BenchFormulation(StrEnum):
    sparse = "sparse"
    condensed = "condensed"
    both = "both"


class BenchInterface(StrEnum):
    cvxpy = "cvxpy"
    direct = "direct"
    both = "both"


class _BenchProgress:
    """Progress of the bench: a live bar per task on a terminal, a line per task otherwise."""

    def __init__(self) -> None:
        self.title = ""
        self.t0 = time.perf_counter()
        self.progress = Progress(
            TextColumn("[bold]{task.description}"), BarColumn(), TaskProgressColumn(),
            TimeRemainingColumn(), console=err, disable=not err.is_terminal)
        self.task: Any = None

    def __enter__(self) -> _BenchProgress:
        self.progress.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.progress.stop()

    def __call__(self, title: str, done: int, total: int) -> None:
        if title != self.title:
            self.title, self.t0 = title, time.perf_counter()
            if self.progress.disable:
                err.print(f"  {escape(title)} ...")
            else:
                self.task = self.progress.add_task(escape(title), total=total)
        if not self.progress.disable:
            self.progress.update(self.task, completed=done, total=total)
        elif done == total and total > 1:
            err.print(f"  {escape(title)}: {total} steps in {time.perf_counter() - self.t0:.1f} s")


def _ms(v: float | None, digits: int = 2) -> str:
    return "—" if v is None else f"{v:.{digits}f}"


def _pair(d: dict, a: str = "median", b: str = "p99", digits: int = 2) -> str:
    if d.get(a) is None:
        return "—"
    return f"{d[a]:.{digits}f}/{d[b]:.{digits}f}"


def _pct(v: float | None) -> str:
    return "—" if v is None else f"{100 * v:.0f}"


def _bench_phase_table(v: dict) -> Table:
    t = Table(title=f"{v['label']}: controller step per phase, ms "
                    f"(build {v['build_ms']:.1f} ms, first step {v['first_step_ms']:.1f} ms)",
              title_justify="left", box=box.SIMPLE_HEAD, padding=(0, 1),
              caption="update: LPV model + parameters (the step minus its solve calls). "
                      "Parts and iterations: median/p99. skip: governor skipped.",
              caption_justify="left")
    for head in ("phase", "steps", "median", "p90", "p99", "max", "update", "governor",
                 "mpc", "gov it.", "mpc it.", "skip %", "fallbk"):
        t.add_column(head, justify="left" if head == "phase" else "right")
    rows = [("overall", v["overall"]), *v["phases"].items()]
    for name, st in rows:
        qp = st["qp"]
        gov, mpc = qp.get("governor", {}), qp.get("mpc", {})
        s = st["step_ms"]
        t.add_row(name, str(st["steps"]), _ms(s["median"]), _ms(s["p90"]), _ms(s["p99"]),
                  _ms(s["max"]), _pair(st["update_ms"]),
                  _pair(gov.get("time_ms", {})), _pair(mpc.get("time_ms", {})),
                  _pair(gov.get("iterations", {}), digits=0),
                  _pair(mpc.get("iterations", {}), digits=0),
                  _pct(st["governor_skipped_fraction"]), str(st["fallbacks"]))
    return t


def _bench_solver_table(report: dict) -> Table:
    t = Table(title="solvers side by side (overall, ms); agreement with "
                    f"{report['variants'][0]['label']}: largest |Δτ(k)|",
              title_justify="left", box=box.SIMPLE_HEAD, padding=(0, 1),
              caption=f"rel = |Δτ| / τ_max; target {report['agreement_tolerance']:g}. "
                      "× = median / fastest median", caption_justify="left")
    for head in ("solver", "form", "build", "first", "median", "p99", "max", "×",
                 "mpc it.", "skip %", "fallbk", "|Δτ| N", "rel"):
        t.add_column(head, justify="left" if head in ("solver", "form") else "right")
    for v in report["variants"]:
        o, a = v["overall"], v["agreement"]
        mpc = o["qp"].get("mpc", {})
        ok = a["within_tolerance"]
        rel = "—" if a["max_rel"] is None else f"[{'green' if ok else 'red'}]{a['max_rel']:.1e}[/]"
        form = v["formulation"] + ("" if v["interface"] == "cvxpy" else f"/{v['interface']}")
        t.add_row(v["solver"] + (" (ref)" if v["reference"] else ""), form,
                  _ms(v["build_ms"], 1), _ms(v["first_step_ms"], 1),
                  _ms(o["step_ms"]["median"]), _ms(o["step_ms"]["p99"]),
                  _ms(o["step_ms"]["max"]),
                  _ms(v["ratio_to_fastest"], 2), _pair(mpc.get("iterations", {}), digits=0),
                  _pct(o["governor_skipped_fraction"]), str(o["fallbacks"]),
                  "—" if a["max_abs"] is None else f"{a['max_abs']:.2g}", rel)
    return t


def _print_bench(report: dict, path: Path) -> None:
    wide = out if out.is_terminal else Console(file=out.file, width=140, highlight=False)
    r, sc, m = report["replay"], report["scenario"], report["machine"]
    phases = ", ".join(f"{k} {n}" for k, n in r["phases"].items())
    wide.print(f"bench of [bold]{escape(sc['name'])}[/]: {r['timed_steps']} timed steps "
               f"({escape(phases)}) replayed from {escape(r['log'])}"
               f"{' (reused)' if r['reused'] else ''}, repeat {report['repeat']}",
               soft_wrap=True)
    variants = report["variants"]
    wide.print(_bench_phase_table(variants[0]))
    fastest = min((v for v in variants if v["overall"]["step_ms"]["median"] is not None),
                  key=lambda v: v["overall"]["step_ms"]["median"], default=None)
    if fastest is not None and fastest is not variants[0]:
        wide.print(_bench_phase_table(fastest))
    if len(variants) > 1:
        wide.print(_bench_solver_table(report))
    for sk in report["skipped"]:
        wide.print(f"skipped {escape(sk['solver'])}: {escape(sk['reason'])}")
    pl = report.get("plant")
    if pl is not None:
        wide.print(
            f"plant ({'compiled' if pl['compiled'] else 'numpy'}, {pl['substeps']} RK4 "
            f"sub-steps): {_ms(pl['interval_ms']['median'])} ms per interval (median), "
            f"{pl['ratio_to_plain_numpy']:.3f}x a plain numpy RK4 of the same model "
            f"({_ms(pl['plain_numpy_interval_ms']['median'])} ms); the numpy reference path "
            f"{_ms(pl['numpy_interval_ms']['median'])} ms", soft_wrap=True)
    sh = report.get("shares")
    if sh is not None:
        parts = ", ".join(f"{k.removeprefix('controller_')} {100 * v:.0f} %"
                          for k, v in sh["shares"].items())
        wide.print(f"a whole run in this process ({sh['rows']} rows, "
                   f"{sh['total_s']:.1f} s): {parts}", soft_wrap=True)
        est = sh.get("estimator_step_ms")
        if est is not None:
            wide.print(f"estimator update per step: median {_ms(est['median'], 3)} ms, p99 "
                       f"{_ms(est['p99'], 3)} ms", soft_wrap=True)
    sim = report["simulate"]
    if sim is not None:
        if sim.get("rows") is None:
            wide.print(f"[red]simulate failed[/] (exit code {sim['exit_code']}): "
                       f"{escape(str(sim.get('error') or ''))}", soft_wrap=True)
        else:
            st = sim["step_ms"]
            wide.print(
                f"simulate {escape(sc['name'])} (subprocess): {sim['wall_s']:.1f} s wall for "
                f"{sim['simulated_s']:g} s simulated (real-time factor "
                f"{sim['real_time_factor']:.1f}), peak memory {sim['peak_rss_mb']:.0f} MB, "
                f"log {sim['log_mb']:.1f} MB, controller step median {_ms(st['median'])} ms, "
                f"p99 {_ms(st['p99'])} ms, exit code {sim['exit_code']}", soft_wrap=True)
    load = m.get("load_average") or []
    wide.print(f"machine: {escape(str(m['cpu']))}, {m['cores']} cores, load "
               f"{' '.join(f'{x:.2f}' for x in load)}; python {m['python']}, cvxpy "
               f"{m['versions'].get('cvxpy')}, clarabel {m['versions'].get('clarabel')}",
               soft_wrap=True)
    wide.print(f"report written to [bold]{escape(str(path))}[/]", soft_wrap=True)


@app.command(
    help=_paragraphs(
        "Benchmark the control step: replay a run's states through fresh controllers.",
        "Every controller is fed exactly the logged x(k), x(k-1) and tau(k-1) of one run "
        "(from --from-log, or one run of SCENARIO made once and cached in "
        "outputs/bench-replay-<scenario>.h5), so every solver sees the same problems. "
        "Reports step-time statistics per phase and overall, the parts of the step, "
        "solver iterations, build and compile time, the agreement of each solver with "
        "Clarabel on the sparse form, and then a full simulate in a subprocess (wall "
        "time, real-time factor, peak memory, log size). Writes a JSON report. "
        "Solvers that are not installed are skipped.",
    ),
    epilog="[bold]Examples[/]\n\n"
    "auvctl bench   (Case 1, the scenario's solver, then a full simulate)\n\n"
    "auvctl bench --solvers clarabel,osqp,piqp,daqp --formulation both --repeat 3\n\n"
    "auvctl bench --solvers daqp --formulation condensed --interface both\n\n"
    "auvctl bench case2_test1 --set simulation.duration=30 --no-simulate\n\n"
    "auvctl bench --from-log outputs/case1_spiral.h5 --steps 500 --solvers daqp "
    "--formulation condensed",
)
def bench(
    scenario: Annotated[
        str | None,
        typer.Argument(metavar="SCENARIO", help="Scenario TOML file or shipped name. "
                       "Default: case1_spiral.", show_default=False),
    ] = None,
    solvers: Annotated[
        str | None,
        typer.Option("--solvers", help="CVXPY solvers, comma separated "
                     "(clarabel,osqp,piqp,daqp). Default: the scenario's solver.",
                     show_default=False),
    ] = None,
    formulation: Annotated[
        BenchFormulation | None,
        typer.Option("--formulation", help="Formulation of the two QPs. Default: the "
                     "scenario's.", show_default=False),
    ] = None,
    interface: Annotated[
        BenchInterface | None,
        typer.Option("--interface", help="How the solver is called: through CVXPY, or "
                     "direct (DAQP on the condensed QPs only). Default: the scenario's.",
                     show_default=False),
    ] = None,
    steps: Annotated[
        int | None,
        typer.Option("--steps", min=2, help="Replay only the first N steps.",
                     show_default=False),
    ] = None,
    repeat: Annotated[
        int, typer.Option("--repeat", min=1, help="Replays of each solver; the figures "
                          "are medians over the repeats.")
    ] = 1,
    set_: SetOption = None,
    output: Annotated[
        Path, typer.Option("--output", "-o", help="JSON report to write.")
    ] = Path("outputs/bench.json"),
    simulate_: Annotated[
        bool, typer.Option("--simulate/--no-simulate", help="Also time a full simulate "
                           "of the scenario in a subprocess.")
    ] = True,
    from_log: Annotated[
        Path | None,
        typer.Option("--from-log", help="Replay this log (written by auvctl simulate) "
                     "instead of a run of SCENARIO.", show_default=False),
    ] = None,
) -> None:
    """Benchmark the control step by replaying a run through fresh controllers."""
    if scenario is not None and from_log is not None:
        raise typer.BadParameter("give a SCENARIO or --from-log LOG.h5, not both",
                                 param_hint="SCENARIO")
    solver_list = split_list(solvers) if solvers is not None else None
    if solver_list is not None and not solver_list:
        raise typer.BadParameter("no solver given", param_hint="--solvers")
    forms = None
    if formulation is not None:
        forms = ["sparse", "condensed"] if formulation == BenchFormulation.both else [
            formulation.value]
    interfaces = None
    if interface is not None:
        interfaces = ["cvxpy", "direct"] if interface == BenchInterface.both else [
            interface.value]
    if output.is_dir():
        fail(f"{output}: is a folder; give a file name for the JSON report")
    with user_errors():
        from auvctl.bench import run_bench, write_report

        try:
            output.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            fail(f"{output.parent}: cannot create the output folder ({exc.strerror or exc})")
        if not os.access(output.parent, os.W_OK):
            fail(f"{output.parent}: the output folder is not writable")
        try:
            with warnings.catch_warnings(record=True) as caught, _BenchProgress() as progress:
                warnings.simplefilter("always")
                report = run_bench(scenario, overrides=list(set_ or []), from_log=from_log,
                                   solvers=solver_list, formulations=forms,
                                   interfaces=interfaces, steps=steps,
                                   repeat=repeat, simulate=simulate_, progress=progress)
        except KeyboardInterrupt:
            fail("bench interrupted; no report written", EXIT_INTERRUPTED)
        _report_warnings(caught)
        path = write_report(report, output)
    _print_bench(report, path)
    sim = report["simulate"]
    if sim is not None and (sim["exit_code"] != 0 or sim.get("rows") is None):
        fail(f"the simulate subprocess failed (exit code {sim['exit_code']}): "
             f"{sim.get('error') or ''}".strip(), EXIT_FAILED)


#: BLAS thread pools the command line sizes to one thread (unless the user set them)
BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OMP_NUM_THREADS")


def one_blas_thread() -> None:
    """One BLAS thread per process, unless the environment says otherwise.

    The controllers' matrices are small (48 x 48 at most): a BLAS product of that size gains
    nothing from threads, while the threads' spinning competes with the simulation for the
    cores, and with each other (numpy and scipy each bundle an OpenBLAS with its own pool)
    and with the workers of a sweep. Measured on Case 1 ``--fast``: 5 % less wall time on
    2 cores, and without the occasional millisecond stalls. It must run before numpy is
    imported, as BLAS reads it once at load; sweep workers inherit it.
    """
    for var in BLAS_THREAD_VARS:
        os.environ.setdefault(var, "1")


def exit_code_of(code: object) -> int:
    """The process exit code ``sys.exit(code)`` gives: 0 for None, the int, else 1 (the
    value is printed to stderr)."""
    if code is None:
        return 0
    if isinstance(code, int):
        return code
    print(code, file=sys.stderr)
    return 1


def teardown_needed() -> str:
    """Why the interpreter's normal exit is still needed after a command ("" when it is
    not): another thread or a child process left running, whose joins and terminations
    run at exit; a tracer, profiler or coverage, which writes its data then; or rclpy."""
    import threading

    if threading.active_count() > 1:
        return "a thread is running"
    mp = sys.modules.get("multiprocessing")
    if mp is not None and mp.active_children():
        return "a child process is running"
    if sys.gettrace() is not None or sys.getprofile() is not None or "coverage" in sys.modules:
        return "a tracer or profiler is active"
    if "rclpy" in sys.modules:
        return "ROS 2 was loaded (its middleware cleans up in the C++ exit handlers)"
    return ""


def exit_now(code: object) -> None:
    """End the process with ``code`` once the command is done, without the interpreter's
    teardown when nothing needs it (`teardown_needed`).

    The teardown frees every object of some 950 modules; with numba's compiler loaded (the
    fast path, the compiled plant) it took 0.3-0.4 s of a 2.6-s ``simulate --fast`` of
    Case 1, after the log was written. Like mypy's ``hard_exit``: the output streams and
    logging are flushed first, the exit code is the same, and the files the commands write
    are closed (and renamed into place) before they return.
    """
    status = exit_code_of(code)
    if teardown_needed():
        sys.exit(status)
    import logging

    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(status)


def main() -> None:
    """Entry point of the ``auvctl`` script and ``python -m auvctl``."""
    one_blas_thread()
    try:
        app()
    except KeyboardInterrupt:
        # Ctrl-C outside a run (e.g. while importing): no traceback
        err.print("[yellow]interrupted[/]")
        exit_now(EXIT_INTERRUPTED)
    except SystemExit as done:  # every command ends here (Typer's standalone mode)
        exit_now(done.code)


from auvctl.ros.cli import ros_app  # noqa: E402  (it uses the helpers above)

app.add_typer(ros_app, name="ros")
