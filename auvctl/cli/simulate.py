"""``auvctl simulate``: one run of a scenario, its summary and its HDF5 log."""

from __future__ import annotations

from contextlib import nullcontext
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.markup import escape

from auvctl.cli.common import (
    EXIT_INTERRUPTED,
    FastOption,
    SetOption,
    WireFrames,
    check_writable,
    end_run,
    err,
    fail,
    link_latest,
    output_path,
    paragraphs,
    run_progress,
    user_errors,
    warn_scenario,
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
    "auvctl simulate --from outputs/case2_test2.h5   (re-run a log's stored scenario)\n\n"
    "auvctl simulate case1_obstacles --live   (watch it in Foxglove: ws://127.0.0.1:8765)"
)
LIVE = "Live view (Foxglove)"


#: the shipped scenarios, named in the help (listed here, not asked of `auvctl.scenario`,
#: which loads numpy: ``--help`` stays fast; a test checks the list is complete)
SHIPPED = ("case1_spiral", "case1_baseline", "case1_preview", "case1_sensors", "case2_test1",
           "case2_test2", "case1_obstacles", "case2_moving", "bluerov2_station",
           "bluerov2_spiral", "bluerov2_thruster_fault")

ScenarioArg = Annotated[
    str | None,
    typer.Argument(metavar="SCENARIO",
                   help="Scenario TOML file, or the name of a shipped scenario "
                        f"({', '.join(SHIPPED)}).",
                   show_default=False),
]
OutputOption = Annotated[
    Path | None,
    typer.Option("--output", "-o", help="Log file to write (a folder: "
                 "<folder>/<scenario name>.h5). Default: outputs/<scenario name>.h5, "
                 "with outputs/run.h5 pointing at the newest.",
                 show_default=False),
]
SeedOption = Annotated[
    int | None,
    typer.Option("--seed", help="Seed of the wave disturbance (same as "
                 "--set simulation.seed=N).", show_default=False),
]
FromOption = Annotated[
    Path | None,
    typer.Option("--from", help="Re-run the scenario stored in this log (further "
                 "--set apply on top).", show_default=False),
]
QuietOption = Annotated[
    bool, typer.Option("--quiet", "-q", help="No progress bar and no summary table.")
]


class LivePace(StrEnum):
    real = "real"
    fast = "fast"


LiveOption = Annotated[
    bool, typer.Option("--live", help="Stream the run to Foxglove while it goes: a "
                       "Foxglove WebSocket server on 127.0.0.1 with the channels of "
                       "auvctl export (docs/foxglove.md).", rich_help_panel=LIVE)
]
PortOption = Annotated[
    int | None,
    typer.Option("--port", min=0, max=65535, help="Port of the live view (default 8765; "
                 "0: any free port, printed).", show_default=False, rich_help_panel=LIVE),
]
PaceOption = Annotated[
    LivePace | None,
    typer.Option("--pace", help="real: one simulated second per second of wall time; "
                 "fast: as fast as the run goes.", show_default="real",
                 rich_help_panel=LIVE),
]
WaitOption = Annotated[
    bool, typer.Option("--wait", help="Hold the run after its first step until a client "
                       "subscribes.", rich_help_panel=LIVE)
]
FramesOption = Annotated[
    WireFrames | None,
    typer.Option("--frames", help="Frame convention of the live messages: ned or enu, as "
                 "auvctl export --frames.", show_default="ned", rich_help_panel=LIVE),
]


def simulate(scenario: ScenarioArg = None, set_: SetOption = None, output: OutputOption = None,
             seed: SeedOption = None, from_log: FromOption = None, quiet: QuietOption = False,
             fast: FastOption = False, live: LiveOption = False, port: PortOption = None,
             pace: PaceOption = None, wait: WaitOption = False,
             frames: FramesOption = None) -> None:
    """Simulate one scenario, print a summary and write the HDF5 log."""
    if (scenario is None) == (from_log is None):
        raise typer.BadParameter("give a SCENARIO or --from LOG.h5 (one of them)",
                                 param_hint="SCENARIO")
    if not live and (port is not None or pace is not None or wait or frames is not None):
        raise typer.BadParameter("--port, --pace, --wait and --frames go with --live",
                                 param_hint="--live")
    overrides = with_fast(set_, fast) + ([f"simulation.seed={seed}"] if seed is not None
                                         else [])
    with user_errors():
        from auvctl.run import run_scenario

        loaded = _load_checked(scenario, overrides, from_log)
        s = loaded.scenario
        path = output_path(output, s.name, from_log)
        check_writable(path)
        if not quiet:
            err.print(f"simulating [bold]{escape(s.name)}[/] ({s.controller.type} "
                      f"controller, {s.simulation.duration:g} s, {s.simulation.steps} steps)")
        view = (_live_view(loaded, port, (pace or LivePace.real).value, wait,
                           (frames or WireFrames.ned).value) if live else None)
        progress = run_progress(s.name, s.simulation.steps, s.simulation.Ts, quiet)
        with view or nullcontext(), progress as (report, caught):
            result = run_scenario(loaded, on_step=report, on_row=view)
    if view is not None and view.waiting:
        fail("interrupted while waiting for a client, before the run; no log written",
             EXIT_INTERRUPTED)
    end_run(result, path, caught, quiet=quiet, substeps=s.simulation.substeps,
            after_write=link_latest if output is None else None)


def _load_checked(scenario: str | None, overrides: list[str], from_log: Path | None) -> Any:
    """The scenario (or the log's), its solver checked before the run rather than on every
    step, and its warnings said (a gap between obstacles narrower than the vehicle too)."""
    from auvctl.cli.validate import warn_gaps
    from auvctl.controller.factory import check_solver
    from auvctl.log import load_scenario_or_log

    loaded = load_scenario_or_log(scenario, overrides, from_log)
    check_solver(loaded.scenario, loaded.origin)
    warn_scenario(loaded)
    warn_gaps(loaded)
    return loaded


def _live_view(loaded: Any, port: int | None, pace: str, wait: bool, frames: str) -> Any:
    """The live view of ``loaded``'s run, serving before the run starts (its address
    printed, also when quiet: a client needs it)."""
    from auvctl.live import DEFAULT_PORT, LiveView

    s = loaded.scenario
    view = LiveView.for_scenario(s, port=DEFAULT_PORT if port is None else port,
                                 frames=frames, pace=pace, wait=wait)
    err.print(f"live view on [bold]{view.url}[/] (Foxglove: Open connection, Foxglove "
              f"WebSocket){'; waiting for a client' if wait else ''}", soft_wrap=True)
    return view
