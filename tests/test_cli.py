"""The command line: exit codes, messages, help, --set, and the files each command writes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tomllib
from pathlib import Path

import h5py
import numpy as np
import pytest
from cli_helpers import invoke, no_traceback

import auvctl.cli as cli
import auvctl.run
from auvctl import __version__
from auvctl.log import read_log
from auvctl.scenario import shipped_scenarios

SHORT = ["--set", "simulation.duration=20"]  # 200 control steps: tens of seconds simulated
ROWS = 201  # t_k = k Ts, k = 0..200


@pytest.fixture(scope="module")
def log(tmp_path_factory) -> Path:
    """A short real run of Case 2, Test 2 written by `auvctl simulate`."""
    path = tmp_path_factory.mktemp("sim") / "run.h5"
    result = invoke("simulate", "case2_test2", *SHORT, "--seed", "3", "-o", path)
    assert result.exit_code == 0, result.output
    return path


# ---------------------------------------------------------------------------------------
# help and version


def test_version():
    result = invoke("--version")
    assert result.exit_code == 0
    assert result.stdout.strip() == f"auvctl {__version__}"


@pytest.mark.parametrize("command", ["simulate", "validate", "plot", "sweep"])
def test_help_of_each_command_has_examples(command):
    result = invoke(command, "--help")
    assert result.exit_code == 0
    assert "Examples" in result.stdout
    assert f"auvctl {command} " in result.stdout


def test_simulate_help_names_every_shipped_scenario():
    from auvctl.cli.simulate import SHIPPED

    assert sorted(SHIPPED) == shipped_scenarios()
    result = invoke("simulate", "--help")
    text = " ".join(result.stdout.replace("│", " ").split())  # rich wraps the help
    for name in shipped_scenarios():
        assert name in text


def test_top_level_help_lists_the_commands():
    result = invoke("--help")
    assert result.exit_code == 0
    for command in ("simulate", "validate", "plot", "sweep"):
        assert command in result.stdout


def test_split_list_keeps_vectors_together():
    assert cli.split_list("0.01, 0.05,0.5") == ["0.01", "0.05", "0.5"]
    assert cli.split_list("[1, 2, 3],[2,2,2]") == ["[1, 2, 3]", "[2,2,2]"]
    assert cli.split_list('"a,b",c') == ['"a,b"', "c"]


# ---------------------------------------------------------------------------------------
# validate and --set


@pytest.mark.parametrize("name", shipped_scenarios())
def test_validate_every_shipped_scenario_by_name(name):
    result = invoke("validate", name)
    assert result.exit_code == 0, result.output
    assert "valid" in result.stdout and name in result.stdout


def test_validate_reports_every_bad_override_with_its_key(tmp_path):
    result = invoke("validate", "case2_test1", "--set", "controller.N=1",
                    "--set", "limits.theta_max=2.0", "--set", "simulation.Ts=0",
                    "--set", "controller.bogus=3")
    assert result.exit_code == 2
    no_traceback(result)
    for key in ("controller.N", "limits.theta_max", "simulation.Ts", "controller.bogus"):
        assert key in result.stderr
    assert "4 problems" in result.stderr
    assert result.stdout == ""


def test_set_value_in_toml_syntax_reaches_the_scenario():
    result = invoke("validate", "case2_test1", "--set", "controller.N=30",
                    "--set", "controller.type=baseline", "--set", "workspace.x=[-5.0, 16.0]")
    assert result.exit_code == 0, result.output
    assert "baseline, N = 30" in result.stdout
    assert "x in [-5, 16] m" in result.stdout


@pytest.mark.parametrize("item, words", [
    ("controller.N", "expected KEY=VALUE"),
    ("=3", "empty key"),
    ("controller.R=[1, 2", "cannot parse value"),
    ("disturbance.waves.enabled=maybe", "disturbance.waves.enabled"),
])
def test_malformed_set_is_a_user_error(item, words):
    result = invoke("validate", "case2_test1", "--set", item)
    assert result.exit_code == 2
    no_traceback(result)
    assert words in result.stderr


def test_missing_scenario_names_the_file_and_the_shipped_ones(tmp_path):
    result = invoke("validate", tmp_path / "nope.toml")
    assert result.exit_code == 2
    assert "nope.toml" in result.stderr and "case1_spiral" in result.stderr
    result = invoke("simulate", "no_such_scenario")
    assert result.exit_code == 2 and "not found" in result.stderr


def test_toml_syntax_error_gives_line_and_column(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[reference]\ntype = "spiral"\nradius = = 3\n')
    result = invoke("validate", bad)
    assert result.exit_code == 2
    no_traceback(result)
    assert "bad.toml" in result.stderr and "line 4" in result.stderr


def test_bad_option_exits_2():
    result = invoke("simulate", "case2_test1", "--bogus")
    assert result.exit_code == 2
    result = invoke("sweep", "--values", "1,2")  # --param is required
    assert result.exit_code == 2
    result = invoke("simulate", "case2_test1", "--seed", "x")
    assert result.exit_code == 2


def test_simulate_needs_exactly_one_of_scenario_and_from(log):
    assert invoke("simulate").exit_code == 2
    assert invoke("simulate", "case2_test1", "--from", log).exit_code == 2


# ---------------------------------------------------------------------------------------
# simulate and its log


def test_simulate_writes_a_log_of_spec_7(log):
    with h5py.File(log) as f:
        assert f.attrs["format"] == "auvctl-log"
        assert f.attrs["seed"] == 3
        assert list(f.attrs["overrides"]) == [SHORT[1], "simulation.seed=3"]
        assert bool(f.attrs["complete"]) and f.attrs["stop_reason"] == ""
        assert f["time"].shape == (ROWS,) and f["time"].is_scale
        for name in ("state/eta", "state/nu", "reference/desired", "reference/reachable",
                     "input/tau", "disturbance/tau_wave", "disturbance/current_body"):
            assert f[name].shape == (ROWS, 6)
            assert f[name].attrs["units"]
            assert f[name].dims[0][0] == f["time"]
        assert f["prediction/dnu"].shape[0] == ROWS
        stored = tomllib.loads(f.attrs["scenario"])
    assert stored["simulation"]["seed"] == 3 and stored["simulation"]["duration"] == 20.0


def test_simulate_prints_the_summary_table(tmp_path):
    result = invoke("simulate", "case2_test1", "--set", "simulation.duration=1",
                    "-o", tmp_path / "a.h5")
    assert result.exit_code == 0, result.output
    for words in ("RMS position error while tracking", "fallback steps", "99th percentile",
                  "log written to"):
        assert words in result.stdout
    assert "simulating case2_test1" in result.stderr


def test_simulate_from_log_reproduces_the_run(log, tmp_path):
    again = tmp_path / "again.h5"
    result = invoke("simulate", "--from", log, "-o", again, "--quiet")
    assert result.exit_code == 0, result.output
    a, b = read_log(log), read_log(again)
    np.testing.assert_array_equal(b.eta, a.eta)
    np.testing.assert_array_equal(b.tau, a.tau)
    assert b.metadata["scenario"] == a.metadata["scenario"]
    assert b.metadata["source"] == str(log)


def test_simulate_from_a_bad_log_is_a_user_error(tmp_path):
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 100)  # an HDF5 signature, then nothing
    result = invoke("simulate", "--from", bad)
    assert result.exit_code == 2
    no_traceback(result)
    assert "bad.h5" in result.stderr


def test_output_folder_that_cannot_be_made_fails_before_the_run(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("")

    def never(*args, **kwargs):
        raise AssertionError("the run must not start")

    monkeypatch.setattr(auvctl.run, "run_scenario", never)
    result = invoke("simulate", "case2_test1", "-o", blocker / "sub" / "run.h5")
    assert result.exit_code == 2
    no_traceback(result)
    assert "cannot create the output folder" in result.stderr


def _short_run_ending(monkeypatch, stop_reason: str, rows: int = 5):
    """Patch run_scenario: a real short run, cut after ``rows`` rows as if it stopped."""
    real = auvctl.run.run_scenario

    def cut(loaded, on_step=None, controller=None, **options):
        res = real(loaded, on_step, controller, **options)
        res.truncate(rows)
        res.complete, res.stop_reason = False, stop_reason
        return res

    monkeypatch.setattr(auvctl.run, "run_scenario", cut)


def test_diverged_run_writes_the_partial_log_and_exits_1(tmp_path, monkeypatch):
    _short_run_ending(monkeypatch, "|theta| reached pi/2 at t = 0.500 s")
    path = tmp_path / "div.h5"
    result = invoke("simulate", "case2_test1", "--set", "simulation.duration=1", "-o", path)
    assert result.exit_code == 1
    assert "stopped early" in result.stderr and "reached pi/2" in result.stderr
    back = read_log(path)
    assert back.n == 5 and not back.complete
    assert back.stop_reason == "|theta| reached pi/2 at t = 0.500 s"


def test_interrupted_run_writes_the_partial_log_and_exits_130(tmp_path, monkeypatch):
    _short_run_ending(monkeypatch, "interrupted at t = 0.400 s", rows=4)
    path = tmp_path / "int.h5"
    result = invoke("simulate", "case2_test1", "--set", "simulation.duration=1", "-o", path)
    assert result.exit_code == 130
    assert "interrupted" in result.stderr
    back = read_log(path)
    assert back.n == 4 and not back.complete


def test_interrupt_before_the_loop_exits_130_without_a_log(tmp_path, monkeypatch):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(auvctl.run, "run_scenario", interrupted)
    path = tmp_path / "none.h5"
    result = invoke("simulate", "case2_test1", "-o", path)
    assert result.exit_code == 130
    assert "no log written" in result.stderr
    assert not path.exists()


def test_scenario_warning_is_printed(tmp_path):
    # a workspace that excludes the initial position is allowed, with a warning
    result = invoke("validate", "case2_test2", "--set", "workspace.x=[1.0, 16.0]")
    assert result.exit_code == 0, result.output
    assert "warning" in result.stderr and "initial position" in result.stderr


# ---------------------------------------------------------------------------------------
# plot


def test_plot_writes_every_figure_next_to_the_log(log):
    result = invoke("plot", log)
    assert result.exit_code == 0, result.output
    folder = log.parent / f"{log.stem}-figures"
    files = sorted(folder.glob("*.png"))
    assert len(files) >= 8  # Figs. 3, 4, 5 (two), 6, 7, 8, 9
    for f in files:
        assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f.name in result.stdout


def test_plot_svg_to_a_chosen_folder_with_instants(log, tmp_path):
    result = invoke("plot", log, log, "-o", tmp_path / "figs", "--format", "svg",
                    "--at", "1.0,2.0")
    assert result.exit_code == 0, result.output
    svgs = list((tmp_path / "figs").glob("*.svg"))
    assert svgs and all(f.read_text()[:200].lstrip().startswith("<?xml") for f in svgs)


def test_plot_user_errors(log, tmp_path):
    text = tmp_path / "notes.h5"
    text.write_text("hello")
    for args, words in (
        ((tmp_path / "missing.h5",), "not found"),
        ((text,), "not an HDF5 file"),
        ((log, "--at", "900"), "900"),
        ((log, "--at", "abc"), "--at"),
        ((log, "--format", "bmp"), "bmp"),
    ):
        result = invoke("plot", *args)
        assert result.exit_code == 2, (args, result.output)
        no_traceback(result)
        assert words in result.output, (args, result.output)


# ---------------------------------------------------------------------------------------
# sweep


def test_sweep_bad_parameter_is_a_user_error(tmp_path):
    result = invoke("sweep", "case2_test1", "--param", "nonsense", "-o", tmp_path)
    assert result.exit_code == 2
    no_traceback(result)
    assert "nonsense" in result.stderr


def test_sweep_bad_value_is_reported_before_any_run(tmp_path):
    result = invoke("sweep", "case2_test1", "--param", "N", "--values", "10,1",
                    "-o", tmp_path)
    assert result.exit_code == 2
    assert "controller.N" in result.stderr
    assert not (tmp_path / "runs").exists()


def test_sweep_two_values_prints_the_table_and_writes_csv(tmp_path):
    out = tmp_path / "sweep"
    result = invoke("sweep", "case2_test1", "--param", "R", "--values", "0.05,0.5",
                    "--workers", "2", "--set", "simulation.duration=1", "-o", out)
    assert result.exit_code == 0, result.output
    assert "sweep of controller.R" in result.stdout
    assert (out / "summary.csv").is_file()
    lines = (out / "summary.csv").read_text().splitlines()
    assert len(lines) == 3  # header and two runs
    assert len(list((out / "runs").glob("*.h5"))) == 2
    # the same sweep again reuses both runs
    result = invoke("sweep", "case2_test1", "--param", "R", "--values", "0.05,0.5",
                    "--workers", "2", "--set", "simulation.duration=1", "-o", out)
    assert result.exit_code == 0, result.output
    assert "2 run(s) reused" in result.stdout


def test_sweep_with_a_failed_run_lists_it_and_exits_1(tmp_path, monkeypatch):
    import auvctl.study

    real = auvctl.study.execute_task

    def fail_large_R(task):  # a run that fails on purpose, in the parent process
        if task.value_text == "0.5":
            return task.row(auvctl.study.FAILED, "RuntimeError: on purpose")
        return real(task)

    def local(tasks, workers):
        yield from (fail_large_R(t) for t in tasks)

    monkeypatch.setattr(auvctl.study, "_run_local", local)
    out = tmp_path / "sweep"
    result = invoke("sweep", "case2_test1", "--param", "R", "--values", "0.05,0.5",
                    "--set", "simulation.duration=0.5", "-o", out)
    assert result.exit_code == 1, result.output
    assert "failed" in result.stdout and "done" in result.stdout
    assert "on purpose" in result.stderr and "1 of 2 runs failed" in result.stderr


def test_sweep_interrupted_exits_130_and_says_how_to_resume(tmp_path, monkeypatch):
    import auvctl.study

    def interrupted(tasks, workers):
        raise KeyboardInterrupt
        yield

    monkeypatch.setattr(auvctl.study, "_run_local", interrupted)
    result = invoke("sweep", "case2_test1", "--param", "R", "--values", "0.05",
                    "--set", "simulation.duration=0.5", "-o", tmp_path / "sw")
    assert result.exit_code == 130
    assert "resumes" in result.stderr


# ---------------------------------------------------------------------------------------
# real processes


def _python_env() -> dict[str, str]:
    env = dict(os.environ)
    env.pop("COLUMNS", None)
    return env


def test_python_m_auvctl_by_name_from_another_folder_writes_outputs(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "auvctl", "simulate", "case2_test1",
         "--set", "simulation.duration=1", "--quiet"],
        cwd=tmp_path, capture_output=True, text=True, timeout=300, env=_python_env(),
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == ""  # --quiet
    assert read_log(tmp_path / "outputs" / "case2_test1.h5").n == 11


def test_design_card_sequence_simulate_then_plot_outputs_run_h5(tmp_path, monkeypatch):
    """`auvctl simulate <scenario>` then `auvctl plot outputs/run.h5`: run.h5 is the newest
    default log, whichever scenario it came from."""
    monkeypatch.chdir(tmp_path)
    for name in ("case2_test2", "case2_test1"):
        assert invoke("simulate", name, "--set", "simulation.duration=1", "--quiet").exit_code == 0
        latest = read_log(tmp_path / "outputs" / "run.h5")
        assert latest.metadata["scenario_name"] == name
    result = invoke("plot", "outputs/run.h5")
    assert result.exit_code == 0, result.output
    assert (tmp_path / "outputs" / "run-figures" / "fig9_xy.png").stat().st_size > 0


def test_real_process_user_error_has_no_traceback(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "auvctl", "simulate", "case2_test1", "--set", "controller.N=1"],
        cwd=tmp_path, capture_output=True, text=True, timeout=300, env=_python_env(),
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip().startswith("error:") and "controller.N" in proc.stderr


def test_sigint_to_a_real_simulate_keeps_the_partial_log_and_exits_130(tmp_path):
    path = tmp_path / "sigint.h5"
    proc = subprocess.Popen(
        [sys.executable, "-m", "auvctl", "simulate", "case2_test1", "-o", str(path)],
        cwd=tmp_path, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True,
        env=_python_env(),
        # a test runner may have SIGINT ignored; the child must see Ctrl-C as a user would
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        seen = []
        assert proc.stderr is not None
        for line in proc.stderr:  # a progress line means the control loop is running
            seen.append(line)
            if line.lstrip().startswith("t = "):
                proc.send_signal(signal.SIGINT)
                break
        rest = proc.communicate(timeout=120)[1]
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, "".join(seen) + rest
    assert "Traceback" not in rest
    back = read_log(path)
    assert not back.complete and back.stop_reason.startswith("interrupted")
    assert back.n < 3001
    np.testing.assert_allclose(back.time, 0.1 * np.arange(back.n), atol=1e-9)
    assert np.all(np.isfinite(back.eta))


# --- the exit: no interpreter teardown when nothing needs it ------------------------------

_EXIT_PROBE = """
import atexit, sys, threading
atexit.register(lambda: print("teardown ran", flush=True))
done = threading.Event()
if sys.argv[1] == "thread":  # a command that left a thread running (until main is done,
    threading.Thread(target=done.wait, args=(120.0,)).start()  # however slow the machine)
sys.argv = ["auvctl", *sys.argv[2:]]
from auvctl.cli import main
try:
    main()
finally:
    done.set()
"""


def _probe(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("COV")}
    return subprocess.run([sys.executable, "-c", _EXIT_PROBE, *args], capture_output=True,
                          text=True, cwd=cwd, env=env, timeout=300)


def test_a_finished_command_exits_without_teardown_with_its_code_and_output(tmp_path):
    """After a command, `main` ends the process at once (the atexit handler never runs):
    the exit code, the output and the log are those of a normal exit. With a thread
    left running, the normal exit (and its handlers) runs instead."""
    log = tmp_path / "run.h5"
    r = _probe("none", "simulate", "case2_test1", "--set", "simulation.duration=2", "-o",
               str(log), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "teardown ran" not in r.stdout
    out = r.stdout + r.stderr  # the summary table to its last line, flushed
    assert "degraded steps (input held)" in out and "log written to" in out
    res = read_log(log)  # written, closed and renamed before the exit
    assert res.complete and res.n == 21
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[simulation]\nTs = -1.0\n')
    r = _probe("none", "validate", str(bad), cwd=tmp_path)
    assert r.returncode == 2 and "simulation.Ts" in r.stderr and "teardown ran" not in r.stdout
    r = _probe("thread", "validate", "case1_spiral", cwd=tmp_path)
    assert r.returncode == 0 and "teardown ran" in r.stdout, r.stderr
