"""Solving a compiled CVXPY problem and reporting its outcome as a `SolveRecord`."""

from __future__ import annotations

import functools
import time
import warnings
from typing import TYPE_CHECKING, Any

import cvxpy as cp
import numpy as np

from auvctl.controller.base import DATA_ERRORS, USABLE, SolveRecord, SolveStatus
from auvctl.errors import InputError, Problem
from auvctl.kinematics import Array

if TYPE_CHECKING:
    from auvctl.controller.fast_kernel import ControllerKernels
    from auvctl.scenario import Scenario

#: what a failing solve raises: CVXPY's `SolverError` (CVXPY turns a solver's own failure,
#: Clarabel's included, into it) and numpy's numerical errors. Everything else is a bug.
NUMERICAL_ERRORS = (cp.error.SolverError, *DATA_ERRORS)

_STATUS = {
    cp.OPTIMAL: SolveStatus.OPTIMAL,
    cp.OPTIMAL_INACCURATE: SolveStatus.INACCURATE,
    # the last iterate at the iteration limit: used, as an "almost solved" one, only when
    # its plan passes the check, else re-solved accurately (on an AMD EPYC's BLAS, Case 1
    # with preview and predicted scheduling stalled once at 200 iterations)
    cp.USER_LIMIT: SolveStatus.INACCURATE,
    cp.INFEASIBLE: SolveStatus.INFEASIBLE,
    cp.INFEASIBLE_INACCURATE: SolveStatus.INFEASIBLE,
    cp.UNBOUNDED: SolveStatus.ERROR,
    cp.UNBOUNDED_INACCURATE: SolveStatus.ERROR,
}


#: Solver settings chosen for this controller (a scenario's ``[solver.options]`` override
#: them). Clarabel: presolve off, so that CVXPY's warm path updates the data of the
#: existing solver instead of setting up a new one every step; no iterative refinement
#: and a longer step (0.999 of the way to the boundary): on these well-scaled QPs that
#: takes 20 % off the step time with the same number of iterations and plans within
#: 3e-6 of tau_max of a 1e-10-tolerance solve (bench replay of Case 1).
DEFAULT_OPTIONS: dict[str, dict[str, Any]] = {
    "CLARABEL": {
        "presolve_enable": False,
        "iterative_refinement_enable": False,
        "max_step_fraction": 0.999,
    },
}


def installed_qp_solvers() -> list[str]:
    """Installed CVXPY solvers that can solve the controller's QPs: CVXPY's QP solvers, and
    its conic solvers with second-order cones (CVXPY passes them the QP as a cone program).
    An LP-only solver such as ``SCIPY`` is installed with CVXPY but is not one of them."""
    from cvxpy.constraints import SOC
    from cvxpy.reductions.solvers.defines import QP_SOLVERS, SOLVER_MAP_CONIC

    def takes_qp(name: str) -> bool:
        conic = SOLVER_MAP_CONIC.get(name)
        return name in QP_SOLVERS or (conic is not None and SOC in conic.SUPPORTED_CONSTRAINTS)

    return sorted(n for n in cp.installed_solvers() if takes_qp(n))


@functools.cache
def qp_solvers() -> tuple[str, ...]:
    """`installed_qp_solvers`, asked once per process."""
    return tuple(installed_qp_solvers())


#: `why_not_qp_solver`'s answer for a name CVXPY does not know (most likely a typo)
UNKNOWN_SOLVER = "not a CVXPY solver"


def why_not_qp_solver(name: str) -> str | None:
    """Why the CVXPY solver ``name`` (upper case) cannot solve the controller's QPs here.

    Returns
    -------
    str or None
        None when it can (one of `qp_solvers`); else ``"installed, but does not solve
        QPs in CVXPY"``, ``"not installed"`` (a solver CVXPY knows) or `UNKNOWN_SOLVER`.
    """
    from cvxpy.reductions.solvers.defines import CONIC_SOLVERS, QP_SOLVERS

    if name in qp_solvers():
        return None
    if name in cp.installed_solvers():
        return "installed, but does not solve QPs in CVXPY"
    if name in QP_SOLVERS or name in CONIC_SOLVERS:
        return "not installed"
    return UNKNOWN_SOLVER


@functools.lru_cache(maxsize=64)
def _rejected_options(name: str, options: tuple[tuple[str, Any], ...]) -> str | None:
    """Why ``name`` cannot solve a two-variable QP with ``options`` (None: it can).

    Solver options are each solver's own; trying them on a trivial QP is the one check
    that works for all, and it turns what would fail every step of a run into one error.
    """
    x = cp.Variable(2)
    problem = cp.Problem(cp.Minimize(cp.sum_squares(x - 1.0)), [x <= 0.5])
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            problem.solve(solver=name, **{**DEFAULT_OPTIONS.get(name, {}), **dict(options)})
    except Exception as exc:  # each solver raises its own types for a bad setting
        return str(exc).strip() or type(exc).__name__
    return None


def check_cvxpy_solver(s: Scenario, source: str) -> None:
    """Refuse, before a run starts, a ``[solver]`` that would fail on every step: a name
    that is not an installed CVXPY solver for QPs, or options the solver rejects on a
    trivial QP. (The schema only checks the settings' form; this asks the solvers.)

    Parameters
    ----------
    s : Scenario
    source : str
        The file the settings came from, for the message (`LoadedScenario.origin`).

    Raises
    ------
    InputError
        Naming ``solver.name`` or ``solver.options`` (``solver.preset`` when the preset's
        solver is missing).
    """
    name = s.solver.name
    if s.solver.preset is not None and name not in qp_solvers():
        raise InputError(source, [Problem(
            "solver.preset", f"preset = {s.solver.preset!r} needs {name}, which is not "
                             'installed: pip install "auvctl[solvers]"')])
    if name not in qp_solvers():
        raise InputError(source, [Problem(
            "solver.name", f"{name!r} is not an installed CVXPY solver for QPs; installed: "
                           f"{', '.join(qp_solvers())}")])
    if s.solver.options:
        why = _rejected_options(name, tuple(sorted(s.solver.options.items())))
        if why is not None:
            raise InputError(source, [Problem(
                "solver.options", f"{name} does not solve a trivial QP with these options: "
                                  f"{why}")])


def set_parameter(param: cp.Parameter, value: Any) -> None:
    """``param.value = value``, with CVXPY's checks done directly for a plain Parameter.

    CVXPY checks an assigned value by projecting it on the Parameter's attributes and
    comparing (``Leaf._validate_value``): ~30 us a call, and the QPs take ten values a
    solve. For a Parameter without attributes (nonneg, symmetric, bounds...) that check
    comes down to the shape and a real, non-NaN value; those are checked here and the
    value is stored as a float copy, a scalar as a float (nonneg: checked >= 0).
    Anything else (another attribute, a NaN, a complex or object value) goes through
    CVXPY's setter, with its own errors.

    Parameters
    ----------
    param : cvxpy.Parameter
    value : array_like
        The value, in the Parameter's shape (and units).

    Raises
    ------
    ValueError
        A wrong shape (CVXPY's message), or whatever CVXPY's setter raises.
    """
    arr = np.asarray(value)
    # kept on CVXPY's Parameter (a class not ours: an attribute it may not have yet)
    kind = getattr(param, "_auvctl_kind", None)
    if kind is None:  # a Parameter's attributes are fixed at construction
        attrs = param.attributes
        plain = (param.sparse_idx is None and attrs["bounds"] is None
                 and not any(v for k, v in attrs.items() if k not in ("bounds", "nonneg")))
        # the one attribute the QPs use: nonneg (Algorithm 1's selector), checked exactly
        # here (CVXPY's setter, which takes values a tolerance below zero, gets the rest)
        kind = param._auvctl_kind = ("nonneg" if attrs["nonneg"] else "plain") if plain else "other"
    if (kind == "other" or arr.dtype.kind not in "fiu" or np.isnan(arr).any()
            or (kind == "nonneg" and not np.all(arr >= 0))):
        param.value = value
        return
    if arr.shape != param.shape:
        raise ValueError(f"Invalid dimensions {arr.shape} for Parameter value.")
    # a scalar as CVXPY keeps a Python float, an array as a float copy
    param.save_value(float(arr) if arr.ndim == 0 else np.array(arr, dtype=float))


class PreparedProblem(cp.Problem):
    """A CVXPY problem whose Parameters are written from other data just before each solve
    (`prepare_solve`): by its own ``solve``, and by `CvxpySolve` when it solves the compiled
    program without calling ``solve``."""

    def prepare_solve(self) -> None:
        """Write the Parameters."""
        raise NotImplementedError

    def solve(self, *args: Any, **kwargs: Any) -> Any:
        self.prepare_solve()
        return super().solve(*args, **kwargs)


class CvxpySolve:
    """Re-solve a compiled (DPP) CVXPY problem with one solver.

    Parameters
    ----------
    solver : str
        A CVXPY solver name (``"CLARABEL"``, ``"OSQP"``, ...).
    options : dict
        Keyword arguments for the solver.
    fast_path : bool
        For Clarabel: solve from CVXPY's compiled program directly (`_ClarabelProgram`:
        the same data, the same Clarabel calls, the same answer bit for bit, without
        CVXPY's per-solve overhead). False sends every solve through ``problem.solve``
        (the reference the tests compare with). Other solvers always use ``problem.solve``.

    Notes
    -----
    An ``optimal_inaccurate`` answer (Clarabel's "almost solved") is reported as
    INACCURATE; the controllers use it only after checking its plan (docs/qps.md#checks). So is a
    ``user_limit`` one (the iteration or time limit reached, the last iterate kept): the
    same check decides, and a plan that fails it is re-solved once more accurately
    (`auvctl.controller.velocity_mpc.checked_answer`) before the step falls back.

    The problem stays the single source: the first solve of each problem (and of each
    problem the fast path does not reproduce, and each whose ``solve`` is replaced on the
    instance, as the fault-injection tests do) goes through ``problem.solve``, which
    compiles it.
    """

    #: it takes a QP's CVXPY problem and variables (`auvctl.controller.formulation.QPSolver`)
    takes_dense_qp = False

    def __init__(self, solver: str = "CLARABEL", options: dict[str, Any] | None = None,
                 fast_path: bool = True):
        self.solver = solver.upper()
        self.options = {**DEFAULT_OPTIONS.get(self.solver, {}), **(options or {})}
        self.fast_path = fast_path and self.solver == "CLARABEL"

    def use_kernels(self, kernels: ControllerKernels) -> None:
        """Nothing to switch: CVXPY's solves have no compiled twins."""

    def __call__(self, problem: cp.Problem, variables: list[cp.Variable],
                 options: dict[str, Any] | None = None) -> SolveRecord:
        """Solve ``problem``; never raises for a failing solve.

        Parameters
        ----------
        problem : cvxpy.Problem
        variables : list of cvxpy.Variable
            Checked for finite values before the answer is called usable.
        options : dict, optional
            Solver options merged over `options` for this call only (e.g. a re-solve with
            iterative refinement on).

        Returns
        -------
        SolveRecord
            ``status`` is OPTIMAL or INACCURATE only when the variables hold a usable,
            finite answer.

        Raises
        ------
        cvxpy.error.ParameterError
            A Parameter has no value: a bug, not a failed solve (as are shape errors).
        """
        t0 = time.perf_counter()
        opts = self.options if not options else {**self.options, **options}
        try:
            with warnings.catch_warnings():
                # an inaccurate solve is reported in the record, not as a Python warning
                warnings.simplefilter("ignore", UserWarning)
                self._solve(problem, opts)
        except NUMERICAL_ERRORS as exc:
            # docs/qps.md#fallbacks: a failing solver does not end the run; anything else (a missing
            # parameter, a shape error: a bug) raises
            return SolveRecord(status=SolveStatus.ERROR, time=time.perf_counter() - t0,
                               message=f"{type(exc).__name__}: {exc}")
        elapsed = time.perf_counter() - t0
        status = _STATUS.get(problem.status, SolveStatus.ERROR)
        message = "" if status == SolveStatus.OPTIMAL else f"solver status {problem.status}"
        if status in USABLE:
            for v in variables:
                if v.value is None or not np.all(np.isfinite(v.value)):
                    status, message = SolveStatus.ERROR, "non-finite answer"
                    break
        stats = problem.solver_stats
        iters = stats.num_iters if stats is not None and stats.num_iters is not None else -1
        value = problem.value
        objective = float(value) if value is not None and np.isfinite(value) else float("nan")
        return SolveRecord(status=status, time=elapsed, iterations=int(iters),
                           objective=objective, message=message)

    def _solve(self, problem: cp.Problem, opts: dict[str, Any]) -> None:
        """One solve, by `_ClarabelProgram` where it applies, else ``problem.solve``."""
        program = _fast_program(problem) if self.fast_path else None
        key = _options_key(opts) if self.fast_path else None
        if program is None or key is None:
            problem.solve(solver=self.solver, warm_start=True, **opts)
            if key is not None and _fast_program(problem) is None and _may_build(problem):
                # compiled now: reproduce CVXPY from the next solve on (None: it keeps
                # problem.solve)
                problem._auvctl_clarabel = _ClarabelProgram.build(problem, opts, key)
            return
        if isinstance(problem, PreparedProblem):
            problem.prepare_solve()
        program.solve(problem, key, opts)


_UNBUILT = object()


def _fast_program(problem: cp.Problem) -> _ClarabelProgram | None:
    """The problem's `_ClarabelProgram`, when it has one that may be used now: built, the
    compiled program CVXPY still caches, ``solve`` not replaced on the instance."""
    # kept on CVXPY's problem object (a class not ours: an attribute it may not have yet)
    program = getattr(problem, "_auvctl_clarabel", None)
    if (program is None or program is _UNBUILT or "solve" in vars(problem)
            or problem._cache.param_prog is not program.prog):
        return None
    return program


def _may_build(problem: cp.Problem) -> bool:
    """Whether to try a `_ClarabelProgram` for ``problem``: not yet tried, ``solve`` the
    plain one (or one that only prepares the Parameters, `PreparedProblem`)."""
    if getattr(problem, "_auvctl_clarabel", _UNBUILT) is not _UNBUILT:  # as `_fast_program`
        program = problem._auvctl_clarabel
        # tried and refused (None) stays refused; a stale one (recompiled) is rebuilt
        if program is None or problem._cache.param_prog is program.prog:
            return False
    plain = type(problem).solve in (cp.Problem.solve, PreparedProblem.solve)
    return plain and "solve" not in vars(problem)


def _options_key(opts: dict[str, Any]) -> tuple | None:
    """A hashable key of solver options (None: an unhashable value, use problem.solve)."""
    key = tuple(sorted(opts.items()))
    try:
        hash(key)
    except TypeError:
        return None
    return key


class _ClarabelProgram:
    """CVXPY's compiled form of one DPP problem for Clarabel, applied without CVXPY.

    Built after a first ``problem.solve(solver="CLARABEL")`` has compiled the problem (the
    ``ParamConeProg`` CVXPY caches: sparse tensors that map the parameter vector to the
    values of ``P``, ``q``, ``A``, ``b``). Each solve then takes the same steps as
    CVXPY's cached path with presolve off, without the machinery around them: the
    parameter vector is read from the Parameters' values (already checked when the
    controllers assigned them), the tensors are applied with the same sparse products
    (the same sums in the same order, so the same numbers), the values go into fixed
    index sets of the fixed sparsity patterns, and Clarabel's data-update path
    (``DefaultSolver.update``) is called as ``clarabel_conif`` calls it. The answer goes
    back into the Variables through index maps read off CVXPY's own inverse mapping.

    Everything that could make the data differ from CVXPY's is checked once, at build:
    the chain holds only reductions whose parameter handling is the identity, the index
    maps reproduce CVXPY's ``P``, ``q``, ``A``, ``b`` bit for bit, and the inverse mapping
    is a pure gather. A problem that fails a check keeps using ``problem.solve``
    (`build` returns None). Dual values are not recovered: the constraints' are cleared.
    """

    #: reductions whose `update_parameters` this class may skip: the parameters the
    #: compiled program reads are the problem's own (checked in `build`)
    _REDUCTIONS = ("Dcp2Cone", "CvxAttr2Constr", "EliminateZeroSized", "ConeMatrixStuffing",
                   "CLARABEL")

    def __init__(self, problem: cp.Problem, prog: Any, inverse_data: list, solver: Any,
                 key: tuple) -> None:
        import scipy.sparse as sp

        self.prog = prog
        n = prog.x.size
        self.n = n
        self._params = [(p, prog.param_id_to_col[p.id], p.size) for p in prog.parameters]
        # Parameters the compiled program does not read: CVXPY still asks for their values
        used = {p.id for p in prog.parameters}
        self._unread = [p for p in problem.parameters() if p.id not in used]
        from cvxpy.lin_ops.lin_op import CONSTANT_ID

        self._const_col = prog.param_id_to_col[CONSTANT_ID]  # the 1 of the affine maps
        self._param_vec = np.zeros(prog.total_param_size + 1)
        self._q_tensor = prog.q  # (n + 1, params + 1): q and the objective's offset
        # A, b: CVXPY forms the CSC matrix [A b] from the tensor's values and a fixed
        # pattern, cuts off the last column and negates A. The same scipy operations on
        # the positions 1..nnz (exact in floating point) give where each value goes.
        red_A = prog.reduced_A
        self._A_tensor = red_A.reduced_mat
        indices, indptr, shape = red_A.problem_data_index
        probe = sp.csc_array((np.arange(1.0, len(indices) + 1), indices, indptr), shape=shape)
        A_pos = probe[:, :-1].tocsc()
        self._A_take = _positions(A_pos.data, len(indices))
        self._A_pattern = (A_pos.indices.copy(), A_pos.indptr.copy(), A_pos.shape)
        b_pos = probe[:, [-1]].tocsc()  # CVXPY: M[:, [-1]].toarray()
        self._b_rows = b_pos.indices.copy()
        self._b_take = _positions(b_pos.data, len(indices))
        if len(np.unique(self._b_rows)) != len(self._b_rows):
            raise _Unsupported("repeated rows in b")
        self.m = shape[0]
        # P: CVXPY forms the full CSC matrix, clarabel_conif takes sp.triu(P).tocsc()
        red_P = prog.reduced_P
        self._P_tensor = red_P.reduced_mat
        indices, indptr, shape = red_P.problem_data_index
        probe = sp.csc_array((np.arange(1.0, len(indices) + 1), indices, indptr), shape=shape)
        P_pos = sp.triu(probe).tocsc()
        self._P_take = _positions(P_pos.data, len(indices))
        self._P_pattern = (P_pos.indices.copy(), P_pos.indptr.copy(), P_pos.shape)
        self.cones = _clarabel_cones(prog.cone_dims)
        self._var_take = self._inverse_map(problem, inverse_data)
        #: Clarabel instances by solver options: the one CVXPY set up at the first solve
        #: (its ``_solver_cache``), and one of its own for each other set of options
        self.solvers: dict[tuple, Any] = {key: solver}

    def _inverse_map(self, problem: cp.Problem, inverse_data: list) -> list:
        """``(variable, indices)``: each Variable's value is ``x[indices]``, read off
        CVXPY's inverse mapping of two probe solutions (``x = 1..n``, then a random one:
        anything but a pure gather is refused)."""
        from types import SimpleNamespace

        chain = problem._cache.solving_chain

        def invert(x: Array) -> dict:
            fake = SimpleNamespace(x=x, z=None, s=None, status="Solved", obj_val=0.0,
                                   solve_time=0.0, iterations=0)
            return chain.invert(fake, inverse_data).primal_vars

        first = invert(np.arange(1.0, self.n + 1))
        check = np.random.default_rng(0).normal(size=self.n)
        second = invert(check)
        out = []
        for v in problem.variables():
            if v.id not in first or v.sparse_idx is not None:
                raise _Unsupported(f"variable {v.name()} not a slice of x")
            take = _positions(np.asarray(first[v.id], dtype=float), self.n)
            if take.shape != v.shape or not np.array_equal(check[take], second[v.id]):
                raise _Unsupported(f"variable {v.name()} not a gather of x")
            out.append((v, take))
        return out

    @classmethod
    def build(cls, problem: cp.Problem, options: dict[str, Any],
              key: tuple) -> _ClarabelProgram | None:
        """The program of ``problem``, compiled by CVXPY (a solve with ``options``, whose
        key is ``key``, must just have run), or None when its chain or data are not ones
        this class reproduces, or CVXPY's internals are not those of the 1.9 series this
        was written against (then ``problem.solve`` keeps solving it)."""
        try:
            return cls._build(problem, options, key)
        except (AttributeError, KeyError, TypeError, _Unsupported):
            return None

    @classmethod
    def _build(cls, problem: cp.Problem, options: dict[str, Any],
               key: tuple) -> _ClarabelProgram | None:
        cache = problem._cache
        prog, chain = cache.param_prog, cache.solving_chain
        solver = problem._solver_cache.get("CLARABEL")
        # presolve (or chordal decomposition) on: CVXPY sets up a new solver every solve
        if prog is None or chain is None or solver is None or not solver.is_data_update_allowed():
            return None
        if [type(r).__name__ for r in chain.reductions] != list(cls._REDUCTIONS):
            return None
        own = {p.id: p for p in problem.parameters()}
        if (prog.P is None or prog.lb_tensor is not None or prog.ub_tensor is not None
                or prog.reduced_A.problem_data_index is None
                or prog.reduced_P.problem_data_index is None
                or any(own.get(p.id) is not p for p in prog.parameters)
                or prog.cone_dims.soc or prog.cone_dims.psd or prog.cone_dims.exp
                or prog.cone_dims.p3d or prog.cone_dims.pnd):
            return None
        data, _, inverse_data = problem.get_problem_data(solver="CLARABEL", solver_opts=options)
        self = cls(problem, prog, inverse_data, solver, key)
        if not self._reproduces(data):
            return None
        for c in problem.constraints:  # not recovered by this path: no stale values
            for dv in c.dual_variables:
                dv.save_value(None)
        return self

    def _reproduces(self, data: dict) -> bool:
        """Whether `data` gives CVXPY's ``P`` (upper triangle), ``q``, ``A``, ``b`` bit for
        bit, patterns included (`data` from ``problem.get_problem_data``)."""
        import scipy.sparse as sp

        P, q, A, b = self.data()
        P_ref = sp.triu(data[cp.settings.P]).tocsc()
        A_ref = data[cp.settings.A]
        same = [np.array_equal(q, data[cp.settings.C]), np.array_equal(b, data[cp.settings.B])]
        for vals, (idx, ptr, shape), ref in ((P, self._P_pattern, P_ref),
                                             (A, self._A_pattern, A_ref)):
            same += [shape == ref.shape, np.array_equal(idx, ref.indices),
                     np.array_equal(ptr, ref.indptr), np.array_equal(vals, ref.data)]
        return all(same)

    def matrices(self) -> tuple[Any, Any]:
        """This step's ``P`` (upper triangle) and ``A`` as CSC matrices (a new solver)."""
        import scipy.sparse as sp

        P, _, A, _ = self.data()
        return (sp.csc_array((P, *self._P_pattern[:2]), shape=self._P_pattern[2]),
                sp.csc_array((A, *self._A_pattern[:2]), shape=self._A_pattern[2]))

    def data(self) -> tuple[Array, Array, Array, Array]:
        """This step's Clarabel data from the Parameters' values: the values of ``P``'s
        upper triangle and of ``A`` in their CSC patterns, ``q`` and ``b``.

        Raises
        ------
        cvxpy.error.ParameterError
            A Parameter has no value (CVXPY's own message): a bug, never a failed solve.
        """
        vec = self._param_vec
        for p, col, size in self._params:
            value = p.value
            if value is None:
                _missing(p)
            vec[col:col + size] = np.ravel(value, order="F")
        for p in self._unread:
            if p.value is None:
                _missing(p)
        vec[self._const_col] = 1.0
        # the products CVXPY's `get_matrix_from_tensor` computes (same operands)
        A_vals = self._A_tensor @ vec
        P_vals = self._P_tensor @ vec
        q = (self._q_tensor @ vec)[:self.n]
        b = np.zeros(self.m)
        b[self._b_rows] = A_vals[self._b_take]
        return P_vals[self._P_take], q, -A_vals[self._A_take], b

    @staticmethod
    def _objective_value(problem: cp.Problem) -> Any:
        """``problem.objective.value`` once every Parameter has a value."""
        from cvxpy.interface.matrix_utilities import scalar_value

        v = problem.objective.args[0]._value_impl()
        return None if v is None else scalar_value(v)

    def solve(self, problem: cp.Problem, key: tuple, options: dict[str, Any]) -> str:
        """Solve with this step's Parameter values and write the outcome into ``problem``
        (Variables, value, status, solver stats) as CVXPY's ``unpack_results`` would.

        Returns
        -------
        str
            CVXPY's status.

        Raises
        ------
        cvxpy.error.SolverError
            Clarabel failed (CVXPY's message).
        """
        from cvxpy.problems.problem import SolverStats
        from cvxpy.reductions.solvers.conic_solvers.clarabel_conif import CLARABEL

        P, q, A, b = self.data()
        solver = self.solvers.get(key)
        if solver is None:
            # another set of options: a Clarabel instance of its own, set up on this data,
            # so that the normal path's instance keeps its settings
            import clarabel

            Pm, Am = self.matrices()
            settings = CLARABEL.parse_solver_opts(False, options)
            solver = clarabel.DefaultSolver(Pm, q, Am, b, self.cones, settings)
            self.solvers[key] = solver
        else:
            # clarabel_conif's update (same values, same patterns; settings unchanged).
            # (A partial update of only the entries that read a Parameter gave other
            # iterates: Clarabel's update is not entry by entry; all of it, as CVXPY.)
            solver.update(P=P, q=q, A=A, b=b)
        result = solver.solve()
        status_map = CLARABEL.STATUS_MAP
        status = status_map.get(str(result.status), cp.settings.SOLVER_ERROR)
        if (status == cp.settings.SOLVER_ERROR and str(result.status) == "InsufficientProgress"
                and CLARABEL.ACCEPT_UNKNOWN in options and result.x is not None
                and result.z is not None):
            status = cp.OPTIMAL_INACCURATE
        if status in cp.settings.ERROR:
            raise cp.error.SolverError(
                "Solver 'CLARABEL' failed. Try another solver, or solve with verbose=True "
                "for more information.")
        if status in cp.settings.SOLUTION_PRESENT:
            x = np.asarray(result.x, dtype=float)
            for v, take in self._var_take:
                v.save_value(x[take])
            # CVXPY's problem.value, `objective.value` (the expression at the variables'
            # values) without its walk over the parameters: `data` checked them
            value = self._objective_value(problem)
        else:  # infeasible or unbounded: no values, as CVXPY's `failure_solution`
            for v, _ in self._var_take:
                v.save_value(None)
            value = {cp.INFEASIBLE: np.inf, cp.INFEASIBLE_INACCURATE: np.inf,
                     cp.UNBOUNDED: -np.inf, cp.UNBOUNDED_INACCURATE: -np.inf}.get(status, np.nan)
        problem._value, problem._status = value, status
        problem._solver_stats = SolverStats("CLARABEL", solve_time=result.solve_time,
                                            num_iters=result.iterations)
        return status


def _missing(p: cp.Parameter) -> None:
    """Raise CVXPY's error for a Parameter without a value."""
    raise cp.error.ParameterError(
        f"A Parameter (whose name is '{p.name()}') does not have a value associated with "
        "it; all Parameter objects must have values before solving a problem.")


class _Unsupported(Exception):
    """A compiled problem this module does not reproduce (it keeps `problem.solve`)."""


def _positions(probe_values: Array, size: int) -> Array:
    """0-based positions from probe values ``1..size`` (exact integers, each at most once).

    Raises
    ------
    _Unsupported
        A value is not one of them (the operation summed or scaled entries).
    """
    pos = probe_values - 1.0
    take = pos.astype(np.intp)
    if (not np.array_equal(take, pos) or np.any(take < 0) or np.any(take >= size)
            or len(np.unique(take)) != take.size):
        raise _Unsupported("not a selection")
    return take


def _clarabel_cones(dims: Any) -> list:
    """Clarabel's cones of a QP's cone dimensions (CVXPY's order: zero, then nonnegative)."""
    from cvxpy.reductions.solvers.conic_solvers.clarabel_conif import dims_to_solver_cones

    return dims_to_solver_cones(dims)
