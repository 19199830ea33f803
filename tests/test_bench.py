"""The benchmark: the replay feeds the logged sequence, the report's figures, the solver
comparison, the replay cache and the command's errors. No test asserts a time."""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path

import cvxpy as cp
import h5py
import numpy as np
import pytest
from cli_helpers import invoke, no_traceback

from auvctl.bench import (
    AGREEMENT_TOLERANCE,
    ReplayRun,
    Variant,
    agreement,
    load_bench_scenario,
    load_replay,
    median_over_repeats,
    replay_controller,
    replay_variant,
    resolve_solvers,
    run_bench,
    step_statistics,
)
from auvctl.controller.base import ControlStep, SolveStatus
from auvctl.controller.solve import qp_solvers

SHORT = ["simulation.duration=3"]  # 30 control steps, 31 rows

# Case 2 with a 0.5 m first leg (2 s at 0.25 m/s: rows k = 0..20 on the trajectory), then a
# docking transition of 0.3 m at 0.5 m/s: t_s = 0.3 / (0.1 * 0.5) = 6 steps, so rows with
# k - 20 = 1..5 are in transition and k = 26..30 hold the docking pose.
PHASED = [
    *SHORT,
    "reference.points=[[0.0, 0.0, 0.0], [0.5, 0.0, 0.0]]",
    "reference.docking.pose=[0.5, 0.3, 0.0, 0.0, 0.0, 0.0]",
    "reference.docking.speed=0.5",
]
PHASE_ROWS = {"trajectory": 21, "transition": 5, "hold": 5}


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory) -> Path:
    """A short real run of Case 2, Test 1 written by `auvctl simulate`."""
    path = tmp_path_factory.mktemp("bench") / "run.h5"
    result = invoke("simulate", "case2_test1", "--set", SHORT[0], "--quiet", "-o", path)
    assert result.exit_code == 0, result.output
    return path


def logged(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """States and inputs read straight from the HDF5 file (not through auvctl.log)."""
    with h5py.File(path, "r") as f:
        x = np.hstack((f["state/eta"][()], f["state/nu"][()]))
        tau = f["input/tau"][()]
    return x, tau


class Recorder:
    """A controller that records what it is given and returns a fixed input."""

    qp_names = ()
    horizon = 1

    def __init__(self):
        self.seen: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]] = []

    def step(self, k, t, x, x_prev, tau_prev) -> ControlStep:
        self.seen.append((k, x.copy(), x_prev.copy(), tau_prev.copy()))
        return ControlStep(tau=np.full(6, 1e6), desired=np.zeros(6), reachable=np.zeros(6))


# ---------------------------------------------------------------------------------------
# the replay


def test_replay_feeds_exactly_the_logged_states_and_inputs(sim_log):
    loaded = load_bench_scenario(None, from_log=sim_log)
    replay = load_replay(loaded, from_log=sim_log)
    rec = Recorder()
    replay_controller(rec, replay)
    x, tau = logged(sim_log)
    assert [s[0] for s in rec.seen] == list(range(len(x)))
    for k, xk, xp, tp in rec.seen:
        np.testing.assert_array_equal(xk, x[k])
        # docs/conventions.md#time: x(-1) = x(0), tau(-1) = 0; tau(k-1) is the LOGGED input, not the
        # recorder's own (absurd) 1e6 N
        np.testing.assert_array_equal(xp, x[k - 1] if k else x[0])
        np.testing.assert_array_equal(tp, tau[k - 1] if k else np.zeros(6))


def test_replaying_the_default_path_reproduces_the_logged_inputs(sim_log):
    loaded = load_bench_scenario(None, from_log=sim_log)
    replay = load_replay(loaded, from_log=sim_log)
    _, tau = logged(sim_log)
    # the check could fail: the logged input moves by much more than the tolerance
    assert np.ptp(tau, axis=0).max() > 1.0
    run = replay_variant(replay, Variant("CLARABEL", "sparse"))
    np.testing.assert_allclose(run.tau, tau, rtol=0, atol=1e-6)


def test_steps_limits_the_replay_to_the_first_rows(sim_log):
    loaded = load_bench_scenario(None, from_log=sim_log)
    replay = load_replay(loaded, from_log=sim_log, steps=7)
    x, tau = logged(sim_log)
    assert replay.n == 7
    np.testing.assert_array_equal(replay.x, x[:7])
    np.testing.assert_array_equal(replay.tau, tau[:7])


def test_replay_log_is_cached_and_reused_only_for_the_same_scenario(tmp_path):
    quick = ["simulation.duration=1"]  # 11 rows
    loaded = load_bench_scenario("case2_test1", quick)
    first = load_replay(loaded, cache_dir=tmp_path)
    assert not first.reused
    assert Path(first.source) == tmp_path / "bench-replay-case2_test1.h5"
    again = load_replay(loaded, cache_dir=tmp_path)
    assert again.reused
    np.testing.assert_array_equal(again.x, first.x)
    # a shorter replay of the same scenario reuses the longer log
    assert load_replay(loaded, steps=5, cache_dir=tmp_path).reused
    other = load_bench_scenario("case2_test1", [*quick, "simulation.seed=7"])
    assert not load_replay(other, cache_dir=tmp_path).reused


def test_a_cache_shorter_than_the_replay_is_simulated_again(tmp_path):
    loaded = load_bench_scenario("case2_test1", ["simulation.duration=1"])
    short = load_replay(loaded, steps=4, cache_dir=tmp_path)
    assert not short.reused and short.n == 4
    full = load_replay(loaded, cache_dir=tmp_path)
    assert not full.reused and full.n == 11
    # the first rows of the short and the full run are the same run
    np.testing.assert_array_equal(full.x[:4], short.x)


# ---------------------------------------------------------------------------------------
# figures


def test_statistics_of_a_hand_made_run():
    n = 101
    step = np.full(n, 2e-3)
    step[-1] = 0.1  # one slow step
    gov_status = np.where(np.arange(n) % 2 == 0, int(SolveStatus.SKIPPED),
                          int(SolveStatus.OPTIMAL)).astype(np.int8)
    gov_time = np.where(gov_status == int(SolveStatus.SKIPPED), 0.0, 5e-4)
    mpc_time = np.full(n, 1e-3)
    run = ReplayRun(
        label="hand", build_s=0.0, step_s=step, update_s=step - gov_time - mpc_time,
        tau=np.zeros((n, 6)),
        qp={
            "governor": {"status": gov_status, "fallback": np.zeros(n, np.int8),
                         "iterations": np.full(n, 4), "time": gov_time,
                         "calls": (gov_status != 4).astype(int), "solver_time": gov_time},
            "mpc": {"status": np.zeros(n, np.int8), "fallback": np.zeros(n, np.int8),
                    "iterations": np.arange(n), "time": mpc_time,
                    "calls": np.ones(n, int), "solver_time": mpc_time},
        },
        degraded=np.zeros(n, bool),
    )
    mask = np.arange(n) >= 1  # 100 steps: 99 of 2 ms and one of 100 ms
    st = step_statistics(run, mask).to_dict()
    assert st["steps"] == 100
    s = st["step_ms"]
    assert s["median"] == pytest.approx(2.0)
    assert s["max"] == pytest.approx(100.0)
    # linear interpolation at rank 0.99 * 99 = 98.01 between 2 ms and 100 ms
    assert s["p99"] == pytest.approx(2.0 + 0.01 * 98.0)
    # rows 1..100: the odd rows (50 of them) solved the governor
    assert st["governor_skipped_fraction"] == pytest.approx(0.5)
    assert st["qp"]["governor"]["time_ms"]["median"] == pytest.approx(0.5)
    assert st["qp"]["governor"]["calls"] == 50
    assert st["qp"]["mpc"]["iterations"]["median"] == pytest.approx(50.5)  # of 1..100
    assert st["fallbacks"] == 0


def test_agreement_is_the_largest_difference_relative_to_tau_max():
    tau_max = np.array([600.0, 600, 600, 300, 300, 300])
    ref = np.zeros((3, 6))
    tau = ref.copy()
    tau[1, 1] = 3.0  # 3 N of 600 N: 5e-3
    tau[2, 4] = -0.6  # 0.6 N m of 300 N m: 2e-3
    a = agreement(tau, ref, tau_max, ["a", "b", "c"]).to_dict()
    assert a["max_abs"] == pytest.approx(3.0)
    assert a["max_rel"] == pytest.approx(5e-3)
    assert (a["step"], a["phase"]) == (1, "b")
    assert a["within_tolerance"] is False
    assert agreement(ref, ref, tau_max).to_dict()["within_tolerance"] is True


def test_median_over_repeats_is_taken_per_figure():
    trees = [{"a": 1.0, "b": {"c": 3, "d": None}, "label": "x", "ok": True},
             {"a": 4.0, "b": {"c": 5, "d": 2.0}, "label": "x", "ok": True},
             {"a": 2.0, "b": {"c": 4, "d": None}, "label": "x", "ok": True}]
    m = median_over_repeats(trees)
    assert m == {"a": 2.0, "b": {"c": 4, "d": 2.0}, "label": "x", "ok": True}


def check_times(d: dict) -> None:
    values = [d["median"], d["p90"], d["p99"], d["max"]]
    assert all(v is not None and v >= 0 for v in values)
    assert d["median"] <= d["p90"] <= d["p99"] <= d["max"]


def test_bench_command_writes_every_figure(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the replay cache goes to ./outputs
    out = tmp_path / "bench.json"
    args = [a for item in PHASED for a in ("--set", item)]
    result = invoke("bench", "case2_test1", *args, "--repeat", "2", "-o", out)
    no_traceback(result)
    assert result.exit_code == 0, result.output
    assert "report written to" in result.output
    assert (tmp_path / "outputs" / "bench-replay-case2_test1.h5").exists()
    report = json.loads(out.read_text())
    for key in ("report_version", "scenario", "replay", "repeat", "variants", "skipped",
                "simulate", "plant", "shares", "machine"):
        assert key in report
    assert report["repeat"] == 2
    assert report["replay"]["phases"] == PHASE_ROWS
    assert report["replay"]["timed_steps"] == sum(PHASE_ROWS.values()) - 1

    (v,) = report["variants"]  # the scenario's solver is the reference itself
    assert (v["solver"], v["formulation"], v["reference"]) == ("CLARABEL", "sparse", True)
    assert len(v["repeats"]) == 2
    assert v["build_ms"] > 0 and v["first_step_ms"] > 0
    assert set(v["first_solve_ms"]) == {"governor", "mpc"}
    # step 0 is reported apart: the trajectory phase has 20 timed steps
    assert {p: st["steps"] for p, st in v["phases"].items()} == {
        "trajectory": 20, "transition": 5, "hold": 5}
    for st in [v["overall"], *v["phases"].values()]:
        check_times(st["step_ms"])
        check_times(st["update_ms"])
        check_times(st["qp"]["mpc"]["time_ms"])
        assert st["qp"]["mpc"]["iterations"]["median"] >= 1
        assert st["qp"]["mpc"]["iterations"]["p99"] >= st["qp"]["mpc"]["iterations"]["median"]
        assert 0.0 <= st["governor_skipped_fraction"] <= 1.0
        assert st["fallbacks"] == 0  # a clean short run: every QP answered
        assert st["qp"]["mpc"]["solved_fraction"] == 1.0
    # the overall figures are those of the phases' steps together, step 0 (the compile)
    # left out
    assert v["overall"]["steps"] == 20 + 5 + 5
    assert v["agreement"]["max_abs"] == 0.0
    # the run was made by this same controller: the replay reproduces it
    assert v["log_agreement"]["max_abs"] <= 1e-6

    sim = report["simulate"]
    assert sim["exit_code"] == 0 and sim["complete"] is True
    assert sim["rows"] == 31 and sim["simulated_s"] == pytest.approx(3.0)
    assert sim["wall_s"] > 0
    assert sim["real_time_factor"] == pytest.approx(sim["simulated_s"] / sim["wall_s"])
    assert sim["peak_rss_mb"] > 0 and sim["log_mb"] > 0
    check_times(sim["step_ms"])

    # the plant on the replayed intervals, the plant runs use and the numpy reference path
    pl = report["plant"]
    assert pl["intervals"] == {"plant": 30, "numpy": 30}
    for key in ("interval_ms", "numpy_interval_ms"):
        check_times(pl[key])
    assert pl["ratio_to_numpy"] > 0
    # the compiled kernel reproduces the numpy path to the bit (no numba: it is that path)
    assert pl["max_abs_difference"] == 0.0
    assert "per interval" in result.output and "the numpy reference path" in result.output

    # a whole run in parts: disjoint parts of one measured total, so they cannot exceed
    # it, and with the measured remainder ("other") the shares sum to one
    sh = report["shares"]
    assert sh["rows"] == 31
    assert set(sh["seconds"]) == {"build", "controller_update", "controller_governor",
                                  "controller_mpc", "plant", "log", "other"}
    assert all(v >= 0 for v in sh["seconds"].values()), sh["seconds"]
    assert sum(sh["seconds"].values()) == pytest.approx(sh["total_s"], rel=1e-9)
    assert sum(sh["shares"].values()) == pytest.approx(1.0, abs=1e-9)
    assert sh["seconds"]["plant"] == pytest.approx(30 * sh["plant_interval_ms"] / 1e3)
    assert "a whole run in this process" in result.output

    m = report["machine"]
    assert m["cores"] == os.cpu_count()
    assert m["python"] == platform.python_version()
    assert m["versions"]["cvxpy"] == cp.__version__
    assert m["cpu"] and m["date"]


def test_solvers_side_by_side_agree_with_the_default_path(tmp_path):
    if "DAQP" not in qp_solvers():
        pytest.skip("DAQP is not installed")
    report = run_bench("case2_test1", overrides=SHORT, solvers=["clarabel", "daqp"],
                       formulations=["condensed"], interfaces=["cvxpy", "direct"], steps=20,
                       simulate=False, cache_dir=tmp_path).to_dict()
    labels = [v["label"] for v in report["variants"]]
    # the direct interface exists for DAQP on the condensed QPs only
    assert labels == ["CLARABEL/sparse", "CLARABEL/condensed", "DAQP/condensed",
                      "DAQP/condensed/direct"]
    fastest = min(v["overall"]["step_ms"]["median"] for v in report["variants"])
    for v in report["variants"]:
        assert v["overall"]["steps"] == 19
        # the ratio of the variant's median step time to the smallest median
        assert v["ratio_to_fastest"] == pytest.approx(v["overall"]["step_ms"]["median"]
                                                      / fastest, rel=1e-12)
        a = v["agreement"]
        # the same QPs in another form and another solver: the same plans
        assert a["max_rel"] <= AGREEMENT_TOLERANCE, v["label"]
        assert a["within_tolerance"]
    # an active-set solver reports its iterations as well
    assert report["variants"][2]["overall"]["qp"]["mpc"]["iterations"]["median"] >= 1


def _missing_solver() -> str | None:
    from cvxpy.reductions.solvers.defines import QP_SOLVERS

    missing = [s for s in QP_SOLVERS if s not in cp.installed_solvers()]
    return missing[0] if missing else None


def test_a_solver_that_is_not_installed_is_skipped(tmp_path, monkeypatch):
    name = _missing_solver()
    if name is None:
        pytest.skip("every CVXPY QP solver is installed")
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "b.json"
    result = invoke("bench", "case2_test1", "--set", SHORT[0], "--steps", "5",
                    "--solvers", f"clarabel,{name.lower()}", "--no-simulate", "-o", out)
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    assert report["skipped"] == [{"solver": name, "reason": "not installed"}]
    assert [v["solver"] for v in report["variants"]] == ["CLARABEL"]
    assert report["simulate"] is None
    assert f"skipped {name}: not installed" in result.output


def test_resolve_solvers_keeps_the_order_and_drops_duplicates():
    usable, skipped = resolve_solvers(["clarabel", "CLARABEL", " clarabel "])
    assert usable == ["CLARABEL"] and skipped == []


@pytest.mark.parametrize("args, message", [
    (["--solvers", "clarabel,notasolver"], "NOTASOLVER: not a CVXPY solver"),
    (["--solvers", ","], "no solver given"),
    (["--formulation", "dense"], "dense"),
    (["--interface", "direct", "--solvers", "clarabel"], "the direct interface exists for"),
    (["--steps", "1"], "--steps"),
    (["--repeat", "0"], "--repeat"),
    (["--set", "controller.N=1"], "controller.N"),
    (["--set", "nonsense"], "expected KEY=VALUE"),
    (["--from-log", "no/such/log.h5"], "log file not found"),
])
def test_bad_options_exit_2_with_a_message(args, message, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = invoke("bench", *args, "--no-simulate", "-o", tmp_path / "b.json")
    no_traceback(result)
    assert result.exit_code == 2, result.output
    assert message in " ".join(result.output.split())
    assert not (tmp_path / "b.json").exists()
    assert not (tmp_path / "outputs").exists()  # nothing simulated before the error


def test_scenario_and_from_log_together_exit_2(sim_log, tmp_path):
    result = invoke("bench", "case2_test1", "--from-log", sim_log, "--no-simulate",
                    "-o", tmp_path / "b.json")
    no_traceback(result)
    assert result.exit_code == 2
    assert "not both" in result.output


def test_output_that_is_a_folder_exits_2(tmp_path):
    result = invoke("bench", "case2_test1", "--no-simulate", "-o", tmp_path)
    no_traceback(result)
    assert result.exit_code == 2
    assert "is a folder" in result.output


def test_from_log_replays_the_given_log(sim_log, tmp_path):
    out = tmp_path / "b.json"
    result = invoke("bench", "--from-log", sim_log, "--steps", "6", "--no-simulate",
                    "-o", out)
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    assert report["replay"]["from_log"] is True
    assert report["replay"]["log"] == str(sim_log)
    assert report["replay"]["rows"] == 6
    assert report["scenario"]["name"] == "case2_test1"


def test_help_has_examples():
    result = invoke("bench", "--help")
    assert result.exit_code == 0
    assert "Examples" in result.stdout


def test_every_solve_call_is_counted_inside_its_step(sim_log):
    loaded = load_bench_scenario(None, from_log=sim_log)
    replay = load_replay(loaded, from_log=sim_log, steps=10)
    run = replay_variant(replay, Variant("CLARABEL", "sparse"))
    gov, mpc = run.qp["governor"], run.qp["mpc"]
    solved = gov["status"] != int(SolveStatus.SKIPPED)
    assert solved[0]  # nothing is known to be reachable before the first step
    np.testing.assert_array_equal(gov["calls"], solved.astype(int))
    assert mpc["calls"].min() >= 1
    # the solves happen inside the step: the rest of the step is not negative
    assert np.all(run.update_s >= 0)
    assert np.all(gov["time"] + mpc["time"] <= run.step_s)


def test_a_failing_simulate_keeps_the_replay_report_and_exits_1(tmp_path, monkeypatch):
    import sys

    monkeypatch.chdir(tmp_path)
    false = Path("/bin/false")
    if not false.exists():
        pytest.skip("no /bin/false")
    # the child "python" exits 1 at once, writing no log
    monkeypatch.setattr(sys, "executable", str(false))
    out = tmp_path / "b.json"
    result = invoke("bench", "case2_test1", "--set", SHORT[0], "--steps", "4", "-o", out)
    no_traceback(result)
    assert result.exit_code == 1, result.output
    assert "simulate subprocess failed" in " ".join(result.output.split())
    report = json.loads(out.read_text())
    assert report["variants"][0]["overall"]["steps"] == 3
    assert report["simulate"]["exit_code"] == 1
    assert report["simulate"]["error"]


def test_run_shares_time_the_estimator_when_the_scenario_has_one():
    """With the EKF on, a whole run's parts include the estimator's updates: its seconds
    are the sum of the per-step times whose median and p99 the bench reports, and the
    parts still add up to the measured total."""
    from auvctl.bench import run_shares
    from auvctl.scenario import load_scenario

    loaded = load_scenario("case1_sensors", ["simulation.duration=2"])
    sh = run_shares(loaded, 21).to_dict()
    est = sh["estimator_step_ms"]
    assert 0 < est["median"] <= est["p99"]
    assert sh["seconds"]["estimator"] >= 21 * est["median"] / 1e3 * 0.5
    assert sh["seconds"]["estimator"] <= 21 * est["p99"] / 1e3 + 1e-12
    assert sum(sh["seconds"].values()) == pytest.approx(sh["total_s"], rel=1e-9)
    # no estimator: no such part
    plain = run_shares(load_scenario("case2_test1", ["simulation.duration=1"]), 11).to_dict()
    assert plain["estimator_step_ms"] is None and "estimator" not in plain["seconds"]
