"""DAQP on the condensed QPs, called directly: the fast path (``solver.interface =
"direct"``, the ``fast`` preset).

Nothing here imports CVXPY: the condensed QPs' numbers are computed in numpy
(`auvctl.controller.condensed`), so a fast run never loads CVXPY unless some QP is solved
through it.
"""

from __future__ import annotations

import functools
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from auvctl.controller.base import DATA_ERRORS, SolveRecord, SolveStatus
from auvctl.controller.condensed import DenseQP
from auvctl.errors import InputError, Problem
from auvctl.kinematics import Array

if TYPE_CHECKING:
    from auvctl.controller.fast_kernel import ControllerKernels
    from auvctl.scenario import Scenario


class DirectDAQP:
    """Solve the condensed QPs (`auvctl.controller.condensed.DenseQP`) with DAQP directly,
    without CVXPY's per-solve overhead: the fastest option, for users who need it.

    ``G u <= h`` rows that come in pairs ``a u <= b``, ``-a u <= c`` (`DenseQP.pairs`) are
    one two-sided row ``-c <= a u <= b`` for DAQP: half the rows.

    **Screening (exact).** DAQP's setup (the Cholesky factor ``R`` of the Hessian and
    ``A R^-1`` for every row) costs far more than its iterations on these QPs (Case 1's
    MPC: ~65 us on all 140 rows, ~35 us on the 12 equalities alone, one iteration of
    tens of ns), and at an optimum only a few of the 128 two-sided rows are active. So
    each solve first takes the equalities and the rows that were active at the last solve
    of this QP, then checks the answer against every row (one product ``G u``); rows it
    violates by more than `SCREEN_TOL` (relative to the row's bound) join the set and the
    QP is solved again, until no row is violated. The answer is then the full QP's: it
    minimises a strictly convex cost over a superset of the feasible set and lies in the
    feasible set. A reduced QP that is infeasible proves the full one infeasible. Any other
    failure of a reduced solve is retried on all rows.

    Each QP keeps the active set of its last solve, which starts the next one (DAQP's
    ``sense`` flag 1): the QPs of consecutive steps are close, so most constraints that
    were active stay active.

    Parameters
    ----------
    options : dict
        DAQP settings (``primal_tol``, ``iter_limit``, ...).
    warm_start : bool
        Start each solve from the previous solve's active set.
    screen : bool
        Solve on the screened rows (above); False: on all rows every time.
    """

    #: `auvctl.controller.formulation.QPSolver`'s attributes: the controllers pass it the
    #: `DenseQP` itself, not its CVXPY problem
    solver = "DAQP"
    takes_dense_qp = True
    #: DAQP's sense flags: an inequality, active at the start, at its lower bound, an
    #: equality
    _INEQ, _ACTIVE, _LOWER, _EQ = 0, 1, 2, 5
    #: a row joins the screened set when the answer exceeds its bound by more than this
    #: fraction of ``max(1, |bound|)``: 1e-3 of DAQP's default primal tolerance
    SCREEN_TOL = 1e-9

    def __init__(self, options: dict[str, Any] | None = None, warm_start: bool = True,
                 screen: bool = True):
        import daqp  # a dependency; imported only by the direct path

        self._daqp = daqp
        self.options = dict(options or {})
        self.warm_start = warm_start
        self.screen = screen
        #: the compiled kernels of `auvctl.controller.fast_kernel` (None: numpy), given by
        #: a controller that has loaded them (`use_kernels`)
        self.kernels: ControllerKernels | None = None

    def use_kernels(self, kernels: ControllerKernels) -> None:
        """Build DAQP's arrays and check the screened answer with the compiled twins of
        `_arrays` and `_violated` (``kernels.gather``, ``kernels.violations``)."""
        self.kernels = kernels

    @staticmethod
    def _warm(qp: DenseQP) -> Array:
        """The QP's last active set: two-sided row -> sense flag (0: inactive)."""
        ws, m = qp.workspace, qp.layout.m
        warm = ws.get("warm")
        if warm is None or len(warm) != m:
            warm = ws["warm"] = np.zeros(m, dtype=np.int32)
        return warm

    def _arrays(self, qp: DenseQP, rows: Array, warm: Array
                ) -> tuple[Array, Array, Array, Array]:
        """DAQP's ``A``, upper and lower bounds and sense flags for two-sided ``rows``
        followed by the equalities."""
        A2, upper2, lower2 = qp.two_sided()
        d = qp.data
        k, m_e = len(rows), qp.m_eq
        if self.kernels is not None:
            # into buffers of the largest size; their leading rows are DAQP's arrays
            ws = qp.workspace
            buf = ws.get("buffers")
            if buf is None or len(buf[0]) != len(A2) + m_e:
                m = len(A2) + m_e
                buf = ws["buffers"] = (np.empty((m, qp.n)), np.empty(m), np.empty(m),
                                       np.empty(m, dtype=np.int32))
            end = k + m_e
            A, upper, lower, sense = buf[0][:end], buf[1][:end], buf[2][:end], buf[3][:end]
            E, e = (d["E"], d["e"]) if m_e else (np.empty((0, qp.n)), np.empty(0))
            self.kernels.gather(A2, upper2, lower2, E, e, rows, warm, self.warm_start, A,
                                upper, lower, sense)
            return A, upper, lower, sense
        A = np.empty((k + m_e, qp.n))
        upper = np.empty(k + m_e)
        lower = np.empty(k + m_e)
        sense = np.empty(k + m_e, dtype=np.int32)
        np.take(A2, rows, axis=0, out=A[:k])
        np.take(upper2, rows, out=upper[:k])
        np.take(lower2, rows, out=lower[:k])
        if self.warm_start:
            np.take(warm, rows, out=sense[:k])
        else:
            sense[:k] = self._INEQ
        if m_e:
            A[k:] = d["E"]
            upper[k:] = d["e"]
            lower[k:] = d["e"]
            sense[k:] = self._EQ
        return A, upper, lower, sense

    def _violated(self, qp: DenseQP, u: Array, rows: Array) -> Array:
        """Two-sided rows outside ``rows`` whose bounds ``u`` exceeds (see `SCREEN_TOL`)."""
        A, upper, lower = qp.two_sided()
        if self.kernels is not None:
            member = np.zeros(len(A), dtype=np.bool_)
            member[rows] = True
            out = qp.workspace.get("violated")
            if out is None or len(out) != len(A):
                out = qp.workspace["violated"] = np.empty(len(A), dtype=np.intp)
            count = self.kernels.violations(A, upper, lower, u, self.SCREEN_TOL, member, out)
            return out[:count].copy()
        Au = A @ u
        tol = self.SCREEN_TOL
        bad = np.flatnonzero((Au - upper > tol * np.maximum(1.0, np.abs(upper)))
                             | (lower - Au > tol * np.maximum(1.0, np.abs(lower))))
        if not len(bad):
            return bad
        return bad[~np.isin(bad, rows)]

    def __call__(self, problem: DenseQP, variables: Any = None,
                 options: dict[str, Any] | None = None) -> SolveRecord:
        """Solve a condensed QP: ``problem`` is the `DenseQP` itself (a condensed QP's
        ``dense``: its CVXPY problem is never built); ``variables`` is not used;
        ``options``: DAQP settings merged over `options` for this call only (as
        `CvxpySolve`)."""
        t0 = time.perf_counter()
        if not isinstance(problem, DenseQP):
            raise TypeError("DirectDAQP solves the condensed formulation only")
        qp = problem
        d = qp.data
        settings = self.options if options is None else {**self.options, **options}
        try:
            warm = self._warm(qp)
            m_i = len(warm)
            rows = np.flatnonzero(warm) if self.screen else np.arange(m_i)
            H2, g2 = 2.0 * d["Hq"], 2.0 * d["g"]
            iters = 0
            while True:
                A, upper, lower, sense = self._arrays(qp, rows, warm)
                u, fval, exitflag, info = self._daqp.solve(H2, g2, A, upper, lower, sense,
                                                           **settings)
                iters += int(info.get("iterations", 0)) if isinstance(info, dict) else 0
                ok = exitflag >= 1 and bool(np.isfinite(u).all())
                if len(rows) == m_i or (not ok and exitflag == -1):
                    break  # all rows, or a subset already infeasible
                if not ok:
                    rows = np.arange(m_i)  # a reduced solve that failed otherwise: all rows
                    continue
                new = self._violated(qp, u, rows)
                if not len(new):
                    break
                rows = np.sort(np.concatenate((rows, new)))  # disjoint: their union
        except DATA_ERRORS as exc:  # DAQP reports its failures as exit flags
            return SolveRecord(status=SolveStatus.ERROR, time=time.perf_counter() - t0,
                               message=f"{type(exc).__name__}: {exc}")
        elapsed = time.perf_counter() - t0
        # DAQP's exit flags: 1 optimal, 2 soft optimal; <= 0 infeasible, limits, errors
        message = ""
        warm[:] = self._INEQ
        if ok:
            qp.direct_solution = u
            status = SolveStatus.OPTIMAL
            # DAQP's 1/2 u^T (2 Hq) u + (2 g)^T u is the objective without its constant
            objective = float(fval) + float(d["c"])
            lam = info.get("lam") if isinstance(info, dict) else None
            if lam is not None:
                # DAQP's duals: > 0 at the upper bound, < 0 at the lower one (flag 2)
                lam = np.asarray(lam)[:len(rows)]
                warm[rows[lam > 0]] = self._ACTIVE
                warm[rows[lam < 0]] = self._ACTIVE | self._LOWER
        else:
            # the next solve starts cold
            status = SolveStatus.INFEASIBLE if exitflag == -1 else SolveStatus.ERROR
            objective = float("nan")
            message = f"DAQP exit flag {exitflag}" + ("" if exitflag < 1 else ", non-finite answer")
        return SolveRecord(status=status, time=elapsed, iterations=iters, objective=objective,
                           message=message)


@functools.lru_cache(maxsize=64)
def _rejected_daqp_options(options: tuple[tuple[str, Any], ...]) -> str | None:
    """Why DAQP cannot solve a two-variable QP with ``options`` (None: it can), or why
    it cannot be imported."""
    try:
        import daqp
    except ImportError:
        return "daqp is not installed"
    H, f = np.eye(2), -np.ones(2)
    A = np.eye(2)
    try:
        _, _, flag, _ = daqp.solve(H, f, A, np.full(2, 0.5), np.full(2, -1e30),
                                   np.zeros(2, dtype=np.int32), **dict(options))
    except Exception as exc:  # a bad setting raises TypeError (unknown) or others
        return str(exc).strip() or type(exc).__name__
    return None if flag >= 1 else f"DAQP exit flag {flag} on a trivial QP"


def check_daqp(s: Scenario, source: str) -> None:
    """Refuse, before a run starts, a direct interface whose DAQP is missing or rejects
    ``solver.options`` (the counterpart of `auvctl.controller.solve.check_cvxpy_solver`).

    Raises
    ------
    InputError
        Naming ``solver.preset`` (or ``solver.interface``) when DAQP is missing, else
        ``solver.options``.
    """
    why = _rejected_daqp_options(())
    if why is not None:
        key, what = (("solver.preset", f"preset = {s.solver.preset!r}")
                     if s.solver.preset is not None
                     else ("solver.interface", 'interface = "direct"'))
        raise InputError(source, [Problem(
            key, f'{what} needs DAQP ({why}), a dependency of auvctl: pip install "daqp>=0.5"')])
    if s.solver.options:
        why = _rejected_daqp_options(tuple(sorted(s.solver.options.items())))
        if why is not None:
            raise InputError(source, [Problem(
                "solver.options", f"DAQP does not solve a trivial QP with these options: "
                                  f"{why}")])
