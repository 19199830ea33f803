"""Monte Carlo robustness studies: random draws of scenario keys, each draw run once per
variant, planned for and run by the study engine (`auvctl.study`).

`run_montecarlo` draws every ``--vary`` key uniformly in ``[lo, hi]`` (and, optionally, the
wave seed ``simulation.seed``) for each of ``draws`` draws, from a generator seeded by
``(seed, draw)`` so that a draw's values depend only on the study's seed and its index
(a study with more draws reuses the runs of a smaller one). Every draw runs once as the
scenario says and once more per ``--compare`` variant (``controller.type=baseline``), so
the variants are compared on the same plants and waves. It writes ``<outdir>/runs/*.h5``,
``<outdir>/summary.csv`` (one row per run: draw, variant, seed, the drawn values, status
and every metric) and ``<outdir>/robustness.png`` (each metric's distribution over the
draws, the variants side by side, with its acceptance bound).

A draw whose plant is no physical vehicle (``M = M_RB + M_A`` not positive definite: the
Naminow-D's ``M_RB`` alone is not, so added mass and inertia both scaled down give none) is
not a test of the controller: it is reported as ``"rejected"`` and replaced by the next
draw of the same stream (raw index ``draws``, ``draws + 1``, ...) until ``draws`` physical
draws are planned. Every physical draw keeps its raw index, values and log name, so a
study with rejections reuses the runs of one without.

The acceptance bounds are those of the paper's Case 1 (`tests/test_closed_loop.py`):
`acceptance_bounds` states them once. A run *succeeds* when it completes (no divergence,
no failure) and docks within the docking bounds.
"""

from __future__ import annotations

import math
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from auvctl.controller.factory import check_solver
from auvctl.errors import InputError, Problem
from auvctl.files import safe_name
from auvctl.layouts import LAYOUT_KEY, Corridor, PillarLayout, layout_value, parse_layout
from auvctl.scenario import LoadedScenario, Scenario, load_scenario, parse_override
from auvctl.study import (
    FAILED,
    MISSING,
    REJECTED,
    SHORT_NAMES,
    ProgressCallback,
    RunRow,
    RunTask,
    finish_plan,
    flatten_metrics,
    is_number,
    label_panel,
    metric_panels,
    nice_float,
    run_study,
    save_png,
    scenario_value,
    value_text,
    worker_source,
    write_csv,
)

if TYPE_CHECKING:
    from matplotlib.figure import Figure

#: the wave seed, drawn with ``seeds_vary``
SEED_KEY = "simulation.seed"
#: the keys of the simulated plant (`auvctl.simulation.PlantSettings`)
PLANT_KEY = "plant."
#: drawn wave seeds are uniform in ``[0, SEED_RANGE)``
SEED_RANGE = 2**31
#: replacement draws for rejected (unphysical) ones stop after this many raw draws per
#: requested draw: a range where almost no draw is physical is a mistake, not a study
MAX_RAW_PER_DRAW = 10
#: the label of the scenario's own variant when nothing is compared
BASE_VARIANT = "scenario"

#: acceptance bounds of the paper's Case 1 (tests/test_closed_loop.py), the one place
#: they are stated: mean |error| over the final 30 s, m and rad
DOCKING_BOUND_POSITION = 0.01
DOCKING_BOUND_ATTITUDE = 0.005
#: ``|u|, |v|, |w| <= VELOCITY_FACTOR * velocity_max``
VELOCITY_FACTOR = 1.1
#: fallback steps at most this fraction of the run's steps
FALLBACK_FRACTION = 0.01

#: the metrics that decide success (with `complete`)
DOCKING_METRICS = tuple(f"docking_error_{d}" for d in ("x", "y", "z", "phi", "theta", "psi"))

#: the metrics of `robustness.png` and of the table, in order; larger is worse for each
ROBUSTNESS_METRICS = (
    "rms_error", *DOCKING_METRICS,
    "violation_velocity", "violation_tau_force", "violation_tau_moment", "violation_theta",
    "fallbacks",
)
#: the metrics of a vehicle with thrusters that follow `ROBUSTNESS_METRICS` (its input's
#: bounds are the thrusters', `auvctl.metrics.thruster_metrics`)
THRUSTER_ROBUSTNESS_METRICS = ("violation_thrust", "thrust_saturated")
#: the obstacle metrics (`auvctl.metrics.obstacle_metrics`) that follow, each when some
#: run has it: the smallest signed clearance (m), the time inside the margin (s), the
#: largest slack (m), the longest stall of an encounter (s), the path's length beyond
#: the reference's (m), the time stuck (s)
OBSTACLE_METRICS = ("clearance_min", "time_in_margin", "slack_max",
                    "stall_time_encounter_max", "path_length_extra", "stuck_time")
#: the smallest signed clearance: the metric whose worst is its smallest
CLEARANCE_METRIC = "clearance_min"
#: metrics for which smaller is worse (their worst is the smallest)
SMALLER_IS_WORSE = frozenset({CLEARANCE_METRIC})
#: the summary's end status of a run among obstacles, and how a stuck one's begins
STATUS_METRIC, STUCK = "obstacle_status", "stuck"
#: where the summary says why a run is stuck
REASON_METRICS = ("stuck_reason",)


def metric_value(metrics: dict[str, Any], name: str) -> Any:
    """A metric of a run's summary by name: its key, or the one flattened key ending in
    ``.<name>`` (a metric nested in a group); None when it has neither."""
    flat = flatten_metrics(metrics)
    if name in flat:
        return flat[name]
    nested = [k for k in flat if k.endswith(f".{name}")]
    return flat[nested[0]] if len(nested) == 1 else None


def robustness_metrics(rows: Sequence[RunRow]) -> tuple[str, ...]:
    """The metrics of `robustness.png` and of the table for these runs: `ROBUSTNESS_METRICS`,
    `THRUSTER_ROBUSTNESS_METRICS` when some run has them (a vehicle with thrusters), and
    those of `OBSTACLE_METRICS` some run has (a scenario with obstacles)."""
    have = any(k in r.metrics for r in rows if r.metrics for k in THRUSTER_ROBUSTNESS_METRICS)
    obstacles = tuple(k for k in OBSTACLE_METRICS
                      if any(is_number(metric_value(r.metrics, k)) for r in rows))
    return ROBUSTNESS_METRICS + (THRUSTER_ROBUSTNESS_METRICS if have else ()) + obstacles


def acceptance_bounds(scenario: Scenario) -> dict[str, float]:
    """The upper bound of each metric that has one, for runs of ``scenario``.

    Docking: mean ``|error|`` over the final 30 s at most `DOCKING_BOUND_POSITION` (m) in
    x, y, z and `DOCKING_BOUND_ATTITUDE` (rad) in phi, theta, psi. Velocity: ``|u|, |v|,
    |w|`` at most `VELOCITY_FACTOR` times ``limits.velocity_max``; the summary keeps the
    largest excess over the three components, so the bound on ``violation_velocity`` is
    the tightest component's, ``(VELOCITY_FACTOR - 1) * min(velocity_max)`` m/s. Fallback
    steps (summed over the QPs): at most `FALLBACK_FRACTION` of the steps.

    Parameters
    ----------
    scenario : Scenario
        The resolved scenario (its limits and duration).

    Returns
    -------
    dict
        Metric name to bound, in the metric's unit.
    """
    bounds = {k: DOCKING_BOUND_POSITION for k in DOCKING_METRICS[:3]}
    bounds |= {k: DOCKING_BOUND_ATTITUDE for k in DOCKING_METRICS[3:]}
    bounds["violation_velocity"] = nice_float((VELOCITY_FACTOR - 1.0)
                                         * min(scenario.limits.velocity_max))
    steps = round(scenario.simulation.duration / scenario.simulation.Ts) + 1
    bounds["fallbacks"] = FALLBACK_FRACTION * steps
    return bounds


# ---------------------------------------------------------------------------------------
# Planning: the keys, the draws, the validated runs


@dataclass(frozen=True)
class Vary:
    """A key drawn uniformly in ``[lo, hi]`` (integers inclusive, when the key is one)."""

    key: str
    lo: float
    hi: float
    integer: bool = False


def parse_vary(item: str) -> tuple[str, float, float]:
    """Parse ``KEY=LO:HI`` (a short name of `SHORT_NAMES` or a dotted key).

    Raises
    ------
    InputError
        No ``=`` or ``:``, a bound that is not a finite number, or ``LO > HI``; the
        message names ``--vary`` and the key.
    """
    key, sep, rng = item.partition("=")
    key = key.strip()
    if not sep or not key:
        raise InputError("--vary", [Problem(item, "expected KEY=LO:HI")])
    key = SHORT_NAMES.get(key, key)
    lo_text, colon, hi_text = rng.partition(":")
    if not colon:
        raise InputError("--vary", [Problem(key, f"expected LO:HI after '=', got {rng!r}")])
    try:
        lo, hi = float(lo_text), float(hi_text)
    except ValueError:
        raise InputError("--vary", [Problem(key, f"LO and HI must be numbers, got "
                                                 f"{rng!r}")]) from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise InputError("--vary", [Problem(key, f"LO and HI must be finite, got {rng!r}")])
    if lo > hi:
        raise InputError("--vary", [Problem(key, f"LO = {lo:g} is above HI = {hi:g}")])
    return key, lo, hi


def _vary(base: LoadedScenario, key: str, lo: float, hi: float) -> Vary:
    """The `Vary` of a key, checked against the scenario: a scalar number it accepts."""
    current = scenario_value(base.scenario, key)
    if current is not MISSING and (isinstance(current, bool)
                                   or not isinstance(current, (int, float))):
        entry = f" (an entry: {key}[0])" if isinstance(current, list) else ""
        raise InputError("--vary", [Problem(key, f"is not a scalar number ({current!r}); "
                                                 f"only scalar keys can be drawn{entry}")])
    integer = isinstance(current, int) and not isinstance(current, bool)
    if integer and (lo != math.floor(lo) or hi != math.floor(hi)):
        raise InputError("--vary", [Problem(key, "is an integer key; give integer LO:HI")])
    # one run at the middle: an unknown key or a wrong type is one message, not one a draw
    mid = (lo + hi) / 2
    try:
        load_scenario(base.source, [*base.overrides,
                                    f"{key}={value_text(round(mid) if integer else mid)}"])
    except InputError as exc:
        # a plant that is not physical at the middle may still be at other draws (each such
        # draw is a rejected run, see `plan_draws`)
        if not all(p.key.startswith(PLANT_KEY) for p in exc.problems):
            raise
    return Vary(key, lo, hi, integer)


def draw_values(varies: Sequence[Vary], draws: int, seed: int,
                seeds_vary: bool = False) -> list[dict[str, Any]]:
    """The values of each draw, key to value (and `SEED_KEY` with ``seeds_vary``).

    Draw ``i`` comes from ``numpy.random.default_rng([seed, i])``: it depends on the
    study's seed and its index only. A real key is uniform in ``[lo, hi)`` rounded to 12
    significant digits (so that its TOML text is short and exact), an integer key uniform
    in ``lo .. hi``, the wave seed uniform in ``0 .. SEED_RANGE - 1``.
    """
    return [draw_value(varies, i, seed, seeds_vary) for i in range(draws)]


def draw_value(varies: Sequence[Vary], index: int, seed: int,
               seeds_vary: bool = False) -> dict[str, Any]:
    """The values of draw ``index`` alone (see `draw_values`)."""
    rng = np.random.default_rng([seed, index])
    values: dict[str, Any] = {}
    for v in varies:
        if v.integer:
            values[v.key] = int(rng.integers(int(v.lo), int(v.hi) + 1))
        else:
            values[v.key] = min(max(nice_float(float(rng.uniform(v.lo, v.hi))), v.lo), v.hi)
    if seeds_vary:
        values[SEED_KEY] = int(rng.integers(0, SEED_RANGE))
    return values


def _variant_label(base: Scenario, compare: Sequence[str],
                   own: bool = False) -> tuple[str, str]:
    """``key=value`` of each ``--compare`` override, or (``own``) of the scenario's own
    value of its key; and the values alone, for log names (``velocity``)."""
    parts, values = [], []
    for item in compare:
        keys, value = parse_override(item)
        key = ".".join(keys)
        if own:
            value = scenario_value(base, key)
            if value is MISSING:
                value = "default"
        text = value if isinstance(value, str) else value_text(value)
        parts.append(f"{key}={text}")
        values.append(text)
    return ",".join(parts), safe_name("_".join(values))


@dataclass(frozen=True)
class _Variant:
    """One variant of every draw: the overrides it adds, its label, its log name part."""

    extra: tuple[str, ...]
    label: str
    name: str


def _check_counts(vary: Sequence[Any], draws: int, seed: int, seeds_vary: bool,
                  layout: bool = False) -> None:
    """The study's sizes: at least one draw, a seed of 0 or more, something drawn."""
    if draws < 1:
        raise InputError("--draws", [Problem("", f"must be at least 1 (got {draws})")])
    if seed < 0:
        raise InputError("--seed", [Problem("", f"must be 0 or more (got {seed})")])
    if not vary and not seeds_vary and not layout:
        raise InputError("--vary", [Problem("", "give at least one KEY=LO:HI "
                                                "(or --seeds-vary, or --layout)")])


def _layout(base: LoadedScenario, layout: str | PillarLayout | None,
            varies: Sequence[Vary]) -> tuple[PillarLayout, Corridor] | None:
    """The study's layout and its corridor round the scenario's path; none without one.
    A layout replaces ``[[obstacles]]``: a drawn key inside them would be lost."""
    if layout is None:
        return None
    parsed = parse_layout(layout) if isinstance(layout, str) else layout
    for v in varies:
        if v.key == LAYOUT_KEY or v.key.startswith((f"{LAYOUT_KEY}.", f"{LAYOUT_KEY}[")):
            raise InputError("--vary", [Problem(v.key, "the --layout draws the obstacles: "
                                                       "their keys cannot be drawn too")])
    corridor = Corridor.of(base.scenario)
    # the scenario with draw 0's pillars: what obstacles need (the condensed QPs, the
    # proposed controller) is one message here, not one a draw
    load_scenario(base.source, [*base.overrides, f"{LAYOUT_KEY}="
                                f"{value_text(layout_value(parsed, corridor, 0, 0))}"])
    return parsed, corridor


def describe_draws(keys: Sequence[str], layout: str = "") -> str:
    """The drawn keys as titles say them, the layout (``obstacles``) by its spec."""
    return ", ".join(f"obstacles ({layout})" if k == LAYOUT_KEY and layout else k
                     for k in keys)


def _varies(base: LoadedScenario, vary: Sequence[str | tuple[str, float, float]],
            seeds_vary: bool) -> list[Vary]:
    """The checked `Vary` of every ``--vary`` item; a key may be drawn once only."""
    parsed = [parse_vary(v) if isinstance(v, str) else v for v in vary]
    keys = [k for k, _, _ in parsed]
    for k in dict.fromkeys(keys):
        if keys.count(k) > 1 or (seeds_vary and k == SEED_KEY):
            raise InputError("--vary", [Problem(k, "is drawn twice (--seeds-vary draws "
                                                   f"{SEED_KEY})")])
    return [_vary(base, k, lo, hi) for k, lo, hi in parsed]


def _variants(scenario: str, base: LoadedScenario, compare: Sequence[str],
              overrides: Sequence[str]) -> list[_Variant]:
    """The scenario's own variant, and the ``--compare`` one when given, both checked:
    a bad solver, or a bad ``--compare``, is one message, not one a draw."""
    for item in compare:
        try:
            parse_override(item)
        except InputError as exc:
            raise InputError("--compare", exc.problems) from None
    for extra in ([[]] + ([list(compare)] if compare else [])):
        loaded = load_scenario(scenario, [*overrides, *extra])
        check_solver(loaded.scenario, loaded.origin)
    if not compare:
        return [_Variant((), BASE_VARIANT, "")]
    own = _Variant((), *_variant_label(base.scenario, compare, own=True))
    other = _Variant(tuple(compare), *_variant_label(base.scenario, compare))
    if own.name == other.name:  # --compare sets what the scenario has
        raise InputError("--compare", [Problem(compare[0], "gives the scenario's own "
                                                           "values; nothing to compare")])
    return [own, other]


def _load_variant(scenario: str, overrides: Sequence[str], variant: _Variant,
                  drawn: Sequence[str], index: int) -> LoadedScenario | str | list[Problem]:
    """A variant of raw draw ``index`` loaded and checked; or why its plant is not
    physical (a result of the draw: it is rejected and replaced); or the problems of a
    drawn value the scenario rejects (a user error)."""
    try:
        loaded = load_scenario(scenario, [*overrides, *variant.extra, *drawn])
        check_solver(loaded.scenario, loaded.origin)
    except InputError as exc:
        if all(p.key.startswith(PLANT_KEY) for p in exc.problems):
            # a combination of scales that is no physical vehicle (M = M_RB + M_A not
            # positive definite: the Naminow-D's M_RB alone is not)
            return "not a physical plant: " + "; ".join(str(p) for p in exc.problems)
        return [Problem(p.key, f"{p.message} (draw {index}: {', '.join(drawn)})")
                for p in exc.problems]
    return loaded


@dataclass
class _PlanBuilder:
    """What `plan_draws` builds draw after draw: the tasks, and what went wrong."""

    scenario: str
    source: str
    overrides: tuple[str, ...]
    base_seed: int
    runs_dir: Path
    planned: list[tuple[RunTask, LoadedScenario | None]] = field(default_factory=list)
    problems: list[Problem] = field(default_factory=list)
    first_rejected: str = ""

    def add(self, index: int, values: dict[str, Any], variants: Sequence[_Variant]) -> bool:
        """Plan raw draw ``index`` (``values``) for every variant; whether its plant is
        physical (a rejected draw is planned too, as rejected runs)."""
        varied = [(k, v, value_text(v)) for k, v in values.items()]
        drawn = [f"{k}={t}" for k, _, t in varied]
        built: list[tuple[_Variant, LoadedScenario | str]] = []
        for variant in variants:
            got = _load_variant(self.scenario, self.overrides, variant, drawn, index)
            if isinstance(got, list):
                self.problems += got
            else:
                built.append((variant, got))
        # the variants are compared on the same plants: one unphysical variant rejects the
        # draw for all of them
        reason = next((got for _, got in built if isinstance(got, str)), "")
        seed = values.get(SEED_KEY, self.base_seed)
        for variant, got in built:
            stem = f"draw{index:03d}" + (f"_{variant.name}" if variant.name else "")
            log = self.runs_dir / f"{stem}.h5"
            if reason:
                why = got if isinstance(got, str) else (
                    f"another variant of this draw is no physical plant ({reason})")
                task = RunTask(index=len(self.planned), varied=tuple(varied), seed=seed,
                               scenario=self.source,
                               overrides=(*self.overrides, *variant.extra, *drawn), text="",
                               log=str(log.resolve()), variant=variant.label, draw=index,
                               rejected=why)
                self.planned.append((task, None))
            else:
                assert not isinstance(got, str)
                task = RunTask.planned(index=len(self.planned), loaded=got,
                                       source=self.source, log=log, varied=varied, seed=seed,
                                       variant=variant.label, draw=index)
                self.planned.append((task, got))
        self.first_rejected = self.first_rejected or reason
        return not reason


@dataclass(frozen=True)
class MonteCarloPlan:
    """A validated Monte Carlo study (`plan_draws`): its runs, and what follows from them.

    Attributes
    ----------
    tasks : list of RunTask
        In (raw draw index, variant) order: the physical draws, and every rejected draw
        (`RunTask.rejected`) among them.
    warnings : list of str
        The scenarios' warnings, each once.
    base : Scenario
        The scenario with the overrides and no draw (its name, its acceptance bounds).
    layout : str
        The obstacle layout's spec (`PillarLayout.spec`), ``""`` without one.
    """

    tasks: list[RunTask]
    warnings: list[str]
    base: Scenario
    layout: str = ""

    @property
    def keys(self) -> list[str]:
        """The drawn keys, in ``--vary`` order (`SEED_KEY` last with ``seeds_vary``)."""
        return [k for k, _, _ in self.tasks[0].varied]

    @property
    def variants(self) -> list[str]:
        """The variant labels, the scenario's own first."""
        return list(dict.fromkeys(t.variant for t in self.tasks))

    @property
    def rejected(self) -> list[tuple[int, str]]:
        """``(raw draw index, reason)`` of every draw that was no physical plant, in draw
        order (the reason its last variant gives)."""
        return list({t.draw: (t.draw, t.rejected) for t in self.tasks
                     if t.rejected}.values())


def plan_draws(
    scenario: str,
    vary: Sequence[str | tuple[str, float, float]],
    draws: int,
    runs_dir: Path,
    *,
    seed: int = 0,
    seeds_vary: bool = False,
    compare: Sequence[str] = (),
    overrides: Sequence[str] = (),
    layout: str | PillarLayout | None = None,
) -> MonteCarloPlan:
    """Validate every run of a Monte Carlo study and describe it as a `RunTask`.

    Parameters
    ----------
    scenario : str
        Scenario file or shipped name.
    vary : sequence
        ``"KEY=LO:HI"`` or ``(key, lo, hi)`` for each key to draw.
    draws : int
        Number of physical draws to run, at least 1 (rejected draws are replaced).
    runs_dir : Path
        Folder of the logs: ``draw<i>.h5``, or ``draw<i>_<values>.h5`` with ``compare``
        (``draw007_baseline.h5``).
    seed : int
        Seed of the draws (not the wave seed), at least 0.
    seeds_vary : bool
        Draw the wave seed ``simulation.seed`` too; else every draw keeps the scenario's.
    compare : sequence of str
        ``KEY=VALUE`` overrides of a second variant, run on every draw besides the
        scenario's own (the first variant, labelled with the scenario's values of those
        keys).
    overrides : sequence of str
        ``KEY=VALUE`` applied to every run first.
    layout : str or PillarLayout, optional
        ``pillars:NMIN-NMAX[,radius=LO-HI][,corridor=W]`` (`auvctl.layouts`): each draw's
        ``[[obstacles]]`` drawn round the scenario's path (with ``overrides``), the key
        ``obstacles`` set to the drawn array (its TOML text in ``summary.csv``).

    Returns
    -------
    MonteCarloPlan
        Its tasks: ``draws`` physical draws, and every rejected draw among them.

    Raises
    ------
    InputError
        ``draws < 1``, ``seed < 0``, a bad ``--vary`` (no colon, ``LO > HI``, an unknown or
        non-scalar key, one given twice), a bad override, a drawn value the scenario
        rejects (every such draw is listed), or fewer than ``draws`` physical draws in
        ``MAX_RAW_PER_DRAW * draws`` raw ones. A draw whose ``plant.*`` values make no
        physical plant (a mass matrix that is not positive definite) is not an error: its
        runs are planned as rejected (`RunTask.rejected`, status ``"rejected"``) and the
        next raw draw of the stream is added in its place.
    """
    _check_counts(vary, draws, seed, seeds_vary, layout is not None)
    base = load_scenario(scenario, overrides)
    varies = _varies(base, vary, seeds_vary)
    drawn_layout = _layout(base, layout, varies)
    variants = _variants(scenario, base, compare, overrides)
    plan = _PlanBuilder(scenario=scenario, source=worker_source(scenario),
                     overrides=tuple(overrides), base_seed=base.scenario.simulation.seed,
                     runs_dir=runs_dir)
    # raw draws 0, 1, ... until `draws` of them are physical plants: a rejected draw is
    # replaced by the next of the same stream, and every physical draw keeps its index
    physical, i = 0, 0
    while physical < draws and i < MAX_RAW_PER_DRAW * draws:
        values = draw_value(varies, i, seed, seeds_vary)
        if drawn_layout is not None:
            values[LAYOUT_KEY] = layout_value(*drawn_layout, i, seed)
        if plan.add(i, values, variants):
            physical += 1
        i += 1
    if plan.problems:
        raise InputError(f"{base.source} (Monte Carlo draws)",
                         list(dict.fromkeys(plan.problems)))
    if physical < draws:
        raise InputError(f"{base.source} (Monte Carlo draws)",
                         [Problem("--vary", f"only {physical} of {i} draws give a physical "
                                            f"plant ({draws} asked for); the first "
                                            f"rejected: {plan.first_rejected}")])
    tasks, notes = finish_plan(plan.planned)
    return MonteCarloPlan(tasks=tasks, warnings=notes, base=base.scenario,
                          layout="" if drawn_layout is None else drawn_layout[0].spec)


# ---------------------------------------------------------------------------------------
# Statistics over the draws


#: statuses of rows without a completed run's metrics
_NOT_RUN = (FAILED, REJECTED)


def succeeded(row: RunRow, bounds: dict[str, float]) -> bool:
    """Whether a run completed and docked within every docking bound."""
    m = row.metrics
    return row.status not in _NOT_RUN and bool(m.get("complete")) and all(
        is_number(m.get(k)) and m[k] <= bounds[k] for k in DOCKING_METRICS)


@dataclass
class VariantStats:
    """A variant's runs over the draws.

    Attributes
    ----------
    variant : str
    runs : int
        Runs planned on physical plants (the success rate's denominator; rejected draws,
        no physical vehicle, are not counted).
    failed : int
        Runs that failed or diverged.
    successes : int
        Runs that completed and docked within the bounds (`succeeded`).
    median, worst : dict
        Metric to its median and worst value over the runs that completed: the largest,
        the smallest for `SMALLER_IS_WORSE` (NaN when none has a number).
    cleared : int
        Runs with a ``clearance_min`` (among obstacles; 0 without the metric).
    contact : int
        Of those, the runs whose ``clearance_min`` is 0 or less: the hull touched an
        obstacle.
    stuck : list of (str, str)
        ``(log stem, reason)`` of every run whose summary's ``obstacle_status`` is
        ``"stuck since ..."``: it ended stuck.
    """

    variant: str
    runs: int
    failed: int
    successes: int
    median: dict[str, float] = field(default_factory=dict)
    worst: dict[str, float] = field(default_factory=dict)
    cleared: int = 0
    contact: int = 0
    stuck: list[tuple[str, str]] = field(default_factory=list)

    @property
    def success_rate(self) -> float:
        """Fraction of the runs that succeeded."""
        return self.successes / self.runs if self.runs else math.nan


def _values(rows: Sequence[RunRow], metric: str) -> list[float]:
    ys = [metric_value(r.metrics, metric) for r in rows if r.status not in _NOT_RUN]
    return [float(y) for y in ys if is_number(y)]


def _stuck(rows: Sequence[RunRow]) -> list[tuple[str, str]]:
    """``(log stem, reason)`` of the runs that ended stuck."""
    out = []
    for r in rows:
        status = metric_value(r.metrics, STATUS_METRIC)
        if r.status in _NOT_RUN or not str(status).startswith(STUCK):
            continue
        why = next((str(v) for k in REASON_METRICS
                    if (v := metric_value(r.metrics, k)) not in (None, "")), "")
        out.append((r.stem, why))
    return out


def variant_stats(rows: Sequence[RunRow], variants: Sequence[str],
                  bounds: dict[str, float],
                  metrics: Sequence[str] = ROBUSTNESS_METRICS) -> list[VariantStats]:
    """Success count, median and worst of each metric, per variant."""
    out = []
    for variant in variants:
        mine = [r for r in rows if r.variant == variant and r.status != REJECTED]
        clearance = _values(mine, CLEARANCE_METRIC)
        stats = VariantStats(variant=variant, runs=len(mine),
                             failed=sum(r.status == FAILED for r in mine),
                             successes=sum(succeeded(r, bounds) for r in mine),
                             cleared=len(clearance),
                             contact=sum(c <= 0.0 for c in clearance), stuck=_stuck(mine))
        for m in metrics:
            ys = _values(mine, m)
            stats.median[m] = float(np.median(ys)) if ys else math.nan
            worst = min if m in SMALLER_IS_WORSE else max
            stats.worst[m] = worst(ys) if ys else math.nan
        out.append(stats)
    return out


# ---------------------------------------------------------------------------------------
# The figure


#: gid of the bound line of a metric's panel in `robustness_figure`
BOUND_GID = "bound:{metric}"


def robustness_figure(rows: Sequence[RunRow], variants: Sequence[str],
                      bounds: dict[str, float], title: str = "",
                      metrics: Sequence[str] = ROBUSTNESS_METRICS) -> Figure | None:
    """One panel per metric: its distribution over the draws for each variant side by side
    (a box of the quartiles, whiskers to the extremes, every run a dot), and its
    acceptance bound as a dashed red line (gid ``bound:<metric>``).

    Returns
    -------
    Figure or None
        None when no completed run has a number for any of ``metrics``.
    """
    ok = [r for r in rows if r.status not in _NOT_RUN]
    cols = [m for m in metrics if _values(ok, m)]
    if not cols:
        return None
    fig, axes = metric_panels(len(cols))
    jitter = np.random.default_rng(0)  # the dots' spread only, so the figure is repeatable
    for ax, metric in zip(axes.ravel(), cols, strict=False):
        data = [_values([r for r in ok if r.variant == v], metric) for v in variants]
        pos = [i for i, ys in enumerate(data) if ys]
        ax.boxplot([data[i] for i in pos], positions=pos, widths=0.5, whis=(0, 100),
                   showfliers=False, medianprops={"color": "k"})
        for i in pos:
            ax.plot(i + jitter.uniform(-0.12, 0.12, len(data[i])), data[i], "o", ms=3,
                    alpha=0.6, color=f"C{i}")
        if metric in bounds:
            ax.axhline(bounds[metric], color="C3", ls="--", lw=1.2,
                       gid=BOUND_GID.format(metric=metric), label="acceptance bound")
        shown = [y for ys in data for y in ys] + ([bounds[metric]] if metric in bounds else [])
        if min(shown) > 0 and max(shown) / min(shown) >= 100:
            ax.set_yscale("log")  # the variants may differ by decades (offset-free or not)
        ax.set_xticks(range(len(variants)), [_short(v) for v in variants], fontsize=8)
        ax.set_xlim(-0.6, len(variants) - 0.4)
        label_panel(ax, metric)
        ax.grid(True, axis="y", alpha=0.3)
    n_failed = sum(r.status == FAILED for r in rows)
    text = ((title + "; " if title else "") + "distribution over draws, dashed: acceptance "
            "bound" + (f"; {n_failed} failed run(s) left out" if n_failed else ""))
    # wrapped to the figure's width: a centred line wider than the figure (many drawn
    # keys) is cut at both edges; constrained layout makes room for the lines
    fig.suptitle(textwrap.fill(text, width=_title_chars(fig.get_figwidth(), TITLE_SIZE)),
                 fontsize=TITLE_SIZE)
    return fig


#: font size of `robustness_figure`'s title, pt
TITLE_SIZE = 10


def _title_chars(width_in: float, size_pt: float) -> int:
    """Characters of a title line that fit in ``width_in`` inches at ``size_pt`` points
    (DejaVu Sans averages about 0.6 em per character; 10 % margin)."""
    return max(20, int(0.9 * width_in * 72.0 / (0.6 * size_pt)))


def _short(variant: str) -> str:
    # "controller.type=baseline" as "type=baseline": the panels are narrow
    return ",".join(p.split("=", 1)[0].rsplit(".", 1)[-1] + p[p.find("="):] if "=" in p
                    else p for p in variant.split(","))


def write_robustness_plot(rows: Sequence[RunRow], variants: Sequence[str],
                          bounds: dict[str, float], path: Path, title: str = "",
                          metrics: Sequence[str] = ROBUSTNESS_METRICS) -> Path | None:
    """`robustness_figure` saved as a PNG; None when there is nothing to plot."""
    fig = robustness_figure(rows, variants, bounds, title, metrics)
    return None if fig is None else save_png(fig, path)


# ---------------------------------------------------------------------------------------
# The study


@dataclass
class MonteCarloResult:
    """Outcome of a Monte Carlo study.

    Attributes
    ----------
    keys : list of str
        The drawn keys (`SEED_KEY` last with ``seeds_vary``).
    variants : list of str
        Variant labels, the scenario's first.
    rows : list of RunRow
        One per run in (draw, variant) order (`auvctl.study.RunRow`: ``values`` holds
        the drawn values, ``variant`` the label).
    bounds : dict
        `acceptance_bounds` of the scenario.
    stats : list of VariantStats
        Per variant.
    csv_path : Path
    plot_path : Path or None
    failed : list of (str, str)
        ``(log stem, reason)`` of every failed run.
    skipped : int
        Runs reused from a previous study.
    warnings : list of str
    rejected : list of (int, str)
        ``(raw draw index, reason)`` of every draw that was no physical plant and was
        replaced by another (its rows have status ``"rejected"``).
    layout : str
        The obstacle layout's spec, ``""`` without one.
    """

    keys: list[str]
    variants: list[str]
    rows: list[RunRow]
    bounds: dict[str, float]
    stats: list[VariantStats]
    csv_path: Path
    plot_path: Path | None
    failed: list[tuple[str, str]] = field(default_factory=list)
    skipped: int = 0
    warnings: list[str] = field(default_factory=list)
    rejected: list[tuple[int, str]] = field(default_factory=list)
    layout: str = ""

    @property
    def draws(self) -> int:
        """Number of draws run (physical plants; the rejected ones not counted)."""
        return len({r.draw for r in self.rows if r.status != REJECTED})


def run_montecarlo(
    scenario: str = "case1_spiral",
    *,
    vary: Sequence[str | tuple[str, float, float]] = (),
    draws: int = 10,
    seed: int = 0,
    seeds_vary: bool = False,
    compare: Sequence[str] = (),
    overrides: Sequence[str] = (),
    layout: str | PillarLayout | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    outdir: str | Path | None = None,
    progress: ProgressCallback | None = None,
) -> MonteCarloResult:
    """Run a scenario for random draws of some of its keys, per variant, in parallel.

    Parameters
    ----------
    scenario, vary, draws, seed, seeds_vary, compare, overrides, layout
        As in `plan_draws`.
    workers : int, optional
        Local worker processes (default: the core count). Ignored with ``scheduler``.
    scheduler : str, optional
        Address of a running Dask scheduler (``tcp://127.0.0.1:8786``).
    outdir : str or Path, optional
        Output folder, default ``outputs/montecarlo-<scenario name>``.
    progress : callable, optional
        ``progress(done, total, row)`` after each run (reused ones included).

    Returns
    -------
    MonteCarloResult

    Raises
    ------
    InputError
        As `plan_draws`, and an unreachable scheduler or dask not installed.
    KeyboardInterrupt
        On Ctrl-C: finished logs kept; the same study again resumes.
    """
    out = Path(outdir) if outdir is not None else default_outdir(scenario)
    plan: MonteCarloPlan | None = None

    def planner(runs_dir: Path) -> tuple[list[RunTask], list[str]]:
        nonlocal plan
        plan = plan_draws(scenario, vary, draws, runs_dir, seed=seed, seeds_vary=seeds_vary,
                          compare=compare, overrides=overrides, layout=layout)
        return plan.tasks, plan.warnings

    runs = run_study(planner, out, workers=workers, scheduler=scheduler, progress=progress)
    assert plan is not None  # run_study plans before it runs anything
    keys, variants, rejected = plan.keys, plan.variants, plan.rejected
    bounds = acceptance_bounds(plan.base)
    csv_path = write_csv(runs.rows, out / "summary.csv",
                         ("draw", "variant", "seed", *keys, "status", "reason", "log"))
    title = f"{plan.base.name}: {draws} draw(s) of {describe_draws(keys, plan.layout)}"
    if rejected:
        title += f" ({len(rejected)} unphysical draw(s) redrawn)"
    metrics = robustness_metrics(runs.rows)
    plot_path = write_robustness_plot(runs.rows, variants, bounds, out / "robustness.png",
                                      title, metrics)
    return MonteCarloResult(keys=keys, variants=variants, rows=runs.rows, bounds=bounds,
                            stats=variant_stats(runs.rows, variants, bounds, metrics),
                            csv_path=csv_path, plot_path=plot_path, failed=runs.failed,
                            skipped=runs.skipped, warnings=runs.warnings, rejected=rejected,
                            layout=plan.layout)


def default_outdir(scenario: str) -> Path:
    """``outputs/montecarlo-<scenario file stem>``."""
    return Path("outputs") / f"montecarlo-{safe_name(Path(scenario).stem)}"
