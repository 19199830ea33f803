"""``auvctl simulate`` and ``auvctl ros sim`` end a run the same way: given the same run (the
same faults), they print the same warnings, write the same log and exit with the same code.

Both commands are driven in-process with the run they would have made replaced by one
fabricated here (a short real run of Case 2, Test 1, then cut or given faults), so no ROS
traffic is needed; rclpy must still be importable for ``ros sim`` to start.
"""

from __future__ import annotations

import copy
import re
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest
from cli_helpers import invoke, no_traceback

import auvctl.log
import auvctl.run
from auvctl.scenario import load_scenario

pytest.importorskip("rclpy")
pytest.importorskip("nav_msgs.msg")

SETS = ["--set", "simulation.duration=1"]  # 11 rows at Ts = 0.1 s


@pytest.fixture(scope="module")
def run():
    """One complete short run, made once."""
    return auvctl.run.run_scenario(load_scenario("case2_test1", ["simulation.duration=1"]))


def _with_faults(res):
    # two steps where the MPC's answer was replaced, two where the input was held
    res.solver["mpc"]["fallback"][[3, 4]] = 1
    res.degraded[[6, 7]] = True
    return res


def _cut(res, rows: int, reason: str):
    res.truncate(rows)
    res.complete, res.stop_reason = False, reason
    return res


FAULTS = {
    "complete": (lambda r: r, 0),
    "fallbacks and degraded": (_with_faults, 0),
    "diverged": (lambda r: _cut(r, 5, "|theta| reached pi/2 at t = 0.500 s"), 1),
    "interrupted at a step": (lambda r: _cut(r, 4, "interrupted at t = 0.400 s"), 130),
}


def _end(monkeypatch, tmp_path: Path, command: list[str], result, quiet: bool):
    """Run ``command`` (simulate or ros sim) with its run replaced by ``result`` (raising
    a warning three times on the way, as a solver might on every step)."""
    import auvctl.ros.plant_node as plant_node

    def made(*args, **kwargs):
        for _ in range(3):
            warnings.warn("a solver said something", UserWarning, stacklevel=1)
        return copy.deepcopy(result)

    monkeypatch.setattr(auvctl.run, "run_scenario", made)
    monkeypatch.setattr(plant_node, "run_plant",
                        lambda *a, **k: (made(), plant_node.LockStepStats()))
    path = tmp_path / f"{command[-1]}.h5"
    r = invoke(*command, "case2_test1", *SETS, "-o", path, *(["-q"] if quiet else []))
    no_traceback(r)
    # the same text, but for the log's name and the lock-step's own line
    stderr = [line.replace(str(path), "<log>") for line in r.stderr.splitlines()
              if not line.startswith(("lock-step:", "simulating ", "auvctl_plant:"))]
    return r.exit_code, stderr, r.stdout.replace(str(path), "<log>"), path


def _datasets(path: Path) -> dict[str, np.ndarray]:
    out = {}
    with h5py.File(path) as f:
        f.visititems(lambda name, d: out.__setitem__(name, d[()])
                     if isinstance(d, h5py.Dataset) else None)
        out["complete"], out["stop_reason"] = f.attrs["complete"], f.attrs["stop_reason"]
    return out


@pytest.mark.parametrize("quiet", [True, False], ids=["quiet", "summary"])
@pytest.mark.parametrize("fault", list(FAULTS))
def test_simulate_and_ros_sim_end_a_run_alike(run, tmp_path, monkeypatch, fault, quiet):
    make, code = FAULTS[fault]
    result = make(copy.deepcopy(run))
    sim = _end(monkeypatch, tmp_path, ["simulate"], result, quiet)
    ros = _end(monkeypatch, tmp_path, ["ros", "sim"], result, quiet)
    assert sim[0] == ros[0] == code
    assert sim[1] == ros[1]  # warnings and errors
    assert sim[2] == ros[2]  # the summary table (empty when quiet or cut short)
    a, b = _datasets(sim[3]), _datasets(ros[3])
    assert a.keys() == b.keys()
    for name in a:  # the same run: even its step times are the same
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    # what they agree on is what is expected (counted here from the fabricated run)
    assert "warning: UserWarning: a solver said something (3 times)" in sim[1]
    text = "\n".join(sim[1])
    if fault == "fallbacks and degraded":
        assert f"solver fallbacks on 2 of {result.n} steps (mpc 2;" in text
        assert f"degraded run: on 2 of {result.n} steps" in text
    else:
        assert "fallbacks" not in text and "degraded" not in text
    if code == 1:
        assert re.search(r"stopped early: \|theta\| reached pi/2 at t = 0\.500 s; partial log "
                         r"\(5 rows, complete = false\) written to <log>", text)
    if code == 130:
        assert "interrupted at t = 0.400 s: partial log (4 rows, complete = false) " \
               "written to <log>" in text
    assert ("summary" in sim[2]) == (not quiet and code != 130)  # a partial run has one too
    with h5py.File(ros[3]) as f:
        assert "ros_steps" in f.attrs  # the lock-step's figures, after the shared ending


def test_ctrl_c_while_writing_the_log_ends_both_alike(run, tmp_path, monkeypatch):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(auvctl.log, "write_log", interrupted)
    sim = _end(monkeypatch, tmp_path, ["simulate"], run, True)
    ros = _end(monkeypatch, tmp_path, ["ros", "sim"], run, True)
    assert sim[0] == ros[0] == 130
    assert sim[1] == ros[1]
    assert any("interrupted while writing the log; <log> was not written" in line
               for line in sim[1])
    assert not sim[3].exists() and not ros[3].exists()
