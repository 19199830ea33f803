"""What the study commands (``sweep``, ``montecarlo``) share: their parallelism options, the
progress bar over runs, Ctrl-C, the files written, the list of failed runs and the format
of a table cell."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

from auvctl.cli.common import EXIT_FAILED, EXIT_INTERRUPTED, err, fail, out

if TYPE_CHECKING:  # the study engine loads with the command, not with the CLI
    from auvctl.study import RunRow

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


def fmt(v: Any) -> str:
    """A table cell: empty for a missing value, ``—`` for NaN, a float to 3 significant
    digits, anything else as text."""
    if v is None or v == "":
        return ""
    if isinstance(v, float):
        return "—" if math.isnan(v) else f"{v:.3g}"
    return str(v)


def with_study_progress(name: str, where: Path, run: Callable[[Any], Any]) -> Any:
    """``run(on_run)`` under the study's progress bar; Ctrl-C ends the command (exit 130)
    saying where the finished runs are kept and that the same command resumes it."""
    progress, on_run = study_progress(name)
    try:
        with progress:
            return run(on_run)
    except KeyboardInterrupt:
        fail(f"{name} interrupted; finished runs are kept in {where}/runs, and the same "
             "command resumes it", EXIT_INTERRUPTED)


def print_study_files(res: Any, previous: str) -> None:
    """How many runs were reused from a ``previous`` one (a sweep, a study), and where the
    summary and the plot of the study ``res`` were written."""
    if res.skipped:
        out.print(f"{res.skipped} run(s) reused from a previous {previous}")
    out.print(f"summary written to [bold]{escape(str(res.csv_path))}[/]", soft_wrap=True)
    if res.plot_path is not None:
        out.print(f"plot written to [bold]{escape(str(res.plot_path))}[/]", soft_wrap=True)


def fail_on_failed_runs(res: Any) -> None:
    """Each failed run of a study with its reason, then exit 1 (nothing when none failed)."""
    if res.failed:
        for stem, reason in res.failed:
            err.print(f"[red]failed:[/] {escape(stem)}: {escape(reason)}")
        fail(f"{len(res.failed)} of {len(res.rows)} runs failed", EXIT_FAILED)


def study_progress(name: str) -> tuple[Progress, Any]:
    """A progress bar on stderr for a study of runs, and the callback that drives it
    (one line per run when stderr is not a terminal)."""
    progress = Progress(
        TextColumn(f"[bold]{name}"), BarColumn(),
        TextColumn("{task.completed}/{task.total} runs"),
        TimeRemainingColumn(), TextColumn("{task.fields[last]}"),
        console=err, disable=not err.is_terminal,
    )

    def on_run(done: int, total: int, row: RunRow) -> None:
        if progress.disable:
            err.print(f"  {done}/{total} {escape(row.stem)}: {row.status}")
            return
        if not progress.tasks:
            progress.add_task(name, total=total, last="")
        progress.update(progress.tasks[0].id, completed=done,
                        last=escape(f"{row.stem}: {row.status}"))

    return progress, on_run


