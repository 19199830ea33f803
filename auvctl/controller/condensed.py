"""Condensed form of the same two QPs: the prediction (17) eliminated into matrices.

With ``u = vec(Delta U)`` (``Nu * m`` entries, row-major: step-major, input-minor; ``m = 6``
for ``tau``, the number of thrusters for a vehicle with thrusters, docs/qps.md#inputs),
scaled by the input's scale, the velocity-form prediction gives, for ``j = 1..N``::

    Delta x(k+j|k) = A^j Delta x(k) + sum_{i < min(j, Nu)} A^(j-1-i) B Delta tau_i
    x(k+j|k)       = x(k) + sum_{l<=j} Delta x(k+l|k)                 (running sums)

so every predicted state is ``f + Gamma u`` with ``Gamma`` block-Toeplitz in
``S_m = A^m B`` and its cumulative sums. Both problems then become one small dense QP::

    min ||W u + w||^2   s.t.   G u <= h,   E u = e

which CVXPY compiles once (``W, w, G, h, E, e`` are parameters, DPP) and which suits dense
active-set solvers (DAQP) as well as Clarabel. The numbers in the matrices are computed in
numpy each step; the CVXPY problem is built (and CVXPY imported) on first use only, so the
direct DAQP path (`auvctl.controller.direct`) never loads CVXPY. The problems are the same
as those of `auvctl.controller.velocity_form`; the test suite checks that both formulations
give the same plans.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from auvctl.controller.allocation_term import AllocationTerm
from auvctl.controller.base import ConstraintSet
from auvctl.controller.lpv import LPVModel, StageSchedule
from auvctl.kinematics import Array

if TYPE_CHECKING:
    import cvxpy as cp

    from auvctl.controller.fast_kernel import ControllerKernels
    from auvctl.controller.formulation import QPSpec
    from auvctl.controller.obstacle_rows import ObstacleRows


def _chol_upper(H: Array) -> Array:
    """``W`` with ``W^T W = H`` for symmetric positive definite ``H``."""
    return np.linalg.cholesky(0.5 * (H + H.T)).T


class CondensedPrediction:
    """Prediction matrices of the velocity form (17) at one step.

    One instance can serve both problems of a step (the governor and the MPC): `update`
    recomputes only when the model or the states change.

    Parameters
    ----------
    N, Nu : int
    Bnu : (6, m) array
        ``Ts M^-1 G`` (``G``: ``I``, or the allocation ``T`` of a vehicle's thrusters).
    tau_scale : (m,) array
        The decision variables are ``Delta u / tau_scale`` (``tau_max``, or the thrusters'
        ``max(|f_min|, f_max)``: order one), which keeps the condensed matrices well
        conditioned.
    """

    def __init__(self, N: int, Nu: int, Bnu: Array, tau_scale: Array):
        self.N, self.Nu = N, Nu
        self.Bnu = Bnu
        self.tau_scale = np.asarray(tau_scale, dtype=float)
        #: entries of the input
        self.m = m_in = len(self.tau_scale)
        # u(k+i|k) / scale = u(k-1) / scale + T u
        self.T = np.kron(np.tril(np.ones((Nu, Nu))), np.eye(m_in))
        j = np.arange(1, N + 1)[:, None]
        i = np.arange(Nu)[None, :]
        m = j - 1 - i  # power of A multiplying B for input i at stage j
        # index into a stack whose entry 0 is a zero block (input not yet applied)
        idx = np.where(m >= 0, m + 1, 0)
        # Gamma[(j, row), (i, col)] = stack[idx[j, i], row, col] as one gather of the
        # flattened stack into the flattened (N, 12, Nu, m) matrix
        jj, rr, ii, cc = np.indices((N, 12, Nu, m_in))
        self._gather = np.ravel((idx[jj, ii] * 12 + rr) * m_in + cc)
        # buffers of the fixed shapes, written in place each step
        self._W = np.empty((N + 1, 6, m_in + 1))  # Ad^m [Bnu scaled, Delta nu(k)], m = 0..N
        self._cum = np.zeros((N + 1, 6, m_in + 1))  # sums of _W over m' < m
        self._pos = np.empty((N + 1, 6, m_in + 1))  # Ts J _cum: the position rows
        self._S = np.zeros((N + 1, 12, m_in))  # 0, A^m B for m = 0..N-1
        self._C = np.empty((N + 1, 12, m_in))  # running sums of _S
        self._Gdx4 = np.zeros((N, 12, Nu, m_in))
        self._Gx4 = np.zeros((N, 12, Nu, m_in))
        self.Gdx = self._Gdx4.reshape(12 * N, m_in * Nu)  # views of the buffers
        self.Gx = self._Gx4.reshape(12 * N, m_in * Nu)
        self._DX, self._X = np.empty((N, 12)), np.empty((N, 12))
        self.DX_free, self.X_free = self._DX, self._X
        self._key: tuple | None = None
        #: the compiled `update` (`auvctl.controller.fast_kernel`), None: numpy
        self.kernel = None

    def update(self, model: LPVModel, x: Array, x_prev: Array) -> None:
        """Compute ``f`` and ``Gamma`` for the states and state increments.

        Sets ``X_free`` (N, 12), ``Gx`` (12N, m Nu) for ``x(k+j|k)`` and ``DX_free``,
        ``Gdx`` for ``Delta x(k+j|k)``. Nothing is recomputed for the same ``model``
        object and the same states.

        With ``A = [[I, Ts J], [0, Ad]]`` and ``B = [0; Bnu]``, the powers are
        ``A^m [a; b] = [a + Ts J sum_{i<m} Ad^i b; Ad^m b]``: only ``Ad`` (6x6) is raised to
        powers, for the input columns and ``Delta nu(k)`` at once.
        """
        key = self._key
        if (key is not None and key[0] is model and (key[1] == x).all()
                and (key[2] == x_prev).all()):
            return
        N, m = self.N, self.m
        dx = x - x_prev
        W, cum, S = self._W, self._cum, self._S
        if self.kernel is not None:
            # into the own buffers (`update_scheduled` may have replaced the attributes)
            self.Gdx = self._Gdx4.reshape(12 * N, m * self.Nu)
            self.Gx = self._Gx4.reshape(12 * N, m * self.Nu)
            self.DX_free, self.X_free = self._DX, self._X
            self.kernel(model.Ad, model.TsJ1, model.TsJ2, model.Bnu * self.tau_scale[None, :],
                        dx, x, N, self.Nu, W, S, self._C, self._DX, self._X, self._Gdx4,
                        self._Gx4)
            self._key = (model, x.copy(), x_prev.copy())
            return
        W[0, :, :m] = model.Bnu * self.tau_scale[None, :]
        W[0, :, m] = dx[6:]
        # W[m] = Ad^m W[0]: W[n:2n] = Ad^n W[0:n] for n = 1, 2, 4, ...
        P = model.Ad
        n = 1
        while n <= N:
            top = min(2 * n, N + 1)
            np.matmul(P, W[: top - n], out=W[n:top])
            n *= 2
            if n <= N:
                P = P @ P
        np.cumsum(W[:-1], axis=0, out=cum[1:])
        # position rows: Ts J (block-diagonal J1, J2) applied to the sums
        pos = self._pos
        np.matmul(model.TsJ1, cum[:, :3], out=pos[:, :3])
        np.matmul(model.TsJ2, cum[:, 3:], out=pos[:, 3:])
        S[1:, :6] = pos[:N, :, :m]
        S[1:, 6:] = W[:N, :, :m]
        np.cumsum(S, axis=0, out=self._C)  # C[m+1] = sum_{m' <= m} S_m'
        # A^j Delta x(k), j = 1..N
        self.DX_free[:, :6] = dx[:6][None, :] + pos[1:, :, m]
        self.DX_free[:, 6:] = W[1:, :, m]
        np.cumsum(self.DX_free, axis=0, out=self.X_free)
        self.X_free += x[None, :]
        # block-Toeplitz: input i acts on stages i..N-1 through S_0..S_{N-1-i}
        np.take(S.reshape(-1), self._gather, out=self.Gdx.reshape(-1))
        np.take(self._C.reshape(-1), self._gather, out=self.Gx.reshape(-1))
        self._key = (model, x.copy(), x_prev.copy())

    def update_scheduled(self, schedule: StageSchedule, x: Array, x_prev: Array) -> None:
        """`update` with stage matrices (``controller.scheduling = "predicted"``):
        ``Delta x(k+j+1|k) = A_j Delta x(k+j|k) + B Delta tau(k+j|k)``, row by row."""
        self._key = None  # `update`'s memo no longer describes the matrices
        N, Nu, n = self.N, self.Nu, self.m
        B = np.zeros((12, n))
        B[6:] = self.Bnu * self.tau_scale[None, :]
        Gdx = np.zeros((N, 12, n * Nu))
        DX = np.empty((N, 12))
        dx = x - x_prev
        row = np.zeros((12, n * Nu))
        for j, m in enumerate(schedule.models):
            A = m.A
            dx = A @ dx
            row = A @ row
            if j < Nu:
                row[:, n * j : n * j + n] += B
            DX[j], Gdx[j] = dx, row
        self.Gdx = Gdx.reshape(12 * N, n * Nu)
        self.Gx = np.cumsum(Gdx, axis=0).reshape(12 * N, n * Nu)
        self.DX_free = DX
        self.X_free = x[None, :] + np.cumsum(DX, axis=0)

    def rows(self, what: str, j: slice | int, cols: slice) -> tuple[Array, Array]:
        """``(Gamma, f)`` of state (``"x"``) or increment (``"dx"``) entries ``cols`` at
        stages ``j`` (0-based: 0 is ``k+1``), flattened stage-major."""
        G = self.Gx if what == "x" else self.Gdx
        f = self.X_free if what == "x" else self.DX_free
        G3 = G.reshape(self.N, 12, -1)[j, cols]
        f2 = f[j, cols]
        return G3.reshape(-1, G.shape[1]), np.ravel(f2)


@functools.cache
def _dense_problem_type() -> type:
    """The CVXPY problem class of a `DenseQP` (defined on first use: it loads CVXPY)."""
    from auvctl.controller.solve import PreparedProblem

    class DenseProblem(PreparedProblem):
        """`DenseQP.problem`: a `PreparedProblem` whose Parameters are the QP's."""

        #: set once built (CVXPY copies a problem by its constructor's arguments)
        dense_qp: DenseQP

        def prepare_solve(self) -> None:
            self.dense_qp.load_parameters()

    return DenseProblem


def _dense_problem(qp: DenseQP) -> cp.Problem:
    """``qp`` as a CVXPY problem (built on first use, `DenseQP.problem`): its parameters
    are written from ``qp``'s numpy data just before a CVXPY solve, so that a direct
    solver never pays for them."""
    import cvxpy as cp

    n, m_ineq, m_eq = qp.n, qp.m_ineq, qp.m_eq
    qp.u = cp.Variable(n, name="u")
    qp.W = cp.Parameter((n, n), name="W")
    qp.w = cp.Parameter(n, name="w")
    qp.G = cp.Parameter((m_ineq, n), name="G")
    qp.h = cp.Parameter(m_ineq, name="h")
    cons = [qp.G @ qp.u <= qp.h]
    if m_eq:
        qp.E = cp.Parameter((m_eq, n), name="E")
        qp.e = cp.Parameter(m_eq, name="e")
        cons.append(qp.E @ qp.u == qp.e)
    problem = _dense_problem_type()(cp.Minimize(cp.sum_squares(qp.W @ qp.u + qp.w)), cons)
    problem.dense_qp = qp
    return problem


#: the lower bound of a two-sided row that has none (DAQP's infinity)
NO_LOWER = -1e30
#: the condensed governor's plan regulariser for a vehicle with thrusters (the paper's:
#: 1e-6). Its Hessian is the regulariser plus a rank-6 matrix in 8 Nu variables, 16 more
#: than the paper's 6 Nu that only the regulariser and the bounds fix (the null space of
#: T): at 1e-6 Clarabel through CVXPY failed or stalled at "almost solved" on every
#: governor of the station hold of tests/data (the first step, a reachable target); at
#: 1e-5 it solves them in 7-8 iterations and ``r`` moves from the target by ~4e-7 m.
THRUSTER_GOVERNOR_EPS = 1e-5
#: no terminal output row, for the compiled governor update
_EMPTY = np.empty(0)


@dataclass(frozen=True)
class RowLayout:
    """How the rows of ``G u <= h`` pair into two-sided rows ``lower <= A u <= upper``
    (`DenseQP.pairs`): two-sided row ``t`` is ``G`` row ``up[t]`` (``A[t] = G[up[t]]``) and,
    where ``has_lo[t]``, also ``G`` row ``lo[t]`` (``G[lo[t]] = -A[t]``, ``lower[t] =
    -h[lo[t]]``); the pairs' blocks come first, in order, then the unpaired rows."""

    up: Array
    lo: Array
    has_lo: Array
    #: for every ``G`` row, its two-sided row
    two_of: Array

    @property
    def m(self) -> int:
        """The number of two-sided rows."""
        return len(self.up)

    @staticmethod
    def of(m_ineq: int, pairs: list[tuple[slice, slice]]) -> RowLayout:
        used = np.zeros(m_ineq, dtype=bool)
        upper, lower = [], []
        for up, lo in pairs:
            used[up] = used[lo] = True
            upper.append(np.arange(up.start, up.stop))
            lower.append(np.arange(lo.start, lo.stop))
        single = np.flatnonzero(~used)
        upper.append(single)
        lower.append(np.full(len(single), -1))
        up, lo = np.concatenate(upper), np.concatenate(lower)
        two_of = np.empty(m_ineq, dtype=np.intp)
        two_of[up] = np.arange(len(up))
        has_lo = lo >= 0
        two_of[lo[has_lo]] = np.flatnonzero(has_lo)
        return RowLayout(up, lo, has_lo, two_of)


class DenseQP:
    """``min ||W u + w||^2  s.t.  G u <= h,  E u = e``, compiled once in CVXPY.

    The numpy data (`set` or `set_two_sided`) are the QP; the CVXPY problem (`problem`,
    `variables`) is built from them when first asked for. The inequalities have two
    equivalent forms: stacked, ``G u <= h`` (`stacked`, CVXPY's), and two-sided,
    ``lower <= A u <= upper`` (`two_sided`, a direct solver's: half the rows where ``G``
    holds rows in pairs ``a``, ``-a``, `pairs`); either is given, the other follows exactly
    (a negation) when asked for.

    Parameters
    ----------
    n : int
        Number of decision variables.
    m_ineq, m_eq : int
        Number of inequality and equality rows (``G`` rows).
    """

    def __init__(self, n: int, m_ineq: int, m_eq: int):
        self.n, self.m_ineq, self.m_eq = n, m_ineq, m_eq
        self._problem: Any = None
        self.data: dict[str, Any] = {}
        #: (upper, lower) row blocks of G with G[lower] = -G[upper]: two-sided rows
        self.pairs: list[tuple[slice, slice]] = []
        self._layout: RowLayout | None = None
        self._rows: tuple[Array, Array, Array] | None = None
        self._loaded = True
        #: the answer of a direct solver (None: read the CVXPY variable)
        self.direct_solution: Array | None = None
        #: a direct solver's state between steps (e.g. its last active set)
        self.workspace: dict = {}

    @property
    def problem(self) -> cp.Problem:
        """The QP as a DPP CVXPY problem in the parameters ``W, w, G, h, E, e``."""
        if self._problem is None:
            self._problem = _dense_problem(self)
            self._loaded = False
        return self._problem

    @property
    def variables(self) -> list[cp.Variable]:
        return [self.problem.dense_qp.u]  # `problem` builds the variable on first use

    @property
    def layout(self) -> RowLayout:
        """The two-sided rows of `pairs` (built once: the pairs are fixed)."""
        if self._layout is None or len(self._layout.two_of) != self.m_ineq:
            self._layout = RowLayout.of(self.m_ineq, self.pairs)
        return self._layout

    def set(self, Hq: Array, g: Array, c: float, G: Array, h: Array,
            E: Array | None = None, e: Array | None = None) -> None:
        """Set the QP ``min u^T Hq u + 2 g^T u + c  s.t.  G u <= h, E u = e``.

        The numpy data are kept for direct solvers and for `value`; CVXPY's parameters are
        written from them when the problem is solved through CVXPY (`load_parameters`).
        """
        self.data = {"Hq": Hq, "g": g, "c": c, "G": G, "h": h, "E": E, "e": e}
        self._rows = None
        self._loaded = False
        self.direct_solution = None

    def set_two_sided(self, Hq: Array, g: Array, c: float, A: Array, upper: Array,
                      lower: Array, E: Array | None = None, e: Array | None = None) -> None:
        """`set` with the inequalities as the two-sided rows ``lower <= A u <= upper`` of
        `layout` (``lower = NO_LOWER``: none), written by the caller in that order."""
        self.data = {"Hq": Hq, "g": g, "c": c, "G": None, "h": None, "E": E, "e": e}
        self._rows = (A, upper, lower)
        self._loaded = False
        self.direct_solution = None

    def stacked(self) -> tuple[Array, Array]:
        """``G``, ``h`` of ``G u <= h`` (from the two-sided rows when so given: the lower
        rows negated, in `pairs`' places)."""
        d = self.data
        if d["G"] is None:
            A, upper, lower = self._rows
            lay = self.layout
            G = np.empty((self.m_ineq, self.n))
            h = np.empty(self.m_ineq)
            G[lay.up], h[lay.up] = A, upper
            lo = lay.lo[lay.has_lo]
            G[lo] = -A[lay.has_lo]
            h[lo] = -lower[lay.has_lo]
            d["G"], d["h"] = G, h
        return d["G"], d["h"]

    def two_sided(self) -> tuple[Array, Array, Array]:
        """``A``, ``upper``, ``lower`` of the rows ``lower <= A u <= upper`` (`layout`; from
        ``G u <= h`` when so given)."""
        if self._rows is None:
            G, h = self.data["G"], self.data["h"]
            lay = self.layout
            lower = np.full(lay.m, NO_LOWER)
            lower[lay.has_lo] = -h[lay.lo[lay.has_lo]]
            self._rows = (G[lay.up], h[lay.up], lower)
        return self._rows

    def load_parameters(self) -> None:
        """Write the data into CVXPY's parameters: ``||W u + w||^2`` with ``W^T W = Hq`` (a
        quadratic form with a parameter matrix is not DPP)."""
        if self._loaded or self._problem is None:
            return
        from auvctl.controller.solve import set_parameter

        d = self.data
        G, h = self.stacked()
        W = _chol_upper(d["Hq"])
        w = np.linalg.solve(W.T, d["g"])
        for param, value in ((self.W, W), (self.w, w), (self.G, G), (self.h, h)):
            set_parameter(param, value)
        if self.m_eq:
            set_parameter(self.E, d["E"])
            set_parameter(self.e, d["e"])
        self._loaded = True

    @property
    def solution(self) -> Array:
        """The decision vector of the last solve (direct or through CVXPY)."""
        if self.direct_solution is not None:
            return self.direct_solution
        return np.asarray(self.problem.dense_qp.u.value, dtype=float)

    def value(self, u: Array) -> float:
        """The objective ``u^T Hq u + 2 g^T u + c`` at ``u``."""
        d = self.data
        return float(u @ d["Hq"] @ u + 2.0 * d["g"] @ u + d["c"])


class _CondensedBase:
    """Shared constraint rows of both condensed problems."""

    def __init__(self, N: int, Nu: int, Bnu: Array, limits: ConstraintSet, n_extra_ineq: int,
                 n_eq: int, pred: CondensedPrediction | None = None,
                 obstacles: ObstacleRows | None = None):
        self.N, self.Nu = N, Nu
        # a shared prediction may scale the inputs by other bounds than these (the
        # governor's are tightened); the input rows below say lo <= u <= hi of `limits`
        self.pred = pred if pred is not None else CondensedPrediction(N, Nu, Bnu,
                                                                      limits.inputs.scale)
        m = self.pred.m
        n = m * Nu
        n_ineq = 2 * n + 2 * 3 * N + 2 * N + n_extra_ineq
        #: the plan's entries (the QP's ``n`` but for the obstacles' slacks)
        self.n_u = n
        if obstacles is None:
            self.qp = DenseQP(n, n_ineq, n_eq)
        else:  # the obstacles' rows and slacks after the plain QP's (docs/obstacles.md)
            from auvctl.controller.obstacle_rows import ObstacleQP

            self.qp = ObstacleQP(n, n_ineq, n_eq, obstacles, self.pred)
        self.obstacles = obstacles
        self.tau_scale_t = np.tile(self.pred.tau_scale, Nu)
        self.vmax_t = np.tile(limits.velocity_max, N)
        # `_bounds` writes [T; -T; Gv; -Gv; Gt; -Gt]: pairs of row blocks that are one
        # two-sided row each for a solver that takes lo <= a u <= hi (DirectDAQP)
        edges = np.cumsum([0, n, n, 3 * N, 3 * N, N, N])
        self.qp.pairs = [(slice(edges[b], edges[b + 1]), slice(edges[b + 1], edges[b + 2]))
                         for b in (0, 2, 4)]
        # `_rows_into`'s buffers (the shapes are fixed), the two-sided rows in `pairs`'
        # order: the input rows T once, the rows of the states and the bounds each step
        m_two = n + 3 * N + N + n_extra_ineq
        self._A = np.zeros((m_two, n))
        self._upper = np.zeros(m_two)
        self._lower = np.full(m_two, NO_LOWER)
        self._A[:n] = self.pred.T
        self._vmax2 = self.vmax_t.reshape(N, 3)
        self.set_input_bounds(limits)
        #: the compiled `update` (`auvctl.controller.fast_kernel`), None: numpy
        self.kernel = None
        self._H, self._g = np.empty((n, n)), np.empty(n)
        self._E, self._e = np.empty((n_eq, n)), np.empty(n_eq)

    def set_input_bounds(self, limits: ConstraintSet) -> None:
        """Take the input bounds of ``limits`` (the rest of it as built) from the next
        update on: ``hi_t``, ``lo_t`` (``m Nu``), the bounds in units of the prediction's
        scale, tiled over the control horizon."""
        self.limits = limits
        b = limits.inputs
        self.hi_t = np.tile(b.hi, self.Nu) / self.tau_scale_t
        self.lo_t = np.tile(b.lo, self.Nu) / self.tau_scale_t
        self._hi2 = self.hi_t.reshape(self.Nu, -1)
        self._lo2 = self.lo_t.reshape(self.Nu, -1)

    def _predict(self, model: LPVModel, x: Array, x_prev: Array,
                 schedule: StageSchedule | None) -> None:
        """The prediction matrices: eq. (16) frozen at ``x(k)``, or the stage matrices."""
        if schedule is None:
            self.pred.update(model, x, x_prev)
        else:
            self.pred.update_scheduled(schedule, x, x_prev)

    def _bounds(self, tau_prev: Array) -> tuple[list[Array], list[Array]]:
        """Input, velocity and pitch bounds as ``G u <= h`` rows."""
        p = self.pred
        tp = np.tile(tau_prev, self.Nu) / self.tau_scale_t
        Gv, fv = p.rows("x", slice(None), slice(6, 9))
        Gt, ft = p.rows("x", slice(None), slice(4, 5))
        th = self.limits.theta_max
        G = [p.T, -p.T, Gv, -Gv, Gt, -Gt]
        h = [self.hi_t - tp, tp - self.lo_t, self.vmax_t - fv, self.vmax_t + fv,
             th - ft, th + ft]
        return G, h

    def _rows_into(self, tau_prev: Array) -> tuple[Array, Array, Array]:
        """`_bounds` as two-sided rows ``lower <= A u <= upper`` (`DenseQP.layout`'s order:
        inputs, velocities, pitch; the numbers of `_bounds`, the lower ones negated),
        written into the problem's buffers; the rows after them are the caller's."""
        p, N, Nu, m = self.pred, self.N, self.Nu, self.pred.m
        n = m * Nu
        A, up, lo = self._A, self._upper, self._lower
        v, t, end = n, n + 3 * N, n + 4 * N
        tp = np.asarray(tau_prev, dtype=float) / p.tau_scale
        np.subtract(self._hi2, tp, out=up[:v].reshape(Nu, m))
        np.subtract(tp, self._lo2, out=lo[:v].reshape(Nu, m))
        Gx3 = p.Gx.reshape(N, 12, n)
        A[v:t].reshape(N, 3, n)[...] = Gx3[:, 6:9]
        A[t:end] = Gx3[:, 4]
        fv = p.X_free[:, 6:9]
        np.subtract(self._vmax2, fv, out=up[v:t].reshape(N, 3))
        np.add(self._vmax2, fv, out=lo[v:t].reshape(N, 3))
        th, ft = self.limits.theta_max, p.X_free[:, 4]
        np.subtract(th, ft, out=up[t:end])
        np.add(th, ft, out=lo[t:end])
        np.negative(lo[:end], out=lo[:end])
        return A, up, lo

    def _terminal_velocity(self) -> tuple[Array, Array]:
        """``Delta nu(k+N|k) = 0`` as ``E u = e``, imposed as the equivalent
        ``Delta nu(k+N_u|k) = 0`` (``Delta nu`` evolves by the invertible ``Ad`` beyond
        ``N_u``; see `VelocityFormPrediction`), which is far better conditioned than the
        product ``Ad^(N - N_u)``."""
        G, f = self.pred.rows("dx", self.Nu - 1, slice(6, 12))
        return G, -f

    def _u(self) -> Array:
        """The solution's scaled plan ``Delta U / scale`` (without the obstacles' slacks)."""
        return np.asarray(self.qp.solution, dtype=float)[: self.pred.m * self.Nu]

    def plan(self) -> Array:
        """The optimal ``Delta U`` as (Nu, m): N and N m, or N (thruster forces)."""
        u = self._u() * self.tau_scale_t
        return u.reshape(self.Nu, self.pred.m)

    def predicted_dnu(self) -> Array:
        """Predicted ``Delta nu(k+j|k)``, ``j = 1..N``, (N, 6)."""
        p = self.pred
        dx = p.DX_free + (p.Gdx @ self._u()).reshape(self.N, 12)
        return dx[:, 6:]

    def predicted_positions(self) -> Array:
        """Predicted positions ``p(k+j|k)``, ``j = 1..N``, (N, 3), m."""
        p = self.pred
        return (p.X_free + (p.Gx @ self._u()).reshape(self.N, 12))[:, :3]

    def obstacle_slack(self) -> float:
        """The largest obstacle slack of the solution, m (0 without obstacles)."""
        if self.obstacles is None:
            return 0.0
        return float(np.max(self.qp.slack(), initial=0.0))

    @property
    def problem(self) -> cp.Problem:
        """The QP as a CVXPY problem (built on first use, `DenseQP.problem`)."""
        return self.qp.problem

    @property
    def dense(self) -> DenseQP:
        """The QP's numbers, for a direct solver."""
        return self.qp

    @property
    def variables(self) -> list[cp.Variable]:
        return self.qp.variables


class CondensedGovernor(_CondensedBase):
    """Eq. (20) in condensed form: ``r = y(k+N|k) = f_N + Gamma_N u`` is eliminated.

    A small term ``eps ||Delta u / scale||^2`` makes the plan unique (the objective alone
    fixes only ``r``). It is larger than the sparse form's (1e-6 against 1e-8): the condensed
    Hessian is this term plus a rank-6 matrix, and dense solvers need it better conditioned.
    ``r`` agrees with the sparse form's to ~1e-8 m; the plans, used only as fallbacks,
    within ~1 N. (With thrusters the formulation passes `THRUSTER_GOVERNOR_EPS`.)
    """

    def __init__(self, N: int, Nu: int, Bnu: Array, limits: ConstraintSet, P: Array,
                 eps: float = 1e-6, pred: CondensedPrediction | None = None,
                 obstacles: ObstacleRows | None = None):
        lo, hi = limits.box_lo, limits.box_hi
        self.box_rows = [(i, +1, hi[i]) for i in range(3) if np.isfinite(hi[i])]
        self.box_rows += [(i, -1, -lo[i]) for i in range(3) if np.isfinite(lo[i])]
        super().__init__(N, Nu, Bnu, limits, len(self.box_rows), 6, pred, obstacles)
        self.LP_T = np.linalg.cholesky(0.5 * (P + P.T)).T
        # eps ||Delta u / scale||^2 with this problem's scale (the tightened tau_max;
        # the thrusters' own), whatever the shared prediction's scaling: the same QP as
        # with its own prediction
        own = np.tile(limits.inputs.scale, Nu) / self.tau_scale_t
        self.reg = eps * np.diag(own ** -2)
        # the box rows as the compiled update takes them, and its scratch
        self._box = (np.array([i for i, _, _ in self.box_rows], dtype=np.int64),
                     np.array([sg for _, sg, _ in self.box_rows], dtype=float),
                     np.array([b for _, _, b in self.box_rows], dtype=float))
        self._M = np.empty((6, self.n_u))

    def update(self, model: LPVModel, x: Array, x_prev: Array, tau_prev: Array,
               y_d: Array, schedule: StageSchedule | None = None) -> None:
        """Write one step's data (see `ReachableReferenceProblem.update`)."""
        p = self.pred
        self._predict(model, x, x_prev, schedule)
        GN, fN = p.rows("x", self.N - 1, slice(0, 6))
        self._GN, self._fN = GN, fN
        if self.kernel is not None:
            H, g, E, e = self._H, self._g, self._E, self._e
            c = self.kernel(p.Gx, p.X_free, p.Gdx, p.DX_free, self.N, self.Nu, self.LP_T,
                            self.reg, np.asarray(y_d, dtype=float), *self._box,
                            self._hi2, self._lo2, np.asarray(tau_prev, dtype=float),
                            p.tau_scale,
                            self._vmax2, float(self.limits.theta_max), self._M, H, g,
                            self._A, self._upper, self._lower, E, e, _EMPTY)
            self.qp.set_two_sided(H, g, float(c), self._A, self._upper, self._lower, E, e)
            return
        A, up, lo = self._rows_into(tau_prev)
        row = self.n_u + 4 * self.N
        for i, sign, b in self.box_rows:  # one-sided rows, after the two-sided ones
            np.multiply(sign, GN[i], out=A[row])
            up[row] = b - sign * fN[i]
            row += 1
        # ||L^T (f_N + G_N u - y_d)||^2 + eps ||u||^2
        M = self.LP_T @ GN
        c = self.LP_T @ (fN - y_d)
        E, e = self._terminal_velocity()
        self.qp.set_two_sided(M.T @ M + self.reg, M.T @ c, float(c @ c), A, up, lo, E, e)

    def reference(self) -> Array:
        """``r(k) = y(k+N|k)`` of the solution."""
        return self._fN + self._GN @ self._u()

    def objective(self) -> float:
        """``||r - y^d||_P^2 + eps ||Delta u / scale||^2`` of the solution."""
        return self.qp.value(np.asarray(self.qp.solution, dtype=float))


class CondensedMPC(_CondensedBase):
    """Eqs. (21)-(22) in condensed form, ``r(k)`` fixed; with thrusters, plus the
    allocation term (`auvctl.controller.allocation_term`)."""

    def __init__(self, N: int, Nu: int, Bnu: Array, limits: ConstraintSet, Q1: Array,
                 Q2: Array, R: Array, pred: CondensedPrediction | None = None,
                 allocation: AllocationTerm | None = None,
                 obstacles: ObstacleRows | None = None):
        super().__init__(N, Nu, Bnu, limits, 0, 12, pred, obstacles)
        # costs divided by the largest weight (order-one numbers), multiplied back in
        # `objective`; R acts on the increments scaled by the input's scale
        self.cost_scale = float(max(np.abs(Q1).max(), np.abs(Q2).max(), 1e-12))
        self.Q1 = 0.5 * (Q1 + Q1.T) / self.cost_scale
        self.Q2 = 0.5 * (Q2 + Q2.T) / self.cost_scale
        Ds = np.diag(self.pred.tau_scale)
        self.Rbar = np.kron(np.eye(Nu), Ds @ (0.5 * (R + R.T)) @ Ds) / self.cost_scale
        #: the allocation term (None: none); its Hessian joins Rbar (`_set_allocation`)
        self.allocation = allocation
        self._R_only = self.Rbar
        if allocation is not None:
            self._set_allocation(allocation)
        n = self.n_u
        # the compiled update's scratch (`_mpc_data`)
        self._Y = np.empty((6 * (N - 1), n))
        self._QY = np.empty((6 * (N - 1), n))
        self._ey = np.empty(6 * (N - 1))
        self._no_refs = np.empty((0, 6))

    def update(self, model: LPVModel, x: Array, x_prev: Array, tau_prev: Array, r: Array,
               use_Q2: bool, stage_refs: Array | None = None,
               schedule: StageSchedule | None = None) -> None:
        """Write one step's data, ``r(k)`` and Algorithm 1's choice of ``Q2`` over ``Q1``;
        with preview, ``stage_refs`` = ``y^d(k+j)``, ``j = 1..N-1``, are the stage costs'
        references and ``r`` is ``r_N(k)`` (see `VelocityMPCProblem`)."""
        Q = self.Q2 if use_Q2 else self.Q1
        p = self.pred
        self._predict(model, x, x_prev, schedule)
        N = self.N
        if self.kernel is not None:
            H, g, E, e = self._H, self._g, self._E, self._e
            refs = self._no_refs if stage_refs is None else np.asarray(stage_refs, float)
            c = self.kernel(p.Gx, p.X_free, p.Gdx, p.DX_free, N, self.Nu, Q, refs,
                            np.asarray(r, dtype=float), self._hi2, self._lo2,
                            np.asarray(tau_prev, dtype=float), p.tau_scale, self._vmax2,
                            float(self.limits.theta_max), self._Y, self._QY, self._ey, g,
                            self._A, self._upper, self._lower, E, e)
            np.matmul(self._Y.T, self._QY, out=H)  # the Hessian's one large product
            H += self.Rbar
            c = self._add_allocation(g, float(c), tau_prev)
            self.qp.set_two_sided(H, g, c, self._A, self._upper, self._lower, E, e)
            return
        Gy, fy = p.rows("x", slice(0, N - 1), slice(0, 6))
        n = Gy.shape[1]
        # y(k+j|k) - r (or y^d(k+j)) stage by stage, broadcast rather than tiled
        ey = fy.reshape(N - 1, 6) - (r if stage_refs is None else stage_refs)
        # blkdiag(Q, ..., Q) applied stage by stage
        QG = np.matmul(Q, Gy.reshape(N - 1, 6, n)).reshape(-1, n)
        Qe = ey @ Q.T
        A, up, lo = self._rows_into(tau_prev)
        GN, fN = p.rows("x", N - 1, slice(0, 6))
        Ev, ev = self._terminal_velocity()
        g = QG.T @ ey.ravel()
        c = self._add_allocation(g, float(np.sum(Qe * ey)), tau_prev)
        self.qp.set_two_sided(Gy.T @ QG + self.Rbar, g, c, A, up, lo, np.vstack((GN, Ev)),
                              np.concatenate((r - fN, ev)))

    def _set_allocation(self, allocation: AllocationTerm) -> None:
        """The allocation term's Hessian added to R's, and its linear map ``L`` of
        ``F(k-1)``."""
        self.allocation = allocation
        H_alloc, self._alloc_L = allocation.quadratic(self.Nu, self.pred.tau_scale)
        self.Rbar = self._R_only + H_alloc

    def set_input_bounds(self, limits: ConstraintSet) -> None:
        """`_CondensedBase.set_input_bounds`, and the allocation term of the thrusters
        that can still move (`AllocationTerm.for_bounds`)."""
        super().set_input_bounds(limits)
        if getattr(self, "allocation", None) is not None:
            self._set_allocation(self.allocation.for_bounds(limits.inputs))

    def _add_allocation(self, g: Array, c: float, F_prev: Array) -> float:
        """The allocation term's linear part added to ``g`` (in place) and its constant to
        ``c`` (returned); nothing without thrusters."""
        if self.allocation is None:
            return c
        F_prev = np.asarray(F_prev, dtype=float)
        g += self._alloc_L @ F_prev
        return c + self.allocation.constant(self.Nu, F_prev)

    def objective(self) -> float:
        """The cost (21) of the solution."""
        return self.qp.value(np.asarray(self.qp.solution, dtype=float)) * self.cost_scale


class _RecoveryQP(DenseQP):
    """The recovery's `DenseQP` in ``z = [u; s_box; s_obs]``: with obstacles, the
    obstacles' block (``K N`` rows, then ``s_obs >= 0``) starts at row ``block_row``;
    `block_state` and `slack` read it as `ObstacleQP`'s do."""

    def __init__(self, n: int, m_ineq: int, m_eq: int, n_u: int, K: int, N: int,
                 block_row: int):
        super().__init__(n, m_ineq, m_eq)
        self.n_u, self.K, self.N, self.block_row = n_u, K, N, block_row

    def block_state(self, tol: float = 1e-6) -> tuple[Array, Array]:
        """Per slot, its rows holding with equality (within ``tol`` m) and its slack (m)."""
        G, h = self.stacked()
        z = np.asarray(self.solution, dtype=float)
        rows = slice(self.block_row, self.block_row + self.K * self.N)
        tight = (G[rows] @ z >= h[rows] - tol) & np.any(G[rows, :self.n_u] != 0.0, axis=1)
        return tight.reshape(self.K, self.N).sum(axis=1), np.maximum(self.slack(), 0.0)

    def slack(self) -> Array:
        """The obstacles' slacks of the last solution (K,), m."""
        return np.asarray(self.solution, dtype=float)[self.n - self.K:]


class CondensedWorkspaceRecovery(CondensedGovernor):
    """`auvctl.controller.velocity_form.WorkspaceRecoveryProblem` in condensed form: the
    decision variables are ``u`` and the box excess ``s`` (3, m), ``z = [u; s]``; the cost
    ``||s||^2 + w ||L^T (r - y^d)||^2 / max(P) + eps ||u||^2``. With obstacles, their
    slacks follow (``z = [u; s; s_obs]``) with the rows and costs of the governor's
    (docs/obstacles.md#rows): 1e3 per m of slack against 1 per m^2 of box excess, so
    keeping clear ranks before reaching the box."""

    def __init__(self, N: int, Nu: int, Bnu: Array, limits: ConstraintSet, P: Array,
                 weight: float = 1e-4, eps: float = 1e-6,
                 obstacles: ObstacleRows | None = None):
        super().__init__(N, Nu, Bnu, limits, P / float(np.abs(P).max()), eps)
        self.weight = weight
        n = self.qp.n
        # the shared rows, the box rows with their excess, and s >= 0; with obstacles
        # their block and s_obs >= 0
        pairs = self.qp.pairs  # the shared rows keep their order (and their pairs)
        K = 0 if obstacles is None else obstacles.K
        extra = 0 if obstacles is None else K * N + K
        self.qp = _RecoveryQP(n + 3 + K, self.qp.m_ineq + 3 + extra, self.qp.m_eq, n, K, N,
                              self.qp.m_ineq + 3)
        self.qp.pairs = pairs
        self.obstacles = obstacles

    def update(self, model: LPVModel, x: Array, x_prev: Array, tau_prev: Array,
               y_d: Array) -> None:
        p = self.pred
        p.update(model, x, x_prev)
        GN, fN = p.rows("x", self.N - 1, slice(0, 6))
        self._GN, self._fN = GN, fN
        n = GN.shape[1]
        G, h = self._bounds(tau_prev)
        G = [np.hstack((g, np.zeros((len(g), 3)))) for g in G]
        for i, sign, b in self.box_rows:
            row = np.zeros((1, n + 3))
            row[0, :n], row[0, n + i] = sign * GN[i], -1.0
            G.append(row)
            h.append(np.array([b - sign * fN[i]]))
        G.append(np.hstack((np.zeros((3, n)), -np.eye(3))))
        h.append(np.zeros(3))
        w = self.weight
        M = self.LP_T @ GN
        c = self.LP_T @ (fN - y_d)
        Hq = np.zeros((n + 3, n + 3))
        Hq[:n, :n] = w * (M.T @ M) + self.reg
        Hq[n:, n:] = np.eye(3)
        g = np.concatenate((w * (M.T @ c), np.zeros(3)))
        E, e = self._terminal_velocity()
        E = np.hstack((E, np.zeros((len(E), 3))))
        G = np.vstack(G)
        h = np.concatenate(h)
        if self.obstacles is not None:
            G, h, Hq, g, E = self._with_obstacles(G, h, Hq, g, E)
        self.qp.set(Hq, g, float(w * (c @ c)), G, h, E, e)

    def _with_obstacles(self, G: Array, h: Array, Hq: Array, g: Array,
                        E: Array) -> tuple[Array, Array, Array, Array, Array]:
        """The recovery's data with the obstacles' slack columns, rows and costs
        (`ObstacleQP`'s block, after the box rows)."""
        block = self.obstacles
        K, N = block.K, block.N
        A_obs, up_obs = block.rows(self.pred)
        m, n = G.shape
        G2 = np.zeros((m + K * N + K, n + K))
        G2[:m, :n] = G
        G2[m:m + K * N, :A_obs.shape[1]] = A_obs
        G2[m + np.arange(K * N), n + np.repeat(np.arange(K), N)] = -1.0
        G2[m + K * N:, n:] = -np.eye(K)
        H2 = np.zeros((n + K, n + K))
        H2[:n, :n] = Hq
        H2[n:, n:] = block.quadratic * np.eye(K)
        g2 = np.concatenate((g, np.full(K, 0.5 * block.weight)))
        return (G2, np.concatenate((h, up_obs, np.zeros(K))), H2, g2,
                np.hstack((E, np.zeros((len(E), K)))))


@dataclass(frozen=True)
class CondensedFormulation:
    """The controller's QPs in condensed form (`auvctl.controller.formulation.Formulation`):
    the governor and the MPC share one prediction per step (scaled by the MPC's input
    scale); the workspace recovery, solved only when the box is out of reach, has its own
    and stays on numpy."""

    governor: CondensedGovernor
    mpc: CondensedMPC
    recovery: CondensedWorkspaceRecovery | None

    @classmethod
    def build(cls, spec: QPSpec) -> CondensedFormulation:
        """The QPs of ``spec``. They take preview's references, the stage matrices and
        the step's ``B`` in each ``update``: the flags of ``spec`` do not change them."""
        N, Nu, Bnu, w = spec.N, spec.Nu, spec.Bnu, spec.weights
        pred = CondensedPrediction(N, Nu, Bnu, spec.limits.inputs.scale)
        eps = {} if spec.limits.thrust is None else {"eps": THRUSTER_GOVERNOR_EPS}
        return cls(
            governor=CondensedGovernor(N, Nu, Bnu, spec.gov_limits, w.P, pred=pred,
                                       obstacles=spec.obstacles, **eps),
            mpc=CondensedMPC(N, Nu, Bnu, spec.limits, w.Q1, w.Q2, w.R, pred=pred,
                             allocation=spec.allocation, obstacles=spec.obstacles),
            recovery=(CondensedWorkspaceRecovery(N, Nu, Bnu, spec.gov_limits, w.P,
                                                 obstacles=spec.obstacles)
                      if spec.limits.boxed else None))

    def set_input_bounds(self, limits: ConstraintSet, gov_limits: ConstraintSet) -> None:
        """The MPC's input bounds from ``limits``, the governor's and the recovery's from
        ``gov_limits``, from the next update on."""
        self.mpc.set_input_bounds(limits)
        self.governor.set_input_bounds(gov_limits)
        if self.recovery is not None:
            self.recovery.set_input_bounds(gov_limits)

    def use_kernels(self, kernels: ControllerKernels) -> bool:
        """The shared frozen-model prediction and both QPs' data through the kernels
        (True: taken)."""
        self.mpc.pred.kernel = kernels.predict
        self.mpc.kernel, self.governor.kernel = kernels.mpc_data, kernels.gov_data
        return True
