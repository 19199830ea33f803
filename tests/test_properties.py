"""Property tests, with hypothesis.

1. Any valid scenario within the documented ranges (docs/scenario.md and the scenario schema: Ts,
   substeps, horizons, weights, limits, current, waves, workspace, both controllers) runs
   a few closed-loop steps with real Clarabel solves: no exception, the input finite and
   within ``|tau| <= tau_max`` on every step, and a log that reads back. A run may stop
   early (a coarse RK4 step can diverge); then it must say why.
2. Random mutations of a valid scenario file, and random ``--set`` items, never give a
   traceback: ``auvctl validate`` exits 0, or 2 with one ``error:`` message naming the file.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import pytest
import tomli_w
from cli_helpers import invoke
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from auvctl.controller.base import Fallback, SolveStatus
from auvctl.log import read_log, write_log
from auvctl.run import run_scenario
from auvctl.scenario import scenario_dir, scenario_from_text

# ---------------------------------------------------------------------------------------
# 1. random valid scenarios run


def positive(lo: float, hi: float) -> st.SearchStrategy[float]:
    """Log-uniform-ish reals in ``[lo, hi]`` (the ranges span decades)."""
    return st.floats(math.log10(lo), math.log10(hi)).map(lambda e: float(f"{10**e:.6g}"))


def spd_matrix(scale: st.SearchStrategy[float]) -> st.SearchStrategy[list[list[float]]]:
    """A symmetric positive definite 6x6 weight, ``s (A A^T / 6 + I / 10)``."""
    def build(args: tuple[float, list[float]]) -> list[list[float]]:
        s, entries = args
        A = np.asarray(entries).reshape(6, 6)
        M = s * (A @ A.T / 6 + 0.1 * np.eye(6))
        M = 0.5 * (M + M.T)
        return [[float(v) for v in row] for row in M]
    return st.tuples(scale, st.lists(st.floats(-1, 1), min_size=36, max_size=36)).map(build)


def weight(scale: st.SearchStrategy[float]) -> st.SearchStrategy:
    """Each form a scenario accepts: scalar, diagonal, full matrix."""
    return st.one_of(scale, st.lists(scale, min_size=6, max_size=6), spd_matrix(scale))


vec3 = st.lists(st.floats(-5, 5), min_size=3, max_size=3)


@st.composite
def scenarios(draw) -> dict:
    N = draw(st.integers(2, 8))
    Ts = draw(positive(0.02, 0.5))
    steps = draw(st.integers(3, 5))
    tau_max = draw(st.lists(positive(20, 2000), min_size=6, max_size=6))
    velocity_max = draw(st.lists(positive(0.2, 3), min_size=3, max_size=3))
    theta_max = draw(st.floats(0.05, 1.5))
    eta0 = draw(vec3) + draw(st.lists(st.floats(-0.3, 0.3), min_size=3, max_size=3))
    eta0[4] = float(np.clip(eta0[4], -0.9 * theta_max, 0.9 * theta_max))
    nu0 = [draw(st.floats(-0.9, 0.9)) * v for v in velocity_max] + draw(
        st.lists(st.floats(-0.2, 0.2), min_size=3, max_size=3))
    if draw(st.booleans()):
        reference = {"type": "waypoints", "speed": draw(positive(0.05, 1.0)),
                     "points": [eta0[:3], [p + d for p, d in zip(eta0[:3], draw(vec3),
                                                                 strict=True)]]}
        if np.allclose(reference["points"][0], reference["points"][1]):
            reference["points"][1][0] += 1.0
    else:
        reference = {"type": "spiral", "radius": draw(positive(0.5, 20)),
                     "omega": draw(st.floats(-0.2, 0.2)), "climb_rate": draw(st.floats(-1, 1)),
                     "t_end": draw(positive(0.05, 100))}
    if draw(st.booleans()):
        reference["docking"] = {"pose": [*draw(vec3), 0.0, 0.0, draw(st.floats(-3, 3))],
                                "speed": draw(positive(0.05, 0.5))}
    data = {
        "name": "random",
        "simulation": {"Ts": Ts, "duration": steps * Ts, "substeps": draw(st.integers(1, 20)),
                       "seed": draw(st.integers(0, 2**32))},
        "initial": {"eta": eta0, "nu": nu0},
        "reference": reference,
        "controller": {"type": draw(st.sampled_from(["velocity", "baseline"])), "N": N,
                       "Nu": draw(st.integers(1, N)),
                       "Q1": draw(weight(positive(1e-2, 1e4))),
                       "Q2": draw(weight(positive(1e-2, 1e4))),
                       "R": draw(weight(positive(1e-3, 1e2))),
                       "P": draw(weight(positive(1e-2, 1e2)))},
        "limits": {"tau_max": tau_max, "velocity_max": velocity_max, "theta_max": theta_max},
        "disturbance": {
            "current": {"enabled": draw(st.booleans()),
                        "velocity_ned": draw(st.lists(st.floats(-0.5, 0.5), min_size=3,
                                                      max_size=3))},
            "waves": {"enabled": draw(st.booleans()), "independent": draw(st.booleans()),
                      "d_max": draw(st.floats(0, 200)), "sigma": draw(st.floats(0, 0.5))},
        },
        "solver": {"formulation": draw(st.sampled_from(["sparse", "condensed"])),
                   "skip_governor": draw(st.booleans())},
    }
    if draw(st.booleans()):  # a box, which may or may not hold the start (a warning)
        box = {}
        for axis in draw(st.sets(st.sampled_from("xyz"), min_size=1)):
            if draw(st.booleans()):
                box[axis] = draw(positive(0.1, 30))  # half-width
            else:
                lo = draw(st.floats(-30, 30))
                box[axis] = [lo, lo + draw(st.floats(0, 30))]
        data["workspace"] = box
    return data


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=scenarios())
def test_random_valid_scenarios_run_with_inputs_within_bounds(data, tmp_path_factory):
    loaded = scenario_from_text(tomli_w.dumps(data), "random.toml")  # valid by construction
    s = loaded.scenario
    with warnings.catch_warnings():
        # a diverging run overflows on its way to the clean stop; that is the point
        warnings.simplefilter("ignore", RuntimeWarning)
        res = run_scenario(loaded)
    steps = s.simulation.steps
    event("complete" if res.complete else res.stop_reason.split(" at ")[0])
    fallbacks = int(sum(res.fallback_count().values()))
    event(f"fallback steps: {fallbacks if fallbacks < 2 else '2 or more'}")
    assert 1 <= res.n <= steps + 1
    if res.complete:
        assert res.n == steps + 1 and res.stop_reason == ""
    else:
        # the plant's own ends only: a failing controller falls back (the condensed
        # governor's factorisation on a diverging state, tests/test_robustness.py, too)
        assert res.stop_reason.startswith(("non-finite state", "|theta| reached pi/2")), \
            res.stop_reason
    tau_max = np.asarray(s.limits.tau_max)
    assert np.all(np.isfinite(res.tau)), res.tau
    assert np.all(np.abs(res.tau_unclipped) <= tau_max * (1 + 1e-6)), (res.tau, tau_max)
    assert np.all(np.isfinite(res.eta)) and np.all(np.abs(res.eta[:, 4]) < math.pi / 2)
    for qp, d in res.solver.items():  # every step's outcome is a known code
        assert set(np.unique(d["status"])) <= {int(m) for m in SolveStatus}, qp
        assert set(np.unique(d["fallback"])) <= {int(m) for m in Fallback}, qp
    # the held input of a degraded step is the previous one
    for k in np.flatnonzero(res.degraded):
        if k > 0:
            np.testing.assert_array_equal(res.tau[k], res.tau[k - 1])
    back = read_log(write_log(res, tmp_path_factory.mktemp("prop") / "run.h5"))
    np.testing.assert_array_equal(back.tau, res.tau)
    assert back.complete == res.complete


# ---------------------------------------------------------------------------------------
# 2. mutated files and --set items never give a traceback

VALID = (scenario_dir() / "case1_spiral.toml").read_text()
LINES = VALID.splitlines(keepends=True)

TOKENS = st.one_of(
    st.sampled_from(["nan", "inf", "-inf", "+inf", "1e400", "-1e400", "0", "-1", "1.5", "1e9",
                     "true", "false", '"text"', "''", '"""', "[]", "[[]]", "[1, 2]",
                     "[1, [2]]", "{a = 1}", "{}", "1979-05-27T07:32:00Z", "07:32:00", "0x1F",
                     "0o7", "0b1", "1_000", "[", "]", "{", "=", "#", '"\\u0000"', "'\\'",
                     "\"[bold red]x\"", '"../../etc/passwd"', "-0.0", "9" * 30]),
    st.text(max_size=12),
)


HEADERS = st.sampled_from(["controller", "limits", "reference", "x", "simulation.Ts",
                           "reference.docking", "disturbance.waves.enabled", "[workspace]"])


def _value_span(line: str) -> tuple[int, int] | None:
    if "=" not in line or line.lstrip().startswith(("#", "[")):
        return None
    start = line.index("=") + 1
    end = line.find("#", start)
    return start, (end if end >= 0 else len(line.rstrip("\n")))


@st.composite
def mutated(draw) -> str:
    lines = list(LINES)
    for _ in range(draw(st.integers(1, 3))):
        kind = draw(st.sampled_from(["delete", "duplicate", "value", "garbage", "truncate",
                                     "swap", "header"]))
        i = draw(st.integers(0, len(lines) - 1))
        if kind == "delete":
            del lines[i]
        elif kind == "duplicate":  # the same key twice, or a table twice
            lines.insert(i, lines[i])
        elif kind == "value":
            span = _value_span(lines[i])
            if span is not None:
                a, b = span
                lines[i] = lines[i][:a] + " " + draw(TOKENS) + " " + lines[i][b:]
        elif kind == "garbage":
            lines.insert(i, draw(st.one_of(TOKENS, st.text(max_size=30))) + "\n")
        elif kind == "truncate":
            text = "".join(lines)
            return text[: draw(st.integers(0, len(text)))]
        elif kind == "swap":
            j = draw(st.integers(0, len(lines) - 1))
            lines[i], lines[j] = lines[j], lines[i]
        else:  # a table header where none belongs, or a table twice
            lines.insert(i, f"[{draw(HEADERS)}]\n")
        if not lines:
            break
    return "".join(lines)


def _assert_clean(result, source: str) -> None:
    assert result.exception is None or isinstance(result.exception, SystemExit), (
        repr(result.exception), result.output)
    assert "Traceback" not in result.output
    assert result.exit_code in (0, 2), result.output
    if result.exit_code == 2:
        first = result.stderr.lstrip()
        assert first.startswith("error: "), result.stderr
        assert source in result.stderr, result.stderr
    else:
        assert result.stdout.startswith("valid"), result.stdout


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                 HealthCheck.function_scoped_fixture])
@given(text=mutated())
def test_mutated_scenario_files_never_give_a_traceback(text, tmp_path):
    path: Path = tmp_path / "mutated.toml"
    path.write_text(text, encoding="utf-8", errors="surrogatepass")
    result = invoke("validate", path)
    event(f"exit {result.exit_code}")
    _assert_clean(result, str(path))


KEYS = ["simulation.Ts", "simulation.duration", "simulation.substeps", "simulation.seed",
        "controller.N", "controller.Nu", "controller.R", "controller.Q1", "controller.type",
        "limits.tau_max", "limits.theta_max", "workspace.x", "disturbance.waves.d_max",
        "disturbance.waves.enabled", "disturbance.current.velocity_ned", "solver.name",
        "solver.options.max_iter", "reference.type", "reference.docking.pose", "vehicle",
        "initial.eta", "name", "nonsense.key", "controller", "simulation.Ts.x", ""]


@settings(max_examples=100, deadline=None)
@given(items=st.lists(st.tuples(st.sampled_from(KEYS), st.sampled_from(["=", "", "==", " = "]),
                                TOKENS), min_size=1, max_size=3))
def test_random_set_items_never_give_a_traceback(items):
    args = ["validate", "case2_test2"]
    for key, eq, value in items:
        args += ["--set", f"{key}{eq}{value}"]
    result = invoke(*args)
    event(f"exit {result.exit_code}")
    assert result.exception is None or isinstance(result.exception, SystemExit), (
        repr(result.exception), args, result.output)
    assert "Traceback" not in result.output
    assert result.exit_code in (0, 2), (args, result.output)
    if result.exit_code == 2:
        assert result.stderr.lstrip().startswith("error: "), (args, result.stderr)


@pytest.mark.parametrize("text", ["", "\n", "[", "name = ", "\ufeff" + VALID, VALID[:40]])
def test_a_few_mutations_by_hand(tmp_path, text):
    # examples hypothesis may or may not draw: empty, a byte-order mark, a cut-off file
    path = tmp_path / "hand.toml"
    path.write_text(text, encoding="utf-8")
    _assert_clean(invoke("validate", path), str(path))
