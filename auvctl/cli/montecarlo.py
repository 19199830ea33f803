"""``auvctl montecarlo``: a scenario for random draws of some of its keys."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any

import typer
from rich import box
from rich.table import Table

from auvctl.cli.common import (
    FastOption,
    SetOption,
    out,
    paragraphs,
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

HELP = paragraphs(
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
    "name. A \\[plant] gets the RK4 sub-steps its stiffness needs (simulation.substeps "
    "is a lower bound). Exit code 1 if some run failed (the others still run).",
    "--layout pillars:NMIN-NMAX draws each draw's obstacles: NMIN..NMAX vertical "
    "pillars of every depth, radius 0.5-1.5 m (radius=LO-HI), axes within 3 m "
    "(corridor=W) of the reference path's xy-track, a layout that blocks the start or "
    "the dock drawn again; they replace the scenario's \\[\\[obstacles]] and are in "
    "summary.csv's obstacles column and every log. Among obstacles the table adds the "
    "obstacle metrics, the runs in contact (min clearance <= 0) and those that ended "
    "stuck, with their reason.",
)
EPILOG = (
    "[bold]Examples[/]\n\n"
    "auvctl montecarlo case1_spiral --draws 100 --vary plant.scale.added_mass=0.7:1.3 "
    "--vary plant.scale.damping=0.7:1.3 --seeds-vary --compare controller.type=baseline\n\n"
    "auvctl montecarlo case2_test1 --draws 5 --vary sigma=0.5:2 --set simulation.duration=60"
    "\n\n"
    "auvctl montecarlo scenarios/case1_obstacles.toml --draws 100 --layout pillars:3-6 --fast"
)


def montecarlo(
    scenario: Annotated[
        str, typer.Argument(metavar="SCENARIO", help="Scenario TOML file or shipped name.")
    ] = "case1_spiral",
    draws: Annotated[int, typer.Option("--draws", "--runs", "-n", help="Number of draws (of "
                                       "physical plants: unphysical ones are redrawn).")
                     ] = 10,
    vary: Annotated[
        list[str] | None,
        typer.Option("--vary", metavar="KEY=LO:HI", help="A scalar key (dotted, or a short "
                     "name such as R or sigma) drawn uniformly in [LO, HI]; repeatable.",
                     show_default=False),
    ] = None,
    seeds_vary: Annotated[bool, typer.Option("--seeds-vary", help="Draw the wave seed "
                                             "(simulation.seed) too.")] = False,
    layout: Annotated[
        str | None,
        typer.Option("--layout", metavar="pillars:NMIN-NMAX[,radius=LO-HI][,corridor=W]",
                     help="Draw each draw's obstacles: NMIN..NMAX pillars round the "
                     "reference path (radius 0.5-1.5 m, within 3 m of its xy-track "
                     "unless given).", show_default=False),
    ] = None,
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

        res = with_study_progress("montecarlo", outdir or default_outdir(scenario),
                                  lambda on_run: run_montecarlo(
                                      scenario=scenario, vary=list(vary or []), draws=draws,
                                      seed=seed, seeds_vary=seeds_vary,
                                      compare=list(compare or []), layout=layout,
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
    _print_stuck(res)
    fail_on_failed_runs(res)


def _print_stuck(res: Any) -> None:
    """The runs that ended stuck at an obstacle, with their reason, per variant."""
    for s in res.stats:
        for stem, why in s.stuck:
            out.print(f"stuck: {stem}" + (f" ({s.variant})" if len(res.stats) > 1 else "")
                      + (f": {why}" if why else ""), soft_wrap=True, markup=False)


def _obstacle_rows(table: Table, res: Any) -> None:
    """The runs in contact and the stuck ones, when the runs are among obstacles."""
    if any(s.cleared for s in res.stats):
        table.add_row("in contact (min clearance <= 0)", "", "",
                      *(c for s in res.stats for c in (f"{s.contact}/{s.cleared}", "")))
    if any(s.stuck for s in res.stats):
        table.add_row("ended stuck", "", "",
                      *(c for s in res.stats for c in (f"{len(s.stuck)}/{s.runs}", "")))


def _print_montecarlo(res: Any) -> None:
    from auvctl.metrics import label, unit
    from auvctl.montecarlo import describe_draws

    table = Table(title=f"Monte Carlo: {res.draws} draw(s) of "
                  f"{describe_draws(res.keys, res.layout)}",
                  title_justify="left", box=box.SIMPLE_HEAD, padding=(0, 1),
                  caption="success: the run completed and docked within the bounds of "
                  "every docking error; median and worst over the completed runs"
                  + ("; the worst min clearance is the smallest"
                     if "clearance_min" in res.stats[0].median else ""),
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
    _obstacle_rows(table, res)
    for metric in res.stats[0].median:
        if all(math.isnan(s.median[metric]) for s in res.stats):
            continue
        bound = res.bounds.get(metric)
        cells = []
        for s in res.stats:
            worst = fmt(s.worst[metric])
            over = bound is not None and s.worst[metric] > bound
            cells += [fmt(s.median[metric]), f"[red]{worst}[/]" if over else worst]
        table.add_row(label(metric).strip(), unit(metric),
                      fmt(bound) if bound is not None else "", *cells)
    wide_console(160).print(table)
    print_study_files(res, "study")
