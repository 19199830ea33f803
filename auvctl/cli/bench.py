"""``auvctl bench``: the control step timed by replaying a run through fresh controllers."""

from __future__ import annotations

import time
import warnings
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.markup import escape
from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn, TimeRemainingColumn

from auvctl.cli.common import (
    EXIT_FAILED,
    EXIT_INTERRUPTED,
    SetOption,
    check_writable,
    err,
    fail,
    paragraphs,
    report_warnings,
    split_list,
    user_errors,
    wide_console,
)


class BenchFormulation(StrEnum):
    sparse = "sparse"
    condensed = "condensed"
    both = "both"


class BenchInterface(StrEnum):
    cvxpy = "cvxpy"
    direct = "direct"
    both = "both"


class _BenchProgress:
    """Progress of the bench: a live bar per task on a terminal, a line per task otherwise."""

    def __init__(self) -> None:
        self.title = ""
        self.t0 = time.perf_counter()
        self.progress = Progress(
            TextColumn("[bold]{task.description}"), BarColumn(), TaskProgressColumn(),
            TimeRemainingColumn(), console=err, disable=not err.is_terminal)
        self.task: Any = None

    def __enter__(self) -> _BenchProgress:
        self.progress.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.progress.stop()

    def __call__(self, title: str, done: int, total: int) -> None:
        if title != self.title:
            self.title, self.t0 = title, time.perf_counter()
            if self.progress.disable:
                err.print(f"  {escape(title)} ...")
            else:
                self.task = self.progress.add_task(escape(title), total=total)
        if not self.progress.disable:
            self.progress.update(self.task, completed=done, total=total)
        elif done == total and total > 1:
            err.print(f"  {escape(title)}: {total} steps in {time.perf_counter() - self.t0:.1f} s")


HELP = paragraphs(
    "Benchmark the control step: replay a run's states through fresh controllers.",
    "Every controller is fed exactly the logged x(k), x(k-1) and tau(k-1) (for a "
    "vehicle with thrusters their forces F(k-1)) of one run "
    "(from --from-log, or one run of SCENARIO made once and cached in "
    "outputs/bench-replay-<scenario>.h5), so every solver sees the same problems. "
    "Reports step-time statistics per phase and overall, the parts of the step, "
    "solver iterations, build and compile time, the agreement of each solver with "
    "Clarabel on the sparse form, and then a full simulate in a subprocess (wall "
    "time, real-time factor, peak memory, log size). Writes a JSON report. "
    "Solvers that are not installed are skipped.",
)
EPILOG = (
    "[bold]Examples[/]\n\n"
    "auvctl bench   (Case 1, the scenario's solver, then a full simulate)\n\n"
    "auvctl bench --solvers clarabel,osqp,piqp,daqp --formulation both --repeat 3\n\n"
    "auvctl bench --solvers daqp --formulation condensed --interface both\n\n"
    "auvctl bench case2_test1 --set simulation.duration=30 --no-simulate\n\n"
    "auvctl bench bluerov2_station --solvers clarabel,daqp --formulation both "
    "--interface both --repeat 3   (the BlueROV2 Heavy, eight thrusters)\n\n"
    "auvctl bench case1_pillars10 --solvers clarabel,daqp --formulation condensed "
    "--interface both   (10 obstacles in reach)\n\n"
    "auvctl bench --from-log outputs/case1_spiral.h5 --steps 500 --solvers daqp "
    "--formulation condensed"
)


ScenarioArg = Annotated[
    str | None,
    typer.Argument(metavar="SCENARIO", help="Scenario TOML file or shipped name, or "
                   "one of the bench's cases among obstacles: case1_pillars3, "
                   "case1_pillars10 (Case 1 with 3 or 10 pillars in reach at most steps). "
                   "Default: case1_spiral.", show_default=False),
]
SolversOption = Annotated[
    str | None,
    typer.Option("--solvers", help="CVXPY solvers, comma separated "
                 "(clarabel,osqp,piqp,daqp). Default: the scenario's solver.",
                 show_default=False),
]
FormulationOption = Annotated[
    BenchFormulation | None,
    typer.Option("--formulation", help="Formulation of the two QPs. Default: the "
                 "scenario's.", show_default=False),
]
InterfaceOption = Annotated[
    BenchInterface | None,
    typer.Option("--interface", help="How the solver is called: through CVXPY, or "
                 "direct (DAQP on the condensed QPs only). Default: the scenario's.",
                 show_default=False),
]
StepsOption = Annotated[
    int | None,
    typer.Option("--steps", min=2, help="Replay only the first N steps.",
                 show_default=False),
]
RepeatOption = Annotated[
    int, typer.Option("--repeat", min=1, help="Replays of each solver; the figures "
                      "are medians over the repeats.")
]
OutputOption = Annotated[Path, typer.Option("--output", "-o", help="JSON report to write.")]
SimulateOption = Annotated[
    bool, typer.Option("--simulate/--no-simulate", help="Also time a full simulate "
                       "of the scenario in a subprocess.")
]
FromLogOption = Annotated[
    Path | None,
    typer.Option("--from-log", help="Replay this log (written by auvctl simulate) "
                 "instead of a run of SCENARIO.", show_default=False),
]


def bench(scenario: ScenarioArg = None, solvers: SolversOption = None,
          formulation: FormulationOption = None, interface: InterfaceOption = None,
          steps: StepsOption = None, repeat: RepeatOption = 1, set_: SetOption = None,
          output: OutputOption = Path("outputs/bench.json"), simulate_: SimulateOption = True,
          from_log: FromLogOption = None) -> None:
    """Benchmark the control step by replaying a run through fresh controllers."""
    if scenario is not None and from_log is not None:
        raise typer.BadParameter("give a SCENARIO or --from-log LOG.h5, not both",
                                 param_hint="SCENARIO")
    solver_list = split_list(solvers) if solvers is not None else None
    if solver_list is not None and not solver_list:
        raise typer.BadParameter("no solver given", param_hint="--solvers")
    with user_errors():
        from auvctl.bench import run_bench, write_report
        from auvctl.bench.tables import print_report

        check_writable(output, "the JSON report")
        try:
            with warnings.catch_warnings(record=True) as caught, _BenchProgress() as progress:
                warnings.simplefilter("always")
                report = run_bench(scenario, overrides=list(set_ or []), from_log=from_log,
                                   solvers=solver_list,
                                   formulations=_chosen(formulation, ("sparse", "condensed")),
                                   interfaces=_chosen(interface, ("cvxpy", "direct")),
                                   steps=steps, repeat=repeat, simulate=simulate_,
                                   progress=progress)
        except KeyboardInterrupt:
            fail("bench interrupted; no report written", EXIT_INTERRUPTED)
        report_warnings(caught)
        path = write_report(report, output)
    print_report(report, path, wide_console(140))
    sim = report.simulate
    if sim is not None and sim.failed:
        fail(f"the simulate subprocess failed (exit code {sim.exit_code}): "
             f"{sim.error or ''}".strip(), EXIT_FAILED)


def _chosen(choice: StrEnum | None, both: tuple[str, str]) -> list[str] | None:
    """What ``--formulation`` or ``--interface`` asks for: None for the scenario's own,
    both values for ``both``, else the one given."""
    if choice is None:
        return None
    return list(both) if choice == "both" else [choice.value]
