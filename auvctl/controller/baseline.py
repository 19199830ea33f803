"""The baseline "MPC [31]" the paper compares against: positional LPV-MPC (docs/qps.md#baseline).

Same LPV model (16), same input and state constraints, but the positional prediction
``x(k+j+1|k) = A x(k+j|k) + B tau(k+j|k)`` from ``x(k|k) = x(k)``, the cost
``sum_{j=1}^{N} ||y(k+j|k) - y^d(k)||_Q^2 + sum_i ||Delta tau(k+i|k)||_R^2``, no terminal
constraint and no governor. Without the velocity form it has no integral action, so
persistent disturbances (current, buoyancy, wave bias) leave a steady-state offset.
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np

from auvctl.controller.base import (
    ConstraintSet,
    ControlStep,
    Fallback,
    clip_input,
)
from auvctl.controller.lpv import BOUND_TOL, LPVModel, free_response, lpv_model
from auvctl.controller.solve import CvxpySolve, set_parameter
from auvctl.controller.velocity_form import _sqrt_weight
from auvctl.controller.velocity_mpc import MPCWeights, PlanMemory, checked_answer, select_Q
from auvctl.kinematics import Array
from auvctl.reference import Reference
from auvctl.vehicle import Vehicle


class PositionalMPCProblem:
    """The baseline QP, compiled once; per-step data are parameters (DPP).

    Parameters
    ----------
    N, Nu : int
        Prediction and control horizons (the input is held after ``Nu``).
    Bnu : (6, 6) array
        ``Ts M^-1``.
    limits : ConstraintSet
    R : (6, 6) array
    """

    def __init__(self, N: int, Nu: int, Bnu: Array, limits: ConstraintSet, R: Array):
        self.N, self.Nu = N, Nu
        self.tau = cp.Variable((Nu, 6), name="tau")  # tau(k+i|k), i = 0..Nu-1
        self.x = cp.Variable((N, 12), name="x")  # x(k+j|k), j = 1..N
        self.TsJ1_T = cp.Parameter((3, 3), name="TsJ1_T")
        self.TsJ2_T = cp.Parameter((3, 3), name="TsJ2_T")
        self.Ad_T = cp.Parameter((6, 6), name="Ad_T")
        self.x1_free = cp.Parameter(12, name="x1_free")  # A x(k)
        self.tau_prev = cp.Parameter(6, name="tau_prev")
        self.LQ = cp.Parameter((6, 6), name="LQ")
        self.yd_LQ = cp.Parameter(6, name="yd_LQ")  # y^d(k)^T L, kept DPP (see VelocityMPC)
        x, tau, BT = self.x, self.tau, Bnu.T
        # inputs for j = 0..N-1: the last planned input is held after Nu
        tau_seq = cp.vstack([tau[min(j, Nu - 1)] for j in range(N)])
        c = [
            x[0, :6] == self.x1_free[:6],
            x[0, 6:] == self.x1_free[6:] + tau[0] @ BT,
        ]
        if N > 1:
            c += [
                x[1:, 0:3] == x[:-1, 0:3] + x[:-1, 6:9] @ self.TsJ1_T,
                x[1:, 3:6] == x[:-1, 3:6] + x[:-1, 9:12] @ self.TsJ2_T,
                x[1:, 6:] == x[:-1, 6:] @ self.Ad_T + tau_seq[1:] @ BT,
            ]
        tmax = limits.tau_max[None, :]
        vmax = limits.velocity_max[None, :]
        c += [tau <= tmax, tau >= -tmax, x[:, 6:9] <= vmax, x[:, 6:9] >= -vmax,
              x[:, 4] <= limits.theta_max, x[:, 4] >= -limits.theta_max]
        dtau = cp.vstack([tau[0] - self.tau_prev, tau[1:] - tau[:-1]]) if Nu > 1 else (
            cp.reshape(tau[0] - self.tau_prev, (1, 6), order="C"))
        tracking = cp.sum_squares(x[:, :6] @ self.LQ - self.yd_LQ[None, :])
        effort = cp.sum_squares(dtau @ _sqrt_weight(R))
        self.problem = cp.Problem(cp.Minimize(tracking + effort), c)
        self.variables = [self.tau]

    def update(self, model: LPVModel, x: Array, tau_prev: Array, y_d: Array, Q: Array) -> None:
        """Write one step's data into the parameters."""
        free = free_response(model, x)
        L = _sqrt_weight(Q)
        for param, value in ((self.TsJ1_T, model.TsJ1.T), (self.TsJ2_T, model.TsJ2.T),
                             (self.Ad_T, model.Ad.T), (self.x1_free, free),
                             (self.tau_prev, tau_prev), (self.LQ, L), (self.yd_LQ, y_d @ L)):
            set_parameter(param, value)

    def check(self, model: LPVModel, x: Array, limits: ConstraintSet) -> str:
        """Roll the plan out through the positional model in numpy and check its bounds
        within `BOUND_TOL` (for an inaccurate answer); ``""`` when it meets them."""
        A, B = model.A, model.B
        plan = np.asarray(self.tau.value, dtype=float)
        xj, out = np.array(x, dtype=float), []
        worst = {"tau": float(np.max((np.abs(plan) - limits.tau_max) / limits.tau_max)),
                 "u, v, w": -np.inf, "theta": -np.inf}
        for j in range(self.N):
            xj = A @ xj + B @ plan[min(j, self.Nu - 1)]
            worst["u, v, w"] = max(worst["u, v, w"], float(np.max(
                (np.abs(xj[6:9]) - limits.velocity_max) / limits.velocity_max)))
            worst["theta"] = max(worst["theta"],
                                 (abs(xj[4]) - limits.theta_max) / limits.theta_max)
        for name, excess in worst.items():
            if not excess <= BOUND_TOL:
                out.append(f"|{name}| exceeds its bound by {excess:.2e} of it")
        return "; ".join(out)

    def predicted_dnu(self, nu_k: Array) -> Array:
        """``Delta nu(k+j|k)``, ``j = 1..N``, from the predicted velocities."""
        nu = np.vstack((nu_k[None, :], self.x.value[:, 6:]))
        return np.diff(nu, axis=0)


class BaselineMPC:
    """Positional LPV-MPC, "MPC [31]" (docs/qps.md#baseline), with Algorithm 1's Q switching.

    Parameters are as for `VelocityFormMPC`; ``weights.P`` is unused.
    """

    qp_names = ("mpc",)

    def __init__(self, vehicle: Vehicle, reference: Reference, Ts: float, N: int, Nu: int,
                 weights: MPCWeights, limits: ConstraintSet, solve: CvxpySolve | None = None):
        self.vehicle, self.reference, self.Ts = vehicle, reference, float(Ts)
        self.N, self.Nu, self.weights, self.limits = N, Nu, weights, limits
        self.horizon = N
        self.solve = solve if solve is not None else CvxpySolve()
        self.mpc = PositionalMPCProblem(N, Nu, Ts * vehicle.M_inv, limits, weights.R)
        self.memory = PlanMemory(Nu)

    def step(self, k: int, t: float, x: Array, x_prev: Array, tau_prev: Array) -> ControlStep:
        y_d = self.reference.at_step(k)
        Q, _ = select_Q(y_d, self.reference.at_step(k - 1), self.weights)
        model = lpv_model(self.vehicle, x, self.Ts)
        self.mpc.update(model, x, tau_prev, y_d, Q)
        rec = self.solve(self.mpc.problem, self.mpc.variables)
        degraded, dnu, applied = False, None, None
        tmax = self.limits.tau_max
        if checked_answer(self.solve, self.mpc.problem, self.mpc.variables, rec,
                          lambda: self.mpc.check(model, x, self.limits)):
            plan = np.asarray(self.mpc.tau.value, dtype=float)
            applied = clip_input(plan[0], tmax)  # tau(k) = tau(k-1) + Delta tau(k|k)
            if applied is None:
                excess = float(np.max((np.abs(plan[0]) - tmax) / tmax))
                rec.note(f"plan unusable: tau(k) exceeds tau_max by {excess:.2e} of it")
            else:
                # keep the plan as increments so the shifted-plan fallback is shared
                self.memory.store(np.diff(np.vstack((tau_prev[None, :], plan)), axis=0))
                dnu = self.mpc.predicted_dnu(x[6:])
        if applied is None:
            tau, clipped, rec.fallback = self.memory.fallback_input(tau_prev, tmax)
            degraded = rec.fallback == Fallback.HOLD
        else:
            tau, clipped = applied
        return ControlStep(tau=tau, desired=y_d, reachable=y_d.copy(), solves={"mpc": rec},
                           dnu=dnu, degraded=degraded, tau_clipped=clipped)
