"""The compiled obstacle kernels (`auvctl.controller.obstacle_kernel`) against their numpy
references, to rounding, on the QPs of a real step and on made-up geometry; and the
bench's cases among obstacles (their pillars in reach, the report's figures). No test
asserts a time."""

from __future__ import annotations

import json

import numpy as np
import pytest
from cli_helpers import invoke, no_traceback

from auvctl.bench.cases import PILLAR_CASES, pillar_case
from auvctl.controller import obstacle_kernel
from auvctl.controller.factory import build_controller
from auvctl.controller.fast_kernel import kernels as controller_kernels
from auvctl.controller.lookahead import LookAhead
from auvctl.obstacles import AvoidanceSettings, Obstacle
from auvctl.run import build_reference
from auvctl.vehicle import load_vehicle

pytest.importorskip("numba")

TOL = 1e-12
INF = np.array([-np.inf, np.inf])


@pytest.fixture(scope="module")
def compiled():
    ks = obstacle_kernel.kernels()
    if ks is None:
        pytest.skip("the compiled obstacle kernels are unavailable")
    return ks


def _obstacles() -> list[Obstacle]:
    """A pillar, a cut cylinder sinking at 0.2 m/s, a crossing sphere and a far sphere."""
    return [Obstacle("cylinder", np.array([9.0, 1.0, 0.0]), 0.6, np.zeros(3), INF),
            Obstacle("cylinder", np.array([7.0, -2.0, 0.0]), 0.4, np.array([0.0, 0.0, 0.2]),
                     np.array([-1.0, 0.5])),
            Obstacle("sphere", np.array([6.0, 3.0, -0.5]), 0.8, np.array([0.1, -0.3, 0.0]),
                     INF),
            Obstacle("sphere", np.array([60.0, 0.0, 0.0]), 1.0, np.zeros(3), INF)]


def _controller(obstacles: list[Obstacle], K: int = 4):
    """Case 1's proposed controller on the condensed QPs with ``obstacles``, its MPC
    written at (7.5, 0, 0) moving along x at 0.25 m/s (numpy: no kernels)."""
    loaded = pillar_case("case1_pillars3", [f"avoidance.max_in_reach={K}",
                                            'solver.formulation="condensed"'])
    s = loaded.scenario
    vehicle = load_vehicle(s.vehicle)
    ctrl = build_controller(s, vehicle, build_reference(s))
    ctrl.options.obstacles.obstacles = obstacles
    return ctrl


def _write(ctrl, t: float, plan: np.ndarray | None, use_kernels: bool):
    x = np.zeros(12)
    x[0], x[1], x[6] = 7.5, 0.2, 0.25
    rows = ctrl.options.obstacles
    ks = controller_kernels() if use_kernels else None
    pred = ctrl.mpc.pred
    pred.kernel = None if ks is None else ks.predict
    pred._key = None
    rows.begin_step(t, plan)
    model, _ = ctrl._model(x)
    ctrl.mpc.update(model, x, x, np.zeros(6), np.array([9.5, 0.3, 0.0, 0, 0, 0]), False)
    return ctrl.mpc.qp


@pytest.mark.parametrize("with_plan", [False, True])
def test_compiled_geometry_rows_and_block_state_match_numpy(compiled, with_plan):
    ctrl = _controller(_obstacles())
    rng = np.random.default_rng(3)
    plan = rng.normal(scale=20.0, size=(ctrl.Nu, 6)) if with_plan else None
    rows = ctrl.options.obstacles
    qp = _write(ctrl, 2.0, plan, use_kernels=False)
    assert rows.kernels(ctrl.mpc.pred) is None
    ref_geo = [a.copy() for a in rows.geometry(ctrl.mpc.pred)]
    ref_slots = rows.slots.copy()
    ref_A, ref_up = qp._A.copy(), qp._up.copy()
    z = rng.normal(size=qp.n)
    qp.direct_solution = z
    ref_state = qp.block_state(tol=0.5)

    qp = _write(ctrl, 2.0, plan, use_kernels=True)
    assert rows.kernels(ctrl.mpc.pred) is compiled
    geo = rows.geometry(ctrl.mpc.pred)
    # three obstacles in reach, the far sphere not; the nearest first
    assert list(rows.slots) == list(ref_slots) and sorted(ref_slots[:3]) == [0, 1, 2]
    for a, b in zip(geo, ref_geo, strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=TOL)
    np.testing.assert_array_equal(geo[2], ref_geo[2])
    np.testing.assert_allclose(qp._A, ref_A, rtol=0, atol=TOL)
    np.testing.assert_allclose(qp._up, ref_up, rtol=0, atol=TOL)
    qp.direct_solution = z
    tight, slack = qp.block_state(tol=0.5)
    np.testing.assert_array_equal(tight, ref_state[0])
    np.testing.assert_allclose(slack, ref_state[1], rtol=0, atol=TOL)


def test_a_stage_on_the_axis_takes_the_fallback_normal_in_both(compiled):
    # the free response's stages pass through the pillar's axis: its normal there is the
    # one toward x(k) (numpy's `_fill`)
    N = 3
    pillar = Obstacle("cylinder", np.array([1.0, 0.0, 0.0]), 0.5, np.zeros(3), INF)
    X = np.zeros((N, 12))
    X[:, 0] = [0.5, 1.0, 1.5]
    X[1, 2] = 3.0  # on the axis at another depth
    Gx = np.zeros((12 * N, 4))
    for j in range(N):
        Gx[12 * j:12 * j + 3, :3] = np.eye(3) * (j + 1)
    DX0 = np.zeros(12)
    DX0[0] = 0.5
    from auvctl.controller.obstacle_rows import ObstacleRows

    rows = ObstacleRows([pillar], 0.2, AvoidanceSettings(max_in_reach=2), 0.1, N, 1, 20.0)
    from types import SimpleNamespace

    pred = SimpleNamespace(X_free=X, DX_free=np.vstack([DX0, np.zeros((N - 1, 12))]), Gx=Gx,
                           tau_scale=np.ones(1))
    ref = [a.copy() for a in rows.geometry(pred)]
    arr = obstacle_kernel.obstacle_arrays([pillar])
    out = (np.zeros((2, N, 3)), np.ones((2, N)), np.zeros((2, N), dtype=bool))
    slots = np.full(2, -1, dtype=np.int64)
    used = compiled.geometry(arr.center, arr.velocity, arr.radius, arr.cylinder, arr.z_range,
                             0.0, 0.1, rows.grow, rows.reach, X, DX0, Gx, np.empty((0, 1)),
                             np.ones(1), np.empty((N, 3)), *out, slots)
    assert used == 1 and list(slots) == [0, -1]
    np.testing.assert_allclose(ref[0][0, 1], [-1.0, 0.0, 0.0])  # toward x(k) = (0, 0, 0)
    for a, b in zip(out, ref, strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=TOL)


def test_the_obstacle_arrays_follow_a_replaced_set():
    arrays = obstacle_kernel.ArraysOf()
    obs = _obstacles()
    first = arrays(obs)
    assert arrays(obs) is first
    obs[1] = Obstacle("sphere", np.array([1.0, 2.0, 3.0]), 0.7, np.zeros(3), INF)
    second = arrays(obs)
    assert second is not first
    np.testing.assert_array_equal(second.center[1], [1.0, 2.0, 3.0])
    assert second.radius[1] == 0.7 and not second.cylinder[1]


def _first_entries(la: LookAhead, t: float, p: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Per obstacle, the first fraction of the segment ``p -> g`` (sampled every 1e-4)
    inside the inner half of its detour circle, with `Obstacle`'s own methods: 0 when it
    starts inside heading inwards, inf when it never enters (or starts inside heading
    out, or lies out of depth at both ends)."""
    lam = np.linspace(0.0, 1.0, 10001)
    out = np.full(len(la.obstacles), np.inf)
    for i, o in enumerate(la.obstacles):
        if not (o.in_depth(p[2], t, la.grow) or o.in_depth(g[2], t, la.grow)):
            continue
        R = la.radius(o) - 0.5 * la.clearance
        r = np.linalg.norm(o.offset(p[None] + lam[:, None] * (g - p)[None], t), axis=1)
        if r[0] < R:
            out[i] = 0.0 if r[1] < r[0] else np.inf
        elif (r < R).any():
            out[i] = lam[np.argmax(r < R)]
    return out


def test_the_lookahead_on_arrays_finds_the_first_obstacle_in_the_way():
    la = LookAhead(_obstacles(), 1.7)
    rng = np.random.default_rng(5)
    hits = 0
    for _ in range(300):
        p = rng.uniform([-2, -6, -2], [14, 6, 2])
        g = rng.uniform([-2, -6, -2], [14, 6, 2])
        t = float(rng.uniform(0.0, 10.0))
        first = _first_entries(la, t, p, g)
        got = la._first_in_the_way(t, p, g)
        if not np.isfinite(first).any():
            assert got is None
            continue
        hits += 1
        assert got is not None and first[got] <= first.min() + 2e-4
        inside = any(o.in_depth(g[2], t, la.grow)
                     and np.linalg.norm(o.offset(g, t)) < la.radius(o) for o in la.obstacles)
        assert la._inside(t, g) == inside
    assert 30 < hits < 300  # both answers were tried


@pytest.mark.parametrize("name", sorted(PILLAR_CASES))
def test_the_bench_cases_have_their_pillars_in_reach_at_most_steps(name):
    # along the reference (the vehicle follows it within centimetres), the pillars whose
    # axis lies within reach + hull + margin + radius of it, counted here from the
    # pillars' centres
    n = PILLAR_CASES[name][0]
    s = pillar_case(name).scenario
    assert s.avoidance.max_in_reach >= n
    ref = build_reference(s)
    p = np.array([ref.at_step(k)[:2] for k in range(s.simulation.steps + 1)])
    centres = np.array([o.center[:2] for o in s.obstacles])
    radius = s.obstacles[0].radius
    reach = s.controller.N * s.simulation.Ts * np.linalg.norm(s.limits.velocity_max)
    D = reach + 1.4 + s.avoidance.margin + radius
    counts = (np.linalg.norm(p[:, None, :] - centres[None], axis=-1) <= D).sum(axis=1)
    assert np.mean(counts == n) > 0.7
    assert np.median(counts) == n


def test_bench_of_a_case_among_obstacles_reports_the_obstacles_in_reach(tmp_path,
                                                                        monkeypatch):
    monkeypatch.chdir(tmp_path)  # the replay cache goes to ./outputs
    out = tmp_path / "bench.json"
    result = invoke("bench", "case1_pillars3", "--set", "simulation.duration=3",
                    "--solvers", "daqp", "--formulation", "condensed", "--interface",
                    "direct", "--no-simulate", "-o", out)
    no_traceback(result)
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    assert report["report_version"] == 4
    sc = report["scenario"]
    s = pillar_case("case1_pillars3").scenario
    assert (sc["obstacles"], sc["max_in_reach"]) == (len(s.obstacles), 4)
    ir = report["replay"]["in_reach"]
    assert sum(ir["rows"]) == report["replay"]["rows"] == 31
    # the first rows: the vehicle at (2, 8), the spiral's start (0, 10); the pillars of
    # the ring within D of the logged positions, counted here
    from auvctl.log import read_log

    x = read_log(tmp_path / "outputs" / "bench-replay-case1_pillars3.h5").x_given[:31, :2]
    centres = np.array([o.center[:2] for o in s.obstacles])
    D = 20 * 0.1 * np.linalg.norm(s.limits.velocity_max) + 1.4 + 0.3 + 0.5
    counts = (np.linalg.norm(x[:, None, :] - centres[None], axis=-1) <= D).sum(axis=1)
    assert ir["rows"] == np.bincount(counts).tolist()
    assert ir["median"] == np.median(counts)
    v = {v["label"]: v for v in report["variants"]}
    assert set(v) == {"CLARABEL/sparse", "DAQP/condensed/direct"}
    assert v["CLARABEL/sparse"]["log_agreement"]["max_abs"] <= 1e-6  # the run's own path
    assert v["DAQP/condensed/direct"]["agreement"]["max_rel"] is not None
    assert "in reach per row" in result.output
