"""The machine a bench ran on: platform, CPU, cores, load, versions and date."""

from __future__ import annotations

import datetime as _dt
import importlib.metadata
import os
import platform
import subprocess
from pathlib import Path

from auvctl import __version__
from auvctl.bench.report import MachineInfo

#: distributions whose versions the report gives
VERSIONS_OF = ("cvxpy", "clarabel", "numpy", "scipy", "osqp", "piqp", "daqp", "highspy")


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith(("model name", "hardware", "cpu model")):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _version_of(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def _git_commit() -> str | None:
    """The checkout's commit (``-dirty`` when ``auvctl/`` has changes), None outside git."""
    repo = Path(__file__).resolve().parents[2]
    try:
        head = subprocess.run(["git", "-C", str(repo), "rev-parse", "--short", "HEAD"],
                              capture_output=True, text=True, timeout=10)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "-C", str(repo), "diff", "--quiet", "HEAD", "--",
                                "auvctl"], capture_output=True, timeout=10).returncode != 0
    except (OSError, subprocess.SubprocessError):
        return None
    return head.stdout.strip() + ("-dirty" if dirty else "")


def load_average() -> list[float] | None:
    """The 1, 5 and 15-minute load averages (None where the system has none)."""
    return list(os.getloadavg()) if hasattr(os, "getloadavg") else None


def machine_info() -> MachineInfo:
    """Platform, CPU, cores, load, versions and date of the measurement."""
    try:
        affinity = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        affinity = None
    return MachineInfo(
        platform=platform.platform(),
        cpu=_cpu_model(),
        cores=os.cpu_count(),
        cores_usable=affinity,
        load_average=load_average(),
        python=platform.python_version(),
        auvctl=__version__,
        auvctl_git=_git_commit(),
        versions={p: _version_of(p) for p in VERSIONS_OF},
        date=_dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
    )
