"""The rest of the tool with a vehicle with thrusters (the BlueROV2 Heavy's hold of
tests/data): the run's limits as they apply, the known faults told outside the simulator,
the bench's replay of the forces and of the thruster plant, the figures, ``validate``,
``sweep --param R`` and ``montecarlo --compare controller.type=pid``. Short runs."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import invoke, no_traceback

from auvctl.bench import load_bench_scenario, load_replay, replay_controller, replay_variant
from auvctl.bench.plant import _ReplayPlant, _timed
from auvctl.bench.variants import Variant
from auvctl.controller.base import ControlStep
from auvctl.faults import FaultSettings, KnownFaults
from auvctl.log import read_log, write_log
from auvctl.metrics import summarize
from auvctl.run import run_scenario
from auvctl.scenario import load_scenario
from auvctl.vehicle import load_vehicle

HOLD = Path(__file__).resolve().parent / "data" / "bluerov2_heavy_hold.toml"
#: T1 dead from 1 s (known to the controller), T6 weakened from 1.5 s (unknown)
FAULTS = ("faults=[{thruster = 1, t = 1.0, bounds = [0.0, 0.0], known = true}, "
          "{thruster = 6, t = 1.5, bounds = [-10.0, 10.0]}]")
SHORT = "simulation.duration=2"


@pytest.fixture(scope="module")
def fault_log(tmp_path_factory) -> Path:
    """2 s of the hold with the two faults, written by ``auvctl simulate`` (Clarabel)."""
    path = tmp_path_factory.mktemp("thr") / "hold.h5"
    result = invoke("simulate", HOLD, "--set", SHORT, "--set", FAULTS, "-q", "-o", path)
    assert result.exit_code == 0, result.output
    return path


# ---------------------------------------------------------------------------------------
# the run's limits and its known faults


def test_a_thruster_run_has_no_tau_max_in_its_limits(fault_log):
    # the thrusters' bounds bound the input: the default tau_max (600 N) applies to nothing
    res = read_log(fault_log)
    assert "tau_max" not in res.metadata["limits"]
    assert res.metadata["limits"]["theta_max"] == 1.0
    assert res.metadata["thrusters"]["f_max"] == [50.0] * 8
    fresh = run_scenario(load_scenario(HOLD, ["simulation.duration=0.3"]))
    assert "tau_max" not in fresh.metadata["limits"]
    m = summarize(res)
    assert np.isnan(m["violation_tau_force"]) and m["violation_thrust"] < 1e-9


def test_a_tau_box_run_keeps_its_tau_max(tmp_path):
    loaded = load_scenario("case2_test1", ["simulation.duration=0.3",
                                           "limits.tau_max=[500, 500, 500, 250, 250, 250]"])
    res = run_scenario(loaded)
    assert res.metadata["limits"]["tau_max"] == [500.0] * 3 + [250.0] * 3
    back = read_log(write_log(res, tmp_path / "c2.h5"))
    assert back.metadata["limits"] == res.metadata["limits"]


def test_known_faults_strike_at_their_steps_as_simulate_tells_them():
    """A known fault at its first step ``k Ts >= t`` (a decimal time on its step), a later
    one of the same thruster winning, the faults of skipped steps with the next one,
    unknown ones never."""
    thr = load_vehicle("bluerov2_heavy").thrusters
    faults = [FaultSettings(thruster=2, t=0.3, bounds=[-5.0, 5.0], known=True),
              FaultSettings(thruster=2, t=0.7, bounds=[0.0, 0.0], known=True),
              FaultSettings(thruster=4, t=0.25, bounds=[0.0, 0.0], known=False),
              FaultSettings(thruster=5, t=0.5, bounds=[-1.0, 2.0], known=True)]
    kf = KnownFaults(faults, 0.1, thr)
    assert not kf.strike(2)
    assert kf.strike(3) and (kf.lo[1], kf.hi[1]) == (-5.0, 5.0)
    assert kf.lo[3] == thr.f_min[3]  # the unknown fault is the plant's only
    assert not kf.strike(4)
    assert kf.strike(9)  # steps 5 and 7 skipped: both faults now
    assert (kf.lo[1], kf.hi[1]) == (0.0, 0.0) and (kf.lo[4], kf.hi[4]) == (-1.0, 2.0)
    assert not kf.strike(10) and not kf.pending

    class Told:
        def __init__(self):
            self.calls = []

        def set_input_bounds(self, lo, hi):
            self.calls.append((lo, hi))

    told, kf = Told(), KnownFaults(faults, 0.1, thr)
    for k in range(12):
        kf.tell(told, k)
    assert len(told.calls) == 3  # steps 3, 5 and 7
    lo, hi = told.calls[-1]
    assert lo is not kf.lo and (lo[1], hi[1], lo[4], hi[4]) == (0.0, 0.0, -1.0, 2.0)


# ---------------------------------------------------------------------------------------
# the bench


class Recorder:
    """Records the previous input it is given; answers with absurd forces."""

    qp_names = ()
    horizon = 1

    def __init__(self):
        self.prev: list[np.ndarray] = []
        self.bounds: list[tuple[int, np.ndarray]] = []

    def set_input_bounds(self, lo, hi):
        self.bounds.append((len(self.prev), hi.copy()))

    def step(self, k, t, x, x_prev, u_prev) -> ControlStep:
        self.prev.append(u_prev.copy())
        return ControlStep(tau=np.zeros(6), desired=np.zeros(6), reachable=np.zeros(6),
                           thrust=np.full(8, 1e6))


def test_the_replay_feeds_the_logged_forces_and_tells_the_known_fault(fault_log):
    res = read_log(fault_log)
    loaded = load_bench_scenario(None, from_log=fault_log)
    replay = load_replay(loaded, from_log=fault_log)
    assert replay.thrust.shape == (21, 8)
    rec = Recorder()
    run = replay_controller(rec, replay)
    # F(k-1) as logged (F(-1) = 0), never the controller's own 1e6 N
    np.testing.assert_array_equal(rec.prev[0], np.zeros(8))
    for k in range(1, 21):
        np.testing.assert_array_equal(rec.prev[k], res.thrust[k - 1])
    assert np.all(run.thrust == 1e6) and run.u is run.thrust
    # the known fault (T1 dead at 1 s) told before step 10, once; the unknown one never
    assert [k for k, _ in rec.bounds] == [10] and rec.bounds[0][1][0] == 0.0


def test_replaying_the_default_path_reproduces_the_logged_forces(fault_log):
    res = read_log(fault_log)
    replay = load_replay(load_bench_scenario(None, from_log=fault_log), from_log=fault_log)
    assert np.ptp(res.thrust, axis=0).max() > 1.0  # the check could fail
    run = replay_variant(replay, Variant("CLARABEL", "sparse"))
    np.testing.assert_allclose(run.thrust, res.thrust, rtol=0, atol=1e-6)
    assert np.all(run.thrust[10:, 0] == 0.0)  # the known fault reached the replay


def test_the_plant_replay_drives_the_thruster_plant_as_the_run(fault_log):
    """The logged commands F(k) through a fresh thruster plant (bounds, lags, the
    faults at their steps) give the logged next states, bit for bit."""
    res = read_log(fault_log)
    replay = load_replay(load_bench_scenario(None, from_log=fault_log), from_log=fault_log)
    np.testing.assert_array_equal(replay.u, res.thrust)
    n = replay.n - 1
    for compiled in (True, False):
        plant = _ReplayPlant(replay.loaded.scenario, load_vehicle("bluerov2_heavy"), compiled)
        sec, out = np.zeros(n), np.zeros((n, 12))
        _timed(plant, replay.x, replay.u, range(n), sec, out)
        np.testing.assert_array_equal(out, res.x[1:])
        # the unknown fault (T6 within +-10 N from 1.5 s) is the plant's
        assert plant.plant.thrust_hi[5] == 10.0 and plant.plant.thrust_hi[0] == 0.0


def test_bench_of_the_bluerov2_heavy_reports_both_paths(tmp_path, monkeypatch):
    """``auvctl bench`` of the eight-thruster vehicle: the CVXPY/Clarabel path and the
    fast path (DAQP direct) side by side, their step times, the agreement of the forces
    relative to the thrusters' bounds, the vehicle in the report."""
    import json

    monkeypatch.chdir(tmp_path)
    out = tmp_path / "bench.json"
    result = invoke("bench", HOLD, "--set", SHORT, "--solvers", "clarabel,daqp",
                    "--formulation", "both", "--interface", "both", "--no-simulate",
                    "-o", out)
    no_traceback(result)
    assert result.exit_code == 0, result.output
    assert "(BlueROV2 Heavy, 8 thrusters)" in result.output and "|ΔF|" in result.output
    report = json.loads(out.read_text())
    assert report["report_version"] == 4
    assert report["scenario"]["vehicle"] == "BlueROV2 Heavy"
    assert report["scenario"]["thrusters"] == 8
    labels = [v["label"] for v in report["variants"]]
    assert labels[0] == "CLARABEL/sparse" and "DAQP/condensed/direct" in labels
    for v in report["variants"]:
        if v["label"].startswith("DAQP"):
            assert v["agreement"]["within_tolerance"], v["label"]
        assert v["overall"]["step_ms"]["median"] > 0 and v["overall"]["step_ms"]["p99"] > 0
    ref = report["variants"][0]
    assert ref["log_agreement"]["max_rel"] < 1e-6  # the replay reproduces the log's forces
    assert report["plant"]["max_abs_difference"] == 0.0


# ---------------------------------------------------------------------------------------
# the figures, validate, the studies


def test_every_figure_of_a_thruster_run_renders_without_the_tau_box(fault_log, tmp_path):
    from auvctl.plots import FIGURES, build_figures

    res = read_log(fault_log)
    figs = build_figures([res])
    assert set(figs) == set(FIGURES) - {"fig10_estimate", "fig12_clearance"}
    inputs = figs["fig5_inputs"]
    assert not [ln for ax in inputs.axes for ln in ax.lines if ln.get_gid() == "limit"]
    assert "T F" in inputs._suptitle.get_text()
    # beside a tau-box run the box is the other run's
    c2 = run_scenario(load_scenario("case2_test1", ["simulation.duration=0.5"]))
    both = build_figures([c2, res])["fig5_inputs"]
    lines = [ln for ln in both.axes[0].lines if ln.get_gid() == "limit"]
    assert sorted(ln.get_ydata()[0] for ln in lines) == [-600.0, 600.0]
    assert r"\tau_{max}" in both._suptitle.get_text()
    result = invoke("plot", fault_log, "-o", tmp_path / "figs")
    assert result.exit_code == 0, result.output
    # every figure but the estimate's and the clearance's (no sensors, no obstacles)
    assert len(list((tmp_path / "figs").glob("*.png"))) == len(FIGURES) - 2


def test_validate_shows_the_thrusters_and_the_faults():
    result = invoke("validate", HOLD, "--set", FAULTS)
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())
    assert "thrusters 8 (T1..T8), -40 .. 50 N each, lag 0.03 s" in text
    assert "at t = 1 s: T1 dead, known to the controller" in text
    assert "at t = 1.5 s: T6 bounds [-10, 10] N, unknown to the controller" in text
    plain = invoke("validate", "case2_test1")
    assert plain.exit_code == 0 and "thrusters" not in plain.output


def _csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_sweep_of_R_on_a_thruster_scenario(tmp_path):
    """R is one number for all eight thrusters: a sweep of it runs, its thruster metrics
    reach summary.csv and the figure."""
    from auvctl.sweep import plot_columns, run_sweep

    res = run_sweep(str(HOLD), "R", ["0.2", "2.0"], overrides=["simulation.duration=1",
                                                               "solver.preset=fast"],
                    workers=1, outdir=tmp_path)
    assert not res.failed
    rows = _csv(tmp_path / "summary.csv")
    assert [r["value"] for r in rows] == ["0.2", "2.0"]
    for r in rows:
        assert float(r["violation_thrust"]) == 0.0 and float(r["thrust_energy"]) > 0
        assert r["thrust_rate_T8"] != "" and r["violation_tau_force"] == "nan"
    # a lower weight on the force increments moves the thrusters faster
    assert float(rows[0]["thrust_rate_T1"]) > float(rows[1]["thrust_rate_T1"])
    cols = plot_columns(res.rows)
    assert "thrust_energy" in cols and "violation_tau_force" not in cols


def test_montecarlo_against_the_pid_on_a_thruster_scenario(tmp_path):
    result = invoke("montecarlo", HOLD, "--draws", "1", "--vary",
                    "plant.scale.damping=0.9:1.1", "--compare", "controller.type=pid",
                    "--set", "simulation.duration=1", "--fast", "--workers", "1",
                    "-o", tmp_path)
    no_traceback(result)
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())
    assert "largest violation of the thruster bounds the controller had" in text
    assert "share of steps with a thruster at a bound" in text
    rows = _csv(tmp_path / "summary.csv")
    assert sorted(r["variant"] for r in rows) == ["controller.type=pid",
                                                  "controller.type=velocity"]
    assert all(r["thrust_energy"] != "" and r["status"] == "done" for r in rows)

    from auvctl.montecarlo import robustness_figure, robustness_metrics
    from auvctl.study import RunRow

    fake = [RunRow(variant="a", metrics={"violation_thrust": 0.5, "rms_error": 1.0})]
    assert robustness_metrics(fake)[-2:] == ("violation_thrust", "thrust_saturated")
    fig = robustness_figure(fake, ["a"], {}, metrics=robustness_metrics(fake))
    assert [ax.get_ylabel().split(" ")[0] for ax in fig.axes if ax.get_visible()] == [
        "rms_error", "violation_thrust"]


def test_montecarlo_help_names_the_plant_table():
    result = invoke("montecarlo", "--help")
    assert "A [plant] gets the RK4 sub-steps" in " ".join(result.output.split())
