"""What the commands of ``auvctl`` share: the consoles, the exit codes, user errors and
warnings, the output path and its writability, the progress of a run, its summary table,
and the process exit (loading a scenario or a log's is `auvctl.log.load_scenario_or_log`).

Exit codes: 0 success; 1 a run stopped early (diverged) or a sweep or montecarlo run
failed; 2 a user error (bad scenario, missing or bad file, bad option), reported as one
message without a traceback; 130 interrupted by Ctrl-C (the partial log is kept).

Nothing here imports numpy or the solvers at load time: the command line must start fast,
and `one_blas_thread` must run before numpy loads.
"""

from __future__ import annotations

import contextlib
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

from auvctl.errors import AuvctlError

#: exit codes other than 0, success (also in the module docstring and docs/usage.md)
EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 1, 2, 130


def paragraphs(*texts: str) -> str:
    """Help text of several paragraphs (rich help keeps single newlines, so each paragraph
    is one string)."""
    return "\n\n".join(texts)


out = Console(highlight=False)
# messages are never wrapped: a path or key split over two lines cannot be copied
err = Console(stderr=True, highlight=False, soft_wrap=True)


class WireFrames(StrEnum):
    """The frame conventions of the ROS messages (`auvctl.ros.frames.FRAMES`)."""

    ned = "ned"
    enu = "enu"


FastOption = Annotated[
    bool,
    typer.Option("--fast", help="The fastest solver option that meets the acceptance "
                 "figures (same as --set solver.preset=fast: DAQP on the condensed QPs, "
                 "directly)."),
]


def with_fast(overrides: list[str] | None, fast: bool) -> list[str]:
    """The ``--set`` overrides, with ``solver.preset=fast`` first when ``--fast`` is given
    (first: an explicit ``--set solver.preset=...`` decides)."""
    return (["solver.preset=fast"] if fast else []) + list(overrides or [])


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


def warn_scenario(loaded: Any) -> None:
    """Each warning of a `LoadedScenario`, prefixed with its source."""
    for w in loaded.warnings:
        warn(f"{loaded.source}: {w}")


def wide_console(width: int) -> Console:
    """The console for a wide table: ``out`` on a terminal; piped, one of ``width``
    columns (rich assumes 80 without a terminal, and piped output need not fit them)."""
    return out if out.is_terminal else Console(file=out.file, width=width, highlight=False)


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


SetOption = Annotated[
    list[str] | None,
    typer.Option("--set", "-s", metavar="KEY=VALUE",
                 help="Override a scenario key (dotted key, TOML value), repeatable: "
                      "--set controller.R=0.5 --set disturbance.waves.enabled=false"),
]


class Reporter:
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

    def __enter__(self) -> Reporter:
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


def print_summary(result: Any, log: Path) -> None:
    """The run's summary table (`auvctl.metrics.summary_rows`), its events (thruster
    faults) and where its log is."""
    from auvctl.metrics import summarize, summary_rows

    table = Table(title=f"{result.metadata.get('scenario_name', '')}: summary",
                  title_justify="left")
    table.add_column("metric")
    table.add_column("value", justify="right")
    table.add_column("unit")
    for label, value, unit in summary_rows(summarize(result)):
        table.add_row(escape(label), value, unit)
    out.print(table)
    for e in result.events:  # thruster faults, when they struck
        out.print(f"{escape(e.kind.replace('_', ' '))} at t = {e.time:g} s: {escape(e.text)}",
                  soft_wrap=True)
    out.print(f"log written to [bold]{escape(str(log))}[/]", soft_wrap=True)


def check_writable(path: Path, what: str = "the log") -> None:
    """Fail now, not after a long run, when the file ``path`` (``what``: the log, a
    report) cannot be written: its folder is made if missing, and must be writable."""
    folder = path.parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        fail(f"{folder}: cannot create the output folder ({exc.strerror or exc})")
    if not os.access(folder, os.W_OK):
        fail(f"{folder}: the output folder is not writable")
    if path.is_dir():
        fail(f"{path}: is a folder; give a file name for {what}")


def output_path(output: Path | None, name: str, from_log: Path | None) -> Path:
    """The log of ``simulate``: ``--output`` (a folder: ``<folder>/<name>.h5``), else
    ``outputs/<name>.h5``, never the log given to ``--from``."""
    if output is not None and output.is_dir():
        return output / f"{name}.h5"
    if output is not None:
        return output
    path = Path("outputs") / f"{name}.h5"
    if from_log is not None and path.resolve() == from_log.resolve():
        path = path.with_name(f"{name}-rerun.h5")  # never overwrite the log being re-run
    return path


LATEST = "run.h5"


def link_latest(path: Path) -> None:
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


def warn_solver_faults(result: Any) -> None:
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


def report_warnings(caught: list[warnings.WarningMessage]) -> None:
    """Each caught warning once, on stderr, with how many times it came."""
    # a solver warning may come every step: say each once, with its count
    counts = Counter(f"{w.category.__name__}: {w.message}" for w in caught)
    for msg, n in counts.items():
        warn(msg + (f" ({n} times)" if n > 1 else ""))


@contextlib.contextmanager
def run_progress(name: str, steps: int, Ts: float,
                 quiet: bool) -> Iterator[tuple[Reporter, list[warnings.WarningMessage]]]:
    """Around a run: its progress (`Reporter`) and the warnings it raises, caught to be
    reported once each by `end_run`; Ctrl-C before the loop has started ends the command
    (exit 130, no log: the loop itself stops at a step and returns a partial run).

    Parameters
    ----------
    name : str
        The scenario's name, on the progress bar.
    steps : int
        Control steps of the run.
    Ts : float
        Sample time, s.
    quiet : bool
        No progress.
    """
    try:
        with warnings.catch_warnings(record=True) as caught, \
                Reporter(name, steps, Ts, quiet) as report:
            warnings.simplefilter("always")
            yield report, caught
    except KeyboardInterrupt:
        fail("interrupted before the first step; no log written", EXIT_INTERRUPTED)


def end_run(result: Any, path: Path, caught: list[warnings.WarningMessage], *, quiet: bool,
            substeps: int, after_write: Callable[[Path], None] | None = None) -> None:
    """End a run of ``auvctl simulate`` or ``auvctl ros sim``: the same warnings, log,
    summary and exit code for both.

    Reports the caught warnings, writes the log (Ctrl-C while writing leaves no half
    file: exit 130), calls ``after_write(path)``, then ends the command with exit 130 for
    a run interrupted at a step (its partial log kept); prints the summary unless
    ``quiet``; warns of solver fallbacks and a degraded run (also when quiet); exits 1 for
    a run that stopped early (diverged), and returns for a complete run (exit 0).

    Parameters
    ----------
    result : SimulationResult
        The run, complete or not.
    path : Path
        The log to write (`check_writable` was asked before the run).
    caught : list of warnings.WarningMessage
        The warnings the run raised (`run_progress`).
    quiet : bool
        No summary table and no note on the RK4 sub-steps.
    substeps : int
        ``simulation.substeps`` of the scenario, to say when the plant needed more.
    after_write : callable, optional
        Called with the path once the log is written (the newest-log link, the lock-step's
        figures).
    """
    from auvctl.log import write_log

    report_warnings(caught)
    with user_errors():
        try:
            write_log(result, path)
        except KeyboardInterrupt:
            fail(f"interrupted while writing the log; {path} was not written "
                 "(an existing file of that name is unchanged)", EXIT_INTERRUPTED)
        if after_write is not None:
            after_write(path)
    if result.stop_reason.startswith("interrupted"):
        err.print(f"[yellow]{escape(result.stop_reason)}: partial log "
                  f"({result.n} rows, complete = false) written to {escape(str(path))}[/]")
        raise typer.Exit(EXIT_INTERRUPTED)
    if not quiet:
        _note_substeps(result, substeps)
        print_summary(result, path)
    warn_solver_faults(result)
    if not result.complete:
        fail(f"the run stopped early: {result.stop_reason}; partial log ({result.n} rows, "
             f"complete = false) written to {path}", EXIT_FAILED)


def _note_substeps(result: Any, configured: int) -> None:
    used = result.metadata.get("substeps", configured)
    if used != configured:
        err.print(f"the plant was integrated with {used} RK4 sub-steps per interval "
                  f"(simulation.substeps = {configured} is a lower bound; "
                  "its stiffness needs more)")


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
