"""The bench's report as typed objects, and its JSON file (`write_report`).

Every figure of `outputs/bench.json` is a field here, in the file's order: `to_dict`
gives the JSON layout, with NaN written as null. Times are in ms unless a name ends in
``_s``; sizes in MB (1e6 bytes).

Layout versions: 1 timed the plant against a plain numpy RK4 written for the bench
(``plain_numpy_interval_ms``, ``ratio_to_plain_numpy``, ``numpy_ratio_to_plain_numpy``);
2 times it against the numpy reference path of the plant (``ratio_to_numpy``), the rest
unchanged; 3 adds the scenario's ``vehicle`` and ``thrusters`` (their number, 0 without),
and for a vehicle with thrusters the agreement is of their forces ``F`` (N, relative to
each thruster's larger bound), the controller's input; 4 adds the scenario's
``obstacles`` (their number) and ``max_in_reach`` (0 without obstacles) and the replay's
``in_reach`` (how many obstacles are in reach of the horizon per replayed row; null
without obstacles).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from auvctl.bench.variants import Skipped

#: version of the JSON report's layout
REPORT_VERSION = 4
#: relative |tau| (or |F|) agreement asked of a faster solver option (docs/speed.md)
AGREEMENT_TOLERANCE = 1e-3
REPLAY_NOTE = ("step 0 (compile) is reported as first_step_ms and left out of the "
               "statistics; times in ms; figures are medians over the repeats")


def _json_ready(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_ready(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return None if not math.isfinite(float(obj)) else float(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


class Figures:
    """Base of the report's dataclasses: `to_dict` is the JSON layout."""

    def to_dict(self) -> dict[str, Any]:
        """The fields as nested dicts and lists of plain numbers (NaN as None)."""
        return _json_ready(dataclasses.asdict(self))  # type: ignore[call-overload]


# ---------------------------------------------------------------------------------------
# statistics


@dataclass
class TimeStats(Figures):
    """Median, p90, p99 and max of a time, ms (None: nothing measured)."""

    median: float | None = None
    p90: float | None = None
    p99: float | None = None
    max: float | None = None


@dataclass
class CountStats(Figures):
    """Median and p99 of a count (solver iterations; None: none known)."""

    median: float | None = None
    p99: float | None = None


@dataclass
class QpStats(Figures):
    """One QP over a set of steps.

    ``time_ms`` (wall time of its solve calls, over the steps it was solved),
    ``iterations``, ``solver_time_ms`` (the solver's own time), ``solved_fraction`` of
    the steps, ``calls``, ``fallbacks`` and the count of each ``status``.
    """

    time_ms: TimeStats
    iterations: CountStats
    solver_time_ms: TimeStats
    solved_fraction: float | None
    calls: int
    fallbacks: int
    status: dict[str, int]


@dataclass
class StepStats(Figures):
    """The steps of a phase (or all of them).

    ``step_ms`` and ``update_ms`` (the step minus its solve calls), per QP `QpStats`,
    ``governor_skipped_fraction`` (None without a governor), ``fallbacks`` (steps with
    any fallback) and ``degraded`` steps.
    """

    steps: int
    step_ms: TimeStats
    update_ms: TimeStats
    qp: dict[str, QpStats]
    governor_skipped_fraction: float | None
    fallbacks: int
    degraded: int


@dataclass
class RunStats(Figures):
    """One replay: build and first-step times, overall and per-phase `StepStats`."""

    build_ms: float
    first_step_ms: float
    first_solve_ms: dict[str, float]
    overall: StepStats
    phases: dict[str, StepStats]


@dataclass
class Agreement(Figures):
    """Largest ``|tau(k) - tau_ref(k)|`` over the replay (for a vehicle with thrusters
    ``|F(k) - F_ref(k)|``): ``max_abs`` (N or N m), ``max_rel`` (relative to each
    component's ``tau_max``, or each thruster's larger bound), the ``step`` and ``phase``
    of ``max_rel`` and whether it is within `AGREEMENT_TOLERANCE` (None: a non-finite
    difference)."""

    max_abs: float | None
    max_rel: float | None
    step: int | None
    phase: str | None
    within_tolerance: bool


@dataclass
class RepeatFigures(Figures):
    """Overall step time of one repeat, ms."""

    median_ms: float | None
    p99_ms: float | None


@dataclass
class VariantResult(Figures):
    """A variant's figures: `RunStats` (medians over the repeats), the agreement with
    the reference and with the log, each repeat's step time, and the ratio of its median
    step time to the fastest variant's."""

    solver: str
    formulation: str
    interface: str
    label: str
    reference: bool
    build_ms: float
    first_step_ms: float
    first_solve_ms: dict[str, float]
    overall: StepStats
    phases: dict[str, StepStats]
    agreement: Agreement
    log_agreement: Agreement
    repeats: list[RepeatFigures]
    ratio_to_fastest: float | None = None


# ---------------------------------------------------------------------------------------
# the plant, a whole run, the subprocess, the machine


@dataclass
class PlantTiming(Figures):
    """One control interval of the plant (`auvctl.bench.plant.plant_timing`).

    ``compiled`` (the plant runs use is the numba kernel), ``substeps``, ``intervals``
    timed (``plant``: every interval of the replay; ``numpy``: those of the paired
    timing), ``interval_ms`` and ``numpy_interval_ms`` (the numpy reference path),
    ``ratio_to_numpy`` (the plant's median over the numpy path's, paired) and
    ``max_abs_difference`` of the states the two give.
    """

    compiled: bool
    substeps: int
    intervals: dict[str, int]
    interval_ms: TimeStats
    numpy_interval_ms: TimeStats
    ratio_to_numpy: float
    max_abs_difference: float | None


@dataclass
class EstimatorStep(Figures):
    """The estimator's update per step, ms."""

    median: float
    p99: float


@dataclass
class RunShares(Figures):
    """One whole run in this process, split into its parts (`auvctl.bench.whole.run_shares`).

    ``seconds`` and ``shares`` (of ``total_s``) per part; ``plant_interval_ms`` is the
    mean over the run.
    """

    rows: int
    solver: dict[str, Any]
    total_s: float
    seconds: dict[str, float]
    shares: dict[str, float]
    plant_interval_ms: float
    estimator_step_ms: EstimatorStep | None


@dataclass
class LogFigures(Figures):
    """What the ``simulate`` child's log says: rows, simulated time, real-time factor,
    size, the controller's summed and per-step (median, p90, p99, max) time."""

    rows: int
    complete: bool
    simulated_s: float
    real_time_factor: float | None
    log_mb: float
    controller_s: float
    step_ms: TimeStats


@dataclass
class SimulateRun(Figures):
    """A full ``auvctl simulate`` in a subprocess (`auvctl.bench.whole.simulate_subprocess`).

    ``command`` is None when the child could not be started (the JSON then holds
    ``exit_code`` and ``error`` only); ``log`` is None when it wrote no log that could be
    read. ``error`` is the end of the child's stderr when it failed.
    """

    exit_code: int | None
    error: str | None
    command: str | None = None
    wall_s: float | None = None
    peak_rss_mb: float | None = None
    log: LogFigures | None = None

    @property
    def failed(self) -> bool:
        """Whether the run failed: a non-zero (or unknown) exit code, or no readable log."""
        return self.exit_code != 0 or self.log is None

    def to_dict(self) -> dict[str, Any]:
        """The run as the report's JSON holds it (NaN as None).

        Returns
        -------
        dict
            ``exit_code`` and ``error`` only when the child could not be started; else
            also ``command``, ``wall_s`` (s) and ``peak_rss_mb`` (MB), and the log's
            figures (`LogFigures`) at the same level when it wrote a readable one.
        """
        if self.command is None:
            return _json_ready({"exit_code": self.exit_code, "error": self.error})
        out = {"command": self.command, "exit_code": self.exit_code, "wall_s": self.wall_s,
               "peak_rss_mb": self.peak_rss_mb, "error": self.error}
        if self.log is not None:
            out |= self.log.to_dict()
        return _json_ready(out)


@dataclass
class MachineInfo(Figures):
    """Platform, CPU, cores, load (before and after), versions and date."""

    platform: str
    cpu: str
    cores: int | None
    cores_usable: int | None
    load_average: list[float] | None
    python: str
    auvctl: str
    auvctl_git: str | None
    versions: dict[str, str | None]
    date: str
    load_average_after: list[float] | None = None


# ---------------------------------------------------------------------------------------
# the report


@dataclass
class ScenarioInfo(Figures):
    """The benchmarked scenario: name, source, overrides, ``Ts`` (s), steps, controller
    type, the ``[solver]`` settings, the vehicle's name and its number of thrusters (0:
    driven by ``tau``), the number of obstacles and ``avoidance.max_in_reach`` (0 without
    obstacles)."""

    name: str
    source: str
    overrides: list[str]
    Ts: float
    steps: int
    controller: str
    solver: dict[str, Any]
    vehicle: str = ""
    thrusters: int = 0
    obstacles: int = 0
    max_in_reach: int = 0


@dataclass
class InReach(Figures):
    """How many obstacles are in reach of the horizon per replayed row (from the logged
    state, `auvctl.controller.obstacle_rows.ObstacleRows.in_reach`): median, least and
    most, and the rows with 0, 1, 2, ... in reach."""

    median: float
    min: int
    max: int
    rows: list[int]

    @classmethod
    def of(cls, counts: np.ndarray) -> InReach:
        counts = np.asarray(counts, dtype=np.int64)
        return cls(median=float(np.median(counts)), min=int(counts.min()),
                   max=int(counts.max()), rows=np.bincount(counts).tolist())


@dataclass
class ReplayInfo(Figures):
    """The replayed log, whether it was reused, its rows, timed steps and rows per phase,
    and with obstacles how many are in reach per row (`InReach`)."""

    log: str
    reused: bool
    from_log: bool
    rows: int
    timed_steps: int
    phases: dict[str, int]
    note: str = REPLAY_NOTE
    in_reach: InReach | None = None


@dataclass
class BenchReport(Figures):
    """The whole report (`auvctl.bench.run_bench`); `write_report` writes it as JSON.

    ``simulate``, ``plant`` and ``shares`` are None when not measured.
    """

    scenario: ScenarioInfo
    replay: ReplayInfo
    repeat: int
    variants: list[VariantResult]
    skipped: list[Skipped]
    machine: MachineInfo
    simulate: SimulateRun | None = None
    plant: PlantTiming | None = None
    shares: RunShares | None = None
    agreement_tolerance: float = AGREEMENT_TOLERANCE
    report_version: int = REPORT_VERSION

    def to_dict(self) -> dict[str, Any]:
        """The report as nested dicts and lists of plain numbers (NaN as None), in the
        order of the JSON file (`write_report`).

        Returns
        -------
        dict
            ``report_version`` first, then the scenario, the replay, the variants, the
            skipped solvers, the parts not measured as None, and the machine.
        """
        def part(obj: Figures | None) -> Any:
            return None if obj is None else obj.to_dict()

        return {
            "report_version": self.report_version,
            "scenario": self.scenario.to_dict(),
            "replay": self.replay.to_dict(),
            "repeat": self.repeat,
            "agreement_tolerance": self.agreement_tolerance,
            "variants": [v.to_dict() for v in self.variants],
            "skipped": [_json_ready(dataclasses.asdict(s)) for s in self.skipped],
            "simulate": part(self.simulate),
            "plant": part(self.plant),
            "shares": part(self.shares),
            "machine": self.machine.to_dict(),
        }


def write_report(report: BenchReport, path: str | Path) -> Path:
    """Write the report as JSON (NaN written as null); the folder is created."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report.to_dict(), indent=2, allow_nan=False) + "\n")
    return path
