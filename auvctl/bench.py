"""Benchmark of the control step: replay one run's states through fresh controllers.

The bench takes the state sequence of a closed-loop run (a log written by ``auvctl
simulate``, or one run of the scenario made here and cached under
``outputs/bench-replay-<scenario>.h5``) and feeds it, step by step, to a freshly built
controller: ``x(k)``, ``x(k-1)`` and ``tau(k-1)`` all come from the log, never from the
controller under test, so every solver and formulation sees exactly the same sequence of
problems. Each ``controller.step`` is timed with `time.perf_counter`.

Reported, per phase of the reference (``trajectory``, ``transition``, ``hold``) and overall:
median, p90, p99 and max of the step time and of its parts (the LPV model and parameter
update, i.e. the step minus its QP solve calls; the governor (20); the MPC (22)), solver
iterations, how often the governor was skipped, fallbacks; the one-time build time of the
problems and the first step (CVXPY compiles each problem on its first solve). Several
solvers, formulations and interfaces (``solver.interface``) are compared with the Clarabel
default path (largest ``|tau(k)|`` difference). Optionally a full ``auvctl simulate`` of
the scenario runs in a subprocess for its wall time, real-time factor, peak memory and log
size.

Step 0 carries the compile time, so it is reported on its own (``first_step_ms``) and left
out of the step statistics. Times are in ms, sizes in MB (1e6 bytes).
"""

from __future__ import annotations

import datetime as _dt
import importlib.metadata
import json
import math
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from auvctl import __version__
from auvctl.controller.base import Controller, SolveRecord, SolveStatus
from auvctl.controller.factory import build_controller
from auvctl.controller.solve import qp_solvers
from auvctl.errors import InputError, Problem
from auvctl.kinematics import Array
from auvctl.scenario import LoadedScenario, Scenario, load_scenario

#: version of the JSON report's layout
REPORT_VERSION = 1
#: the path every other option is compared with (issue 5: "the Clarabel default path")
REFERENCE_SOLVER, REFERENCE_FORMULATION = "CLARABEL", "sparse"
FORMULATIONS = ("sparse", "condensed")
INTERFACES = ("cvxpy", "direct")
#: (solver, formulation) pairs that have a direct interface
DIRECT = {("DAQP", "condensed")}
#: relative |tau| agreement asked of a faster solver option (issue 5)
AGREEMENT_TOLERANCE = 1e-3
DEFAULT_SCENARIO = "case1_spiral"
PHASES = ("trajectory", "transition", "hold")

#: progress(description, done, total): a new description starts a new task
Progress = Callable[[str, int, int], None]


# ---------------------------------------------------------------------------------------
# solvers and variants


@dataclass(frozen=True)
class Variant:
    """One configuration under test: a solver, a formulation of the two QPs and the
    interface to the solver (``solver.interface``: through CVXPY, or ``direct``)."""

    solver: str
    formulation: str
    interface: str = "cvxpy"

    @property
    def label(self) -> str:
        tail = "" if self.interface == "cvxpy" else f"/{self.interface}"
        return f"{self.solver}/{self.formulation}{tail}"

    @property
    def is_reference(self) -> bool:
        return (self.solver, self.formulation, self.interface) == (
            REFERENCE_SOLVER, REFERENCE_FORMULATION, "cvxpy")

    @property
    def is_valid(self) -> bool:
        """The direct interface exists for DAQP on the condensed QPs only (SPEC of
        ``solver.interface``)."""
        return self.interface == "cvxpy" or (self.solver, self.formulation) in DIRECT


def available_qp_solvers() -> list[str]:
    """Installed solvers that can solve the controller's QPs (`auvctl.controller.solve.qp_solvers`:
    CVXPY's QP solvers and its conic solvers that take a QP, such as Clarabel)."""
    return list(qp_solvers())


def _known_solvers() -> set[str]:
    import cvxpy as cp
    from cvxpy.reductions.solvers.defines import CONIC_SOLVERS, QP_SOLVERS

    return set(QP_SOLVERS) | set(CONIC_SOLVERS) | set(cp.installed_solvers())


def resolve_solvers(names: Sequence[str]) -> tuple[list[str], list[dict[str, str]]]:
    """Split requested solver names into the usable ones and the skipped ones.

    Parameters
    ----------
    names : sequence of str
        CVXPY solver names, any case; duplicates are dropped.

    Returns
    -------
    usable : list of str
        Upper-case names of installed solvers that take a QP, in the order asked.
    skipped : list of dict
        ``{"solver": name, "reason": ...}`` for known solvers that are not installed or
        do not take QPs.

    Raises
    ------
    InputError
        A name CVXPY does not know at all (most likely a typo), or no name given.
    """
    wanted = list(dict.fromkeys(n.strip().upper() for n in names if n.strip()))
    if not wanted:
        raise InputError("--solvers", [Problem("", "no solver given")])
    usable_here = available_qp_solvers()
    known = _known_solvers()
    unknown = [n for n in wanted if n not in known]
    if unknown:
        raise InputError("--solvers", [
            Problem(n, "not a CVXPY solver (installed QP solvers: "
                       f"{', '.join(usable_here)})") for n in unknown])
    import cvxpy as cp

    usable, skipped = [], []
    for n in wanted:
        if n in usable_here:
            usable.append(n)
        elif n in cp.installed_solvers():
            skipped.append({"solver": n, "reason": "installed, but does not solve QPs in CVXPY"})
        else:
            skipped.append({"solver": n, "reason": "not installed"})
    return usable, skipped


def variant_scenario(s: Scenario, v: Variant) -> Scenario:
    """``s`` with its solver, formulation and interface replaced by ``v``'s.

    The scenario's ``[solver.options]`` belong to its own solver, so they are kept only
    when ``v`` uses that solver; other settings (``skip_governor``, ``governor_margin``)
    are kept.
    """
    same = v.solver == s.solver.name.upper()
    solver = s.solver.model_copy(update={
        "preset": None,  # the variant says what to run
        "name": v.solver,
        "formulation": v.formulation,
        "interface": v.interface,
        "options": dict(s.solver.options) if same else {},
    })
    return s.model_copy(update={"solver": solver})


# ---------------------------------------------------------------------------------------
# the replayed sequence


@dataclass
class ReplayData:
    """The logged sequence fed to every controller.

    Attributes
    ----------
    loaded : LoadedScenario
        The scenario the controllers are built from.
    x : (n, 12) array
        Logged states ``x(k)``.
    tau : (n, 6) array
        Logged inputs ``tau(k)``, N and N m.
    phases : list of str
        ``reference.phase(k)`` of each row.
    source : str
        The log the sequence was read from.
    reused : bool
        True when a cached or given log was used, False when it was simulated here.
    """

    loaded: LoadedScenario
    x: Array
    tau: Array
    phases: list[str]
    source: str
    reused: bool

    @property
    def n(self) -> int:
        return len(self.x)

    def inputs(self, k: int) -> tuple[Array, Array, Array]:
        """``x(k)``, ``x(k-1)``, ``tau(k-1)`` with ``x(-1) = x(0)``, ``tau(-1) = 0``."""
        if k == 0:
            return self.x[0], self.x[0], np.zeros(6)
        return self.x[k], self.x[k - 1], self.tau[k - 1]


def replay_cache_path(loaded: LoadedScenario, cache_dir: str | Path = "outputs") -> Path:
    """``<cache_dir>/bench-replay-<scenario name>.h5``."""
    name = re.sub(r"[^A-Za-z0-9_.-]", "_", loaded.scenario.name) or "scenario"
    return Path(cache_dir) / f"bench-replay-{name}.h5"


def _cache_matches(path: Path, text: str, rows_needed: int) -> bool:
    """Whether the cached log holds this scenario with enough rows (or stopped early,
    which a rerun would repeat)."""
    try:
        with h5py.File(path, "r") as f:
            stored = f.attrs.get("scenario")
            stored = stored.decode() if isinstance(stored, bytes) else str(stored)
            rows = len(f["time"])
            complete = bool(f.attrs.get("complete", True))
    except (OSError, KeyError, ValueError, TypeError):
        return False
    return stored == text and (rows >= rows_needed or not complete)


def _simulate_rows(loaded: LoadedScenario, rows: int,
                   progress: Progress | None) -> Any:
    """Run the scenario's own controller for ``rows`` rows (the first rows of the full
    run: the duration does not change the reference, the waves or the controller)."""
    from auvctl.run import run_scenario

    s = loaded.scenario
    short = s
    if rows < s.simulation.steps + 1:
        sim = s.simulation.model_copy(update={"duration": (rows - 1) * s.simulation.Ts})
        short = s.model_copy(update={"simulation": sim})
    on_step = None
    if progress is not None:
        def on_step(k: int, n: int, t: float, step: Any, seconds: float) -> None:
            if k % 25 == 0 or k == n - 1:
                progress("simulate the replay run", k + 1, n)
    res = run_scenario(LoadedScenario(short, loaded.source, list(loaded.overrides)), on_step)
    # the cache is keyed by the full scenario's text, which also says what was run
    res.metadata["scenario"] = loaded.text
    return res


def load_replay(
    loaded: LoadedScenario,
    from_log: str | Path | None = None,
    steps: int | None = None,
    cache_dir: str | Path = "outputs",
    progress: Progress | None = None,
) -> ReplayData:
    """The sequence to replay: from ``from_log``, from the cache, or simulated now.

    Parameters
    ----------
    loaded : LoadedScenario
        Scenario of the controllers (with ``from_log``: the log's stored scenario, with any
        overrides on top).
    from_log : path, optional
        A log written by ``auvctl simulate``.
    steps : int, optional
        Keep the first ``steps`` rows only.
    cache_dir : path
        Folder of the cached replay log.
    progress : callable, optional

    Returns
    -------
    ReplayData
    """
    from auvctl.log import read_log, write_log
    from auvctl.run import build_reference

    s = loaded.scenario
    rows = s.simulation.steps + 1 if steps is None else min(steps, s.simulation.steps + 1)
    if from_log is not None:
        res = read_log(from_log)
        source, reused = str(from_log), True
    else:
        path = replay_cache_path(loaded, cache_dir)
        if path.exists() and _cache_matches(path, loaded.text, rows):
            res, reused = read_log(path), True
        else:
            res, reused = _simulate_rows(loaded, rows, progress), False
            write_log(res, path)
        source = str(path)
    n = res.n if steps is None else min(res.n, steps)
    if n < 2:
        raise InputError(source, [Problem("", f"the log has {res.n} row(s); the bench needs "
                                              "at least 2")])
    reference = build_reference(s)
    return ReplayData(
        loaded=loaded,
        x=np.ascontiguousarray(res.x_given[:n], dtype=float),  # what the controller saw
        tau=np.ascontiguousarray(res.tau[:n], dtype=float),
        phases=[reference.phase(k) for k in range(n)],
        source=source,
        reused=reused,
    )


# ---------------------------------------------------------------------------------------
# replaying one controller


class _SolveProbe:
    """Wraps a controller's solve function: counts every solve call of each QP in a step
    (the MPC may be solved twice when the governor skip is tried and fails) and keeps the
    solver's own reported time, to separate it from CVXPY's overhead."""

    def __init__(self, inner: Callable[..., SolveRecord], names: dict[int, str]):
        self.inner = inner
        self.names = names
        self.wall = dict.fromkeys(names.values(), 0.0)
        self.solver_time = dict.fromkeys(names.values(), math.nan)
        self.calls = dict.fromkeys(names.values(), 0)
        self.first_call: dict[str, float] = {}

    def reset(self) -> None:
        for name in self.wall:
            self.wall[name], self.solver_time[name], self.calls[name] = 0.0, math.nan, 0

    def __call__(self, problem: Any, variables: Any, *args: Any, **kwargs: Any) -> SolveRecord:
        # extra arguments (per-call solver options) pass through to the real solve
        rec = self.inner(problem, variables, *args, **kwargs)
        name = self.names.get(id(problem))
        if name is None:
            return rec
        self.wall[name] += rec.time
        self.calls[name] += 1
        self.first_call.setdefault(name, rec.time)
        stats = getattr(problem, "solver_stats", None)
        st = getattr(stats, "solve_time", None) if rec.status != SolveStatus.ERROR else None
        # some interfaces report 0 when the solver was not asked to time itself
        if st is not None and st > 0:
            prev = self.solver_time[name]
            self.solver_time[name] = st if math.isnan(prev) else prev + st
        return rec

    def __getattr__(self, attr: str) -> Any:
        return getattr(self.inner, attr)


@dataclass
class ReplayRun:
    """Per-step outcome of one replay.

    Attributes
    ----------
    label : str
    build_s : float
        Controller construction (building the CVXPY problems), s.
    step_s : (n,) array
        Wall time of each ``controller.step``, s.
    update_s : (n,) array
        ``step_s`` minus the wall time of every solve call in the step, s.
    tau : (n, 6) array
        The controller's ``tau(k)``.
    qp : dict
        Per QP name: ``status``, ``fallback``, ``iterations`` (from the step's record),
        ``time`` (wall time of every solve call of the QP's problem in the step, s: the
        MPC's includes a failed governor-skip trial, also recorded as ``mpc_trial``;
        the record's time for a QP the probe does not see), ``calls`` (solve calls in the step),
        ``solver_time`` (solver-reported time of those calls, s; NaN when unknown).
    degraded : (n,) bool array
    first_solve_s : dict of str to float
        Wall time of the first solve call of each QP (includes CVXPY's compile), s.
    """

    label: str
    build_s: float
    step_s: Array
    update_s: Array
    tau: Array
    qp: dict[str, dict[str, Array]]
    degraded: Array
    first_solve_s: dict[str, float] = field(default_factory=dict)


def replay_controller(controller: Controller, replay: ReplayData, label: str = "",
                      build_s: float = math.nan,
                      progress: Progress | None = None) -> ReplayRun:
    """Feed ``controller`` the logged sequence, one timed step per row.

    Parameters
    ----------
    controller : Controller
        A fresh controller (its internal state starts at step 0).
    replay : ReplayData
    label : str
        Name of the run (progress and report).
    build_s : float
        Construction time to record, s.
    progress : callable, optional

    Returns
    -------
    ReplayRun
    """
    n = replay.n
    names = tuple(controller.qp_names)
    problems = {}

    def solved_as(qp: Any) -> Any:
        """What the controller hands its solve function for ``qp`` (`solve_args`: the
        condensed QP itself for a direct solver, else the CVXPY problem)."""
        if qp is None:
            return None
        args = getattr(controller, "solve_args", None)
        return args(qp)[0] if args is not None else getattr(qp, "problem", None)

    for name in names:
        prob = solved_as(getattr(controller, name, None))
        if prob is not None:
            problems[id(prob)] = name
    recovery = solved_as(getattr(controller, "recovery", None))
    if recovery is not None and "governor" in names:  # (20)'s second stage, timed with it
        problems[id(recovery)] = "governor"
    probe = None
    if problems and callable(getattr(controller, "solve", None)):
        probe = _SolveProbe(controller.solve, problems)
        controller.solve = probe  # type: ignore[attr-defined]
    qp = {name: {"status": np.full(n, int(SolveStatus.SKIPPED), dtype=np.int8),
                 "fallback": np.zeros(n, dtype=np.int8),
                 "iterations": np.full(n, -1, dtype=np.int64),
                 "time": np.zeros(n), "calls": np.zeros(n, dtype=np.int64),
                 "solver_time": np.full(n, np.nan)} for name in names}
    step_s, update_s = np.zeros(n), np.zeros(n)
    tau = np.zeros((n, 6))
    degraded = np.zeros(n, dtype=bool)
    # copies made outside the timed region, so the controller cannot alter the log
    inputs = [tuple(np.array(a, dtype=float) for a in replay.inputs(k)) for k in range(n)]
    Ts = replay.loaded.scenario.simulation.Ts
    every = max(1, n // 200)
    for k in range(n):
        x, x_prev, tau_prev = inputs[k]
        if probe is not None:
            probe.reset()
        t0 = time.perf_counter()
        out = controller.step(k, k * Ts, x, x_prev, tau_prev)
        dt = time.perf_counter() - t0
        step_s[k] = dt
        tau[k] = out.tau
        degraded[k] = out.degraded
        solve_wall = 0.0
        for name, rec in out.solves.items():
            d = qp.get(name)
            if d is None:
                continue
            d["status"][k] = int(rec.status)
            d["fallback"][k] = int(rec.fallback)
            d["iterations"][k] = rec.iterations
            d["time"][k] = rec.time
            if probe is not None and name in probe.calls:
                # every call of this QP's problem (the MPC's includes a failed skip trial)
                d["calls"][k] = probe.calls[name]
                d["solver_time"][k] = probe.solver_time[name]
                d["time"][k] = probe.wall[name]
                solve_wall += probe.wall[name]
            elif probe is not None:  # a record of a call the probe counted under another
                d["calls"][k] = int(rec.status != SolveStatus.SKIPPED)  # name (mpc_trial)
            else:  # the probe saw nothing (a controller that solves another way)
                d["calls"][k] = int(rec.status != SolveStatus.SKIPPED)
                solve_wall += rec.time
        update_s[k] = max(dt - solve_wall, 0.0)
        if progress is not None and (k % every == 0 or k == n - 1):
            progress(label, k + 1, n)
    first = dict(probe.first_call) if probe is not None else {}
    for name, d in qp.items():
        if name not in first:
            solved = np.flatnonzero(d["status"] != int(SolveStatus.SKIPPED))
            if solved.size:
                first[name] = float(d["time"][solved[0]])
    return ReplayRun(label, build_s, step_s, update_s, tau, qp, degraded, first)


def replay_variant(replay: ReplayData, v: Variant,
                   progress: Progress | None = None) -> ReplayRun:
    """Build a fresh controller for variant ``v`` (timed) and replay it."""
    from auvctl.run import build_run

    s = variant_scenario(replay.loaded.scenario, v)
    parts = build_run(replay.loaded)
    t0 = time.perf_counter()
    controller = build_controller(s, parts.vehicle, parts.reference)
    build_s = time.perf_counter() - t0
    return replay_controller(controller, replay, v.label, build_s, progress)


# ---------------------------------------------------------------------------------------
# statistics


def _ms_stats(seconds: Array) -> dict[str, float | None]:
    a = np.asarray(seconds, dtype=float)
    a = a[np.isfinite(a)] * 1e3
    if a.size == 0:
        return {"median": None, "p90": None, "p99": None, "max": None}
    med, p90, p99 = np.percentile(a, [50, 90, 99])
    return {"median": float(med), "p90": float(p90), "p99": float(p99), "max": float(a.max())}


def _count_stats(values: Array) -> dict[str, float | None]:
    a = np.asarray(values, dtype=float)
    a = a[a >= 0]
    if a.size == 0:
        return {"median": None, "p99": None}
    med, p99 = np.percentile(a, [50, 99])
    return {"median": float(med), "p99": float(p99)}


def step_statistics(run: ReplayRun, mask: Array) -> dict[str, Any]:
    """Statistics of the steps selected by ``mask``.

    Returns
    -------
    dict
        ``steps``; ``step_ms`` and ``update_ms`` (median, p90, p99, max); per QP
        (``qp[name]``): ``time_ms`` over the steps it was solved, ``iterations`` (median,
        p99), ``solver_time_ms`` (solver-reported), ``solved_fraction``, ``calls``,
        ``fallbacks`` and ``status`` counts; ``governor_skipped_fraction`` (None without a
        governor); ``fallbacks`` (steps with any fallback) and ``degraded`` steps.
    """
    mask = np.asarray(mask, dtype=bool)
    steps = int(mask.sum())
    out: dict[str, Any] = {
        "steps": steps,
        "step_ms": _ms_stats(run.step_s[mask]),
        "update_ms": _ms_stats(run.update_s[mask]),
        "qp": {},
    }
    any_fallback = np.zeros(steps, dtype=bool)
    for name, d in run.qp.items():
        status = d["status"][mask]
        solved = status != int(SolveStatus.SKIPPED)
        fb = d["fallback"][mask] != 0
        any_fallback |= fb
        out["qp"][name] = {
            "time_ms": _ms_stats(d["time"][mask][solved]),
            "iterations": _count_stats(d["iterations"][mask][solved]),
            "solver_time_ms": _ms_stats(d["solver_time"][mask][solved]),
            "solved_fraction": float(solved.mean()) if steps else None,
            "calls": int(d["calls"][mask].sum()),
            "fallbacks": int(fb.sum()),
            "status": {SolveStatus(c).name.lower(): int((status == c).sum())
                       for c in np.unique(status)},
        }
    gov = run.qp.get("governor")
    out["governor_skipped_fraction"] = (
        float((gov["status"][mask] == int(SolveStatus.SKIPPED)).mean())
        if gov is not None and steps else None)
    out["fallbacks"] = int(any_fallback.sum())
    out["degraded"] = int(run.degraded[mask].sum())
    return out


def run_statistics(run: ReplayRun, phases: Sequence[str]) -> dict[str, Any]:
    """Overall and per-phase statistics of one replay (step 0, the compile step, apart)."""
    ph = np.asarray(phases)
    timed = np.arange(len(ph)) >= 1
    return {
        "build_ms": 1e3 * run.build_s,
        "first_step_ms": 1e3 * float(run.step_s[0]),
        "first_solve_ms": {k: 1e3 * v for k, v in run.first_solve_s.items()},
        "overall": step_statistics(run, timed),
        "phases": {p: step_statistics(run, timed & (ph == p)) for p in PHASES
                   if np.any(timed & (ph == p))},
    }


def agreement(tau: Array, tau_ref: Array, tau_max: Array,
              phases: Sequence[str] | None = None) -> dict[str, Any]:
    """Largest ``|tau(k) - tau_ref(k)|`` over the replay.

    Returns
    -------
    dict
        ``max_abs`` (N or N m, whichever component is largest), ``max_rel`` (relative to
        ``tau_max`` of each component), the ``step`` and ``phase`` where ``max_rel`` occurs
        and ``within_tolerance`` (``max_rel <= AGREEMENT_TOLERANCE``).
    """
    diff = np.abs(np.asarray(tau, dtype=float) - np.asarray(tau_ref, dtype=float))
    if not np.all(np.isfinite(diff)):
        return {"max_abs": None, "max_rel": None, "step": None, "phase": None,
                "within_tolerance": False}
    rel = diff / np.asarray(tau_max, dtype=float)[None, :]
    k = int(np.unravel_index(np.argmax(rel), rel.shape)[0])
    max_rel = float(rel.max())
    return {"max_abs": float(diff.max()), "max_rel": max_rel, "step": k,
            "phase": phases[k] if phases is not None else None,
            "within_tolerance": max_rel <= AGREEMENT_TOLERANCE}


def median_over_repeats(trees: Sequence[Any]) -> Any:
    """Element-wise median of equally shaped nested dicts of numbers (None skipped)."""
    first = trees[0]
    if isinstance(first, dict):
        return {k: median_over_repeats([t.get(k) for t in trees]) for k in first}
    numbers = [t for t in trees if isinstance(t, (int, float)) and not isinstance(t, bool)]
    if first is not None and not numbers:
        return first  # text, flags, lists: the same in every repeat
    vals = [float(t) for t in numbers if not math.isnan(float(t))]
    if not vals:
        return None
    m = float(np.median(vals))
    return int(m) if isinstance(first, int) and m.is_integer() else m


# ---------------------------------------------------------------------------------------
# the plant, and the share of each part in a whole run

#: intervals of a replay timed on the numpy paths (milliseconds each: a subset is enough)
NUMPY_PLANT_INTERVALS = 200
#: intervals of one writing of the plant timed in a row before the next (`plant_timing`)
PLANT_BLOCK = 20


def numpy_rk4_advance(plant: Any, x: Array, tau: Array, Ts: float, substeps: int) -> Array:
    """A plain numpy RK4 of eq. (12), written with the 6x6 matrices of Appendix A
    (``J(eta)``, ``C(nu_r)``, ``D(nu_r)``, ``g(eta)``, ``M^-1``): the yardstick of the
    plant's speed (and, in the tests, a second writing of the model).

    Same sub-steps, held input and wave forces as `auvctl.simulator.Plant.advance`
    (it advances ``plant.waves``).
    """
    from auvctl.environment import current_body
    from auvctl.kinematics import kinematics_matrix

    veh, vc = plant.vehicle, plant.current_ned

    def f(x: Array, tw: Array) -> Array:
        eta, nu = x[:6], x[6:]
        nu_r = nu - current_body(eta, vc) if vc is not None else nu
        rhs = tau + tw - veh.coriolis(nu_r) @ nu_r
        if plant.damping:
            rhs = rhs - veh.damping(nu_r) @ nu_r
        if plant.restoring:
            rhs = rhs - veh.restoring(eta)
        return np.concatenate((kinematics_matrix(eta) @ nu, veh.M_inv @ rhs))

    h = Ts / substeps
    for _ in range(substeps):
        tw = plant.waves.force()
        k1 = f(x, tw)
        k2 = f(x + 0.5 * h * k1, tw)
        k3 = f(x + 0.5 * h * k2, tw)
        k4 = f(x + h * k3, tw)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        plant.waves.advance()
    return x


def plant_timing(replay: ReplayData) -> dict[str, Any]:
    """Time one control interval of the plant on the replay's logged ``x(k)``, ``tau(k)``.

    Three writings of the same model, each with a fresh plant of the scenario: the one
    runs use (compiled, `auvctl.plant_kernel`, when numba is installed), the numpy
    reference path (``AUVCTL_PLANT=numpy``) and `numpy_rk4_advance`. The first is timed on
    every interval (its statistics); the ratios come from the three taken in turn on each
    of the first `NUMPY_PLANT_INTERVALS` intervals, in blocks of `PLANT_BLOCK` (pairing, as
    the machine drifts).

    Returns
    -------
    dict
        ``compiled`` (whether the first is the compiled kernel), ``substeps``,
        ``intervals`` (timed of each), ``interval_ms`` / ``numpy_interval_ms`` /
        ``plain_numpy_interval_ms`` (median, p90, p99, max), ``ratio_to_plain_numpy`` and
        ``numpy_ratio_to_plain_numpy`` (medians), ``max_abs_difference`` of the states the
        compiled and the numpy path give.
    """
    from auvctl.plant_kernel import interval_kernel
    from auvctl.run import build_plant
    from auvctl.vehicle import load_vehicle

    s = replay.loaded.scenario
    Ts, substeps = s.simulation.Ts, s.simulation.substeps
    vehicle = load_vehicle(s.vehicle)
    n = replay.n - 1
    few = min(n, NUMPY_PLANT_INTERVALS)
    x = replay.x
    tau = replay.tau

    def timed(advance: Callable[[Array, Array], Array], rows: int) -> tuple[Array, Array]:
        sec, out = np.zeros(rows), np.zeros((rows, 12))
        for k in range(rows):
            t0 = time.perf_counter()
            out[k] = advance(x[k], tau[k])
            sec[k] = time.perf_counter() - t0
        return sec, out

    fast = build_plant(s, vehicle)
    fast.compile_after = 0
    fast.advance(x[0].copy(), tau[0].copy(), Ts, substeps)  # load / compile, untimed
    fast = build_plant(s, vehicle)
    fast.compile_after = 0
    fast_s, fast_x = timed(lambda a, b: fast.advance(a, b, Ts, substeps), n)
    # the ratios from the three writings taken in turn, in blocks of `PLANT_BLOCK`
    # intervals (fresh plants, each its own waves): the machine's speed drifts, so one
    # pass after another would time it; a block keeps each writing's data in cache
    pair = build_plant(s, vehicle)
    pair.compile_after = 0
    ref = build_plant(s, vehicle)
    ref.compiled = False
    plain = build_plant(s, vehicle)
    writings = (lambda a, b: pair.advance(a, b, Ts, substeps),
                lambda a, b: ref.advance(a, b, Ts, substeps),
                lambda a, b: numpy_rk4_advance(plain, a, b, Ts, substeps))
    turn_s, ref_x = np.zeros((3, few)), np.zeros((few, 12))
    for start in range(0, few, PLANT_BLOCK):
        for i, advance in enumerate(writings):
            for k in range(start, min(start + PLANT_BLOCK, few)):
                t0 = time.perf_counter()
                out = advance(x[k], tau[k])
                turn_s[i, k] = time.perf_counter() - t0
                if i == 1:
                    ref_x[k] = out
    pair_s, ref_s, plain_s = turn_s
    med = lambda a: float(np.median(a)) if a.size else math.nan  # noqa: E731
    return {
        "compiled": interval_kernel() is not None,
        "substeps": substeps,
        "intervals": {"plant": n, "numpy": few, "plain_numpy": few},
        "interval_ms": _ms_stats(fast_s),
        "numpy_interval_ms": _ms_stats(ref_s),
        "plain_numpy_interval_ms": _ms_stats(plain_s),
        "ratio_to_plain_numpy": med(pair_s) / med(plain_s),
        "numpy_ratio_to_plain_numpy": med(ref_s) / med(plain_s),
        "max_abs_difference": float(np.abs(fast_x[:few] - ref_x).max()) if few else None,
    }


def run_shares(loaded: LoadedScenario, rows: int) -> dict[str, Any]:
    """One closed-loop run of ``rows`` rows in this process, split into its parts.

    Measured, as sums over the run: building the parts (vehicle, reference, plant,
    controller), the controller's steps (split into its QP solves, as the controller
    reports them, and the rest: LPV model, data, bookkeeping), the plant's intervals
    and writing the log; ``other`` is the measured total minus those (the simulator's
    own loop, recording the rows).

    Returns
    -------
    dict
        ``total_s``; ``seconds`` and ``shares`` (fractions of ``total_s``) of ``build``,
        ``controller_update``, ``controller_<qp>`` for each QP (the MPC's with its refused
        governor-skip trials, ``mpc_trial``), ``estimator`` (its updates, when the
        scenario has one), ``plant``, ``log`` and ``other``; ``plant_interval_ms`` (mean
        over the run); ``estimator_step_ms`` (median and p99 of the estimator's update,
        None without an estimator).
    """
    from auvctl.log import write_log
    from auvctl.run import build_run, run_scenario

    s = loaded.scenario
    if rows < s.simulation.steps + 1:
        sim = s.simulation.model_copy(update={"duration": (rows - 1) * s.simulation.Ts})
        loaded = LoadedScenario(s.model_copy(update={"simulation": sim}), loaded.source,
                                list(loaded.overrides))
    with tempfile.TemporaryDirectory(prefix="auvctl-bench-") as tmp:
        t0 = time.perf_counter()
        run = build_run(loaded)
        t_build = time.perf_counter() - t0
        res = run_scenario(loaded, run=run)
        t1 = time.perf_counter()
        write_log(res, Path(tmp) / "run.h5")
        t_log = time.perf_counter() - t1
        total = time.perf_counter() - t0
    controller = float(np.sum(res.step_time))
    qp_s: dict[str, float] = {}
    for qp, d in res.solver.items():
        part = "mpc" if qp == "mpc_trial" else qp  # the refused skip trial solved (22)
        qp_s[part] = qp_s.get(part, 0.0) + float(np.sum(d["time"]))
    seconds = {"build": t_build, "controller_update": controller - sum(qp_s.values()),
               **{f"controller_{qp}": v for qp, v in qp_s.items()},
               "plant": run.plant.advance_seconds, "log": t_log}
    est = res.estimator_time
    if est is not None:
        seconds["estimator"] = float(np.sum(est))
    seconds["other"] = total - sum(seconds.values())
    intervals = max(run.plant.advance_calls, 1)
    return {
        "rows": res.n,
        "solver": s.solver.model_dump(mode="json"),
        "total_s": total,
        "seconds": seconds,
        "shares": {k: v / total for k, v in seconds.items()},
        "plant_interval_ms": 1e3 * run.plant.advance_seconds / intervals,
        "estimator_step_ms": None if est is None else {
            "median": 1e3 * float(np.median(est)), "p99": 1e3 * float(np.percentile(est, 99))},
    }


# ---------------------------------------------------------------------------------------
# full simulate in a subprocess


def simulate_subprocess(loaded: LoadedScenario) -> dict[str, Any]:
    """Run ``auvctl simulate`` of the scenario in a child process and measure it.

    The resolved scenario text is written to a temporary file so the child runs exactly
    the benchmarked scenario (overrides included). Peak memory is the child's own
    ``ru_maxrss`` from `os.wait4` (the same figure ``getrusage(RUSAGE_CHILDREN)`` gives
    after it exits, but not mixed with other children of this process).

    Returns
    -------
    dict
        ``command``, ``exit_code``, ``wall_s``, ``simulated_s``, ``real_time_factor``,
        ``rows``, ``complete``, ``peak_rss_mb``, ``log_mb``, ``controller_s`` (sum of the
        logged step times), ``step_ms`` (median, p90, p99, max of the closed loop) and
        ``error`` (the end of the child's stderr when it failed, else None).
    """
    with tempfile.TemporaryDirectory(prefix="auvctl-bench-") as tmp:
        d = Path(tmp)
        toml = d / "scenario.toml"
        toml.write_text(loaded.text)
        log = d / "run.h5"
        cmd = [sys.executable, "-m", "auvctl", "simulate", str(toml), "--quiet", "-o", str(log)]
        with open(d / "stdout", "wb") as so, open(d / "stderr", "wb") as se:
            t0 = time.perf_counter()
            proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=so, stderr=se)
            try:
                _, status, usage = os.wait4(proc.pid, 0)
            except BaseException:
                proc.kill()
                os.wait4(proc.pid, 0)
                proc.returncode = -9
                raise
            wall = time.perf_counter() - t0
        code = os.waitstatus_to_exitcode(status)
        proc.returncode = code  # reaped by wait4; Popen must not wait again
        stderr = (d / "stderr").read_text(errors="replace")
        out: dict[str, Any] = {
            "command": f"{Path(sys.executable).name} -m auvctl simulate "
                       f"<{loaded.scenario.name}> --quiet -o <tmp>.h5",
            "exit_code": code,
            "wall_s": wall,
            # ru_maxrss is in KiB on Linux
            "peak_rss_mb": usage.ru_maxrss * 1024 / 1e6,
            "error": None,
        }
        if not log.exists():
            out["error"] = stderr.strip()[-2000:] or f"exit code {code}, no log written"
            return out
        try:
            out.update(_log_figures(log, loaded.scenario.simulation.Ts, wall))
        except (OSError, KeyError, ValueError) as exc:
            # the replay figures must not be lost to a log this version cannot read
            out["error"] = f"cannot read the child's log: {exc}"
            return out
        if code != 0:
            out["error"] = stderr.strip()[-2000:]
    return out


def _log_figures(log: Path, Ts: float, wall: float) -> dict[str, Any]:
    """Rows, simulated time, real-time factor, size and closed-loop step times of a log,
    read with h5py alone (the child may run a newer auvctl than this process)."""
    with h5py.File(log, "r") as f:
        rows = len(f["time"])
        step_time = np.asarray(f["solver/step_time"][()], dtype=float)
        complete = bool(f.attrs.get("complete", False))
    simulated = (rows - 1) * Ts
    return {
        "rows": rows,
        "complete": complete,
        "simulated_s": simulated,
        "real_time_factor": simulated / wall if wall > 0 else None,
        "log_mb": log.stat().st_size / 1e6,
        "controller_s": float(np.sum(step_time)),
        "step_ms": _ms_stats(step_time[1:]),
    }


# ---------------------------------------------------------------------------------------
# machine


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
    repo = Path(__file__).resolve().parent.parent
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


def machine_info() -> dict[str, Any]:
    """Platform, CPU, cores, load, versions and date of the measurement."""
    try:
        affinity = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        affinity = None
    return {
        "platform": platform.platform(),
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "cores_usable": affinity,
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "python": platform.python_version(),
        "auvctl": __version__,
        "auvctl_git": _git_commit(),
        "versions": {p: _version_of(p) for p in
                     ("cvxpy", "clarabel", "numpy", "scipy", "osqp", "piqp", "daqp",
                      "highspy")},
        "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
    }


# ---------------------------------------------------------------------------------------
# the whole bench


def load_bench_scenario(scenario: str | None, overrides: Sequence[str] = (),
                        from_log: str | Path | None = None) -> LoadedScenario:
    """The scenario to bench: by name or path, or the one stored in ``from_log``."""
    if from_log is not None:
        from auvctl.log import scenario_from_log

        return scenario_from_log(from_log, overrides)
    return load_scenario(scenario or DEFAULT_SCENARIO, overrides)


def bench_variants(solvers: Sequence[str], formulations: Sequence[str],
                   interfaces: Sequence[str] = ("cvxpy",)) -> list[Variant]:
    """The reference (Clarabel, sparse, through CVXPY) first, then every requested
    combination that exists (a direct interface only for DAQP on the condensed QPs).

    Raises
    ------
    InputError
        An unknown formulation or interface, or a direct interface asked for none of the
        requested solvers and formulations.
    """
    for f in formulations:
        if f not in FORMULATIONS:
            raise InputError("--formulation", [Problem(f, "expected sparse, condensed or both")])
    for i in interfaces:
        if i not in INTERFACES:
            raise InputError("--interface", [Problem(i, "expected cvxpy, direct or both")])
    out = [Variant(REFERENCE_SOLVER, REFERENCE_FORMULATION)]
    asked = [Variant(s, f, i) for f in formulations for s in solvers for i in interfaces]
    valid = [v for v in asked if v.is_valid]
    if "direct" in interfaces and not any(v.interface == "direct" for v in valid):
        raise InputError("--interface", [Problem("direct", "the direct interface exists for "
                                                 "--solvers daqp --formulation condensed only")])
    for v in valid:
        if v not in out:
            out.append(v)
    return out


def _retitled(progress: Progress | None, title: str) -> Progress | None:
    if progress is None:
        return None
    return lambda _title, done, total: progress(title, done, total)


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
) -> dict[str, Any]:
    """Replay, compare and (optionally) simulate; returns the report (JSON-ready).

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
    dict
        See the module docstring; `write_report` writes it as JSON.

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
    variants = bench_variants(usable, formulations or [s.solver.formulation],
                              interfaces or [s.solver.interface])
    machine_before = machine_info()
    replay = load_replay(loaded, from_log, steps, cache_dir, progress)

    runs: dict[Variant, list[ReplayRun]] = {v: [] for v in variants}
    # repeats interleaved over the variants, so a busy spell of the machine hits all alike
    for r in range(repeat):
        for v in variants:
            tag = v.label + (f" ({r + 1}/{repeat})" if repeat > 1 else "")
            runs[v].append(replay_variant(replay, v, _retitled(progress, tag)))

    tau_max = np.asarray(s.limits.tau_max, dtype=float)
    ref_tau = runs[variants[0]][0].tau
    results = []
    for v in variants:
        per_repeat = [run_statistics(run, replay.phases) for run in runs[v]]
        stats = median_over_repeats(per_repeat)
        first = runs[v][0]
        results.append({
            "solver": v.solver,
            "formulation": v.formulation,
            "interface": v.interface,
            "label": v.label,
            "reference": v.is_reference,
            **stats,
            "agreement": agreement(first.tau, ref_tau, tau_max, replay.phases),
            "log_agreement": agreement(first.tau, replay.tau, tau_max, replay.phases),
            "repeats": [{"median_ms": p["overall"]["step_ms"]["median"],
                         "p99_ms": p["overall"]["step_ms"]["p99"]} for p in per_repeat],
        })
    medians = [r["overall"]["step_ms"]["median"] for r in results
               if r["overall"]["step_ms"]["median"] is not None]
    fastest = min(medians) if medians else None
    for r in results:
        m = r["overall"]["step_ms"]["median"]
        r["ratio_to_fastest"] = m / fastest if m is not None and fastest else None

    phase_counts = {p: replay.phases.count(p) for p in PHASES if p in replay.phases}
    report: dict[str, Any] = {
        "report_version": REPORT_VERSION,
        "scenario": {
            "name": s.name,
            "source": loaded.source,
            "overrides": list(loaded.overrides),
            "Ts": s.simulation.Ts,
            "steps": s.simulation.steps,
            "controller": s.controller.type,
            "solver": s.solver.model_dump(mode="json"),
        },
        "replay": {
            "log": replay.source,
            "reused": replay.reused,
            "from_log": from_log is not None,
            "rows": replay.n,
            "timed_steps": replay.n - 1,
            "phases": phase_counts,
            "note": "step 0 (compile) is reported as first_step_ms and left out of the "
                    "statistics; times in ms; figures are medians over the repeats",
        },
        "repeat": repeat,
        "agreement_tolerance": AGREEMENT_TOLERANCE,
        "variants": results,
        "skipped": skipped,
        "simulate": None,
        "plant": None,
        "shares": None,
        "machine": machine_before,
    }
    if progress is not None:
        progress("plant", 0, 1)
    report["plant"] = plant_timing(replay)
    if simulate:
        if progress is not None:
            progress(f"{s.name}: a whole run in parts", 0, 1)
        report["shares"] = run_shares(loaded, replay.n)
        if progress is not None:
            progress(f"simulate {s.name} (subprocess)", 0, 1)
        try:
            report["simulate"] = simulate_subprocess(loaded)
        except (OSError, subprocess.SubprocessError) as exc:
            report["simulate"] = {"exit_code": None, "error": f"cannot run simulate: {exc}"}
        if progress is not None:
            progress(f"simulate {s.name} (subprocess)", 1, 1)
    report["machine"]["load_average_after"] = (list(os.getloadavg())
                                               if hasattr(os, "getloadavg") else None)
    return report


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


def write_report(report: dict[str, Any], path: str | Path) -> Path:
    """Write the report as JSON (NaN written as null); the folder is created."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_json_ready(report), indent=2, allow_nan=False) + "\n")
    return path
