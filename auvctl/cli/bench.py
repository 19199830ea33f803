"""``auvctl bench``: the control step timed by replaying a run through fresh controllers."""

from __future__ import annotations

import time
import warnings
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer
from rich import box
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn, TimeRemainingColumn
from rich.table import Table

from auvctl.cli.common import (
    EXIT_FAILED,
    EXIT_INTERRUPTED,
    SetOption,
    check_writable,
    err,
    fail,
    out,
    paragraphs,
    report_warnings,
    split_list,
    user_errors,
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


def _ms(v: float | None, digits: int = 2) -> str:
    return "—" if v is None else f"{v:.{digits}f}"


def _pair(d: dict, a: str = "median", b: str = "p99", digits: int = 2) -> str:
    if d.get(a) is None:
        return "—"
    return f"{d[a]:.{digits}f}/{d[b]:.{digits}f}"


def _pct(v: float | None) -> str:
    return "—" if v is None else f"{100 * v:.0f}"


def _bench_phase_table(v: dict) -> Table:
    t = Table(title=f"{v['label']}: controller step per phase, ms "
                    f"(build {v['build_ms']:.1f} ms, first step {v['first_step_ms']:.1f} ms)",
              title_justify="left", box=box.SIMPLE_HEAD, padding=(0, 1),
              caption="update: LPV model + parameters (the step minus its solve calls). "
                      "Parts and iterations: median/p99. skip: governor skipped.",
              caption_justify="left")
    for head in ("phase", "steps", "median", "p90", "p99", "max", "update", "governor",
                 "mpc", "gov it.", "mpc it.", "skip %", "fallbk"):
        t.add_column(head, justify="left" if head == "phase" else "right")
    rows = [("overall", v["overall"]), *v["phases"].items()]
    for name, st in rows:
        qp = st["qp"]
        gov, mpc = qp.get("governor", {}), qp.get("mpc", {})
        s = st["step_ms"]
        t.add_row(name, str(st["steps"]), _ms(s["median"]), _ms(s["p90"]), _ms(s["p99"]),
                  _ms(s["max"]), _pair(st["update_ms"]),
                  _pair(gov.get("time_ms", {})), _pair(mpc.get("time_ms", {})),
                  _pair(gov.get("iterations", {}), digits=0),
                  _pair(mpc.get("iterations", {}), digits=0),
                  _pct(st["governor_skipped_fraction"]), str(st["fallbacks"]))
    return t


def _bench_solver_table(report: dict) -> Table:
    t = Table(title="solvers side by side (overall, ms); agreement with "
                    f"{report['variants'][0]['label']}: largest |Δτ(k)|",
              title_justify="left", box=box.SIMPLE_HEAD, padding=(0, 1),
              caption=f"rel = |Δτ| / τ_max; target {report['agreement_tolerance']:g}. "
                      "× = median / fastest median", caption_justify="left")
    for head in ("solver", "form", "build", "first", "median", "p99", "max", "×",
                 "mpc it.", "skip %", "fallbk", "|Δτ| N", "rel"):
        t.add_column(head, justify="left" if head in ("solver", "form") else "right")
    for v in report["variants"]:
        o, a = v["overall"], v["agreement"]
        mpc = o["qp"].get("mpc", {})
        ok = a["within_tolerance"]
        rel = "—" if a["max_rel"] is None else f"[{'green' if ok else 'red'}]{a['max_rel']:.1e}[/]"
        form = v["formulation"] + ("" if v["interface"] == "cvxpy" else f"/{v['interface']}")
        t.add_row(v["solver"] + (" (ref)" if v["reference"] else ""), form,
                  _ms(v["build_ms"], 1), _ms(v["first_step_ms"], 1),
                  _ms(o["step_ms"]["median"]), _ms(o["step_ms"]["p99"]),
                  _ms(o["step_ms"]["max"]),
                  _ms(v["ratio_to_fastest"], 2), _pair(mpc.get("iterations", {}), digits=0),
                  _pct(o["governor_skipped_fraction"]), str(o["fallbacks"]),
                  "—" if a["max_abs"] is None else f"{a['max_abs']:.2g}", rel)
    return t


def _print_bench(report: dict, path: Path) -> None:
    wide = out if out.is_terminal else Console(file=out.file, width=140, highlight=False)
    r, sc, m = report["replay"], report["scenario"], report["machine"]
    phases = ", ".join(f"{k} {n}" for k, n in r["phases"].items())
    wide.print(f"bench of [bold]{escape(sc['name'])}[/]: {r['timed_steps']} timed steps "
               f"({escape(phases)}) replayed from {escape(r['log'])}"
               f"{' (reused)' if r['reused'] else ''}, repeat {report['repeat']}",
               soft_wrap=True)
    variants = report["variants"]
    wide.print(_bench_phase_table(variants[0]))
    fastest = min((v for v in variants if v["overall"]["step_ms"]["median"] is not None),
                  key=lambda v: v["overall"]["step_ms"]["median"], default=None)
    if fastest is not None and fastest is not variants[0]:
        wide.print(_bench_phase_table(fastest))
    if len(variants) > 1:
        wide.print(_bench_solver_table(report))
    for sk in report["skipped"]:
        wide.print(f"skipped {escape(sk['solver'])}: {escape(sk['reason'])}")
    pl = report.get("plant")
    if pl is not None:
        wide.print(
            f"plant ({'compiled' if pl['compiled'] else 'numpy'}, {pl['substeps']} RK4 "
            f"sub-steps): {_ms(pl['interval_ms']['median'])} ms per interval (median), "
            f"{pl['ratio_to_plain_numpy']:.3f}x a plain numpy RK4 of the same model "
            f"({_ms(pl['plain_numpy_interval_ms']['median'])} ms); the numpy reference path "
            f"{_ms(pl['numpy_interval_ms']['median'])} ms", soft_wrap=True)
    sh = report.get("shares")
    if sh is not None:
        parts = ", ".join(f"{k.removeprefix('controller_')} {100 * v:.0f} %"
                          for k, v in sh["shares"].items())
        wide.print(f"a whole run in this process ({sh['rows']} rows, "
                   f"{sh['total_s']:.1f} s): {parts}", soft_wrap=True)
        est = sh.get("estimator_step_ms")
        if est is not None:
            wide.print(f"estimator update per step: median {_ms(est['median'], 3)} ms, p99 "
                       f"{_ms(est['p99'], 3)} ms", soft_wrap=True)
    sim = report["simulate"]
    if sim is not None:
        if sim.get("rows") is None:
            wide.print(f"[red]simulate failed[/] (exit code {sim['exit_code']}): "
                       f"{escape(str(sim.get('error') or ''))}", soft_wrap=True)
        else:
            st = sim["step_ms"]
            wide.print(
                f"simulate {escape(sc['name'])} (subprocess): {sim['wall_s']:.1f} s wall for "
                f"{sim['simulated_s']:g} s simulated (real-time factor "
                f"{sim['real_time_factor']:.1f}), peak memory {sim['peak_rss_mb']:.0f} MB, "
                f"log {sim['log_mb']:.1f} MB, controller step median {_ms(st['median'])} ms, "
                f"p99 {_ms(st['p99'])} ms, exit code {sim['exit_code']}", soft_wrap=True)
    load = m.get("load_average") or []
    wide.print(f"machine: {escape(str(m['cpu']))}, {m['cores']} cores, load "
               f"{' '.join(f'{x:.2f}' for x in load)}; python {m['python']}, cvxpy "
               f"{m['versions'].get('cvxpy')}, clarabel {m['versions'].get('clarabel')}",
               soft_wrap=True)
    wide.print(f"report written to [bold]{escape(str(path))}[/]", soft_wrap=True)


HELP = paragraphs(
    "Benchmark the control step: replay a run's states through fresh controllers.",
    "Every controller is fed exactly the logged x(k), x(k-1) and tau(k-1) of one run "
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
    "auvctl bench --from-log outputs/case1_spiral.h5 --steps 500 --solvers daqp "
    "--formulation condensed"
)


ScenarioArg = Annotated[
    str | None,
    typer.Argument(metavar="SCENARIO", help="Scenario TOML file or shipped name. "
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
    _print_bench(report, path)
    sim = report["simulate"]
    if sim is not None and (sim["exit_code"] != 0 or sim.get("rows") is None):
        fail(f"the simulate subprocess failed (exit code {sim['exit_code']}): "
             f"{sim.get('error') or ''}".strip(), EXIT_FAILED)


def _chosen(choice: StrEnum | None, both: tuple[str, str]) -> list[str] | None:
    """What ``--formulation`` or ``--interface`` asks for: None for the scenario's own,
    both values for ``both``, else the one given."""
    if choice is None:
        return None
    return list(both) if choice == "both" else [choice.value]
