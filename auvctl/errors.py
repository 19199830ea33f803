"""Errors a user can act on: each names the file and the key that is wrong."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class Problem:
    """One thing wrong with an input file.

    Parameters
    ----------
    key : str
        Dotted key path inside the file (``controller.R``), or ``""`` for the whole file.
    message : str
        What is wrong, in words a user can act on.
    """

    key: str
    message: str

    def __str__(self) -> str:
        return f"{self.key}: {self.message}" if self.key else self.message


class AuvctlError(Exception):
    """Base class of the errors that reach the user as a message, not a traceback."""


class InputError(AuvctlError):
    """An input file (scenario, vehicle, log) is missing or invalid.

    Parameters
    ----------
    source : str
        The file (or ``"--set"`` for command-line overrides) the problems belong to.
    problems : sequence of Problem
        Every problem found, so a user can fix them all at once.
    """

    def __init__(self, source: str, problems: Sequence[Problem]):
        self.source = str(source)
        self.problems = list(problems)
        super().__init__(self.__str__())

    def __str__(self) -> str:
        if len(self.problems) == 1:
            return f"{self.source}: {self.problems[0]}"
        lines = [f"{self.source}: {len(self.problems)} problems"]
        lines += [f"  - {p}" for p in self.problems]
        return "\n".join(lines)
