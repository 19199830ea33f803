"""Helpers the command-line tests share (importable because pytest puts ``tests/`` on the
path)."""

from __future__ import annotations

import subprocess
import sys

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


def fresh_python(code: str, env: dict[str, str] | None = None) -> str:
    """Run ``code`` in a fresh interpreter (this process has long loaded what a test may
    ask about), check that it exited 0 (its stderr otherwise) and return its stdout."""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env=env, timeout=300)
    assert r.returncode == 0, r.stderr
    return r.stdout
