"""The velocity-form prediction (17) and the two QPs of the proposed controller.

Both problems are written once in CVXPY with everything that changes per step as a
``cp.Parameter`` (they are DPP), compiled on the first solve and re-solved every step.

Prediction, no state augmentation (docs/qps.md#prediction), for ``j = 1..N``::

    Delta x(k+j|k) = A Delta x(k+j-1|k) + B Delta tau(k+j-1|k),  Delta x(k|k) = Delta x(k)
    x(k+j|k)       = x(k) + sum_{l<=j} Delta x(k+l|k)              (running sum)
    tau(k+i|k)     = tau(k-1) + sum_{l<=i} Delta tau(k+l|k),       Delta tau = 0 for i >= N_u

The running sums are written as the sparse recursion ``x_j = x_{j-1} + Delta x_j``, which
keeps every constraint row short (stage-wise sparse) for the solver.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import cvxpy as cp
import numpy as np

from auvctl.controller.allocation_term import AllocationTerm
from auvctl.controller.base import ConstraintSet, InputBounds
from auvctl.controller.lpv import LPVModel, StageSchedule, free_response
from auvctl.controller.solve import set_parameter
from auvctl.kinematics import Array

if TYPE_CHECKING:
    from auvctl.controller.condensed import CondensedPrediction
    from auvctl.controller.fast_kernel import ControllerKernels
    from auvctl.controller.formulation import QPSpec
    from auvctl.controller.obstacle_rows import ObstacleRows


class VelocityFormPrediction:
    """Variables, parameters and constraints of the velocity-form prediction (17).

    One instance belongs to one CVXPY problem; `update` writes the step's data into the
    parameters. The decision variables are the input increments ``Delta tau``, the
    velocity increments ``Delta nu``, the outputs and the linear velocities (the only
    velocities with bounds); the position increments ``Delta eta_j = eta_j - eta_{j-1}``
    are expressions, so the outputs are running sums of the predicted increments.

    The outputs are carried relative to an offset ``eta_ref`` chosen by each problem
    (``r(k)`` for (22), ``y^d(k)`` for (20)): ``e_j = y(k+j|k) - eta_ref``. The costs are
    then plain quadratic forms of the variables, and the QP never sees absolute positions
    of hundreds of metres, which would swamp the solver's tolerances.

    **The steps beyond ``N_u``.** With ``Delta tau = 0`` beyond ``N_u``,
    ``Delta nu(k+N|k) = Ad^(N-N_u) Delta nu(k+N_u|k)``, and the velocity block ``Ad`` of
    ``A`` is invertible (it is ``I - Ts M^-1 (C + D)``, close to ``I`` for the control
    step), so the terminal constraint ``Delta nu(k+N|k) = 0`` holds exactly when
    ``Delta nu(k+N_u|k) = 0``. From step ``N_u``
    on, the predicted velocity is then constant and the output moves on a straight line,
    ``y(k+j|k) = y(k+N_u|k) + (j - N_u) Delta eta(k+N_u|k)``. The problem carries the
    first ``N_u`` steps as variables and the rest as that line (`line_step`), which is the
    same problem at less than half the size for ``N_u = 8``, ``N = 20``; `tail_outputs`
    gives the outputs of the line for the costs and bounds. (The controller checks the
    smallest singular value of ``Ad`` each step, `auvctl.controller.lpv.ad_message`: were
    ``Ad`` singular, ``Delta nu(k+N_u|k) = 0`` would be stricter than the paper's
    constraint, never looser.)

    **The input** (docs/qps.md#inputs) is ``tau`` within ``|tau| <= tau_max`` (the
    paper's: its bounds are constants of the compiled problem), or, for a vehicle with
    thrusters, the forces ``F`` within ``f_min <= F <= f_max``, which a known fault
    changes (`set_input_bounds`): then the bounds are parameters.

    Parameters
    ----------
    N, Nu : int
        Prediction and control horizons.
    Bnu : (6, m) array
        ``Ts M^-1 G`` (constant, so not a parameter, unless ``variable_b``; ``G``: ``I``, or
        the allocation ``T``).
    limits : ConstraintSet
    scheduled : bool
        Stage matrices as parameters (``controller.scheduling = "predicted"``).
    variable_b : bool
        ``B`` a parameter too, written by `update` from the step's model
        (``controller.hold_mass`` switches it); False: ``Bnu`` compiled in (the paper).
    """

    def __init__(self, N: int, Nu: int, Bnu: Array, limits: ConstraintSet,
                 scheduled: bool = False, variable_b: bool = False):
        self.N, self.Nu = N, Nu
        self.scheduled = scheduled
        n = Nu  # steps carried as variables
        self.bounds = limits.inputs
        self.tau_scale = np.asarray(self.bounds.scale, dtype=float)
        self.m = m = len(self.tau_scale)  # entries of the input
        # Decision variables. The ones that carry quadratic costs are flat vectors, so that
        # CVXPY puts the costs straight into the QP's P matrix (a quadratic form of a
        # reshaped variable would cost one auxiliary variable per entry); the reshaped
        # views, one row per prediction step, are used everywhere else. The input
        # increments are scaled by tau_max (order one), which keeps the QP's numbers
        # within a few decades of each other (B = Ts M^-1 alone is ~2.5e-4).
        self.dtau_vec = cp.Variable(m * Nu, name="dtau_scaled")  # Delta u / scale
        self.e_vec = cp.Variable(6 * n, name="e")  # y(k+j|k) - eta_ref, j = 1..Nu
        self.dtau = cp.reshape(self.dtau_vec, (Nu, m), order="C")
        self.e = cp.reshape(self.e_vec, (n, 6), order="C")
        self.dnu = cp.Variable((n, 6), name="dnu")  # Delta nu(k+j|k), j = 1..Nu
        self.uvw = cp.Variable((n, 3), name="uvw")  # [u, v, w](k+j|k), j = 1..Nu
        # Delta eta on the line beyond Nu (zero-length when Nu = N)
        self.line_step = cp.Variable(6, name="line_step")
        # per-step data; the transposes let the stage recursion be one matrix product
        self.TsJ1_T = cp.Parameter((3, 3), name="TsJ1_T")
        self.TsJ2_T = cp.Parameter((3, 3), name="TsJ2_T")
        self.Ad_T = cp.Parameter((6, 6), name="Ad_T")
        self.dx1_free = cp.Parameter(12, name="dx1_free")  # A Delta x(k)
        self.e_k = cp.Parameter(6, name="e_k")  # eta(k) - eta_ref
        self.theta_ref = cp.Parameter(name="theta_ref")  # pitch of eta_ref
        self.uvw_k = cp.Parameter(3, name="uvw_k")  # [u, v, w](k)
        self.tau_prev = cp.Parameter(m, name="tau_prev")  # u(k-1) / scale
        self.thrusters = limits.thrust is not None

        dtau, dnu, e = self.dtau, self.dnu, self.e
        BT = (Bnu * self.tau_scale[None, :]).T  # (B diag(tau_max))^T acts on scaled rows
        self.BT = None
        if variable_b:
            self.BT = cp.Parameter((m, 6), name="BT", value=BT)
            BT = self.BT
        # Delta eta(k+j|k) = y(k+j|k) - y(k+j-1|k): the outputs are running sums
        deta = cp.vstack([e[0] - self.e_k, e[1:] - e[:-1]]) if n > 1 else (
            cp.reshape(e[0] - self.e_k, (1, 6), order="C"))
        c = []
        # Delta x(k+1|k) = A Delta x(k) + B Delta tau(k|k)
        c.append(deta[0] == self.dx1_free[:6])
        c.append(dnu[0] == self.dx1_free[6:] + dtau[0] @ BT)
        if n > 1 and scheduled:
            c += self._scheduled_recursion(deta, dnu, dtau, BT)
        elif n > 1:
            # Delta eta_j = Delta eta_{j-1} + Ts J Delta nu_{j-1}
            c.append(deta[1:, 0:3] == deta[:-1, 0:3] + dnu[:-1, 0:3] @ self.TsJ1_T)
            c.append(deta[1:, 3:6] == deta[:-1, 3:6] + dnu[:-1, 3:6] @ self.TsJ2_T)
            # Delta nu_j = Ad Delta nu_{j-1} + B Delta tau_{j-1}
            c.append(dnu[1:] == dnu[:-1] @ self.Ad_T + dtau[1:] @ BT)
        # linear velocities as running sums of Delta nu, for their bounds
        c.append(self.uvw[0] == self.uvw_k + dnu[0, :3])
        if n > 1:
            c.append(self.uvw[1:] == self.uvw[:-1] + dnu[1:, :3])
        # the terminal constraint Delta nu(k+N|k) = 0, as Delta nu(k+Nu|k) = 0 (see above);
        # beyond Nu the output moves by Delta eta(k+Nu|k) per step
        c.append(dnu[n - 1] == 0)
        c.append(self.line_step == deta[n - 1])
        c += self._input_bounds()
        # states: |u|, |v|, |w| and |theta| bounds on x(k+j|k), j = 1..N. Beyond Nu the
        # velocities equal those at Nu and theta is linear in j, so its bound at N covers
        # the line.
        vmax = limits.velocity_max[None, :]
        c += [self.uvw <= vmax, self.uvw >= -vmax]
        theta = e[:, 4] + self.theta_ref
        c += [theta <= limits.theta_max, theta >= -limits.theta_max]
        if N > n:
            theta_N = self.e_N[4] + self.theta_ref
            c += [theta_N <= limits.theta_max, theta_N >= -limits.theta_max]
        self.constraints = c

    def _input_bounds(self) -> list[cp.Constraint]:
        """The inputs ``u(k+i|k) = u(k-1) + sum_{l<=i} Delta u(k+l|k)`` within their bounds,
        divided by the scale (the running sum is a constant lower-triangular matrix):
        ``|tau| <= tau_max`` with constant bounds (the paper's problem), or the thrusters'
        ``lo <= F <= hi`` with the bounds, less ``F(k-1)``, as parameters (`update`)."""
        Nu, m = self.Nu, self.m
        T = np.kron(np.tril(np.ones((Nu, Nu))), np.eye(m))
        if self.thrusters:
            # (hi - F(k-1)) / scale and (lo - F(k-1)) / scale, tiled over the horizon
            self.room_hi = cp.Parameter(m * Nu, name="input_room_hi")
            self.room_lo = cp.Parameter(m * Nu, name="input_room_lo")
            return [T @ self.dtau_vec <= self.room_hi, T @ self.dtau_vec >= self.room_lo]
        tau_prev = cp.hstack([self.tau_prev] * Nu) if Nu > 1 else self.tau_prev
        return [T @ self.dtau_vec <= 1.0 - tau_prev, -(T @ self.dtau_vec) <= 1.0 + tau_prev]

    def set_input_bounds(self, bounds: InputBounds) -> None:
        """The thrusters' bounds from the next `update` on (their scale kept)."""
        if not self.thrusters:
            raise ValueError("the input box |tau| <= tau_max is compiled in")
        self.bounds = bounds

    def _scheduled_recursion(self, deta, dnu, dtau, BT) -> list[cp.Constraint]:
        """Rows ``j = 1..Nu-1`` of the prediction with stage matrices (``scheduling =
        "predicted"``): ``Delta x(k+j+1|k) = A_j Delta x(k+j|k) + B Delta tau(k+j|k)``,
        the kinematic blocks of each ``A_j`` their own parameters, ``Ad`` that of ``x(k)``
        (see `StageSchedule`); the tail beyond ``Nu`` is the line, as when frozen."""
        n = self.Nu
        self.stage_TsJ1_T = [cp.Parameter((3, 3), name=f"TsJ1_T_{j}") for j in range(1, n)]
        self.stage_TsJ2_T = [cp.Parameter((3, 3), name=f"TsJ2_T_{j}") for j in range(1, n)]
        c = []
        for j in range(1, n):
            i = j - 1  # parameter index of row j
            c.append(deta[j, 0:3] == deta[j - 1, 0:3] + dnu[j - 1, 0:3] @ self.stage_TsJ1_T[i])
            c.append(deta[j, 3:6] == deta[j - 1, 3:6] + dnu[j - 1, 3:6] @ self.stage_TsJ2_T[i])
        c.append(dnu[1:] == dnu[:-1] @ self.Ad_T + dtau[1:] @ BT)
        return c

    def set_schedule(self, schedule: StageSchedule) -> None:
        """Write the kinematic blocks of rows ``1..Nu-1`` (``scheduling = "predicted"``;
        ``Ad`` is that of ``x(k)``, checked)."""
        for i in range(self.Nu - 1):
            m = schedule.models[i + 1]
            if not np.array_equal(m.Ad, schedule.models[0].Ad):
                raise ValueError("the predicted schedule keeps Ad at x(k)")
            set_parameter(self.stage_TsJ1_T[i], m.TsJ1.T)
            set_parameter(self.stage_TsJ2_T[i], m.TsJ2.T)

    @property
    def e_N(self) -> cp.Expression:
        """``y(k+N|k) - eta_ref``."""
        return self.e[self.Nu - 1] + (self.N - self.Nu) * self.line_step

    def tail_weight(self) -> float:
        """``sum_{j=Nu+1}^{N-1} (N - j)^2``: the stages on the line enter the MPC cost as
        this multiple of ``||Delta eta(k+Nu|k)||_Q^2`` once ``y(k+N|k) = r`` holds."""
        m = np.arange(1, self.N - self.Nu)
        return float(np.sum(m.astype(float) ** 2))

    def update(self, model: LPVModel, x: Array, x_prev: Array, tau_prev: Array,
               eta_ref: Array, schedule: StageSchedule | None = None) -> None:
        """Write one step's data into the parameters.

        Parameters
        ----------
        model : LPVModel
            Eq. (16) at ``x(k)``.
        x, x_prev : (12,) arrays
            ``x(k)`` and ``x(k-1)``.
        tau_prev : (m,) array
            ``u(k-1)``: ``tau(k-1)`` or the thruster forces ``F(k-1)``.
        eta_ref : (6,) array
            Offset the outputs are carried relative to.
        schedule : StageSchedule, optional
            Stage matrices of rows ``1..Nu-1``, for a problem built ``scheduled``; None
            there means every stage at ``model`` (eq. (16) frozen: step 0, fallbacks).
        """
        if self.scheduled:
            self.set_schedule(schedule if schedule is not None
                              else StageSchedule.frozen(model, self.N))
        free = free_response(model, x - x_prev)
        set_parameter(self.TsJ1_T, model.TsJ1.T)
        set_parameter(self.TsJ2_T, model.TsJ2.T)
        set_parameter(self.Ad_T, model.Ad.T)
        if self.BT is not None:
            set_parameter(self.BT, (model.Bnu * self.tau_scale[None, :]).T)
        set_parameter(self.dx1_free, free)
        self.eta_ref = np.asarray(eta_ref, dtype=float)
        set_parameter(self.e_k, x[:6] - eta_ref)
        set_parameter(self.theta_ref, float(eta_ref[4]))
        set_parameter(self.uvw_k, x[6:9])
        set_parameter(self.tau_prev, tau_prev / self.tau_scale)
        if self.thrusters:
            b = self.bounds
            set_parameter(self.room_hi, np.tile((b.hi - tau_prev) / self.tau_scale, self.Nu))
            set_parameter(self.room_lo, np.tile((b.lo - tau_prev) / self.tau_scale, self.Nu))

    def plan(self) -> Array:
        """The optimal ``Delta U`` as an (Nu, m) array (N, N m; N for thruster forces)."""
        scaled = np.asarray(self.dtau_vec.value, dtype=float).reshape(self.Nu, self.m)
        return scaled * self.tau_scale[None, :]

    def predicted_dnu(self) -> Array:
        """Predicted ``Delta nu(k+j|k)``, ``j = 1..N``, (N, 6): zero beyond ``Nu``."""
        out = np.zeros((self.N, 6))
        out[: self.Nu] = self.dnu.value
        return out

    def position_map(self) -> Array:
        """``S`` (3N, 6 Nu + 6): the stages' positions ``p(k+j|k) - eta_ref[:3]``,
        ``j = 1..N``, flattened stage-major, are ``S [e_vec; line_step]`` (the variables
        up to ``N_u``, then the line)."""
        N, Nu = self.N, self.Nu
        S = np.zeros((N, 3, 6 * Nu + 6))
        c = np.arange(3)
        for j in range(N):  # stage k+j+1
            if j < Nu:
                S[j, c, 6 * j + c] = 1.0
            else:
                S[j, c, 6 * (Nu - 1) + c] = 1.0
                S[j, c, 6 * Nu + c] = j + 1 - Nu
        return S.reshape(3 * N, -1)

    def predicted_positions(self) -> Array:
        """Predicted positions ``p(k+j|k)``, ``j = 1..N``, (N, 3), m, of the solution."""
        z = np.concatenate((np.asarray(self.e_vec.value, dtype=float),
                            np.asarray(self.line_step.value, dtype=float)))
        return (self.position_map() @ z).reshape(self.N, 3) + self.eta_ref[None, :3]


#: the L1 weight on an unused slot's slack (its rows never bind, so its slack is 0 at
#: any positive weight, as in the condensed QPs): with slack_weight there too, the
#: multipliers of 1e3 on the unused slots' s >= 0 left Clarabel "almost solved" on the
#: governor near a moving sphere (no iterative refinement); with 0 the complementarity
#: is degenerate (a third more iterations); 1, of the order of the costs, solves both
UNUSED_SLOT_WEIGHT = 1.0


class SparseObstacleBlock:
    """The obstacles' rows of one stage-wise problem (docs/obstacles.md#rows): per slot
    ``i`` (``K = max_in_reach``) and stage ``j = 1..N``,
    ``n_ij^T p(k+j|k) >= rhs_ij - s_i``, ``s >= 0``, and the cost
    ``slack_weight s + slack_quadratic s^2`` per slot.

    The normals and right-hand sides are `ObstacleRows.geometry`'s, the same numbers the
    condensed QPs take (computed once per step and shared), from the linearisation points
    of a `CondensedPrediction` of this step's model (only its free response and its
    position rows are read). They enter as Parameters of fixed size (the normals times
    the position variables as ``cp.multiply``: DPP), so the problem is compiled once; the
    positions relative to the problem's offset ``eta_ref`` make the right-hand side
    ``rhs - n^T eta_ref``. An inactive row has zero normals and the right-hand side
    -1: ``0 >= -1 - s``, never active.

    The costs: (22)'s sparse cost is the condensed one's (divided by the same largest
    weight), (20)'s is ``||r - y^d||_P^2`` in both forms, so the slack's terms are the
    condensed ones as they are and the optimum is the same QP's.

    Parameters
    ----------
    block : ObstacleRows
    pred : VelocityFormPrediction
        The problem's prediction (its ``e_vec``, ``line_step``).
    points : CondensedPrediction
        The prediction the linearisation points are computed from (may be shared by the
        problems of a formulation).
    """

    def __init__(self, block: ObstacleRows, pred: VelocityFormPrediction,
                 points: CondensedPrediction):
        import scipy.sparse as sp

        K, N = block.K, block.N
        self.block, self.pred, self.points = block, pred, points
        #: the slacks, one per slot, m (a plain variable with the row s >= 0: a
        #: nonnegative attribute would add a reduction the compiled fast path refuses)
        #: the slacks in units of their L1 penalty (``sigma = slack_weight s``, one per
        #: slot; a plain variable with the row sigma >= 0: a nonnegative attribute would
        #: add a reduction the compiled fast path refuses). In metres the rows' column
        #: would be 1 against an L1 cost of 1e3: Clarabel failed on one governor in ten
        #: near a ring of pillars; in penalty units both are order one
        self.scale = float(block.weight)
        self.s = cp.Variable(K, name="obstacle_slack")
        self.normals = cp.Parameter(K * N * 3, name="obstacle_normals")
        self.rhs = cp.Parameter(K * N, name="obstacle_rhs")  # rhs - n^T eta_ref, m
        self._S = pred.position_map()
        tile = sp.csr_array(np.tile(self._S, (K, 1)))  # the positions once per slot
        sums = sp.csr_array(np.kron(np.eye(K * N), np.ones((1, 3))))
        per_slot = sp.csr_array(np.kron(np.eye(K), np.ones((N, 1))) / self.scale)
        z = cp.hstack([pred.e_vec, pred.line_step])
        lhs = sums @ cp.multiply(self.normals, tile @ z)
        self.constraints = [lhs >= self.rhs - per_slot @ self.s, self.s >= 0]
        # the L1 weight per slot a parameter, `UNUSED_SLOT_WEIGHT` on an unused one
        self.weights = cp.Parameter(K, nonneg=True, name="obstacle_slack_weight")
        self.cost = ((self.weights / self.scale) @ self.s
                     + (block.quadratic / self.scale**2) * cp.sum_squares(self.s))
        self._n = np.zeros((K, N, 3))
        self._rhs = np.ones((K, N))
        self._active = np.zeros((K, N), dtype=bool)

    def update(self, model: LPVModel, x: Array, x_prev: Array,
               schedule: StageSchedule | None) -> None:
        """The step's rows into the Parameters, after the problem's prediction was
        written (its ``eta_ref``): the linearisation points from ``model`` frozen, or
        from the stage matrices when ``schedule`` is given (as the condensed QPs)."""
        if schedule is None:
            self.points.update(model, x, x_prev)
        else:
            self.points.update_scheduled(schedule, x, x_prev)
        normals, rhs, active = self.block.geometry(self.points)
        n = np.where(active[..., None], normals, 0.0)
        self._n, self._rhs, self._active = n, rhs, active
        offset = np.where(active, rhs - n @ self.pred.eta_ref[:3], -1.0)
        set_parameter(self.normals, n.ravel())
        set_parameter(self.rhs, offset.ravel())
        set_parameter(self.weights, np.where(self.block.slots >= 0, self.block.weight,
                                                UNUSED_SLOT_WEIGHT))

    def slack(self) -> Array:
        """The slacks of the last solution (K,), m."""
        return np.asarray(self.s.value, dtype=float) / self.scale

    def block_state(self, tol: float = 1e-6) -> tuple[Array, Array]:
        """Of the last solution: per slot, the number of its rows that hold with equality
        (within ``tol`` m, the slack included) and its slack (m); (K,) each (as
        `auvctl.controller.obstacle_rows.ObstacleQP.block_state`); after a failed solve
        (no solution) no rows and NaN slacks."""
        if self.s.value is None or self.pred.e_vec.value is None:
            return np.zeros(self.block.K, dtype=int), np.full(self.block.K, np.nan)
        p = self.pred.predicted_positions()
        s = self.slack()
        tight = (np.einsum("kjc,jc->kj", self._n, p) + s[:, None] <= self._rhs + tol)
        return (tight & self._active).sum(axis=1), np.maximum(s, 0.0)


def _obstacle_block(obstacles: ObstacleRows | None, pred: VelocityFormPrediction,
                    points: CondensedPrediction | None, Bnu: Array,
                    scale: Array) -> SparseObstacleBlock | None:
    """A problem's obstacle block (None without obstacles); ``points`` None: a
    prediction of its own, scaled by ``scale``."""
    if obstacles is None:
        return None
    if points is None:
        from auvctl.controller.condensed import CondensedPrediction

        points = CondensedPrediction(pred.N, pred.Nu, Bnu, scale)
    return SparseObstacleBlock(obstacles, pred, points)


def _sqrt_weight(W: Array) -> Array:
    """``L`` with ``L L^T = W`` (W symmetric PSD), so ``||e||_W^2 = ||e^T L||^2``."""
    w, V = np.linalg.eigh(0.5 * (W + W.T))
    return V * np.sqrt(np.clip(w, 0.0, None))[None, :]


class ReachableReferenceProblem:
    """The reachable-reference governor, eq. (20).

    ``r(k) = argmin ||r - y^d(k)||_P^2`` over ``(r, Delta U)`` such that ``Delta U`` satisfies
    the input, state and terminal constraints with ``y(k+N|k) = r`` and, with a workspace,
    ``r_xyz`` in the box. (The lambda-condition of R_y holds by convexity.) The decision
    variable is the offset ``d = r - y^d(k)``. The objective fixes ``r`` but not
    ``Delta U``; a tiny ``eps ||Delta u / scale||^2`` picks the smallest plan, so the
    plan (used as the MPC's fallback) is unique.

    Parameters
    ----------
    N, Nu : int
    Bnu : (6, m) array
    limits : ConstraintSet
    P : (6, 6) array
        Positive definite weight.
    eps : float
        Weight of the plan regulariser (dimensionless; ``r`` moves by about ``eps``).
    scheduled : bool
        Stage matrices as parameters (``controller.scheduling = "predicted"``).
    variable_b : bool
        ``B`` as a parameter (see `VelocityFormPrediction`).

    With ``controller.preview`` the controller passes ``y^d(k+N)`` for ``y_d``: the answer
    is then the reachable terminal reference ``r_N(k)`` nearest the reference of the end
    of the horizon (the problem is the same).
    """

    #: no condensed numbers: a direct solver cannot take it
    dense = None

    def __init__(self, N: int, Nu: int, Bnu: Array, limits: ConstraintSet, P: Array,
                 eps: float = 1e-8, scheduled: bool = False, variable_b: bool = False,
                 obstacles: ObstacleRows | None = None,
                 points: CondensedPrediction | None = None):
        self.prediction = pred = VelocityFormPrediction(N, Nu, Bnu, limits, scheduled,
                                                        variable_b)
        self.d = cp.Variable(6, name="r_minus_yd")  # r - y^d(k)
        self.y_d = cp.Parameter(6, name="y_d")
        cons = [*pred.constraints, pred.e_N == self.d]  # y(k+N|k) = r, outputs rel. to y^d
        # workspace box on r_xyz = y^d_xyz + d_xyz
        lo, hi = limits.box_lo, limits.box_hi
        for i in range(3):
            if np.isfinite(lo[i]):
                cons.append(self.y_d[i] + self.d[i] >= lo[i])
            if np.isfinite(hi[i]):
                cons.append(self.y_d[i] + self.d[i] <= hi[i])
        # ||d||_P^2 + eps ||Delta tau / tau_max||^2 (the increments are already scaled)
        objective = cp.quad_form(self.d, 0.5 * (P + P.T)) + eps * cp.sum_squares(pred.dtau_vec)
        #: the obstacles' rows and slacks (None: none); ``qp`` is what the controller
        #: reads of them (``block_state``), as of a condensed QP's ``qp``
        self.qp = _obstacle_block(obstacles, pred, points, Bnu, limits.inputs.scale)
        if self.qp is not None:
            cons += self.qp.constraints
            objective = objective + self.qp.cost
        self.problem = cp.Problem(cp.Minimize(objective), cons)
        self._y_d = np.zeros(6)

    def update(self, model: LPVModel, x: Array, x_prev: Array, tau_prev: Array,
               y_d: Array, schedule: StageSchedule | None = None) -> None:
        """Write one step's data (model, ``x(k)``, ``x(k-1)``, ``tau(k-1)``, ``y^d(k)``,
        the stage matrices when scheduled)."""
        self.prediction.update(model, x, x_prev, tau_prev, eta_ref=y_d, schedule=schedule)
        if self.qp is not None:
            self.qp.update(model, x, x_prev, schedule)
        set_parameter(self.y_d, y_d)
        self._y_d = np.asarray(y_d, dtype=float)

    def reference(self) -> Array:
        """``r(k)`` of the solution."""
        return self._y_d + np.asarray(self.d.value, dtype=float)

    def objective(self) -> float:
        """``||r - y^d||_P^2`` (plus the tiny plan regulariser) of the solution."""
        return float(self.problem.value)

    def plan(self) -> Array:
        return self.prediction.plan()

    def predicted_dnu(self) -> Array:
        return self.prediction.predicted_dnu()

    def predicted_positions(self) -> Array:
        return self.prediction.predicted_positions()

    def obstacle_slack(self) -> float:
        """The largest obstacle slack of the solution, m (0 without obstacles)."""
        if self.qp is None:
            return 0.0
        return float(np.max(self.qp.slack(), initial=0.0))

    @property
    def variables(self) -> list[cp.Variable]:
        return [self.d, self.prediction.dtau_vec]


class WorkspaceRecoveryProblem:
    """The governor when the workspace box is out of reach within the horizon.

    When (20) is infeasible because no point of the box can be reached (the vehicle starts,
    or was pushed, farther outside than ``N`` steps can recover), this problem gives the
    reachable ``r`` nearest the box and, among those, nearest ``y^d``: the box becomes the
    soft constraint ``lo - s <= r_xyz <= hi + s``, ``s >= 0``, and the cost
    ``||s||^2 + w ||r - y^d||_P^2 / max(P)`` with a small ``w`` ranks the box first (the
    target term moves ``r`` off the nearest-to-box point by about ``w`` times the distance
    to the target). It is used only when (20) is infeasible, so wherever the box is
    reachable the answer is that of (20).

    Parameters
    ----------
    N, Nu : int
    Bnu : (6, m) array
    limits : ConstraintSet
        The governor's (tightened) set, with a workspace box.
    P : (6, 6) array
    weight : float
        ``w`` above (dimensionless).
    eps : float
        Weight of the plan regulariser, as in `ReachableReferenceProblem`.
    variable_b : bool
        ``B`` as a parameter (see `VelocityFormPrediction`).
    """

    def __init__(self, N: int, Nu: int, Bnu: Array, limits: ConstraintSet, P: Array,
                 weight: float = 1e-4, eps: float = 1e-8, variable_b: bool = False,
                 obstacles: ObstacleRows | None = None,
                 points: CondensedPrediction | None = None):
        self.prediction = pred = VelocityFormPrediction(N, Nu, Bnu, limits,
                                                        variable_b=variable_b)
        self.d = cp.Variable(6, name="r_minus_yd")
        self.s = cp.Variable(3, nonneg=True, name="box_excess")  # m outside, per axis
        self.y_d = cp.Parameter(6, name="y_d")
        cons = [*pred.constraints, pred.e_N == self.d]
        lo, hi = limits.box_lo, limits.box_hi
        for i in range(3):
            if np.isfinite(lo[i]):
                cons.append(self.y_d[i] + self.d[i] >= lo[i] - self.s[i])
            if np.isfinite(hi[i]):
                cons.append(self.y_d[i] + self.d[i] <= hi[i] + self.s[i])
        Pn = 0.5 * (P + P.T) / float(np.abs(P).max())
        objective = (cp.sum_squares(self.s) + weight * cp.quad_form(self.d, Pn)
                     + eps * cp.sum_squares(pred.dtau_vec))
        # the obstacles' rows as in (20), their slack's cost as it is: 1e3 per m against
        # the box excess's 1 per m^2, so keeping clear ranks before reaching the box
        self.qp = _obstacle_block(obstacles, pred, points, Bnu, limits.inputs.scale)
        if self.qp is not None:
            cons += self.qp.constraints
            objective = objective + self.qp.cost
        self.problem = cp.Problem(cp.Minimize(objective), cons)
        self._y_d = np.zeros(6)

    dense = None
    update = ReachableReferenceProblem.update
    reference = ReachableReferenceProblem.reference
    objective = ReachableReferenceProblem.objective
    plan = ReachableReferenceProblem.plan
    predicted_dnu = ReachableReferenceProblem.predicted_dnu
    predicted_positions = ReachableReferenceProblem.predicted_positions
    obstacle_slack = ReachableReferenceProblem.obstacle_slack
    variables = ReachableReferenceProblem.variables


class VelocityMPCProblem:
    """The velocity-form MPC, eqs. (21)-(22), with ``r(k)`` fixed.

    ``min sum_{j=1}^{N-1} ||r(k) - y(k+j|k)||_Q^2 + sum_{i=0}^{Nu-1} ||Delta tau(k+i|k)||_R^2``
    subject to the prediction, input and state bounds and the terminal constraints
    ``y(k+N|k) = r(k)``, ``Delta nu(k+N|k) = 0``. The outputs are carried as
    ``e_j = y(k+j|k) - r(k)``.

    Parameters
    ----------
    N, Nu : int
    Bnu : (6, m) array
    limits : ConstraintSet
    Q1, Q2 : (6, 6) arrays
        Output weights between which Algorithm 1 switches (positive semidefinite).
    R : (6, 6) array
        Positive definite weight on the increments.
    preview : bool
        ``controller.preview``: the stage cost compares ``y(k+j|k)`` with a reference of
        its own, ``y^d(k+j)`` (`update`'s ``stage_refs``), instead of ``r(k)``;
        ``r(k)`` is then the terminal reference ``r_N(k)`` (the governor's answer for
        ``y^d(k+N)``). With the outputs carried relative to ``r_N``,
        ``||e_j - c_j||_Q^2 = ||e_j||_Q^2 - 2 (Q c_j)^T e_j + const`` with
        ``c_j = y^d(k+j) - r_N``: the same quadratic form plus a term linear in the
        variables with a parameter vector, so the problem stays DPP.
    scheduled : bool
        Stage matrices as parameters (``controller.scheduling = "predicted"``).
    variable_b : bool
        ``B`` as a parameter (see `VelocityFormPrediction`).

    Notes
    -----
    **Recursive feasibility** (the paper's proof, Step I), preview or not. Let
    ``Delta U(k)`` be a feasible plan of (20) or (22) at ``k``. The shifted plan
    ``{Delta tau(k+1|k), ..., Delta tau(k+N_u-1|k), 0}`` keeps every input of the plan and
    then holds ``tau(k+N_u-1|k)``; since ``Delta nu(k+N_u|k) = 0``, the velocity is
    constant from ``k+N_u`` on, so every input and velocity of the shifted plan is one the
    plan at ``k`` already had, and it ends with ``Delta nu(k+N+1|k) = 0`` at the output
    ``y(k+N+1|k)``, one more step along the line. For the *nominal* model (the stage
    matrices of step ``k`` shifted by one, and ``x(k+1) = x(k+1|k)``) it therefore meets
    every constraint at ``k + 1`` with the terminal reference ``y(k+N+1|k)`` (with a
    workspace, if that point is in the box; the pitch bound is needed one step further on
    the line). Applied to the governor's plan (within the tightened bounds): (20) is
    feasible at ``k + 1``, and its answer is at least as close to its target
    (``y^d(k+N+1)`` with preview, ``y^d(k+1)`` without) as ``y(k+N+1|k)``; (22) is
    feasible with the answer of (20) by definition of (20), its bounds being the looser
    ones. On the plant, the LPV model is re-evaluated at the measured ``x(k+1)`` and the
    disturbance moves ``x(k+1)`` off ``x(k+1|k)``, so the shifted plan is only nearly
    feasible; the fallbacks (`PlanMemory`) cover what is left. The test suite checks the
    nominal statement at logged states and that the QPs of the next logged state solve.
    """

    #: no condensed numbers: a direct solver cannot take it
    dense = None

    def __init__(self, N: int, Nu: int, Bnu: Array, limits: ConstraintSet, Q1: Array,
                 Q2: Array, R: Array, preview: bool = False, scheduled: bool = False,
                 variable_b: bool = False, allocation: AllocationTerm | None = None,
                 obstacles: ObstacleRows | None = None,
                 points: CondensedPrediction | None = None):
        self.prediction = pred = VelocityFormPrediction(N, Nu, Bnu, limits, scheduled,
                                                        variable_b)
        self.N = N
        self.preview = preview
        self.allocation = allocation
        # Algorithm 1 switches Q between Q1 and Q2: Q = a1 Q1 + a2 Q2 with the selector
        # (a1, a2) = (1, 0) or (0, 1) as parameters, which keeps the problem DPP.
        self.a1 = cp.Parameter(nonneg=True, name="a1")
        self.a2 = cp.Parameter(nonneg=True, name="a2")
        # stages j = 1..Nu are variables (j = N, fixed by y(k+N|k) = r, carries no cost);
        # the stages on the line beyond Nu add tail_weight * ||Delta eta(k+Nu|k)||_Q^2
        stages = np.diag([0.0 if j == N else 1.0 for j in range(1, Nu + 1)])
        tail = pred.tail_weight()
        # The cost is divided by `cost_scale` (the largest weight) so the solver sees numbers
        # of order one; `objective` multiplies it back.
        self.cost_scale = float(max(np.abs(Q1).max(), np.abs(Q2).max(), 1e-12))
        Qs1 = 0.5 * (Q1 + Q1.T) / self.cost_scale
        Qs2 = 0.5 * (Q2 + Q2.T) / self.cost_scale
        Ds = np.diag(pred.tau_scale)
        Rbar = np.kron(np.eye(Nu), Ds @ (0.5 * (R + R.T)) @ Ds) / self.cost_scale
        e, line = pred.e_vec, pred.line_step
        tracking = sum(
            a * (cp.quad_form(e, np.kron(stages, Qs)) + tail * cp.quad_form(line, Qs))
            for a, Qs in ((self.a1, Qs1), (self.a2, Qs2))
        )
        cost = tracking + self._effort(Rbar)
        if preview:
            self._Qs = (Qs1, Qs2)
            self.lin_e = cp.Parameter(6 * Nu, name="preview_linear_e")
            self.lin_line = cp.Parameter(6, name="preview_linear_line")
            cost = cost + self.lin_e @ e + self.lin_line @ line
            self._const = 0.0
        cons = [*pred.constraints, pred.e_N == 0]  # terminal constraint y(k+N|k) = r(k)
        if allocation is not None:
            cons += self._alloc_rows
        #: the obstacles' rows and slacks (None: none), as in `ReachableReferenceProblem`
        self.qp = _obstacle_block(obstacles, pred, points, Bnu, limits.inputs.scale)
        if self.qp is not None:
            cons += self.qp.constraints
            cost = cost + self.qp.cost
        self.problem = cp.Problem(cp.Minimize(cost), cons)

    def _effort(self, Rbar: Array) -> cp.Expression:
        """``sum ||Delta u||_R^2`` (scaled), with thrusters plus the allocation term
        (`auvctl.controller.allocation_term`) on variables of its own: the null-space
        coordinates ``z_i = V^T F(k+i|k)`` (``P_N = V V^T``, ``n - 6`` per step) as the
        running sum ``z_i = z_{i-1} + V^T D u_i`` from the parameter ``V^T F(k-1)``, and
        the term ``weight ||z||^2``. The same QP as the condensed form's ``u^T H u + ...``
        with a dense ``H``, but its rows stay short (the KKT system sparse)."""
        pred = self.prediction
        effort = cp.quad_form(pred.dtau_vec, Rbar)
        if self.allocation is None:
            return effort
        Nu, r = pred.Nu, pred.m - 6
        self.alloc_z_prev = cp.Parameter(r, name="allocation_null_prev")  # V^T F(k-1)
        # D V: V on the scaled increments (a parameter: a fault changes V, `for_bounds`)
        self.alloc_DV = cp.Parameter((pred.m, r), name="allocation_basis")
        self._set_allocation(self.allocation)
        self.alloc_z_vec = cp.Variable(r * Nu, name="allocation_null")
        z = cp.reshape(self.alloc_z_vec, (Nu, r), order="C")
        self._alloc_rows = [z[0] == self.alloc_z_prev + pred.dtau[0] @ self.alloc_DV]
        if Nu > 1:
            self._alloc_rows.append(z[1:] == z[:-1] + pred.dtau[1:] @ self.alloc_DV)
        return effort + self.allocation.weight * cp.sum_squares(self.alloc_z_vec)

    def _set_allocation(self, allocation: AllocationTerm) -> None:
        """The basis ``V`` of the allocation term's null space (into its parameter)."""
        self.allocation = allocation
        self._alloc_V = allocation.basis
        set_parameter(self.alloc_DV, self.prediction.tau_scale[:, None] * self._alloc_V)

    def set_input_bounds(self, bounds: InputBounds) -> None:
        """The thrusters' bounds from the next update on, and the allocation term of the
        thrusters that can still move (`AllocationTerm.for_bounds`)."""
        self.prediction.set_input_bounds(bounds)
        if self.allocation is not None:
            self._set_allocation(self.allocation.for_bounds(bounds))

    def update(self, model: LPVModel, x: Array, x_prev: Array, tau_prev: Array, r: Array,
               use_Q2: bool, stage_refs: Array | None = None,
               schedule: StageSchedule | None = None) -> None:
        """Write one step's data, ``r(k)`` and Algorithm 1's choice of ``Q2`` over ``Q1``.

        Parameters
        ----------
        stage_refs : (N-1, 6) array, optional
            With ``preview``: ``y^d(k+j)``, ``j = 1..N-1`` (m, rad); ``r`` is then
            ``r_N(k)``. Required when the problem was built with ``preview``.
        schedule : StageSchedule, optional
            Stage matrices when built ``scheduled``.
        """
        self.prediction.update(model, x, x_prev, tau_prev, eta_ref=r, schedule=schedule)
        if self.qp is not None:
            self.qp.update(model, x, x_prev, schedule)
        if self.allocation is not None:
            set_parameter(self.alloc_z_prev, self._alloc_V.T @ np.asarray(tau_prev, float))
        a1, a2 = (0.0, 1.0) if use_Q2 else (1.0, 0.0)
        set_parameter(self.a1, a1)
        set_parameter(self.a2, a2)
        if self.preview:
            self._set_preview(np.asarray(stage_refs, dtype=float) - r[None, :], use_Q2)

    def _set_preview(self, c: Array, use_Q2: bool) -> None:
        """The linear terms of the preview cost for ``c_j = y^d(k+j) - r_N``, j = 1..N-1."""
        N, Nu = self.N, self.prediction.Nu
        Q = self._Qs[1] if use_Q2 else self._Qs[0]
        Qc = c @ Q.T  # rows Q c_j
        lin_e = np.zeros((Nu, 6))
        m = min(Nu, N - 1)  # stage N carries no cost
        lin_e[:m] = -2.0 * Qc[:m]
        # beyond Nu, e_j = -(N - j) line_step (since e_N = 0)
        j = np.arange(Nu + 1, N)
        set_parameter(self.lin_e, lin_e.ravel())
        set_parameter(self.lin_line, 2.0 * ((N - j)[:, None] * Qc[j - 1]).sum(axis=0)
                      if len(j) else np.zeros(6))
        self._const = float(np.sum(Qc * c))

    plan = ReachableReferenceProblem.plan
    predicted_dnu = ReachableReferenceProblem.predicted_dnu
    predicted_positions = ReachableReferenceProblem.predicted_positions
    obstacle_slack = ReachableReferenceProblem.obstacle_slack

    def objective(self) -> float:
        """The cost (21) of the solution (with preview, against ``y^d(k+j)``; with
        thrusters, with the allocation term)."""
        const = self._const if self.preview else 0.0
        return (float(self.problem.value) + const) * self.cost_scale

    @property
    def variables(self) -> list[cp.Variable]:
        return [self.prediction.dtau_vec]


@dataclass(frozen=True)
class SparseFormulation:
    """The controller's QPs as the stage-wise CVXPY problems of this module
    (`auvctl.controller.formulation.Formulation`)."""

    governor: ReachableReferenceProblem
    mpc: VelocityMPCProblem
    recovery: WorkspaceRecoveryProblem | None

    @classmethod
    def build(cls, spec: QPSpec) -> SparseFormulation:
        """The problems of ``spec`` (the recovery is compiled on its first solve)."""
        w, flags = spec.weights, {"scheduled": spec.scheduled, "variable_b": spec.variable_b}
        if spec.obstacles is not None:
            from auvctl.controller.condensed import CondensedPrediction

            # one prediction for the linearisation points of both problems' rows, scaled
            # as the condensed formulation's shared one
            flags["obstacles"] = spec.obstacles
            flags["points"] = CondensedPrediction(spec.N, spec.Nu, spec.Bnu,
                                                  spec.limits.inputs.scale)
        governor = ReachableReferenceProblem(spec.N, spec.Nu, spec.Bnu, spec.gov_limits, w.P,
                                             **flags)
        mpc = VelocityMPCProblem(spec.N, spec.Nu, spec.Bnu, spec.limits, w.Q1, w.Q2, w.R,
                                 preview=spec.preview, allocation=spec.allocation, **flags)
        recovery = None
        if spec.limits.boxed:
            recovery = WorkspaceRecoveryProblem(
                spec.N, spec.Nu, spec.Bnu, spec.gov_limits, w.P, variable_b=spec.variable_b,
                obstacles=flags.get("obstacles"), points=flags.get("points"))
        return cls(governor, mpc, recovery)

    def use_kernels(self, kernels: ControllerKernels) -> bool:
        """Declined (False): CVXPY builds these problems' data, no numpy arithmetic with
        compiled twins (the kernels are the condensed QPs')."""
        return False

    def set_input_bounds(self, limits: ConstraintSet, gov_limits: ConstraintSet) -> None:
        """The thrusters' bounds of ``limits`` for the MPC, of ``gov_limits`` for the
        governor and the recovery, from the next update on (parameters: a vehicle with
        thrusters only)."""
        self.mpc.set_input_bounds(limits.inputs)
        self.governor.prediction.set_input_bounds(gov_limits.inputs)
        if self.recovery is not None:
            self.recovery.prediction.set_input_bounds(gov_limits.inputs)
