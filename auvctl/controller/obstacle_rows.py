"""The obstacles' rows of the condensed QPs (docs/obstacles.md#rows).

Per obstacle in reach (at most ``K = max_in_reach``, the nearest) and per predicted stage
``j = 1..N``, the half-space

    n_j^T p(k+j|k) >= n_j^T c(t_k + j Ts) + rho + hull_radius + margin - s

with ``n_j`` the unit normal from the obstacle's centre (for a cylinder horizontal) to
the stage's *linearisation point*: the position of stage ``j`` along the previous plan
shifted by one step, re-predicted from ``x(k)`` (the free response when there is no
plan). A point inside the obstacle gives the same row: the half-space is the tangent
plane at its projection onto the inflated surface. One slack ``s >= 0`` per obstacle
carries the exact L1 penalty ``slack_weight s`` and the quadratic ``slack_quadratic s^2``.

The block has a fixed size, ``K N`` rows and ``K`` slack variables (and ``K`` rows
``s >= 0``), so the QP's shapes never change: an unused slot, or a stage of a cylinder
outside its depth range, is the row ``-s <= 1``, never active. `ObstacleQP` is the
`DenseQP` with the block: the QPs' updates write the plain QP as before (numpy or the
compiled kernels) and it appends the block.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from auvctl.controller import obstacle_kernel
from auvctl.controller.condensed import NO_LOWER, DenseQP
from auvctl.kinematics import Array
from auvctl.obstacles import ArraysOf, AvoidanceSettings, Obstacle, ObstacleArrays

if TYPE_CHECKING:
    from auvctl.controller.condensed import CondensedPrediction
    from auvctl.controller.obstacle_kernel import ObstacleKernels

#: `ObstacleRows`' plan when there is none, as the compiled geometry takes it
_NO_PLAN = np.empty((0, 1))


class ObstacleRows:
    """The obstacles of a run and one step's geometry, shared by the QPs of the step.

    Parameters
    ----------
    obstacles : sequence of Obstacle
    hull_radius : float
        m
    settings : AvoidanceSettings
    Ts : float
        s
    N, Nu : int
    reach_speed : float
        m/s, the fastest the vehicle can move (the norm of the velocity bounds): an
        obstacle whose inflated surface stays farther than ``N Ts reach_speed`` from the
        vehicle over the horizon is out of reach and carries no rows.
    """

    def __init__(self, obstacles: Sequence[Obstacle], hull_radius: float,
                 settings: AvoidanceSettings, Ts: float, N: int, Nu: int,
                 reach_speed: float):
        self.obstacles = list(obstacles)
        self.K = int(settings.max_in_reach)
        self.N, self.Nu, self.Ts = N, Nu, float(Ts)
        self.grow = float(hull_radius + settings.margin)
        self.hull_radius = float(hull_radius)
        self.weight, self.quadratic = float(settings.slack_weight), float(settings.slack_quadratic)
        self.reach = N * self.Ts * float(reach_speed)
        self.t = 0.0
        self._plan: Array | None = None
        self._token = 0
        self._cached: tuple | None = None
        #: the obstacle (index) of each slot of the last geometry, -1: unused
        self.slots = np.full(self.K, -1, dtype=np.int64)
        self._arrays_of = ArraysOf()
        self._kernels: tuple[ObstacleKernels | None] | None = None  # asked for once

    def set_obstacles(self, obstacles: Sequence[Obstacle]) -> None:
        """Replace the obstacles (a ROS node's new set, say) between steps.

        The list is replaced in place, so whoever holds `obstacles` sees the new set; the
        block keeps its ``K`` slots, so no QP changes shape and nothing is recompiled. The
        next `geometry` is computed afresh; `slots` index the new list.
        """
        self.obstacles[:] = list(obstacles)
        self._cached = None
        # the arrays are keyed by the obstacles' ids (held, so not reused): rebuilt anew
        self._arrays_of = ArraysOf()
        self.slots[:] = -1

    def begin_step(self, t: float, previous_plan: Array | None) -> None:
        """A new step at time ``t`` (s); ``previous_plan``: the last step's ``Delta U``
        (Nu, m) in the input's units, None when it made none."""
        self.t = float(t)
        self._plan = None if previous_plan is None else np.array(previous_plan, dtype=float)
        self._token += 1

    def linearisation_points(self, pred: CondensedPrediction) -> Array:
        """The stages' positions (N, 3), m, along the previous plan shifted by one step
        (its last increment 0), predicted from this step's state; the free response
        without a plan."""
        X = pred.X_free
        if self._plan is None:
            return X[:, :3].copy()
        u = np.zeros_like(self._plan)
        u[:-1] = self._plan[1:]
        u = (u / pred.tau_scale[None, :]).ravel()
        return (X + (pred.Gx @ u).reshape(self.N, 12))[:, :3]

    def _arrays(self) -> ObstacleArrays:
        """The obstacles as arrays (`obstacle_arrays`; M = their number): centres at
        ``t = 0`` and velocities (M, 3), radii (M,), cylinder flags (M,), depth spans
        (M, 2); rebuilt when the set changes."""
        return self._arrays_of(self.obstacles)

    def kernels(self, pred: CondensedPrediction) -> ObstacleKernels | None:
        """The compiled obstacle kernels when ``pred`` computes with its compiled kernel
        (the fast path after its switch), else None: numpy. Asked for once, when the
        prediction first has its kernel."""
        if getattr(pred, "kernel", None) is None:
            return None
        if self._kernels is None:
            self._kernels = (obstacle_kernel.kernels(),)
        return self._kernels[0]

    def geometry(self, pred: CondensedPrediction) -> tuple[Array, Array, Array]:
        """The step's normals (K, N, 3), right-hand sides ``n^T c + rho + grow`` (K, N), m,
        and active stages (K, N), bool; computed once per step (`begin_step`) and shared
        by its QPs (so the MPC's trial plan is a witness for the governor's rows).

        All obstacles at once (`Obstacle.offset`, `Obstacle.in_depth` as array
        arithmetic): the obstacles in reach by the least distance of their inflated surface
        from the vehicle's position over the horizon, the nearest ``K`` of them in order.
        """
        if self._cached is not None and self._cached[0] == self._token and self._token:
            return self._cached[1]
        N, K = self.N, self.K
        normals, rhs = np.zeros((K, N, 3)), np.ones((K, N))
        active = np.zeros((K, N), dtype=bool)
        ks = self.kernels(pred)
        if ks is not None:
            self._compiled_geometry(ks, pred, normals, rhs, active)
            out = (normals, rhs, active)
            self._cached = (self._token, out)
            return out
        self.slots[:] = -1
        _, vel, radius, cyl, zr = self._arrays()
        if len(radius):
            here = pred.X_free[0, :3] - pred.DX_free[0, :3]  # x(k)'s position
            times, centres, d_here, gap = self._gaps(here, self.t)
            near = np.flatnonzero(gap <= self.reach)
            chosen = near[np.argsort(gap[near], kind="stable")][:K]
            if len(chosen):
                pts = self.linearisation_points(pred)
                self._fill(chosen, pts, times, centres, d_here, radius, cyl, zr, vel,
                           normals, rhs, active)
        out = (normals, rhs, active)
        self._cached = (self._token, out)
        return out

    def _gaps(self, here: Array, t: float) -> tuple[Array, Array, Array, Array]:
        """The stages' times (N,) after ``t``, s, the obstacles' centres at them (M, N, 3),
        ``here``'s offsets from them (M, N, 3; horizontal for a cylinder) and the least
        distance of each inflated surface from ``here`` over the horizon (M,), m."""
        c0, vel, radius, cyl, _ = self._arrays()
        times = t + self.Ts * np.arange(1, self.N + 1)
        centres = c0[:, None, :] + times[None, :, None] * vel[:, None, :]  # (M, N, 3)
        horizontal = np.where(cyl, 0.0, 1.0)[:, None]  # a cylinder's offsets: no z
        d_here = here[None, None, :] - centres
        d_here[..., 2] *= horizontal
        gap = np.linalg.norm(d_here, axis=-1).min(axis=1) - radius - self.grow
        return times, centres, d_here, gap

    def in_reach(self, t: float, p: Array) -> int:
        """How many obstacles are in reach at time ``t`` (s) of a vehicle at ``p`` (3,),
        m: those `geometry` takes while there are at most ``K`` (it takes the nearest
        ``K``)."""
        if not len(self.obstacles):
            return 0
        gap = self._gaps(np.asarray(p, dtype=float), float(t))[3]
        return int(np.count_nonzero(gap <= self.reach))

    def _compiled_geometry(self, ks: ObstacleKernels, pred: CondensedPrediction,
                           normals: Array, rhs: Array, active: Array) -> None:
        """`geometry` through the compiled kernel (``ks.geometry``), into its outputs."""
        arr = self._arrays()
        plan = self._plan if self._plan is not None else _NO_PLAN
        ks.geometry(arr.center, arr.velocity, arr.radius, arr.cylinder, arr.z_range,
                    self.t, self.Ts, self.grow, self.reach,
                    np.ascontiguousarray(pred.X_free), np.ascontiguousarray(pred.DX_free[0]),
                    np.ascontiguousarray(pred.Gx), np.ascontiguousarray(plan),
                    pred.tau_scale, np.empty((self.N, 3)), normals, rhs, active, self.slots)

    def _fill(self, chosen: Array, pts: Array, times: Array, centres: Array,
              d_here: Array, radius: Array, cyl: Array, zr: Array, vel: Array,
              normals: Array, rhs: Array, active: Array) -> None:
        """`geometry`'s rows of the ``chosen`` obstacles (indices), into its outputs."""
        n_c = len(chosen)
        self.slots[:n_c] = chosen
        c = centres[chosen]  # (n_c, N, 3)
        d = pts[None] - c
        d[cyl[chosen], :, 2] = 0.0
        norm = np.linalg.norm(d, axis=-1)
        # a point on the centre (axis): the normal toward the vehicle's position
        small = norm < 1e-9
        if small.any():
            fb = d_here[chosen]
            fb_small = np.linalg.norm(fb, axis=-1) <= 1e-9
            fb[fb_small] = [1.0, 0.0, 0.0]
            d[small] = fb[small]
            norm = np.linalg.norm(d, axis=-1)
        n = d / norm[..., None]
        normals[:n_c] = n
        rhs[:n_c] = np.einsum("kjc,kjc->kj", n, c) + (radius[chosen] + self.grow)[:, None]
        # a cylinder's stages within its depth span grown at both ends (its caps: none)
        dz = times[None, :] * vel[chosen, 2][:, None]
        z = pts[None, :, 2]
        inside = ((z >= zr[chosen, 0][:, None] + dz - self.grow)
                  & (z <= zr[chosen, 1][:, None] + dz + self.grow))
        active[:n_c] = np.where(cyl[chosen][:, None], inside, True)

    def rows(self, pred: CondensedPrediction) -> tuple[Array, Array]:
        """The block's rows in the plain decision vector ``u`` and their upper bounds:
        ``-n^T Gamma_j u <= n^T f_j - rhs`` (K N rows), the slack's column not included;
        inactive rows are zero with the bound 1."""
        normals, rhs, active = self.geometry(pred)
        N = self.N
        Gp = pred.Gx.reshape(N, 12, -1)[:, :3]
        A = -np.einsum("kjc,jcn->kjn", normals, Gp)
        up = np.einsum("kjc,jc->kj", normals, pred.X_free[:, :3]) - rhs
        A[~active] = 0.0
        up[~active] = 1.0
        return A.reshape(self.K * N, -1), up.ravel()

    def rows_into(self, pred: CondensedPrediction, A: Array, up: Array, first: int
                  ) -> Array | None:
        """`rows` written into rows ``first..first + K N`` of ``A`` (its first ``m Nu``
        columns) and ``up``; returns, when computed by the compiled kernel, whether each
        row has a nonzero coefficient (K N,), else None."""
        normals, rhs, active = self.geometry(pred)
        ks = self.kernels(pred)
        k = first + self.K * self.N
        if ks is None:
            A_obs, up_obs = self.rows(pred)
            A[first:k, :A_obs.shape[1]], up[first:k] = A_obs, up_obs
            return None
        used = np.empty(self.K * self.N, dtype=np.bool_)
        ks.rows(normals, rhs, active, np.ascontiguousarray(pred.Gx),
                np.ascontiguousarray(pred.X_free), A, up, used, first)
        return used


class ObstacleQP(DenseQP):
    """A `DenseQP` in ``z = [u; s]`` whose two-sided rows are the plain QP's (written by
    `set_two_sided` in ``u``, as without obstacles) followed by the obstacles' block and
    ``s >= 0``; the cost adds ``slack_weight s + slack_quadratic s^2`` per slack (in
    ``u^T H u + 2 g^T u``: ``H_ss = slack_quadratic``, ``g_s = slack_weight / 2``).

    Parameters
    ----------
    n, m_ineq, m_eq : int
        The plain QP's sizes.
    block : ObstacleRows
    pred : CondensedPrediction
        The prediction the plain QP's data were computed from (read at each `set_two_sided`).
    """

    def __init__(self, n: int, m_ineq: int, m_eq: int, block: ObstacleRows,
                 pred: CondensedPrediction):
        K, N = block.K, block.N
        super().__init__(n + K, m_ineq + K * N + K, m_eq)
        self.n_plain, self.block, self.pred = n, block, pred
        self._H = np.zeros((n + K, n + K))
        self._H[n:, n:] = block.quadratic * np.eye(K)
        self._g = np.zeros(n + K)
        self._g[n:] = 0.5 * block.weight
        self._m_two = -1  # the plain QP's two-sided rows: known at the first write
        self._E = np.zeros((m_eq, n + K))
        #: per block row, a nonzero coefficient (from the compiled rows; None: unknown)
        self._used: Array | None = None

    def set_two_sided(self, Hq: Array, g: Array, c: float, A: Array, upper: Array,
                      lower: Array, E: Array | None = None, e: Array | None = None) -> None:
        """`DenseQP.set_two_sided` with the plain QP's data (in ``u``); the block is added."""
        n, m = self.n_plain, len(A)
        if m != self._m_two:  # the buffers, sized on the first write
            self._resize(m)
        self._H[:n, :n] = Hq
        self._g[:n] = g
        self._A[:m, :n], self._up[:m], self._lo[:m] = A, upper, lower
        self._used = self.block.rows_into(self.pred, self._A, self._up, m)
        if E is not None and len(E):
            self._E[:, :n] = E
        super().set_two_sided(self._H, self._g, c, self._A, self._up, self._lo,
                              self._E if E is not None else None, e)

    def _resize(self, m: int) -> None:
        K, N, n = self.block.K, self.block.N, self.n_plain
        self._A = np.zeros((m + K * N + K, n + K))
        self._A[m + np.arange(K * N), n + np.repeat(np.arange(K), N)] = -1.0
        self._A[m + K * N:, n:] = -np.eye(K)
        self._up = np.zeros(m + K * N + K)
        self._lo = np.full(m + K * N + K, NO_LOWER)
        self._m_two = m

    def block_state(self, tol: float = 1e-6) -> tuple[Array, Array]:
        """Of the last solution: per slot, the number of its rows that hold with equality
        (within ``tol`` m, the slack included) and its slack (m); (K,) each."""
        K, N, n, m = self.block.K, self.block.N, self.n_plain, self._m_two
        z = np.asarray(self.solution, dtype=float) if m >= 0 else np.zeros(0)
        if z.shape != (n + K,):  # no answer (a failed solve): nothing known
            return np.zeros(K, dtype=np.int64), np.zeros(K)
        ks = self.block.kernels(self.pred)
        if ks is not None and self._used is not None:
            tight, slack = np.empty(K, dtype=np.int64), np.empty(K)
            ks.block_state(self._A, self._up, self._used, z, m, K, N, n, float(tol),
                           tight, slack)
            return tight, slack
        A, up = self._A[m:m + K * N], self._up[m:m + K * N]
        tight = (A @ z >= up - tol) & np.any(A[:, :n] != 0.0, axis=1)
        return tight.reshape(K, N).sum(axis=1), np.maximum(z[n:], 0.0)

    def slack(self) -> Array:
        """The slacks of the last solution (K,), m."""
        return np.asarray(self.solution, dtype=float)[self.n_plain:]
