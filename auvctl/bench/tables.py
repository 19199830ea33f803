"""The bench's report on a terminal: the per-phase and side-by-side tables and the lines
around them (`print_report`)."""

from __future__ import annotations

from pathlib import Path

from rich import box
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from auvctl.bench.report import BenchReport, CountStats, TimeStats, VariantResult


def _ms(v: float | None, digits: int = 2) -> str:
    return "—" if v is None else f"{v:.{digits}f}"


def _pair(d: TimeStats | CountStats | None, digits: int = 2) -> str:
    """``median/p99`` (a dash when not measured)."""
    if d is None or d.median is None:
        return "—"
    return f"{d.median:.{digits}f}/{d.p99:.{digits}f}"


def _pct(v: float | None) -> str:
    return "—" if v is None else f"{100 * v:.0f}"


def phase_table(v: VariantResult) -> Table:
    """One variant's step time and its parts, overall and per phase."""
    t = Table(title=f"{v.label}: controller step per phase, ms "
                    f"(build {v.build_ms:.1f} ms, first step {v.first_step_ms:.1f} ms)",
              title_justify="left", box=box.SIMPLE_HEAD, padding=(0, 1),
              caption="update: LPV model + parameters (the step minus its solve calls). "
                      "Parts and iterations: median/p99. skip: governor skipped.",
              caption_justify="left")
    for head in ("phase", "steps", "median", "p90", "p99", "max", "update", "governor",
                 "mpc", "gov it.", "mpc it.", "skip %", "fallbk"):
        t.add_column(head, justify="left" if head == "phase" else "right")
    for name, st in [("overall", v.overall), *v.phases.items()]:
        gov, mpc = st.qp.get("governor"), st.qp.get("mpc")
        s = st.step_ms
        t.add_row(name, str(st.steps), _ms(s.median), _ms(s.p90), _ms(s.p99), _ms(s.max),
                  _pair(st.update_ms),
                  _pair(gov and gov.time_ms), _pair(mpc and mpc.time_ms),
                  _pair(gov and gov.iterations, digits=0),
                  _pair(mpc and mpc.iterations, digits=0),
                  _pct(st.governor_skipped_fraction), str(st.fallbacks))
    return t


def solver_table(report: BenchReport) -> Table:
    """Every variant's overall figures and its agreement with the reference."""
    thr = report.scenario.thrusters
    # the controller's input: tau, or a vehicle's thruster forces F
    d, rel_to = ("ΔF", "max(|f_min|, |f_max|)") if thr else ("Δτ", "τ_max")
    t = Table(title="solvers side by side (overall, ms); agreement with "
                    f"{report.variants[0].label}: largest |{d}(k)|",
              title_justify="left", box=box.SIMPLE_HEAD, padding=(0, 1),
              caption=f"rel = |{d}| / {rel_to}; target {report.agreement_tolerance:g}. "
                      "× = median / fastest median", caption_justify="left")
    for head in ("solver", "form", "build", "first", "median", "p99", "max", "×",
                 "mpc it.", "skip %", "fallbk", f"|{d}| N", "rel"):
        t.add_column(head, justify="left" if head in ("solver", "form") else "right")
    for v in report.variants:
        o, a = v.overall, v.agreement
        mpc = o.qp.get("mpc")
        ok = a.within_tolerance
        rel = "—" if a.max_rel is None else f"[{'green' if ok else 'red'}]{a.max_rel:.1e}[/]"
        form = v.formulation + ("" if v.interface == "cvxpy" else f"/{v.interface}")
        t.add_row(v.solver + (" (ref)" if v.reference else ""), form,
                  _ms(v.build_ms, 1), _ms(v.first_step_ms, 1),
                  _ms(o.step_ms.median), _ms(o.step_ms.p99), _ms(o.step_ms.max),
                  _ms(v.ratio_to_fastest, 2), _pair(mpc and mpc.iterations, digits=0),
                  _pct(o.governor_skipped_fraction), str(o.fallbacks),
                  "—" if a.max_abs is None else f"{a.max_abs:.2g}", rel)
    return t


def _print_tables(report: BenchReport, console: Console) -> None:
    """The reference's phases, the fastest variant's when another, the solvers side by
    side when more than one, and the skipped solvers."""
    variants = report.variants
    console.print(phase_table(variants[0]))
    fastest = min((v for v in variants if v.overall.step_ms.median is not None),
                  key=lambda v: v.overall.step_ms.median, default=None)
    if fastest is not None and fastest is not variants[0]:
        console.print(phase_table(fastest))
    if len(variants) > 1:
        console.print(solver_table(report))
    for sk in report.skipped:
        console.print(f"skipped {escape(sk.solver)}: {escape(sk.reason)}")


def _print_whole_runs(report: BenchReport, console: Console) -> None:
    """The plant's interval, a whole run's parts and the subprocess, when measured."""
    pl = report.plant
    if pl is not None:
        console.print(
            f"plant ({'compiled' if pl.compiled else 'numpy'}, {pl.substeps} RK4 "
            f"sub-steps): {_ms(pl.interval_ms.median)} ms per interval (median), "
            f"{pl.ratio_to_numpy:.3f}x the numpy reference path of the same model "
            f"({_ms(pl.numpy_interval_ms.median)} ms)", soft_wrap=True)
    sh = report.shares
    if sh is not None:
        parts = ", ".join(f"{k.removeprefix('controller_')} {100 * v:.0f} %"
                          for k, v in sh.shares.items())
        console.print(f"a whole run in this process ({sh.rows} rows, "
                      f"{sh.total_s:.1f} s): {parts}", soft_wrap=True)
        est = sh.estimator_step_ms
        if est is not None:
            console.print(f"estimator update per step: median {_ms(est.median, 3)} ms, p99 "
                          f"{_ms(est.p99, 3)} ms", soft_wrap=True)
    sim = report.simulate
    if sim is not None:
        if sim.log is None:
            console.print(f"[red]simulate failed[/] (exit code {sim.exit_code}): "
                          f"{escape(str(sim.error or ''))}", soft_wrap=True)
        else:
            lg, st = sim.log, sim.log.step_ms
            console.print(
                f"simulate {escape(report.scenario.name)} (subprocess): {sim.wall_s:.1f} s "
                f"wall for {lg.simulated_s:g} s simulated (real-time factor "
                f"{lg.real_time_factor:.1f}), peak memory {sim.peak_rss_mb:.0f} MB, "
                f"log {lg.log_mb:.1f} MB, controller step median {_ms(st.median)} ms, "
                f"p99 {_ms(st.p99)} ms, exit code {sim.exit_code}", soft_wrap=True)


def print_report(report: BenchReport, path: Path, console: Console) -> None:
    """Print the report: what was replayed, the tables, the whole runs, the machine and
    where the JSON went."""
    r, m = report.replay, report.machine
    phases = ", ".join(f"{k} {n}" for k, n in r.phases.items())
    sc = report.scenario
    vehicle = (f" ({escape(sc.vehicle)}, {sc.thrusters} thrusters)" if sc.thrusters
               else "")
    console.print(f"bench of [bold]{escape(sc.name)}[/]{vehicle}: {r.timed_steps} timed "
                  f"steps ({escape(phases)}) replayed from {escape(r.log)}"
                  f"{' (reused)' if r.reused else ''}, repeat {report.repeat}",
                  soft_wrap=True)
    if r.in_reach is not None:
        ir = r.in_reach
        console.print(f"obstacles: {sc.obstacles} (max_in_reach {sc.max_in_reach}); in reach "
                      f"per row: median {ir.median:g}, {ir.min} to {ir.max}", soft_wrap=True)
    _print_tables(report, console)
    _print_whole_runs(report, console)
    load = m.load_average or []
    console.print(f"machine: {escape(str(m.cpu))}, {m.cores} cores, load "
                  f"{' '.join(f'{x:.2f}' for x in load)}; python {m.python}, cvxpy "
                  f"{m.versions.get('cvxpy')}, clarabel {m.versions.get('clarabel')}",
                  soft_wrap=True)
    console.print(f"report written to [bold]{escape(str(path))}[/]", soft_wrap=True)
