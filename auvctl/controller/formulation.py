"""What the proposed controller asks of its QPs and of the solver that solves them.

`auvctl.controller.velocity_mpc.VelocityFormMPC` solves the same two QPs, the governor
(20) and the MPC (22), in one of three ways: the stage-wise CVXPY problems
(`auvctl.controller.velocity_form`), the same problems condensed
(`auvctl.controller.condensed`) and solved through CVXPY, or the condensed ones handed to
DAQP directly (`auvctl.controller.direct`, with the compiled kernels of
`auvctl.controller.fast_kernel`). It sees them only through the interfaces here:

- a `GovernorQP` and an `MPCQP` (each a `QP`: write the step's data with ``update``, then
  read the answer the solver left: ``plan``, ``objective``...), grouped with the
  workspace recovery in a `Formulation`;
- a `QPSolver`: ``solve(problem, variables)`` gives a `SolveRecord`, where ``problem,
  variables`` are `solve_args` of a QP.

Nothing here imports CVXPY.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple, Protocol

from auvctl.kinematics import Array

if TYPE_CHECKING:
    from auvctl.controller.allocation_term import AllocationTerm
    from auvctl.controller.base import ConstraintSet, SolveRecord
    from auvctl.controller.condensed import DenseQP
    from auvctl.controller.fast_kernel import ControllerKernels
    from auvctl.controller.lpv import LPVModel, StageSchedule
    from auvctl.controller.obstacle_rows import ObstacleRows
    from auvctl.controller.velocity_mpc import MPCWeights


@dataclass(frozen=True)
class QPSpec:
    """What the controller's QPs are built from, in any formulation."""

    #: prediction and control horizons
    N: int
    Nu: int
    #: ``Ts M^-1 G``, the block of ``B = [0; Bnu]`` (6, m): ``G = I`` for ``tau``, the
    #: allocation ``T`` for thruster forces (docs/qps.md#inputs)
    Bnu: Array
    #: the MPC's bounds, and the governor's (tightened); their `ConstraintSet.inputs` are
    #: the bounds and scale of the input
    limits: ConstraintSet
    gov_limits: ConstraintSet
    weights: MPCWeights
    #: (22)'s stage cost against the preview's references (``controller.preview``)
    preview: bool = False
    #: stage matrices per row (``controller.scheduling = "predicted"``)
    scheduled: bool = False
    #: ``B`` changes between steps (a hold model): the sparse problems carry it as a
    #: parameter (the condensed ones take each step's anyway)
    variable_b: bool = False
    #: the MPC's allocation term of a vehicle with thrusters (None: none)
    allocation: AllocationTerm | None = None
    #: the obstacles' rows of both QPs, in every formulation (None: none)
    obstacles: ObstacleRows | None = None


class StepData(NamedTuple):
    """The measurements every QP of one control step is built from."""

    #: eq. (16) at ``x(k)`` (with the step's input matrix)
    model: LPVModel
    #: ``x(k)``, (12,)
    x: Array
    #: ``x(k-1)``, (12,)
    x_prev: Array
    #: ``u(k-1)``: ``tau(k-1)``, (6,), N and N m, or the thruster forces ``F(k-1)``, (n,), N
    tau_prev: Array


class QP(Protocol):
    """One QP of the controller, in any formulation: its data are written by ``update``
    (see `GovernorQP`, `MPCQP`), a `QPSolver` solves it, and these read the answer."""

    @property
    def problem(self) -> Any:
        """The QP as a DPP CVXPY problem (a condensed QP builds it on first use)."""
        ...

    @property
    def variables(self) -> list:
        """The CVXPY variables whose values must be finite for a usable answer."""
        ...

    @property
    def dense(self) -> DenseQP | None:
        """The condensed QP's numbers, for a solver that takes them directly
        (`QPSolver.takes_dense_qp`); None for the stage-wise CVXPY problems."""
        ...

    def plan(self) -> Array:
        """The answer's ``Delta U``, (Nu, m): N and N m, or N (thruster forces)."""
        ...

    def predicted_dnu(self) -> Array:
        """The answer's ``Delta nu(k+j|k)``, ``j = 1..N``, (N, 6)."""
        ...

    def objective(self) -> float:
        """The answer's cost."""
        ...


class GovernorQP(QP, Protocol):
    """The reachable-reference problem (20)."""

    def update(self, model: LPVModel, x: Array, x_prev: Array, tau_prev: Array,
               y_d: Array, schedule: StageSchedule | None = None) -> None:
        """Write one step's data: `StepData`, the target ``y_d`` (m, rad) and the stage
        matrices (``"predicted"`` scheduling; None: eq. (16) frozen)."""
        ...

    def reference(self) -> Array:
        """The answer's ``r(k)``, (6,), m and rad."""
        ...


class RecoveryQP(QP, Protocol):
    """The governor when the workspace box is out of reach within the horizon (then (20)
    is infeasible): the box a soft constraint, the model always frozen."""

    def update(self, model: LPVModel, x: Array, x_prev: Array, tau_prev: Array,
               y_d: Array) -> None:
        """Write one step's data: `StepData` and the target ``y_d`` (m, rad)."""
        ...

    def reference(self) -> Array:
        """The answer's ``r(k)``, (6,), m and rad."""
        ...


class MPCQP(QP, Protocol):
    """The velocity-form MPC (22) with ``r(k)`` fixed."""

    def update(self, model: LPVModel, x: Array, x_prev: Array, tau_prev: Array, r: Array,
               use_Q2: bool, stage_refs: Array | None = None,
               schedule: StageSchedule | None = None) -> None:
        """Write one step's data: `StepData`, ``r(k)``, Algorithm 1's choice of ``Q2``,
        the preview's stage references and the stage matrices (None: none)."""
        ...


class Formulation(Protocol):
    """The controller's QPs in one formulation."""

    governor: GovernorQP
    mpc: MPCQP
    #: None without a workspace box
    recovery: RecoveryQP | None

    def use_kernels(self, kernels: ControllerKernels) -> bool:
        """Compute the governor's and the MPC's data with the compiled kernels; False
        when these QPs have no numpy arithmetic with compiled twins (then nothing
        changes and the controller stays on numpy)."""
        ...

    def set_input_bounds(self, limits: ConstraintSet, gov_limits: ConstraintSet) -> None:
        """The input bounds of ``limits`` for the MPC and of ``gov_limits`` for the
        governor and the recovery, from their next update on (a known thruster fault)."""
        ...


class QPSolver(Protocol):
    """How the controller's QPs are solved (`auvctl.controller.solve.CvxpySolve`,
    `auvctl.controller.direct.DirectDAQP`)."""

    #: the solver's name (upper case): it picks the settings of a re-solve
    solver: str
    #: True: it takes a QP's `QP.dense` itself, else its CVXPY problem and variables
    takes_dense_qp: bool

    def __call__(self, problem: Any, variables: Any,
                 options: dict[str, Any] | None = None) -> SolveRecord:
        """Solve; never raises for a failing solve (the record says so). ``options``:
        solver settings for this call only."""
        ...

    def use_kernels(self, kernels: ControllerKernels) -> None:
        """Switch the solver's own arithmetic to the compiled kernels, where it has any."""
        ...


def solve_args(solve: QPSolver, qp: QP) -> tuple[Any, Any]:
    """What ``solve`` takes for ``qp``: a direct solver the condensed QP's numbers (its
    CVXPY problem is then never built), any other the CVXPY problem and variables."""
    if solve.takes_dense_qp:
        return qp.dense, None
    return qp.problem, qp.variables
