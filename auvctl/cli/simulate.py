"""``auvctl simulate``: one run of a scenario, its summary and its HDF5 log."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape

from auvctl.cli.common import (
    EXIT_FAILED,
    EXIT_INTERRUPTED,
    FastOption,
    Reporter,
    SetOption,
    check_writable,
    err,
    fail,
    link_latest,
    load_scenario_or_log,
    output_path,
    paragraphs,
    print_summary,
    report_warnings,
    user_errors,
    warn,
    warn_solver_faults,
    with_fast,
)

HELP = paragraphs(
    "Simulate one scenario, print a summary and write the HDF5 log.",
    "Exit code 0 when the run completes; 1 when it stops early (diverged: the partial "
    "log is still written, with complete = false); 2 on bad input; 130 on Ctrl-C "
    "(the partial log is kept).",
)
EPILOG = (
    "[bold]Examples[/]\n\n"
    "auvctl simulate case2_test2\n\n"
    "auvctl simulate scenarios/case1_spiral.toml -o outputs/spiral.h5\n\n"
    "auvctl simulate case1_spiral --set controller.type=baseline --set controller.R=0.5\n\n"
    "auvctl simulate case2_test1 --set simulation.duration=30 --seed 3 --quiet\n\n"
    "auvctl simulate --from outputs/case2_test2.h5   (re-run a log's stored scenario)"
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

        loaded = load_scenario_or_log(scenario, overrides, from_log)
        check_solver(loaded.scenario, loaded.origin)  # before the run, not on every step
        for w in loaded.warnings:
            warn(f"{loaded.source}: {w}")
        s = loaded.scenario
        path = output_path(output, s.name, from_log)
        check_writable(path)
        if not quiet:
            err.print(f"simulating [bold]{escape(s.name)}[/] ({s.controller.type} "
                      f"controller, {s.simulation.duration:g} s, {s.simulation.steps} steps)")
        try:
            with warnings.catch_warnings(record=True) as caught, \
                    Reporter(s.name, s.simulation.steps, s.simulation.Ts, quiet) as report:
                warnings.simplefilter("always")
                result = run_scenario(loaded, on_step=report)
        except KeyboardInterrupt:
            fail("interrupted before the first step; no log written", EXIT_INTERRUPTED)
        report_warnings(caught)
        try:
            write_log(result, path)
        except KeyboardInterrupt:
            fail(f"interrupted while writing the log; {path} was not written "
                 "(an existing file of that name is unchanged)", EXIT_INTERRUPTED)
        if output is None:
            link_latest(path)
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
        print_summary(result, path)
    warn_solver_faults(result)
    if not result.complete:
        fail(f"the run stopped early: {result.stop_reason}; partial log ({result.n} rows, "
             f"complete = false) written to {path}", EXIT_FAILED)
