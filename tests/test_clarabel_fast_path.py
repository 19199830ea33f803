"""CvxpySolve's Clarabel fast path (docs/speed.md): solving from CVXPY's compiled program gives
what ``problem.solve`` gives, bit for bit.

The reference is the same controller with ``CvxpySolve(fast_path=False)``, which sends
every solve through ``problem.solve(solver="CLARABEL", warm_start=True, ...)``: the same
states go to both, and the plans, references, records and variables must be equal (not
close). The fast path's own failure handling (infeasible, iteration limit, a missing
Parameter) is checked against the old path's, and `set_parameter` against CVXPY's setter.
"""

from __future__ import annotations

import dataclasses

import cvxpy as cp
import numpy as np
import pytest

from auvctl.controller.base import SolveStatus
from auvctl.controller.factory import build_controller
from auvctl.controller.solve import CvxpySolve, _ClarabelProgram, set_parameter
from auvctl.run import build_reference, build_run, run_scenario
from auvctl.scenario import LoadedScenario, load_scenario
from auvctl.vehicle import load_vehicle


def _short(overrides: list[str], seconds: float) -> LoadedScenario:
    loaded = load_scenario("case1_spiral", overrides)
    s = loaded.scenario
    sim = s.simulation.model_copy(update={"duration": seconds})
    return LoadedScenario(s.model_copy(update={"simulation": sim}), loaded.source,
                          list(loaded.overrides))


def _controller(loaded: LoadedScenario, fast: bool):
    s = loaded.scenario
    ctrl = build_controller(s, load_vehicle(s.vehicle), build_reference(s))
    ctrl.solve = CvxpySolve(s.solver.name, s.solver.options, fast_path=fast)
    return ctrl


def _records_equal(a, b) -> None:
    for name in a.solves:
        ra, rb = a.solves[name], b.solves[name]
        assert (ra.status, ra.fallback, ra.iterations, ra.message) == (
            rb.status, rb.fallback, rb.iterations, rb.message), name
        np.testing.assert_array_equal(ra.objective, rb.objective)


@pytest.mark.parametrize("overrides", [
    [],
    ['solver.formulation="condensed"'],
    ["controller.preview=true"],
], ids=["sparse", "condensed", "sparse-preview"])
def test_fast_path_gives_the_answers_of_problem_solve_bit_for_bit(overrides):
    # the states of a short closed-loop run, replayed into two controllers: one solving
    # through problem.solve, one through the compiled program
    loaded = _short(overrides, 3.0)
    res = run_scenario(loaded, controller=_controller(loaded, fast=False))
    old, new = _controller(loaded, fast=False), _controller(loaded, fast=True)
    x = np.hstack((res.eta, res.nu))
    fast_solves = 0
    for k in range(len(x)):
        x_prev, tau_prev = (x[0], np.zeros(6)) if k == 0 else (x[k - 1], res.tau[k - 1])
        a = old.step(k, k * 0.1, x[k], x_prev, tau_prev)
        b = new.step(k, k * 0.1, x[k], x_prev, tau_prev)
        np.testing.assert_array_equal(a.tau, b.tau)
        np.testing.assert_array_equal(a.reachable, b.reachable)
        np.testing.assert_array_equal(a.dnu, b.dnu)
        _records_equal(a, b)
        # every variable of both QPs, as the last solve of each left it
        for qa, qb in ((old.governor, new.governor), (old.mpc, new.mpc)):
            for va, vb in zip(qa.problem.variables(), qb.problem.variables(), strict=True):
                np.testing.assert_array_equal(va.value, vb.value)
            assert qa.problem.status == qb.problem.status
            assert qa.problem.value == qb.problem.value
        fast_solves += sum(r.status != SolveStatus.SKIPPED for r in b.solves.values())
    # the comparison is real: both QPs went through the compiled program
    for qp in (new.governor, new.mpc):
        assert isinstance(getattr(qp.problem, "_auvctl_clarabel", None), _ClarabelProgram)
    assert fast_solves > 40


@pytest.mark.parametrize("formulation", ["sparse", "condensed"])
def test_cvxpys_compiled_program_is_the_layout_the_fast_path_reads(formulation):
    """The fast path reads CVXPY's private compiled form of a problem (the solving chain,
    the tensors of its ``ParamConeProg``, the cached Clarabel instance), which pyproject
    pins below CVXPY's next minor version. When an upgrade moves it, this fails and says
    what moved (`_ClarabelProgram._build` raises what ``build`` turns into a silent
    ``problem.solve`` on every step), for every QP of the controller the fast path
    takes: the governor, the MPC and the condensed workspace recovery (the sparse one,
    whose box excess CVXPY maps through a nonnegativity reduction, keeps
    ``problem.solve``). Every solve gives what ``problem.solve`` gives on a twin built
    alike, bit for bit (the condensed governor, ill-conditioned for Clarabel, is at times
    "almost solved" or failed: alike on both)."""
    from auvctl.controller.condensed import CondensedFormulation
    from auvctl.controller.factory import constraint_set, weights
    from auvctl.controller.formulation import QPSpec
    from auvctl.controller.lpv import lpv_model
    from auvctl.controller.solve import _options_key
    from auvctl.controller.velocity_form import SparseFormulation

    s = load_scenario("case1_spiral").scenario
    vehicle, Ts = load_vehicle(s.vehicle), s.simulation.Ts
    limits = dataclasses.replace(constraint_set(s), box_lo=np.array([-16.0, -25.0, -np.inf]),
                                 box_hi=np.array([16.0, 25.0, np.inf]))
    spec = QPSpec(s.controller.N, s.controller.Nu, Ts * vehicle.M_inv, limits,
                  limits.tightened(0.01), weights(s))
    build = {"sparse": SparseFormulation.build, "condensed": CondensedFormulation.build}
    fast_qps, slow_qps = build[formulation](spec), build[formulation](spec)
    fast, slow = CvxpySolve(), CvxpySolve(fast_path=False)
    names = ("governor", "mpc", "recovery")
    expected = set(names) - ({"recovery"} if formulation == "sparse" else set())
    read = set()
    nu = np.array([0.3, -0.1, 0.1, 0.01, 0.02, -0.01])
    for step in range(4):
        x = np.r_[1.0 + 0.1 * step, -2.0, 3.0, 0.05, -0.1, 0.3, nu]
        x_prev = x - Ts * np.r_[nu, np.zeros(6)]
        model = lpv_model(vehicle, x, Ts)
        y_d = x[:6] + np.r_[0.5, 0.5, 0.2, 0.0, 0.0, 0.0]
        for qps in (fast_qps, slow_qps):
            qps.governor.update(model, x, x_prev, np.zeros(6), y_d)
            qps.mpc.update(model, x, x_prev, np.zeros(6), y_d, False)
            qps.recovery.update(model, x, x_prev, np.zeros(6), y_d)
        for name in names:
            a, b = getattr(fast_qps, name), getattr(slow_qps, name)
            ra, rb = fast(a.problem, a.variables), slow(b.problem, b.variables)
            assert (ra.status, ra.iterations, ra.message) == (
                rb.status, rb.iterations, rb.message), name
            for va, vb in zip(a.problem.variables(), b.problem.variables(), strict=True):
                np.testing.assert_array_equal(va.value, vb.value, err_msg=name)
            assert a.problem.status == b.problem.status, name
            if name in expected and name not in read and ra.status != SolveStatus.ERROR:
                # compiled (a failed solve builds no program): its layout must be readable
                program = _ClarabelProgram._build(a.problem, fast.options,
                                                  _options_key(fast.options))
                assert isinstance(program, _ClarabelProgram), (
                    f"cvxpy {cp.__version__}: the {name} QP's compiled program is not one "
                    "auvctl.controller.solve reproduces")
                read.add(name)
    assert read == expected
    for name in names:  # and the fast solves went through the program (or, refused, not)
        program = getattr(fast_qps, name).problem._auvctl_clarabel
        assert isinstance(program, _ClarabelProgram) == (name in expected), name


def _log_arrays(res) -> dict[str, np.ndarray]:
    """Every array of a SimulationResult but the wall times, by name."""
    out = {}
    for f in dataclasses.fields(res):
        value = getattr(res, f.name)
        if f.name == "step_time":
            continue
        if isinstance(value, np.ndarray):
            out[f.name] = value
        elif f.name == "solver":
            for qp, fields in value.items():
                for key, arr in fields.items():
                    if key != "time":
                        out[f"{f.name}/{qp}/{key}"] = arr
    return out


def test_a_30_s_closed_loop_run_logs_what_the_old_path_logs():
    loaded = _short([], 30.0)
    old = run_scenario(loaded, controller=_controller(loaded, fast=False))
    run = build_run(loaded)
    assert run.controller.solve.fast_path  # the default path is the fast one
    new = run_scenario(loaded, run=run)
    a, b = _log_arrays(old), _log_arrays(new)
    assert a.keys() == b.keys() and len(a) > 20
    for name in a:
        if a[name].dtype == object:
            assert list(a[name]) == list(b[name]), name
        else:
            np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def _box_qp():
    """``min ||x - p||^2`` s.t. ``lo <= x <= hi`` with parameters ``p``, ``lo``."""
    x, p, lo = cp.Variable(3, name="x"), cp.Parameter(3, name="p"), cp.Parameter(3, name="lo")
    problem = cp.Problem(cp.Minimize(cp.sum_squares(x - p)), [x >= lo, x <= 1.0])
    return problem, x, p, lo


def test_other_options_get_their_own_clarabel_instance_and_leave_the_normal_one():
    problem, x, p, lo = _box_qp()
    twin, tx, tp, tlo = _box_qp()
    fast, slow = CvxpySolve(), CvxpySolve(fast_path=False)
    rng = np.random.default_rng(3)
    extra = {"iterative_refinement_enable": True, "tol_gap_abs": 1e-10}
    for i in range(6):
        value, low = rng.normal(size=3), -np.abs(rng.normal(size=3))
        for pp, ll in ((p, lo), (tp, tlo)):
            set_parameter(pp, value)
            set_parameter(ll, low)
        options = extra if i == 3 else None
        a, b = fast(problem, [x], options), slow(twin, [tx], options)
        assert a.status == b.status == SolveStatus.OPTIMAL
        if options is None:
            np.testing.assert_array_equal(x.value, tx.value)
        else:
            # the old path updates its one instance's settings; this path sets up its
            # own, on this step's data: the same problem, solved to tolerance
            np.testing.assert_allclose(x.value, np.clip(value, low, 1.0), atol=1e-7)
    program = problem._auvctl_clarabel
    assert len(program.solvers) == 2
    normal = program.solvers[tuple(sorted(fast.options.items()))]
    assert normal.get_settings().iterative_refinement_enable is False


def test_failures_are_reported_as_the_old_path_reports_them():
    problem, x, p, lo = _box_qp()
    twin, tx, tp, tlo = _box_qp()
    clean, cx, cp_, clo = _box_qp()  # the old path, without the call with other options
    fast, slow = CvxpySolve(), CvxpySolve(fast_path=False)

    def both(value, low, options=None):
        for pp, ll in ((p, lo), (tp, tlo), (cp_, clo)):
            set_parameter(pp, value)
            set_parameter(ll, low)
        if options is None:
            slow(clean, [cx])
        return fast(problem, [x], options), slow(twin, [tx], options)

    a, b = both(np.zeros(3), -np.ones(3))  # the first solve compiles (problem.solve)
    assert a.status == b.status == SolveStatus.OPTIMAL
    a, b = both(np.zeros(3), np.full(3, 2.0))  # lo > 1: infeasible
    assert a.status == b.status == SolveStatus.INFEASIBLE
    assert a.message == b.message and x.value is None and tx.value is None
    a, b = both(np.full(3, 5.0), -np.ones(3), {"max_iter": 1})  # the iteration limit
    # its last iterate is kept, INACCURATE (the controllers check its plan), on both paths
    assert a.status == b.status == SolveStatus.INACCURATE and a.message == b.message
    assert "user_limit" in a.message
    np.testing.assert_array_equal(x.value, tx.value)
    # back to the normal options: the iteration limit was this call's only (the old path
    # keeps it, set on its one Clarabel instance, for every later solve)
    a, _ = both(np.full(3, 0.5), -np.ones(3))
    assert a.status == SolveStatus.OPTIMAL
    np.testing.assert_array_equal(x.value, cx.value)
    # a Parameter without a value is a bug, on the fast path as on the old one
    p.value = None
    with pytest.raises(cp.error.ParameterError):
        fast(problem, [x])


def test_a_problem_outside_what_it_reproduces_keeps_problem_solve():
    # a second-order cone: not one of the controller's QPs; CVXPY solves it each time
    x, p = cp.Variable(2), cp.Parameter(2)
    problem = cp.Problem(cp.Minimize(cp.norm(x - p, 2) + cp.sum_squares(x)))
    solve = CvxpySolve()
    for value in ([1.0, 2.0], [3.0, -1.0]):
        p.value = np.array(value)
        rec = solve(problem, [x])
        assert rec.status == SolveStatus.OPTIMAL
    assert problem._auvctl_clarabel is None


def test_set_parameter_stores_what_cvxpys_setter_stores_and_refuses_the_same():
    plain, nonneg = cp.Parameter((2, 3)), cp.Parameter(nonneg=True)
    ref, ref_nonneg = cp.Parameter((2, 3)), cp.Parameter(nonneg=True)
    value = np.arange(6.0).reshape(2, 3) - 2.5
    set_parameter(plain, value)
    ref.value = value
    np.testing.assert_array_equal(plain.value, ref.value)
    value[0, 0] = 99.0  # stored as a copy
    assert plain.value[0, 0] == -2.5
    set_parameter(nonneg, 1.0)
    ref_nonneg.value = 1.0
    assert float(nonneg.value) == float(ref_nonneg.value)
    with pytest.raises(ValueError, match="Invalid dimensions"):
        set_parameter(plain, np.zeros(6))
    with pytest.raises(ValueError):
        set_parameter(plain, np.full((2, 3), np.nan))  # CVXPY: "must be real"
    with pytest.raises(ValueError):
        set_parameter(nonneg, -1.0)  # CVXPY: "must be nonnegative"
