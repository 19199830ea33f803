"""``auvctl validate``: check a scenario and its vehicle file, with a short summary."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.markup import escape
from rich.table import Table

from auvctl.cli.common import (
    FastOption,
    SetOption,
    out,
    paragraphs,
    user_errors,
    warn,
    warn_scenario,
    with_fast,
)

if TYPE_CHECKING:
    from auvctl.scenario import Scenario
    from auvctl.vehicle import Vehicle

HELP = paragraphs(
    "Check a scenario and its vehicle file, listing every problem with its key path.",
    "Exit code 0 when valid (with a short summary), 2 when not.",
)
EPILOG = (
    "[bold]Examples[/]\n\n"
    "auvctl validate scenarios/case1_spiral.toml\n\n"
    "auvctl validate case2_test2 --set controller.N=30 --set workspace.x=10"
)


def _controller_rows(s: Scenario) -> list[tuple[str, str]]:
    """The summary's controller and solver rows (the PID's gains and that it has no QP)."""
    c = s.controller
    if c.type == "pid":
        w = c.pid_omegas(s.simulation.Ts).tolist()
        text = ", ".join(f"{v:g}" for v in (w[:1] if len(set(w)) == 1 else w))
        return [("controller", f"pid, omega_n = {text} rad/s"),
                ("solver", "none: the PID solves no QP ([solver] is ignored)")]
    return [("controller", f"{c.type}, N = {c.N}, Nu = {c.Nu}"),
            ("solver", f"{s.solver.name}, {s.solver.formulation} QPs, through "
                       + ("CVXPY" if s.solver.interface == "cvxpy" else "DAQP directly")
                       + (f" (preset {s.solver.preset})" if s.solver.preset else ""))]


def _thruster_rows(s: Scenario, vehicle: Vehicle) -> list[tuple[str, str]]:
    """The summary's thrusters row (their number, bounds and lag) and faults row, for a
    vehicle with thrusters; none without."""
    from auvctl.faults import faults_from

    thr = vehicle.thrusters
    if thr is None:
        return []
    lo, hi, tc = thr.f_min, thr.f_max, thr.time_constant
    same = lo.min() == lo.max() and hi.min() == hi.max()
    bounds = (f"{lo[0]:g} .. {hi[0]:g} N each" if same
              else f"{lo.min():g} .. {hi.max():g} N (per thruster in the vehicle file)")
    lag = ("no lag" if not tc.any() else f"lag {tc[0]:g} s" if tc.min() == tc.max()
           else f"lags {tc.min():g} .. {tc.max():g} s")
    rows = [("thrusters", f"{thr.n} ({thr.names[0]}..{thr.names[-1]}), {bounds}, {lag}; "
                          "the controller's input is their forces")]
    if s.faults:
        rows.append(("faults", "; ".join(f"at t = {f.t:g} s: {f.describe()}"
                                         for f in faults_from(s.faults))))
    return rows


def _obstacle_rows(s: Scenario, vehicle: Vehicle) -> list[tuple[str, str]]:
    """The summary's obstacles row (how many of each shape, how many move, the inflation),
    for a scenario with obstacles; none without."""
    if not s.obstacles:
        return []
    shapes = [o.shape for o in s.obstacles]
    kinds = ", ".join(f"{shapes.count(k)} {k}{'s' if shapes.count(k) > 1 else ''}"
                      for k in ("sphere", "cylinder") if k in shapes)
    moving = sum(any(v != 0.0 for v in o.velocity) for o in s.obstacles)
    hull, a = vehicle.spec.hull_radius, s.avoidance
    return [("obstacles", f"{len(shapes)}: {kinds}" + (f" ({moving} moving)" if moving else "")
             + f"; grown by hull_radius {hull:g} m + margin {a.margin:g} m; rows for the "
             f"nearest {a.max_in_reach} in reach")]


def warn_gaps(loaded: Any) -> None:
    """A warning for each gap between obstacles (or an obstacle and the workspace box)
    narrower than the vehicle on the reference path (`auvctl.obstacles.gap_warnings`),
    prefixed with the scenario's source. Only a warning: the run may still find its way
    round."""
    from auvctl.obstacles import gap_warnings

    for w in gap_warnings(loaded.scenario):
        warn(f"{loaded.source}: {w}")


def validate(
    scenario: Annotated[
        str, typer.Argument(metavar="SCENARIO", help="Scenario TOML file or shipped name.")
    ],
    set_: SetOption = None,
    fast: FastOption = False,
) -> None:
    """Check a scenario and its vehicle file."""
    with user_errors():
        from auvctl.controller.factory import check_solver
        from auvctl.scenario import load_scenario
        from auvctl.vehicle import load_vehicle

        loaded = load_scenario(scenario, with_fast(set_, fast))
        check_solver(loaded.scenario, loaded.origin)
        vehicle = load_vehicle(loaded.scenario.vehicle)
        from auvctl.run import scenario_substeps

        substeps = scenario_substeps(loaded)  # a [plant] may need more than configured
    warn_scenario(loaded)
    warn_gaps(loaded)
    s = loaded.scenario
    sim = s.simulation
    ws = "none" if s.workspace is None else ", ".join(
        f"{a} in [{lo:g}, {hi:g}] m" for a, lo, hi in zip(("x", "y", "z"), *s.workspace.bounds(),
                                                          strict=True) if math.isfinite(hi))
    dist = s.disturbance
    table = Table(show_header=False, box=None, pad_edge=False)
    table.add_column(style="bold")
    table.add_column()
    for k, v in (
        ("scenario", f"{s.name} ({loaded.source})"),
        ("vehicle", vehicle.name),
        ("reference", s.reference.type + (", then docking" if s.reference.docking else "")),
        ("simulation", f"{sim.duration:g} s at Ts = {sim.Ts:g} s ({sim.steps} steps), "
                       f"{substeps} RK4 sub-steps"
                       + (f" (raised from {sim.substeps} for the plant's stiffness)"
                          if substeps != sim.substeps else "") + f", seed {sim.seed}"),
        *_controller_rows(s),
        *_thruster_rows(s, vehicle),
        *_obstacle_rows(s, vehicle),
        ("workspace", ws or "none"),
        ("disturbance", f"current {'on' if dist.current.enabled else 'off'}, "
                        f"waves {'on' if dist.waves.enabled else 'off'}"),
        ("overrides", ", ".join(loaded.overrides) or "none"),
    ):
        table.add_row(k, escape(v))
    out.print("[green]valid[/]")
    out.print(table)
