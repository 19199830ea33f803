"""``auvctl plot``: the paper's figures from one or more logs."""

from __future__ import annotations

import math
from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape

from auvctl.cli.common import (
    fail,
    out,
    paragraphs,
    split_list,
    user_errors,
    warn,
)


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


HELP = paragraphs(
    "Draw the paper's figures (Figs. 3-9) from one or more logs.",
    "Several logs overlay on the same axes (proposed against baseline, Test 1 against "
    "Test 2). Writes trajectory, errors, inputs, velocities, predicted Δν, profiles, "
    "xy-plane and wave figures; for a run with obstacles they are drawn in the trajectory "
    "and xy-plane figures, and a clearance figure is added.",
)
EPILOG = (
    "[bold]Examples[/]\n\n"
    "auvctl plot outputs/case2_test2.h5\n\n"
    "auvctl plot outputs/case1_spiral.h5 outputs/case1_baseline.h5 -o figures/case1\n\n"
    "auvctl plot outputs/case1_spiral.h5 --at 349.8,350.2 --format pdf"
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
