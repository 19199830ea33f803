"""The ``auvctl`` command line: simulate, validate, plot, sweep, montecarlo, bench, export
and ros.

One module per command (`auvctl.cli.simulate`, ...); what they share is in
`auvctl.cli.common` (and `auvctl.cli.studies` for sweep and montecarlo). This module
assembles the Typer app and holds `main`, the entry point of the ``auvctl`` script and of
``python -m auvctl``. The commands import the library inside their bodies, so that the
command line starts fast and ``--help`` needs neither numpy nor the solvers.

Exit codes: 0 success; 1 a run stopped early (diverged) or a sweep or montecarlo run
failed; 2 a user error (bad scenario, missing or bad file, bad option), reported as one
message without a traceback; 130 interrupted by Ctrl-C (the partial log is kept).
"""

from __future__ import annotations

from typing import Annotated

import typer

from auvctl import __version__
from auvctl.cli import bench, export, montecarlo, plot, simulate, sweep, validate
from auvctl.cli.common import (
    EXIT_INTERRUPTED,
    err,
    exit_now,
    one_blas_thread,
    out,
    paragraphs,
    split_list,
)
from auvctl.cli.ros import ros_app

__all__ = ["app", "main", "one_blas_thread", "split_list"]

app = typer.Typer(
    name="auvctl",
    help=paragraphs(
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


# in the order of ``auvctl --help``; each module gives its command's help and examples
app.command(help=simulate.HELP, epilog=simulate.EPILOG)(simulate.simulate)
app.command(help=validate.HELP, epilog=validate.EPILOG)(validate.validate)
app.command(help=plot.HELP, epilog=plot.EPILOG)(plot.plot)
app.command(help=sweep.HELP, epilog=sweep.EPILOG)(sweep.sweep)
app.command(help=montecarlo.HELP, epilog=montecarlo.EPILOG)(montecarlo.montecarlo)
app.command(help=bench.HELP, epilog=bench.EPILOG)(bench.bench)
app.command(help=export.HELP, epilog=export.EPILOG)(export.export)
app.add_typer(ros_app, name="ros")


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
