"""Helpers the command-line tests share (importable because pytest puts ``tests/`` on the
path)."""

from __future__ import annotations

from typer.testing import CliRunner

import auvctl.cli as cli

runner = CliRunner()


def invoke(*args: object):
    """Run ``auvctl ARGS...`` in-process and return typer's result."""
    return runner.invoke(cli.app, [str(a) for a in args])


def no_traceback(result) -> None:
    """The command ended by itself (an exit code), not by an exception."""
    assert "Traceback" not in result.output
    assert result.exception is None or isinstance(result.exception, SystemExit)
