"""The obstacles' per-step arithmetic compiled with numba, on the fast path.

Kernels, each a loop version of a numpy reference that stays the definition:

- `geometry`: `auvctl.controller.obstacle_rows.ObstacleRows.geometry` (the obstacles in
  reach, the nearest ``K`` in order, and their stages' normals, right-hand sides and
  active flags), its linearisation points included;
- `rows`: `ObstacleRows.rows`, written straight into the rows of the QP's buffers
  (`ObstacleQP`), with a flag per row saying whether any of its coefficients is
  nonzero;
- `block_state`: `ObstacleQP.block_state` (the rows holding with equality per slot, and
  the slacks).

They are loaded with the fast path's other kernels (`auvctl.controller.fast_kernel`):
an `ObstacleRows` whose prediction computes with its compiled kernel takes them (the
controller switches both at step ``kernels_after``). The sums run in another order than
numpy's (no BLAS), so the numbers agree with the reference to rounding (the tests hold
them to 1e-12); the choice of the obstacles in reach compares the same figures, so it
differs only where two gaps tie to rounding. The default path never imports numba; the
compiled code is cached on disk by `auvctl.jit`'s rules, and
``AUVCTL_CONTROLLER_KERNEL=numpy`` selects the numpy reference.

`obstacle_arrays` is the obstacles as arrays, for these kernels and for the numpy
references that work on all obstacles at once.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from auvctl.controller.fast_kernel import ENV_VAR
from auvctl.jit import LazyKernel, compile_kernels
from auvctl.obstacles import ArraysOf, ObstacleArrays, obstacle_arrays  # noqa: F401


def _geometry(c0, vel, radius, cyl, zr, t, Ts, grow, reach, X, DX0, Gx, plan, tau_scale,
              pts, normals, rhs, active, slots
              ):  # pragma: no cover - compiled (tested against numpy)
    """`ObstacleRows.geometry` with its `_fill` and `linearisation_points` as loops:
    into ``normals`` (K, N, 3), ``rhs`` (K, N), ``active`` (K, N), ``slots`` (K,) and the
    linearisation points ``pts`` (N, 3); returns the number of slots used.

    ``X`` (N, 12) and ``DX0`` (12,) are the free response and its first increment,
    ``Gx`` (12N, m Nu) the prediction's; ``plan`` (Nu, m) the last step's ``Delta U``
    (no rows: none), ``tau_scale`` (m,) the prediction's input scale.
    """
    K, N = normals.shape[0], normals.shape[1]
    M = radius.shape[0]
    for k in range(K):
        slots[k] = -1
        for j in range(N):
            rhs[k, j] = 1.0
            active[k, j] = False
            for c in range(3):
                normals[k, j, c] = 0.0
    if M == 0:
        return 0
    here = np.empty(3)
    for c in range(3):
        here[c] = X[0, c] - DX0[c]
    gap = np.empty(M)
    _gaps(c0, vel, radius, cyl, t, Ts, grow, here, N, gap)
    n_c = _nearest(gap, reach, slots)
    if n_c == 0:
        return 0
    _points(X, Gx, plan, tau_scale, pts)
    for k in range(n_c):
        i = slots[k]
        for j in range(N):
            tj = t + Ts * (j + 1)
            cx = c0[i, 0] + tj * vel[i, 0]
            cy = c0[i, 1] + tj * vel[i, 1]
            cz = c0[i, 2] + tj * vel[i, 2]
            dx, dy, dz = pts[j, 0] - cx, pts[j, 1] - cy, pts[j, 2] - cz
            if cyl[i]:
                dz = 0.0
            nrm = math.sqrt(dx * dx + dy * dy + dz * dz)
            if nrm < 1e-9:  # on the centre (axis): the normal toward x(k)'s position
                dx, dy = here[0] - cx, here[1] - cy
                dz = (here[2] - cz) * (0.0 if cyl[i] else 1.0)
                if math.sqrt(dx * dx + dy * dy + dz * dz) <= 1e-9:
                    dx, dy, dz = 1.0, 0.0, 0.0
                nrm = math.sqrt(dx * dx + dy * dy + dz * dz)
            nx, ny, nz = dx / nrm, dy / nrm, dz / nrm
            normals[k, j, 0], normals[k, j, 1], normals[k, j, 2] = nx, ny, nz
            rhs[k, j] = (nx * cx + ny * cy + nz * cz) + (radius[i] + grow)
            if cyl[i]:  # within the depth span grown at both ends
                shift = tj * vel[i, 2]
                z = pts[j, 2]
                active[k, j] = (z >= zr[i, 0] + shift - grow) and (z <= zr[i, 1] + shift + grow)
            else:
                active[k, j] = True
    return n_c


def _gaps(c0, vel, radius, cyl, t, Ts, grow, here, N, gap):  # pragma: no cover - compiled
    """Into ``gap`` (M,): the least distance (m) of each obstacle's inflated surface from
    ``here`` over the ``N`` stages after ``t`` (horizontal for a cylinder)."""
    for i in range(radius.shape[0]):
        h = 0.0 if cyl[i] else 1.0
        best = np.inf
        for j in range(N):
            tj = t + Ts * (j + 1)
            a = here[0] - (c0[i, 0] + tj * vel[i, 0])
            b = here[1] - (c0[i, 1] + tj * vel[i, 1])
            z = (here[2] - (c0[i, 2] + tj * vel[i, 2])) * h
            d = math.sqrt(a * a + b * b + z * z)
            if d != d or best != best:
                best = np.nan  # as numpy's min
            elif d < best:
                best = d
        gap[i] = best - radius[i] - grow


def _nearest(gap, reach, slots):  # pragma: no cover - compiled
    """The obstacles with ``gap <= reach``, the nearest first (ties: the lower index),
    into ``slots`` (K,); returns how many."""
    M = gap.shape[0]
    taken = np.zeros(M, dtype=np.bool_)
    n_c = 0
    for k in range(slots.shape[0]):
        pick = -1
        for i in range(M):
            if taken[i] or not gap[i] <= reach:
                continue
            if pick < 0 or gap[i] < gap[pick]:
                pick = i
        if pick < 0:
            break
        taken[pick] = True
        slots[k] = pick
        n_c += 1
    return n_c


def _points(X, Gx, plan, tau_scale, pts):  # pragma: no cover - compiled
    """`ObstacleRows.linearisation_points` into ``pts`` (N, 3)."""
    N = pts.shape[0]
    Nu, m = plan.shape[0], tau_scale.shape[0]
    for j in range(N):
        for c in range(3):
            acc = 0.0
            if Nu > 0:
                row = 12 * j + c
                for i in range(Nu - 1):  # the plan shifted by one step, its last 0
                    for d in range(m):
                        acc += Gx[row, m * i + d] * (plan[i + 1, d] / tau_scale[d])
            pts[j, c] = X[j, c] + acc


def _rows(normals, rhs, active, Gx, X, A, up, used, first
          ):  # pragma: no cover - compiled (tested against numpy)
    """`ObstacleRows.rows` into rows ``first..first+K N`` of ``A`` (its first ``m Nu``
    columns) and ``up``; ``used`` (K N): whether a row has a nonzero coefficient."""
    K, N = normals.shape[0], normals.shape[1]
    n = Gx.shape[1]
    for k in range(K):
        for j in range(N):
            r = first + k * N + j
            if not active[k, j]:
                for a in range(n):
                    A[r, a] = 0.0
                up[r] = 1.0
                used[k * N + j] = False
                continue
            n0, n1, n2 = normals[k, j, 0], normals[k, j, 1], normals[k, j, 2]
            nonzero = False
            for a in range(n):
                v = -(n0 * Gx[12 * j, a] + n1 * Gx[12 * j + 1, a] + n2 * Gx[12 * j + 2, a])
                A[r, a] = v
                if v != 0.0:
                    nonzero = True
            used[k * N + j] = nonzero
            up[r] = (n0 * X[j, 0] + n1 * X[j, 1] + n2 * X[j, 2]) - rhs[k, j]


def _block_state(A, up, used, z, first, K, N, n, tol, tight, slack
                 ):  # pragma: no cover - compiled (tested against numpy)
    """`ObstacleQP.block_state` of ``z`` (n + K): per slot the rows ``first..`` of ``A``
    that hold within ``tol`` and have a nonzero coefficient (``used``), into ``tight``
    (K,), and the slacks ``max(z[n:], 0)`` into ``slack`` (K,)."""
    w = A.shape[1]
    for k in range(K):
        count = 0
        for j in range(N):
            r = first + k * N + j
            if not used[k * N + j]:
                continue
            acc = 0.0
            for a in range(w):
                acc += A[r, a] * z[a]
            if acc >= up[r] - tol:
                count += 1
        tight[k] = count
        s = z[n + k]
        slack[k] = s if s > 0.0 or s != s else 0.0


class ObstacleKernels(NamedTuple):
    """The compiled kernels (see the module docstring), by name."""

    #: `ObstacleRows.geometry`
    geometry: Callable
    #: `ObstacleRows.rows` into the QP's buffers
    rows: Callable
    #: `ObstacleQP.block_state`
    block_state: Callable


def _compile() -> ObstacleKernels:
    """numba-compile the kernels with their callees (cached by `auvctl.jit`'s rules)."""
    return ObstacleKernels(*compile_kernels((_geometry, _rows, _block_state)))


_kernels = LazyKernel("the compiled obstacle kernels", ENV_VAR, _compile, "numpy")


def kernels() -> ObstacleKernels | None:
    """The compiled kernels, or None when numba is missing or failed, or the numpy
    reference is asked for (``AUVCTL_CONTROLLER_KERNEL=numpy``)."""
    return _kernels.get()
