"""``auvctl export``: a log as an MCAP file of ROS 2 messages (docs/ros.md#export)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape

from auvctl.cli.common import WireFrames, out, paragraphs, user_errors

HELP = paragraphs(
    "Write a log as an MCAP file of ROS 2 messages, for Foxglove or ros2 bag play.",
    "The channels are those the ROS nodes publish (odometry, reference, reachable, wrench, "
    "clock, diagnostics, the predicted path; estimate, measurement, thrust, the obstacles "
    "and their inflated set when the log has them) and tf and the tracking error, "
    "stamped with the simulated time, in the frames of --frames; no ROS install is "
    "needed. The scenario and the log's attributes are the file's metadata. Foxglove "
    "layouts: docs/foxglove/.",
)
EPILOG = (
    "[bold]Examples[/]\n\n"
    "auvctl export outputs/case2_test2.h5\n\n"
    "auvctl export outputs/case1_spiral.h5 -o runs/spiral.mcap --frames enu\n\n"
    "auvctl export outputs/case1_spiral.h5 --no-path   (a smaller file: no predicted path)"
)


def export(
    log: Annotated[Path, typer.Argument(metavar="LOG", help="The log to export.",
                                        show_default=False)],
    output: Annotated[
        Path | None,
        typer.Option("--output", "-o", help="The MCAP file. Default: LOG with the suffix "
                     ".mcap.", show_default=False),
    ] = None,
    frames: Annotated[
        WireFrames,
        typer.Option("--frames", help="Frame convention of the messages: ned (world NED, "
                     "body FRD) or enu (REP-103: world ENU, body FLU), as the ROS nodes' "
                     "parameter frames."),
    ] = WireFrames.ned,
    path: Annotated[
        bool,
        typer.Option("--path/--no-path", help="Write /predicted_path (most of the file: "
                     "without it, the file is smaller than the log)."),
    ] = True,
) -> None:
    """Write a log as an MCAP file of ROS 2 messages."""
    with user_errors():
        from auvctl.export import export_mcap

        written = export_mcap(log, output, frames.value, predicted_path=path)
    out.print(f"MCAP written to [bold]{escape(str(written))}[/]", soft_wrap=True)
