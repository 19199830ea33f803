"""Monte Carlo studies: the draws, the runs on local processes and on a real Dask
LocalCluster, reuse of finished runs, failed runs, summary.csv, robustness.png and the CLI.

Every run is tiny (2 s of simulated time, 20 control steps) so the whole file stays short.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import shutil
import tomllib
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import invoke
from study_helpers import physics, same_metrics

from auvctl.errors import InputError
from auvctl.log import read_log
from auvctl.metrics import summarize
from auvctl.montecarlo import (
    BOUND_GID,
    DOCKING_METRICS,
    ROBUSTNESS_METRICS,
    SEED_KEY,
    Vary,
    acceptance_bounds,
    draw_values,
    plan_draws,
    robustness_figure,
    run_montecarlo,
    succeeded,
)
from auvctl.scenario import load_scenario
from auvctl.study import FAILED, REUSED, RunRow

SCENARIO = "case2_test1"
SHORT = ["simulation.duration=2"]
VARY = ["R=0.02:0.2", "disturbance.waves.sigma=0.05:0.3"]
KEYS = ["controller.R", "disturbance.waves.sigma", SEED_KEY]
COMPARE = ["controller.type=baseline"]
VARIANTS = ["controller.type=velocity", "controller.type=baseline"]
DRAWS = 3


def _study(outdir, **kw):
    args = dict(scenario=SCENARIO, vary=VARY, draws=DRAWS, seed=7, seeds_vary=True,
                compare=COMPARE, overrides=SHORT, workers=2, outdir=outdir)
    return run_montecarlo(**(args | kw))


@pytest.fixture(scope="module")
def local(tmp_path_factory):
    """The reference study: 3 draws of R, sigma and the wave seed, proposed and baseline,
    two local worker processes."""
    out = tmp_path_factory.mktemp("mc-local")
    return _study(out), out


# ---------------------------------------------------------------------------------------
# The draws


def test_draws_are_uniform_within_the_bounds_and_reproducible_from_the_seed():
    varies = [Vary("controller.R", 0.02, 0.2), Vary("controller.N", 10, 12, integer=True)]
    n = 4000
    a = draw_values(varies, n, seed=3, seeds_vary=True)
    r = np.array([d["controller.R"] for d in a])
    assert r.min() >= 0.02 and r.max() <= 0.2
    # uniform on [0.02, 0.2]: mean 0.11, std 0.18 / sqrt(12); each quarter of the interval
    # holds n/4 draws (binomial std sqrt(n * 3/16) ~ 27), here within 5 std
    assert abs(r.mean() - 0.11) <= 5 * 0.18 / math.sqrt(12) / math.sqrt(n)
    counts, _ = np.histogram(r, bins=4, range=(0.02, 0.2))
    assert np.all(np.abs(counts - n / 4) <= 5 * math.sqrt(n * 3 / 16)), counts
    # an integer key takes every value of lo..hi, ends included, and no other
    assert {d["controller.N"] for d in a} == {10, 11, 12}
    seeds = [d[SEED_KEY] for d in a]
    assert len(set(seeds)) > n - 5 and min(seeds) >= 0  # wave seeds: distinct, valid
    # same seed: the same values; another seed: others; a draw does not depend on how
    # many follow it (a longer study reuses the runs of a shorter one)
    assert draw_values(varies, n, seed=3, seeds_vary=True) == a
    assert draw_values(varies, 10, seed=3, seeds_vary=True) == a[:10]
    other = draw_values(varies, 10, seed=4, seeds_vary=True)
    assert all(o["controller.R"] != x["controller.R"] for o, x in zip(other, a, strict=False))


def test_plan_applies_each_draw_to_every_variant_of_it(tmp_path):
    tasks = plan_draws(SCENARIO, VARY, DRAWS, tmp_path, seed=7, seeds_vary=True,
                       compare=COMPARE, overrides=SHORT).tasks
    assert len(tasks) == DRAWS * 2
    values = draw_values([Vary("controller.R", 0.02, 0.2),
                          Vary("disturbance.waves.sigma", 0.05, 0.3)], DRAWS, 7, True)
    for t in tasks:
        stored = tomllib.loads(t.text)  # the resolved scenario the worker must reproduce
        drawn = values[t.draw]
        assert stored["controller"]["R"] == drawn["controller.R"]
        assert stored["disturbance"]["waves"]["sigma"] == drawn["disturbance.waves.sigma"]
        assert stored["simulation"]["seed"] == drawn[SEED_KEY] == t.seed
        assert stored["controller"]["type"] == t.variant.split("=")[1]
        assert stored["simulation"]["duration"] == 2.0
    assert [(t.draw, t.variant) for t in tasks] == [(d, v) for d in range(DRAWS)
                                                    for v in VARIANTS]


def test_acceptance_bounds_of_case_1_by_hand():
    b = acceptance_bounds(load_scenario("case1_spiral").scenario)
    assert [b[k] for k in DOCKING_METRICS] == [0.01] * 3 + [0.005] * 3
    # |w| <= 1.1 * 0.5 m/s, the tightest of velocity_max = [1.5, 1.0, 0.5]
    assert b["violation_velocity"] == pytest.approx(0.05, rel=1e-12)
    assert b["fallbacks"] == pytest.approx(0.01 * 5001)  # 500 s at 0.1 s: 5001 steps


def test_success_needs_a_complete_run_docked_within_every_bound():
    bounds = acceptance_bounds(load_scenario("case1_spiral").scenario)
    metrics = {"complete": True, **{k: 0.5 * bounds[k] for k in DOCKING_METRICS}}
    row = RunRow(status="done", metrics=metrics)
    assert succeeded(row, bounds)
    assert not succeeded(dataclasses.replace(row, status=FAILED), bounds)
    assert not succeeded(dataclasses.replace(row, metrics=metrics | {"complete": False}),
                         bounds)
    assert not succeeded(dataclasses.replace(row, metrics=metrics
                                             | {"docking_error_psi": 0.0051}), bounds)
    assert not succeeded(dataclasses.replace(row, metrics=metrics
                                             | {"docking_error_y": math.nan}), bounds)


# ---------------------------------------------------------------------------------------
# The study on local processes


def test_summary_has_one_row_per_run_with_the_drawn_values_and_variant(local):
    res, out = local
    assert res.failed == [] and res.skipped == 0 and res.draws == DRAWS
    assert res.keys == KEYS and res.variants == VARIANTS
    assert len(list((out / "runs").glob("*.h5"))) == len(res.rows) == DRAWS * 2
    with open(out / "summary.csv", newline="") as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == DRAWS * 2
    assert list(table[0])[:6] == ["draw", "variant", "seed", *KEYS]
    for line in table:
        run = read_log(line["log"])  # the values checked against the log's own scenario
        stored = tomllib.loads(run.metadata["scenario"])
        assert run.complete and line["status"] == "done"
        assert float(line["controller.R"]) == stored["controller"]["R"]
        assert float(line["disturbance.waves.sigma"]) == stored["disturbance"]["waves"]["sigma"]
        assert int(line[SEED_KEY]) == int(line["seed"]) == stored["simulation"]["seed"]
        assert line["variant"] == f"controller.type={stored['controller']['type']}"
        assert 0.02 <= stored["controller"]["R"] <= 0.2
        expected = summarize(run)
        for key in ("rms_error", "docking_error_x", "docking_error_psi", "fallbacks"):
            assert float(line[key]) == pytest.approx(float(expected[key]), rel=1e-15)
    # both variants of a draw share its plant, waves and values
    for d in range(DRAWS):
        pair = [line for line in table if line["draw"] == str(d)]
        assert {line["variant"] for line in pair} == set(VARIANTS)
        assert len({(line["controller.R"], line["seed"]) for line in pair}) == 1


def test_statistics_are_the_median_and_worst_of_the_csv(local):
    res, out = local
    with open(out / "summary.csv", newline="") as fh:
        table = list(csv.DictReader(fh))
    for stats in res.stats:
        col = [float(line["docking_error_x"]) for line in table
               if line["variant"] == stats.variant]
        assert stats.median["docking_error_x"] == pytest.approx(np.median(col), rel=1e-12)
        assert stats.worst["docking_error_x"] == max(col)
        ok = sum(all(float(line[k]) <= res.bounds[k] for k in DOCKING_METRICS)
                 for line in table if line["variant"] == stats.variant)
        assert stats.runs == DRAWS and stats.successes == ok and stats.failed == 0


def test_robustness_png_has_a_panel_per_metric_and_the_bound_lines(local):
    import matplotlib.image

    res, out = local
    assert res.plot_path == out / "robustness.png"
    assert res.plot_path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = matplotlib.image.imread(res.plot_path)
    assert img.shape[0] > 600 and img.shape[1] > 600 and img[..., :3].std() > 0.05
    fig = robustness_figure(res.rows, res.variants, res.bounds)
    panels = [ax for ax in fig.axes if ax.get_visible()]
    # Case 2 has a workspace and runs with numbers for all of them
    assert [ax.get_ylabel().split(" ")[0] for ax in panels] == list(ROBUSTNESS_METRICS)
    for ax, metric in zip(panels, ROBUSTNESS_METRICS, strict=True):
        assert [t.get_text() for t in ax.get_xticklabels()] == ["type=velocity",
                                                                "type=baseline"]
        lines = [ln for ln in ax.lines if ln.get_gid() == BOUND_GID.format(metric=metric)]
        if metric in res.bounds:
            assert len(lines) == 1
            assert set(lines[0].get_ydata()) == {res.bounds[metric]}
        else:
            assert lines == []
        # every completed run is one dot of its variant's column
        dots = [ln for ln in ax.lines if ln.get_marker() == "o"]
        assert sorted(len(ln.get_xdata()) for ln in dots) == [DRAWS, DRAWS]


def test_a_long_title_is_wrapped_inside_the_figure(local):
    res, _ = local
    keys = ", ".join(f"plant.scale.{k}" for k in ("added_mass", "damping", "inertia",
                                                   "buoyancy", "mass")) + ", simulation.seed"
    fig = robustness_figure(res.rows, res.variants, res.bounds,
                            title=f"case1_spiral: 100 draw(s) of {keys}")
    fig.canvas.draw()
    title = fig.get_suptitle()
    assert "\n" in title and "acceptance bound" in title.replace("\n", " ")
    box = fig._suptitle.get_window_extent()
    width = fig.get_figwidth() * fig.dpi
    assert 0 <= box.x0 and box.x1 <= width  # not cut at either edge
    # the panels sit below the title's lines
    assert max(ax.get_window_extent().y1 for ax in fig.axes if ax.get_visible()) <= box.y0


def test_rerun_reuses_every_finished_run_without_running_it(local, tmp_path):
    res, out = local
    copy = tmp_path / "again"
    shutil.copytree(out, copy)
    mtimes = {p.name: p.stat().st_mtime_ns for p in (copy / "runs").glob("*.h5")}
    again = _study(copy)
    assert again.skipped == len(again.rows) == DRAWS * 2
    assert {r.status for r in again.rows} == {REUSED}
    assert {p.name: p.stat().st_mtime_ns for p in (copy / "runs").glob("*.h5")} == mtimes
    for r, first in zip(again.rows, res.rows, strict=True):
        assert r.log != first.log and r.values == first.values
        assert same_metrics(r.metrics, first.metrics)
    # one more draw: the first three are reused, only the new one (both variants) runs
    more = _study(copy, draws=DRAWS + 1)
    assert more.skipped == DRAWS * 2
    assert [r.status for r in more.rows[-2:]] == ["done", "done"]


def test_a_diverging_variant_is_reported_and_the_other_runs_finish(tmp_path):
    # Ts = 5 s with one RK4 step per interval passes validation, but the integrator is
    # unstable at that step and the pitch diverges on the first interval (as in test_sweep)
    res = _study(tmp_path, draws=2, seeds_vary=False,
                 compare=["simulation.Ts=5.0", "simulation.substeps=1"])
    by_variant = {v: [r for r in res.rows if r.variant == v] for v in res.variants}
    ok, bad = by_variant.values()
    assert [r.status for r in ok] == ["done", "done"]
    assert all(read_log(r.log).complete for r in ok)
    assert all(r.status == FAILED and "theta" in r.reason for r in bad)
    assert sorted(name for name, _ in res.failed) == ["draw000_5.0_1", "draw001_5.0_1"]
    assert [s.failed for s in res.stats] == [0, 2] and res.stats[1].successes == 0
    assert all(math.isnan(v) for v in res.stats[1].median.values())
    with open(res.csv_path, newline="") as fh:
        assert [line["status"] for line in csv.DictReader(fh)] == ["done", FAILED] * 2


# ---------------------------------------------------------------------------------------
# Dask


@pytest.fixture(scope="module")
def dask_cluster():
    distributed = pytest.importorskip("dask.distributed")
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                       host="127.0.0.1", dashboard_address=None)
    yield cluster
    cluster.close()


def test_dask_cluster_gives_the_same_metrics_as_local_processes(local, dask_cluster,
                                                                tmp_path):
    res, _ = local
    on_dask = _study(tmp_path / "dask", workers=None,
                     scheduler=dask_cluster.scheduler_address)
    assert on_dask.failed == [] and on_dask.skipped == 0
    assert len(list((tmp_path / "dask" / "runs").glob("*.h5"))) == DRAWS * 2
    for r, ref in zip(on_dask.rows, res.rows, strict=True):
        assert r.status == "done" and r.values == ref.values
        assert same_metrics(physics(r.metrics), physics(ref.metrics))
        np.testing.assert_array_equal(read_log(r.log).eta, read_log(ref.log).eta)
    # the draws differ from each other, so the check above is not vacuous
    assert len({r.metrics["rms_error"] for r in res.rows}) == DRAWS * 2


# ---------------------------------------------------------------------------------------
# Bad input, and the command line


@pytest.mark.parametrize(("args", "names"), [
    (["--vary", "R=0.1"], ["--vary", "controller.R", "LO:HI"]),
    (["--vary", "R0.1:0.2"], ["--vary", "KEY=LO:HI"]),
    (["--vary", "R=0.2:0.1"], ["--vary", "controller.R", "above HI"]),
    (["--vary", "R=a:0.1"], ["--vary", "controller.R", "numbers"]),
    (["--vary", "controller.RR=0.1:0.2"], ["controller.RR", "unknown key"]),
    (["--vary", "tau_max=1:2"], ["--vary", "limits.tau_max", "scalar"]),
    (["--vary", "R=0.1:0.2", "--draws", "0"], ["--draws", "at least 1"]),
    (["--vary", "R=0.1:0.2", "--seed", "-1"], ["--seed"]),
    (["--vary", "R=-1:0.1"], ["controller.R", "positive"]),  # values the schema rejects
    (["--vary", "R=0.1:0.2", "--compare", "controller.type=velocity"], ["--compare"]),
    (["--vary", "R=0.1:0.2", "--compare", "baseline"], ["--compare", "KEY=VALUE"]),
    ([], ["--vary", "KEY=LO:HI"]),
    (["--vary", "R=0.1:0.2", "--set", "solver.name=NOPE"], ["solver.name", "installed"]),
])
def test_bad_input_exits_2_naming_the_option_or_key(args, names, tmp_path):
    out = tmp_path / "never"
    result = invoke("montecarlo", SCENARIO, "--draws", "2", *args, "--set",
                    "simulation.duration=0.5", "-o", out)
    assert result.exit_code == 2, result.output
    for name in names:
        assert name in result.stderr, (name, result.stderr)
    assert "Traceback" not in result.output
    assert not out.exists()  # nothing was launched or written


def test_plant_scale_short_names_draw_the_plant_multipliers(tmp_path):
    tasks = plan_draws(SCENARIO, ["added_mass=0.7:1.3", "buoyancy=0.98:1.02"], 2,
                       tmp_path, overrides=SHORT).tasks
    for t in tasks:
        scale = tomllib.loads(t.text)["plant"]["scale"]
        assert 0.7 <= scale["added_mass"] <= 1.3 and 0.98 <= scale["buoyancy"] <= 1.02
        assert scale["damping"] == scale["inertia"] == 1.0  # not drawn: the default


def test_plan_errors_are_input_errors_before_any_run(tmp_path):
    with pytest.raises(InputError, match="drawn twice"):
        plan_draws(SCENARIO, ["simulation.seed=0:9"], 2, tmp_path, seeds_vary=True)
    with pytest.raises(InputError, match="integer"):
        plan_draws(SCENARIO, ["controller.N=10.5:20"], 2, tmp_path)


def test_cli_prints_success_rate_median_and_worst(local, tmp_path):
    res, out = local
    copy = tmp_path / "cli"
    shutil.copytree(out, copy)
    result = invoke("montecarlo", SCENARIO, "--draws", str(DRAWS), "--seed", "7",
                    *(a for v in VARY for a in ("--vary", v)), "--seeds-vary",
                    "--compare", COMPARE[0], "--set", SHORT[0], "-w", "2", "-o", copy)
    assert result.exit_code == 0, result.output
    text = result.stdout
    assert f"{DRAWS * 2} run(s) reused" in text
    assert "controller.type=velocity" in text and "controller.type=baseline" in text
    for stats in res.stats:
        assert f"{stats.successes}/{DRAWS}" in text
    assert f"{res.stats[0].worst['rms_error']:.3g}" in text
    assert "robustness.png" in text and "summary.csv" in text


def test_help_has_examples_and_the_top_level_help_lists_montecarlo():
    result = invoke("montecarlo", "--help")
    assert result.exit_code == 0
    assert "Examples" in result.stdout and "auvctl montecarlo " in result.stdout
    assert "montecarlo" in invoke("--help").stdout


def test_interrupted_exits_130_and_says_how_to_resume(tmp_path, monkeypatch):
    import auvctl.study

    def interrupted(tasks, workers):
        raise KeyboardInterrupt
        yield

    monkeypatch.setattr(auvctl.study, "_run_local", interrupted)
    result = invoke("montecarlo", SCENARIO, "--draws", "2", "--vary", VARY[0], "--set",
                    "simulation.duration=0.5", "-o", tmp_path / "mc")
    assert result.exit_code == 130
    assert "montecarlo interrupted" in result.stderr and "resumes" in result.stderr


def test_fast_runs_every_draw_with_the_fast_preset(tmp_path):
    # --fast is --set solver.preset=fast: the stored scenario of every run says so
    result = invoke("montecarlo", SCENARIO, "--draws", "1", "--vary", VARY[0], "--fast",
                    "--set", "simulation.duration=0.3", "-o", tmp_path / "fast")
    assert result.exit_code == 0, result.output
    (log,) = (tmp_path / "fast" / "runs").glob("*.h5")
    stored = tomllib.loads(read_log(log).metadata["scenario"])
    assert stored["solver"]["preset"] == "fast"
    assert stored["solver"]["name"] == "DAQP" and stored["solver"]["formulation"] == "condensed"


def _physical(scale: float) -> bool:
    from auvctl.vehicle import added_mass as added_mass_matrix
    from auvctl.vehicle import load_vehicle, rigid_body_mass

    spec = load_vehicle().spec
    M = rigid_body_mass(spec.rigid_body) + scale * added_mass_matrix(spec.added_mass)
    return bool(np.linalg.eigvalsh(M).min() > 0)


def _drawn(task) -> float:
    return {k: v for k, v, _ in task.varied}["plant.scale.added_mass"]


def test_unphysical_draws_are_rejected_and_redrawn_keeping_the_physical_ones(tmp_path):
    """The Naminow-D's M_RB alone is not positive definite, so a small added-mass scale
    gives no physical vehicle. Such a draw is rejected and the next raw draw of the same
    stream is added until --draws physical plants are planned; a physical draw keeps the
    index, values and log name the planner gave it before (when it planned raw draws
    0..N-1 only, the rejected ones as failed runs)."""
    vary, n = ["plant.scale.added_mass=0.5:1.0"], 6
    tasks = plan_draws("case2_test1", vary, n, tmp_path, seed=1,
                       overrides=["simulation.duration=1"]).tasks
    rejected = [t for t in tasks if t.rejected]
    run = [t for t in tasks if not t.rejected]
    assert len(run) == n and rejected  # some raw draws in 0..N-1 are unphysical
    for t in rejected:
        assert not _physical(_drawn(t))
        assert "not a physical plant" in t.rejected and "positive definite" in t.rejected
    # the raw indices are 0, 1, ...: the first N as before, then the replacements
    raw = [t.draw for t in tasks]
    assert raw == list(range(len(tasks)))
    assert max(raw) == n + len(rejected) - 1
    # the old planner's values: raw draw i from default_rng([seed, i]), whatever N is
    old = draw_values([Vary("plant.scale.added_mass", 0.5, 1.0)], len(tasks), seed=1)
    for t in tasks:
        assert _drawn(t) == old[t.draw]["plant.scale.added_mass"]
        assert Path(t.log).name == f"draw{t.draw:03d}.h5"
        assert _physical(old[t.draw]["plant.scale.added_mass"]) == (not t.rejected)


def test_a_range_of_almost_no_physical_plant_is_one_message():
    with pytest.raises(InputError, match=r"--vary: only \d+ of 30 draws give a physical"):
        plan_draws("case2_test1", ["plant.scale.added_mass=0.5:0.62"], 3, Path("unused"),
                   seed=1)


def test_a_rejected_draw_is_reported_and_left_out_of_the_success_rate(tmp_path):
    from auvctl.montecarlo import run_montecarlo
    from auvctl.study import REJECTED

    res = run_montecarlo("case2_test1", vary=["plant.scale.added_mass=0.5:1.0"], draws=3,
                         seed=1, overrides=["simulation.duration=1"], workers=2,
                         outdir=tmp_path / "mc")
    rejected = [r for r in res.rows if r.status == REJECTED]
    assert rejected and res.draws == 3 and res.stats[0].runs == 3
    assert [d for d, _ in res.rejected] == [r.draw for r in rejected]
    for r in res.rows:
        if r.status == REJECTED:
            assert "not a physical plant" in r.reason and not Path(r.log).exists()
        else:
            assert r.status != FAILED, r.reason
    assert not res.failed
    with open(res.csv_path, newline="") as fh:
        lines = list(csv.DictReader(fh))
    assert [line["status"] for line in lines].count(REJECTED) == len(rejected)
    assert all("positive definite" in line["reason"] for line in lines
               if line["status"] == REJECTED)
    # the same study through the CLI (every run reused): exit 0, the rejections said
    result = invoke("montecarlo", "case2_test1", "--draws", "3", "--seed", "1", "--vary",
                    "plant.scale.added_mass=0.5:1.0", "--set", "simulation.duration=1",
                    "-w", "1", "-o", tmp_path / "mc")
    assert result.exit_code == 0, result.output
    k = len(rejected)
    assert (f"{k} of {3 + k} draws were no physical vehicle (M not positive definite) and "
            "were redrawn") in " ".join(result.stdout.split())
