"""A QP's outcome as a diagnostics status, without message packages (no rclpy).

The controller node (`auvctl.ros.wire.solve_status`) and the MCAP export
(`auvctl.export.diagnostics`) both build diagnostic_msgs/DiagnosticStatus of a
`SolveRecord` from `solve_status` here, so the two carry the same name, level, message
and key/value strings.
"""

from __future__ import annotations

from dataclasses import dataclass

from auvctl.controller.base import SolveRecord

#: diagnostic_msgs/DiagnosticStatus's levels (its byte constants)
OK, WARN, ERROR, STALE = 0, 1, 2, 3
#: the diagnostics status of one QP is named ``auvctl_controller/<qp>``
DIAG_PREFIX = "auvctl_controller/"
#: every status's ``hardware_id``
HARDWARE_ID = "auvctl"


@dataclass(frozen=True)
class Status:
    """The fields of one diagnostic_msgs/DiagnosticStatus but ``hardware_id``.

    Attributes
    ----------
    name : str
    level : int
        `OK`, `WARN`, `ERROR` or `STALE`.
    message : str
    values : dict of str to str
        The key/value pairs, in order.
    """

    name: str
    level: int
    message: str
    values: dict[str, str]


def value_text(value: object) -> str:
    """A diagnostics value as text: ``repr`` of a float (it reads back bit for bit),
    ``str`` of anything else."""
    return repr(value) if isinstance(value, float) else str(value)


def solve_status(qp: str, rec: SolveRecord) -> Status:
    """QP ``qp``'s outcome ``rec``: OK when optimal (or skipped) without fallback, WARN
    otherwise; the values are the record's fields (``time`` in s, ``reason`` its message)."""
    ok = rec.status.name in ("OPTIMAL", "SKIPPED") and rec.fallback.name == "NONE"
    values = {"status": int(rec.status), "fallback": int(rec.fallback),
              "iterations": int(rec.iterations), "time": float(rec.time),
              "objective": float(rec.objective), "reason": str(rec.message)}
    return Status(DIAG_PREFIX + qp, OK if ok else WARN,
                  f"{rec.status.name.lower()}, fallback {rec.fallback.name.lower()}",
                  {k: value_text(v) for k, v in values.items()})
