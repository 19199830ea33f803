"""Building the controller a scenario asks for (the one place that does)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from auvctl.controller.allocation_term import DEFAULT_ALLOCATION_WEIGHT
from auvctl.controller.base import ConstraintSet, Controller, InputBounds
from auvctl.controller.settings import weight_matrix, workspace_bounds
from auvctl.controller.solvers import keeps_default_solver, solves_directly, solves_qps
from auvctl.controller.velocity_mpc import (
    KERNELS_AFTER,
    MPCWeights,
    VelocityFormMPC,
    VelocityMPCOptions,
)
from auvctl.jit import kernels_from
from auvctl.reference import Reference
from auvctl.scenario import Scenario
from auvctl.thrusters import Thrusters
from auvctl.vehicle import Vehicle

if TYPE_CHECKING:
    from auvctl.controller.obstacle_rows import ObstacleRows


def constraint_set(s: Scenario, vehicle: Vehicle | None = None) -> ConstraintSet:
    """The scenario's limits and workspace as a `ConstraintSet`; for a ``vehicle`` with
    thrusters, their bounds (and scale) in place of ``tau_max``."""
    lim = s.limits
    lo, hi = workspace_bounds(s.workspace)
    t = None if vehicle is None else vehicle.thrusters
    return ConstraintSet(
        tau_max=None if t is not None else np.asarray(lim.tau_max, dtype=float),
        velocity_max=np.asarray(lim.velocity_max, dtype=float),
        theta_max=float(lim.theta_max),
        box_lo=lo,
        box_hi=hi,
        thrust=None if t is None else thrust_bounds(t),
    )


def thrust_bounds(thrusters: Thrusters) -> InputBounds:
    """The thrusters' bounds as the controller's input bounds: ``f_min <= F <= f_max``,
    scaled by ``max(|f_min|, f_max)`` (N)."""
    lo, hi = np.asarray(thrusters.f_min, float), np.asarray(thrusters.f_max, float)
    return InputBounds(lo, hi, np.maximum(np.abs(lo), np.abs(hi)))


def weights(s: Scenario, vehicle: Vehicle | None = None) -> MPCWeights:
    """The scenario's weights as matrices: 6x6, but ``R`` in the size of a ``vehicle``'s
    thrusters when it has them."""
    c = s.controller
    t = None if vehicle is None else vehicle.thrusters
    return MPCWeights(weight_matrix(c.Q1), weight_matrix(c.Q2),
                      weight_matrix(c.R, 6 if t is None else t.n), weight_matrix(c.P))


def build_controller(s: Scenario, vehicle: Vehicle, reference: Reference, *,
                     take_obstacles: bool = False) -> Controller:
    """The controller a scenario asks for (``controller.type``); ``take_obstacles``: with
    the obstacles' rows even when the scenario has none (`obstacle_rows`).

    The solver settings are not probed here: `auvctl.controller.factory.check_solver` does
    that (`auvctl.run.build_run` calls it).
    """
    c = s.controller
    if c.type == "pid":
        return build_pid(s, vehicle, reference)
    if c.type == "baseline":
        from auvctl.controller.baseline import BaselineMPC
        from auvctl.controller.solve import CvxpySolve

        # the baseline has one formulation, its positional QP through CVXPY; the fast preset
        # (DAQP on the proposed controller's condensed QPs) does not apply to it, so it
        # stays on the default solver (DAQP through CVXPY took 70x Clarabel's step time)
        if keeps_default_solver(c.type, s.solver.interface):
            solve = CvxpySolve()
        else:
            solve = CvxpySolve(s.solver.name, s.solver.options)
        return BaselineMPC(vehicle, reference, s.simulation.Ts, c.N, c.Nu, weights(s),
                           constraint_set(s), solve)
    if solves_directly(c.type, s.solver.interface):
        from auvctl.controller.direct import DirectDAQP  # no CVXPY on this path

        solve = DirectDAQP(s.solver.options)
    else:
        from auvctl.controller.solve import CvxpySolve

        solve = CvxpySolve(s.solver.name, s.solver.options)
    options = VelocityMPCOptions(
        formulation=s.solver.formulation,
        governor_margin=s.solver.governor_margin,
        skip_governor=s.solver.skip_governor,
        preview=c.preview,
        scheduling=c.scheduling,
        scheduling_iterations=c.scheduling_iterations,
        kernels=solves_directly(c.type, s.solver.interface),
        kernels_after=kernels_from(s.simulation.steps, KERNELS_AFTER),
        hold_model=None if c.hold_mass.is_model else c.hold_mass.build_vehicle(vehicle),
        allocation_weight=(DEFAULT_ALLOCATION_WEIGHT if c.allocation_weight is None
                           else c.allocation_weight),
        obstacles=obstacle_rows(s, vehicle, always=take_obstacles),
    )
    return VelocityFormMPC(vehicle, reference, s.simulation.Ts, c.N, c.Nu,
                           weights(s, vehicle), constraint_set(s, vehicle), solve, options)


def obstacle_rows(s: Scenario, vehicle: Vehicle, always: bool = False) -> ObstacleRows | None:
    """The QPs' obstacle rows of a scenario's ``[[obstacles]]`` (None: none); ``always``:
    the rows even without any, for obstacles given later (a ROS node's,
    `ObstacleRows.set_obstacles`)."""
    if not s.obstacles and not always:
        return None
    from auvctl.controller.obstacle_rows import ObstacleRows
    from auvctl.obstacles import obstacles_from

    c = s.controller
    return ObstacleRows(obstacles_from(s.obstacles), float(vehicle.spec.hull_radius),
                        s.avoidance, s.simulation.Ts, c.N, c.Nu,
                        float(np.linalg.norm(s.limits.velocity_max)))


def build_pid(s: Scenario, vehicle: Vehicle, reference: Reference) -> Controller:
    """The PID of ``controller.type = "pid"`` (`auvctl.controller.pid`): gains from
    ``controller.pid.omega_n`` and the model's ``M``, the command within the vehicle's
    thruster bounds or, without thrusters, within ``limits.tau_max``."""
    from auvctl.controller.allocation import Allocation
    from auvctl.controller.pid import PIDController, pid_gains

    Ts = s.simulation.Ts
    return PIDController(vehicle, reference, Ts,
                         pid_gains(vehicle.M, s.controller.pid_omegas(Ts), Ts, vehicle.D_lin),
                         Allocation.of(vehicle.thrusters, np.asarray(s.limits.tau_max)))


def check_solver(s: Scenario, source: str) -> None:
    """Refuse, before a run starts, solver settings that would fail on every step: DAQP
    for the direct interface (`auvctl.controller.direct.check_daqp`, without CVXPY), else
    the CVXPY solver and its options (`auvctl.controller.solve.check_cvxpy_solver`).

    Nothing is checked for a controller that solves no QP (the PID).

    Raises
    ------
    InputError
        Naming the ``solver`` key at fault.
    """
    if not solves_qps(s.controller.type):
        return
    if solves_directly(s.controller.type, s.solver.interface):
        from auvctl.controller.direct import check_daqp

        check_daqp(s, source)
    elif not keeps_default_solver(s.controller.type, s.solver.interface):
        from auvctl.controller.solve import check_cvxpy_solver

        check_cvxpy_solver(s, source)
