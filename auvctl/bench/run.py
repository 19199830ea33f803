"""The whole bench: replay every variant, compare them, time the plant and whole runs."""

from __future__ import annotations

import subprocess
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from auvctl.bench.cases import PILLAR_CASES, pillar_case
from auvctl.bench.machine import load_average, machine_info
from auvctl.bench.plant import plant_timing
from auvctl.bench.replay import Progress, ReplayData, ReplayRun, load_replay, replay_variant
from auvctl.bench.report import (
    BenchReport,
    InReach,
    RepeatFigures,
    ReplayInfo,
    ScenarioInfo,
    SimulateRun,
    VariantResult,
)
from auvctl.bench.stats import PHASES, agreement, median_over_repeats, run_statistics
from auvctl.bench.variants import Variant, bench_variants, resolve_solvers, runnable_variants
from auvctl.bench.whole import run_shares, simulate_subprocess
from auvctl.errors import InputError, Problem
from auvctl.log import load_scenario_or_log
from auvctl.scenario import LoadedScenario

DEFAULT_SCENARIO = "case1_spiral"


def load_bench_scenario(scenario: str | None, overrides: Sequence[str] = (),
                        from_log: str | Path | None = None) -> LoadedScenario:
    """The scenario to bench: by name or path (default `DEFAULT_SCENARIO`), one of the
    bench's cases among obstacles (`auvctl.bench.cases.PILLAR_CASES`, when no file of that
    name exists), or the one stored in ``from_log``."""
    if from_log is None and scenario in PILLAR_CASES and not Path(scenario).exists():
        return pillar_case(scenario, list(overrides))
    return load_scenario_or_log(scenario or DEFAULT_SCENARIO, overrides, from_log)


def _retitled(progress: Progress | None, title: str) -> Progress | None:
    if progress is None:
        return None
    return lambda _title, done, total: progress(title, done, total)


def _replay_all(replay: ReplayData, variants: list[Variant], repeat: int,
                progress: Progress | None) -> dict[Variant, list[ReplayRun]]:
    """``repeat`` replays of each variant, interleaved over the variants so that a busy
    spell of the machine hits all alike."""
    runs: dict[Variant, list[ReplayRun]] = {v: [] for v in variants}
    for r in range(repeat):
        for v in variants:
            tag = v.label + (f" ({r + 1}/{repeat})" if repeat > 1 else "")
            runs[v].append(replay_variant(replay, v, _retitled(progress, tag)))
    return runs


def input_scale(loaded: LoadedScenario) -> np.ndarray:
    """What the agreement of the controller's inputs is relative to: ``limits.tau_max``
    (N, N m), or for a vehicle with thrusters each thruster's larger bound
    ``max(|f_min|, |f_max|)`` (N), their forces being the input then."""
    from auvctl.vehicle import load_vehicle

    s = loaded.scenario
    thr = load_vehicle(s.vehicle).thrusters
    if thr is None:
        return np.asarray(s.limits.tau_max, dtype=float)
    return np.maximum(np.abs(thr.f_min), np.abs(thr.f_max))


def _variant_results(runs: dict[Variant, list[ReplayRun]], replay: ReplayData,
                     scale: np.ndarray) -> list[VariantResult]:
    """Each variant's figures (medians over its repeats), its agreement with the first
    variant (the reference) and with the log (the inputs ``tau``, or a vehicle's thruster
    forces, relative to ``scale``: `input_scale`), and its ratio to the fastest."""
    ref_u = next(iter(runs.values()))[0].u
    results = []
    for v, repeats in runs.items():
        per_repeat = [run_statistics(run, replay.phases) for run in repeats]
        stats = median_over_repeats(per_repeat)
        first = repeats[0]
        results.append(VariantResult(
            solver=v.solver, formulation=v.formulation, interface=v.interface,
            label=v.label, reference=v.is_reference,
            build_ms=stats.build_ms, first_step_ms=stats.first_step_ms,
            first_solve_ms=stats.first_solve_ms, overall=stats.overall, phases=stats.phases,
            agreement=agreement(first.u, ref_u, scale, replay.phases),
            log_agreement=agreement(first.u, replay.u, scale, replay.phases),
            repeats=[RepeatFigures(p.overall.step_ms.median, p.overall.step_ms.p99)
                     for p in per_repeat],
        ))
    medians = [r.overall.step_ms.median for r in results
               if r.overall.step_ms.median is not None]
    fastest = min(medians) if medians else None
    for r in results:
        m = r.overall.step_ms.median
        r.ratio_to_fastest = m / fastest if m is not None and fastest else None
    return results


def _scenario_info(loaded: LoadedScenario) -> ScenarioInfo:
    from auvctl.vehicle import load_vehicle

    s = loaded.scenario
    vehicle = load_vehicle(s.vehicle)
    return ScenarioInfo(name=s.name, source=loaded.source, overrides=list(loaded.overrides),
                        Ts=s.simulation.Ts, steps=s.simulation.steps,
                        controller=s.controller.type,
                        solver=s.solver.model_dump(mode="json"), vehicle=vehicle.name,
                        thrusters=0 if vehicle.thrusters is None else vehicle.thrusters.n,
                        obstacles=len(s.obstacles),
                        max_in_reach=s.avoidance.max_in_reach if s.obstacles else 0)


def in_reach_counts(replay: ReplayData) -> np.ndarray | None:
    """How many obstacles are in reach of the horizon at each replayed row, from its
    logged state (`ObstacleRows.in_reach`); None without obstacles."""
    from auvctl.controller.factory import obstacle_rows
    from auvctl.vehicle import load_vehicle

    s = replay.loaded.scenario
    if not s.obstacles:
        return None
    rows = obstacle_rows(s, load_vehicle(s.vehicle))
    Ts = s.simulation.Ts
    return np.array([rows.in_reach(k * Ts, replay.x[k, :3]) for k in range(replay.n)])


def _replay_info(replay: ReplayData, from_log: bool) -> ReplayInfo:
    counts = in_reach_counts(replay)
    return ReplayInfo(log=replay.source, reused=replay.reused, from_log=from_log,
                      rows=replay.n, timed_steps=replay.n - 1,
                      phases={p: replay.phases.count(p) for p in PHASES
                              if p in replay.phases},
                      in_reach=None if counts is None else InReach.of(counts))


def _time_whole_runs(report: BenchReport, loaded: LoadedScenario, rows: int,
                     progress: Progress | None) -> None:
    """A whole run in this process, in parts, then a full simulate in a subprocess."""
    name = loaded.scenario.name
    if progress is not None:
        progress(f"{name}: a whole run in parts", 0, 1)
    report.shares = run_shares(loaded, rows)
    if progress is not None:
        progress(f"simulate {name} (subprocess)", 0, 1)
    try:
        report.simulate = simulate_subprocess(loaded)
    except (OSError, subprocess.SubprocessError) as exc:
        report.simulate = SimulateRun(exit_code=None, error=f"cannot run simulate: {exc}")
    if progress is not None:
        progress(f"simulate {name} (subprocess)", 1, 1)


def run_bench(
    scenario: str | None = None,
    *,
    overrides: Sequence[str] = (),
    from_log: str | Path | None = None,
    solvers: Sequence[str] | None = None,
    formulations: Sequence[str] | None = None,
    interfaces: Sequence[str] | None = None,
    steps: int | None = None,
    repeat: int = 1,
    simulate: bool = True,
    cache_dir: str | Path = "outputs",
    progress: Progress | None = None,
) -> BenchReport:
    """Replay, compare and (optionally) simulate; returns the report.

    Parameters
    ----------
    scenario : str, optional
        Scenario file or shipped name (default ``case1_spiral``); ignored with ``from_log``.
    overrides : sequence of str
        ``KEY=VALUE`` scenario overrides.
    from_log : path, optional
        Replay this log (written by ``auvctl simulate``) instead of a run made here.
    solvers : sequence of str, optional
        CVXPY solver names; default the scenario's solver.
    formulations : sequence of str, optional
        ``sparse`` and/or ``condensed``; default the scenario's formulation.
    interfaces : sequence of str, optional
        ``cvxpy`` and/or ``direct`` (DAQP on the condensed QPs only; other combinations
        are left out); default the scenario's interface.
    steps : int, optional
        Replay only the first ``steps`` rows (at least 2).
    repeat : int
        Replays of each variant; figures are medians over the repeats.
    simulate : bool
        Also run a full ``auvctl simulate`` in a subprocess.
    cache_dir : path
        Folder of the cached replay log.
    progress : callable, optional
        ``progress(description, done, total)``.

    Returns
    -------
    BenchReport
        See the package docstring; `write_report` writes it as JSON.

    Raises
    ------
    InputError
        Bad scenario, override, log, solver name or formulation.
    """
    if steps is not None and steps < 2:
        raise InputError("--steps", [Problem(str(steps), "at least 2 steps are needed")])
    if repeat < 1:
        raise InputError("--repeat", [Problem(str(repeat), "at least 1")])
    loaded = load_bench_scenario(scenario, overrides, from_log)
    s = loaded.scenario
    usable, skipped = resolve_solvers(solvers or [s.solver.name])
    variants, unrunnable = runnable_variants(loaded, bench_variants(
        usable, formulations or [s.solver.formulation], interfaces or [s.solver.interface]))
    skipped += unrunnable
    if not variants:
        raise InputError(loaded.origin, [Problem(sk.solver, sk.reason) for sk in unrunnable])
    machine = machine_info()
    replay = load_replay(loaded, from_log, steps, cache_dir, progress)
    runs = _replay_all(replay, variants, repeat, progress)
    report = BenchReport(
        scenario=_scenario_info(loaded),
        replay=_replay_info(replay, from_log is not None),
        repeat=repeat,
        variants=_variant_results(runs, replay, input_scale(loaded)),
        skipped=skipped,
        machine=machine,
    )
    if progress is not None:
        progress("plant", 0, 1)
    report.plant = plant_timing(replay)
    if simulate:
        _time_whole_runs(report, loaded, replay.n, progress)
    report.machine.load_average_after = load_average()
    return report
