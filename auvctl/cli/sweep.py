"""``auvctl sweep``: a scenario for each value of one parameter (and each seed)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich import box
from rich.markup import escape
from rich.table import Table

from auvctl.cli.common import (
    FastOption,
    SetOption,
    paragraphs,
    split_list,
    user_errors,
    warn,
    wide_console,
    with_fast,
)
from auvctl.cli.studies import (
    SchedulerOption,
    WorkersOption,
    fail_on_failed_runs,
    fmt,
    print_study_files,
    with_study_progress,
)

if TYPE_CHECKING:  # the sweep loads with the command, not with the CLI
    from auvctl.sweep import SweepResult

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


HELP = paragraphs(
    "Run a scenario for each value of one parameter (and each seed), in parallel.",
    "Each run writes its log to <output>/runs/; runs already complete there are "
    "reused, so an interrupted sweep resumes. Writes <output>/summary.csv and a plot "
    "of each metric against the parameter. Without SCENARIO it sweeps Case 1. Exit "
    "code 1 if some run failed (the others still run).",
)
EPILOG = (
    "[bold]Examples[/]\n\n"
    "auvctl sweep --param R --values 0.01,0.05,0.5 --seeds 3 --workers 2\n\n"
    "auvctl sweep case2_test2 --param N --values 10,20,30 -o outputs/sweep-N\n\n"
    "auvctl sweep --param R --scheduler tcp://127.0.0.1:8786   (a running Dask cluster)\n\n"
    "auvctl sweep case2_test1 --param d_max --set simulation.duration=60   (default grid)"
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
        from auvctl.sweep import default_outdir, run_sweep

        res = with_study_progress("sweep", outdir or default_outdir(param),
                                  lambda on_run: run_sweep(
                                      scenario=scenario, param=param, values=value_list,
                                      seeds=seeds, workers=workers, scheduler=scheduler,
                                      overrides=with_fast(set_, fast), outdir=outdir,
                                      progress=on_run))
    for w in res.warnings:
        warn(w)
    _print_sweep(res)
    fail_on_failed_runs(res)


def _print_sweep(res: SweepResult) -> None:
    table = Table(title=f"sweep of {res.param}", title_justify="left", box=box.SIMPLE_HEAD,
                  caption=SWEEP_CAPTION, caption_justify="left", padding=(0, 1))
    table.add_column(res.param.rsplit(".", 1)[-1], justify="right", min_width=6)
    table.add_column("seed", justify="right", min_width=4)
    table.add_column("status", min_width=6)
    for _, head in SWEEP_COLUMNS:
        table.add_column(head, justify="right", max_width=8)
    style = {"done": "green", "reused": "cyan", "failed": "red"}
    for row in res.rows:
        m = row.metrics
        status = row.status
        table.add_row(escape(str(row.value_text)), str(row.seed),
                      f"[{style.get(status, 'white')}]{status}[/]",
                      *(fmt(m.get(k)) for k, _ in SWEEP_COLUMNS))
    wide_console(132).print(table)
    print_study_files(res, "sweep")
