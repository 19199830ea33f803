"""The velocity-form prediction (17) and the two QPs of the proposed controller.

Both problems are written once in CVXPY with everything that changes per step as a
``cp.Parameter`` (they are DPP), compiled on the first solve and re-solved every step.

Prediction, no state augmentation (SPEC §5), for ``j = 1..N``::

    Delta x(k+j|k) = A Delta x(k+j-1|k) + B Delta tau(k+j-1|k),  Delta x(k|k) = Delta x(k)
    x(k+j|k)       = x(k) + sum_{l<=j} Delta x(k+l|k)              (running sum)
    tau(k+i|k)     = tau(k-1) + sum_{l<=i} Delta tau(k+l|k),       Delta tau = 0 for i >= N_u

The running sums are written as the sparse recursion ``x_j = x_{j-1} + Delta x_j``, which
keeps every constraint row short (stage-wise sparse) for the solver.
"""

from __future__ import annotations

from dataclasses import dataclass

import cvxpy as cp
import numpy as np

from auvctl.controller.lpv import LPVModel
from auvctl.kinematics import Array


@dataclass(frozen=True)
class ConstraintSet:
    """Bounds shared by every QP (paper eqs. (8), (14); SPEC §5).

    Attributes
    ----------
    tau_max : (6,) array
        N, N m.
    velocity_max : (3,) array
        Bounds on ``|u|, |v|, |w|``, m/s.
    theta_max : float
        Bound on ``|theta|``, rad.
    box_lo, box_hi : (3,) arrays
        Workspace box for ``r_xyz`` (m); infinite where unbounded.
    """

    tau_max: Array
    velocity_max: Array
    theta_max: float
    box_lo: Array
    box_hi: Array

    def tightened(self, margin: float) -> ConstraintSet:
        """The same set with input, velocity and pitch bounds shrunk by ``margin`` (a
        fraction); the workspace box is kept."""
        f = 1.0 - margin
        return ConstraintSet(self.tau_max * f, self.velocity_max * f, self.theta_max * f,
                             self.box_lo, self.box_hi)


class VelocityFormPrediction:
    """Variables, parameters and constraints of the velocity-form prediction (17).

    One instance belongs to one CVXPY problem. `update` writes the step's data into the
    parameters.

    Parameters
    ----------
    N, Nu : int
        Prediction and control horizons.
    Bnu : (6, 6) array
        ``Ts M^-1`` (constant, so not a parameter).
    limits : ConstraintSet
    """

    def __init__(self, N: int, Nu: int, Bnu: Array, limits: ConstraintSet):
        self.N, self.Nu = N, Nu
        # decision variables: input increments, predicted state increments and states
        self.dtau = cp.Variable((Nu, 6), name="dtau")  # Delta tau(k+i|k), i = 0..Nu-1
        self.dx = cp.Variable((N, 12), name="dx")  # Delta x(k+j|k), j = 1..N
        self.x = cp.Variable((N, 12), name="x")  # x(k+j|k), j = 1..N
        # per-step data; the transposes let the stage recursion be one matrix product
        self.TsJ1_T = cp.Parameter((3, 3), name="TsJ1_T")
        self.TsJ2_T = cp.Parameter((3, 3), name="TsJ2_T")
        self.Ad_T = cp.Parameter((6, 6), name="Ad_T")
        self.dx1_free = cp.Parameter(12, name="dx1_free")  # A Delta x(k)
        self.x_k = cp.Parameter(12, name="x_k")  # x(k)
        self.tau_prev = cp.Parameter(6, name="tau_prev")  # tau(k-1)

        dx, x, dtau = self.dx, self.x, self.dtau
        BT = Bnu.T
        c = []
        # Delta x(k+1|k) = A Delta x(k) + B Delta tau(k|k)
        c.append(dx[0, :6] == self.dx1_free[:6])
        c.append(dx[0, 6:] == self.dx1_free[6:] + dtau[0] @ BT)
        if N > 1:
            # Delta eta_j = Delta eta_{j-1} + Ts J Delta nu_{j-1}
            c.append(dx[1:, 0:3] == dx[:-1, 0:3] + dx[:-1, 6:9] @ self.TsJ1_T)
            c.append(dx[1:, 3:6] == dx[:-1, 3:6] + dx[:-1, 9:12] @ self.TsJ2_T)
            # Delta nu_j = Ad Delta nu_{j-1} + B Delta tau_{j-1} (zero beyond Nu)
            n_in = min(Nu, N) - 1
            if n_in > 0:
                c.append(dx[1 : n_in + 1, 6:] == dx[:n_in, 6:] @ self.Ad_T + dtau[1:] @ BT)
            if n_in + 1 < N:
                c.append(dx[n_in + 1 :, 6:] == dx[n_in:-1, 6:] @ self.Ad_T)
        # running sums: x_j = x_{j-1} + Delta x_j, x_0 = x(k)
        c.append(x[0] == self.x_k + dx[0])
        if N > 1:
            c.append(x[1:] == x[:-1] + dx[1:])
        # inputs tau(k+i|k) = tau(k-1) + sum Delta tau within |tau| <= tau_max
        tau = self.tau_prev[None, :] + cp.cumsum(dtau, axis=0)
        self.tau = tau
        c += [tau <= limits.tau_max[None, :], tau >= -limits.tau_max[None, :]]
        # states: |u|, |v|, |w| and |theta| bounds on x(k+j|k), j = 1..N
        vmax = limits.velocity_max[None, :]
        c += [x[:, 6:9] <= vmax, x[:, 6:9] >= -vmax]
        c += [x[:, 4] <= limits.theta_max, x[:, 4] >= -limits.theta_max]
        # terminal constraint Delta nu(k+N|k) = 0; y(k+N|k) = r is added by each problem
        c.append(dx[N - 1, 6:] == 0)
        self.constraints = c
        self.y_N = x[N - 1, :6]  # y(k+N|k)
        self.y = x[:, :6]  # y(k+j|k), j = 1..N

    def update(self, model: LPVModel, x: Array, x_prev: Array, tau_prev: Array) -> None:
        """Write one step's data into the parameters.

        Parameters
        ----------
        model : LPVModel
            Eq. (16) at ``x(k)``.
        x, x_prev : (12,) arrays
            ``x(k)`` and ``x(k-1)``.
        tau_prev : (6,) array
            ``tau(k-1)``.
        """
        d = x - x_prev
        free = np.empty(12)
        free[:3] = d[:3] + model.TsJ1 @ d[6:9]
        free[3:6] = d[3:6] + model.TsJ2 @ d[9:12]
        free[6:] = model.Ad @ d[6:]
        self.TsJ1_T.value = model.TsJ1.T
        self.TsJ2_T.value = model.TsJ2.T
        self.Ad_T.value = model.Ad.T
        self.dx1_free.value = free
        self.x_k.value = x
        self.tau_prev.value = tau_prev

    def plan(self) -> Array:
        """The optimal ``Delta U`` as an (Nu, 6) array (N, N m)."""
        return np.asarray(self.dtau.value, dtype=float)

    def predicted_dnu(self) -> Array:
        """Predicted ``Delta nu(k+j|k)``, ``j = 1..N``, (N, 6)."""
        return np.asarray(self.dx.value[:, 6:], dtype=float)


def _sqrt_weight(W: Array) -> Array:
    """``L`` with ``L L^T = W`` (W symmetric PSD), so ``||e||_W^2 = ||e^T L||^2``."""
    w, V = np.linalg.eigh(0.5 * (W + W.T))
    return V * np.sqrt(np.clip(w, 0.0, None))[None, :]


class ReachableReferenceProblem:
    """The reachable-reference governor, eq. (20).

    ``r(k) = argmin ||r - y^d(k)||_P^2`` over ``(r, Delta U)`` such that ``Delta U`` satisfies
    the input, state and terminal constraints with ``y(k+N|k) = r`` and, with a workspace,
    ``r_xyz`` in the box. (The lambda-condition of R_y holds by convexity.)

    Parameters
    ----------
    N, Nu : int
    Bnu : (6, 6) array
    limits : ConstraintSet
    P : (6, 6) array
        Positive definite weight.
    """

    def __init__(self, N: int, Nu: int, Bnu: Array, limits: ConstraintSet, P: Array):
        self.prediction = pred = VelocityFormPrediction(N, Nu, Bnu, limits)
        self.r = cp.Variable(6, name="r")
        self.y_d = cp.Parameter(6, name="y_d")
        LP = _sqrt_weight(P)
        cons = [*pred.constraints, pred.y_N == self.r]
        lo, hi = limits.box_lo, limits.box_hi
        for i in range(3):
            if np.isfinite(lo[i]):
                cons.append(self.r[i] >= lo[i])
            if np.isfinite(hi[i]):
                cons.append(self.r[i] <= hi[i])
        self.problem = cp.Problem(cp.Minimize(cp.sum_squares((self.r - self.y_d) @ LP)), cons)

    @property
    def variables(self) -> list[cp.Variable]:
        return [self.r, self.prediction.dtau]


class VelocityMPCProblem:
    """The velocity-form MPC, eqs. (21)-(22), with ``r(k)`` fixed.

    ``min sum_{j=1}^{N-1} ||r(k) - y(k+j|k)||_Q^2 + sum_{i=0}^{Nu-1} ||Delta tau(k+i|k)||_R^2``
    subject to the prediction, input and state bounds and the terminal constraints
    ``y(k+N|k) = r(k)``, ``Delta nu(k+N|k) = 0``.

    Parameters
    ----------
    N, Nu : int
    Bnu : (6, 6) array
    limits : ConstraintSet
    R : (6, 6) array
        Positive definite weight on the increments.
    """

    def __init__(self, N: int, Nu: int, Bnu: Array, limits: ConstraintSet, R: Array):
        self.prediction = pred = VelocityFormPrediction(N, Nu, Bnu, limits)
        self.r = cp.Parameter(6, name="r")
        # Q is switched by Algorithm 1, so its square root L (Q = L L^T) is a parameter.
        # DPP forbids (y - r) @ L with both r and L parameters, so r^T L is its own
        # parameter, kept consistent by `set_reference`.
        self.LQ = cp.Parameter((6, 6), name="LQ")
        self.r_LQ = cp.Parameter(6, name="r_LQ")
        LR = _sqrt_weight(R)
        tracking = cp.sum_squares(pred.y[: N - 1] @ self.LQ - self.r_LQ[None, :])
        effort = cp.sum_squares(pred.dtau @ LR)
        cons = [*pred.constraints, pred.y_N == self.r]  # terminal constraint y(k+N|k) = r(k)
        self.problem = cp.Problem(cp.Minimize(tracking + effort), cons)

    def set_reference(self, r: Array, Q: Array) -> None:
        """Set ``r(k)`` and the output weight ``Q`` (switched by Algorithm 1)."""
        L = _sqrt_weight(Q)
        self.r.value = r
        self.LQ.value = L
        self.r_LQ.value = r @ L

    @property
    def variables(self) -> list[cp.Variable]:
        return [self.prediction.dtau]
