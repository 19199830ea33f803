"""Closed-loop simulation: fixed-step RK4 on the plant, zero-order hold on the input
(docs/conventions.md#plant).

Per control interval ``[t_k, t_{k+1})`` the simulator takes ``substeps`` RK4 steps with
``tau(k)`` held, the wave force held over each sub-step and the wave state advanced after it.
A vehicle with thrusters is driven by the thruster command ``F(k)`` instead: clipped to the
plant's own bounds (the vehicle's, or a fault's), through each thruster's first-order lag,
``tau = T F_a`` (`auvctl.plant_kernel.thruster_lag`). Results go into preallocated arrays
with named fields (`SimulationResult`).
"""

from __future__ import annotations

import math
import time as _time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from auvctl import plant_kernel
from auvctl.controller.base import Controller, ControlStep
from auvctl.environment import WaveModel, current_body
from auvctl.estimator.base import Estimator
from auvctl.faults import EVENT_KIND, FaultSchedule, KnownFaults, ThrusterFault
from auvctl.kinematics import Array
from auvctl.obstacles import ObstacleStep
from auvctl.sensors import MeasurementModel
from auvctl.thrusters import Thrusters
from auvctl.vehicle import Vehicle

#: |theta| at which a run stops: J(eta) is singular at pi/2
PITCH_STOP = math.pi / 2 - 1e-6
#: intervals on the numpy plant before the compiled one takes over (`Plant.compile_after`)
COMPILE_AFTER = 250


@dataclass
class Plant:
    """The simulated vehicle in its environment, eq. (12).

    Attributes
    ----------
    vehicle : Vehicle
    waves : WaveModel
        Advanced at the sub-step ``Ts / substeps``.
    current_ned : (3,) array or None
        Earth-frame current, m/s (None: no current).
    restoring, damping : bool
        Switch ``g(eta)`` and ``D(nu)`` (tests of invariants).
    compiled : bool
        Integrate with the numba kernel (`auvctl.plant_kernel`, the same numbers bit for
        bit) when numba is installed and ``AUVCTL_PLANT`` is not ``numpy``; False: the
        numpy reference path: the same `auvctl.dynamics.rk4_interval` run in CPython, and
        `WaveModel` step by step.
    compile_after : int
        Intervals integrated on the numpy path before the kernel takes over (the same
        numbers, so the switch changes nothing): a short run never pays for importing
        numba and loading or compiling the kernel (~0.5 s per process, a few seconds the
        first time), which only a run of some hundred intervals wins back.
        `auvctl.run.build_plant` sets it to 0 for a run that reaches it anyway
        (`auvctl.jit.kernels_from`).
    thrust_actual : (n,) array or None
        For a vehicle with thrusters: the thrusters' actual forces, N, the plant's state
        besides ``x`` (0 at the start; `advance` moves them through the lags).
    thrust_lo, thrust_hi : (n,) arrays or None
        The plant's thruster bounds, N: the vehicle's, narrowed by faults
        (`set_thruster_bounds`).
    """

    vehicle: Vehicle
    waves: WaveModel
    current_ned: Array | None = None
    restoring: bool = True
    damping: bool = True
    compiled: bool = True
    compile_after: int = COMPILE_AFTER
    #: wall time spent in `advance` (s) and its number of calls (the bench's shares)
    advance_seconds: float = field(default=0.0, init=False, compare=False)
    advance_calls: int = field(default=0, init=False, compare=False)
    thrust_actual: Array | None = field(default=None, init=False, compare=False)
    thrust_lo: Array | None = field(default=None, init=False, compare=False)
    thrust_hi: Array | None = field(default=None, init=False, compare=False)

    def __post_init__(self) -> None:
        thr = self.vehicle.thrusters
        if thr is not None:
            self.thrust_actual = np.zeros(thr.n)
            self.thrust_lo, self.thrust_hi = thr.f_min.copy(), thr.f_max.copy()

    def advance(self, x: Array, u: Array, Ts: float, substeps: int) -> Array:
        """Integrate over one control interval with the input ``u`` held; returns
        ``x(k+1)``.

        Parameters
        ----------
        x : (12,) array
            ``x(k)``.
        u : (6,) or (n,) array
            ``tau(k)``, N and N m; for a vehicle with thrusters the command ``F(k)``, N
            (clipped to `thrust_lo`, `thrust_hi`, then lagged).
        Ts : float
            Control step, s.
        substeps : int
            RK4 steps over it.
        """
        t0 = _time.perf_counter()
        try:
            return self._advance(x, u, Ts, substeps)
        finally:
            self.advance_seconds += _time.perf_counter() - t0
            self.advance_calls += 1

    def set_thruster_bounds(self, i: int, lo: float, hi: float) -> None:
        """Thruster ``i`` (from 0) gives forces in ``[lo, hi]`` N from now on (a fault);
        its actual force is clipped to them at once."""
        self.thrust_lo[i], self.thrust_hi[i] = lo, hi
        self.thrust_actual[i] = min(max(self.thrust_actual[i], lo), hi)

    def _advance(self, x: Array, u: Array, Ts: float, substeps: int) -> Array:
        use = self.compiled and self.advance_calls >= self.compile_after
        kernel = plant_kernel.interval_kernel() if use else None
        if kernel is not None:
            tw = self.waves.forces(substeps)  # the same stream, batched
        else:  # step by step, as a `WaveModel` subclass may define only these
            tw = np.empty((substeps, 6))
            for s in range(substeps):
                tw[s] = self.waves.force()
                self.waves.advance()
        h = float(Ts / substeps)
        tau = np.asarray(u, dtype=float)
        thr = self.vehicle.thrusters
        if thr is not None:
            # the thrusters' sub-step means join the waves' held force (module docstring
            # of auvctl.plant_kernel): both paths integrate the same numbers
            command = np.minimum(np.maximum(tau, self.thrust_lo), self.thrust_hi)
            means, end = plant_kernel.thruster_lag(self.thrust_actual, command,
                                                   thr.time_constant, h, substeps)
            tw = tw + means @ thr.T.T
            tau = np.zeros(6)
        vc = self.current_ned
        x_next = plant_kernel.advance(
            kernel, self.vehicle.data, np.asarray(x, dtype=float), tau, h, tw,
            None if vc is None else np.asarray(vc, dtype=float),
            bool(self.restoring), bool(self.damping))
        if thr is not None:
            self.thrust_actual = end
        return x_next


@dataclass(frozen=True)
class Event:
    """Something that happened at one time of a run (a thruster fault, the vehicle stuck at
    an obstacle or free again), ``/events`` of the log.

    Attributes
    ----------
    time : float
        ``t_k`` of the step it took effect at, s.
    kind : str
        What it is (`auvctl.faults.EVENT_KIND`, `STUCK_KIND`, `UNSTUCK_KIND`).
    text : str
        One line saying what happened.
    """

    time: float
    kind: str
    text: str


SOLVER_FIELDS = ("status", "fallback", "time", "iterations", "objective")
#: the optional series of a vehicle with thrusters, (n, m) arrays
THRUST_FIELDS = ("thrust", "thrust_clipped", "thrust_actual")
#: per-QP text field besides `SOLVER_FIELDS` (object arrays of str; ``""``: nothing to say)
SOLVER_MESSAGE = "message"
#: the optional series of what the controller was given instead of the true state
OBSERVER_FIELDS = ("measured_eta", "measured_nu", "estimated_eta", "estimated_nu")
#: the optional series of a run with obstacles (`auvctl.obstacles.ObstacleStep` per step)
OBSTACLE_FIELDS = ("obstacle_slots", "obstacle_active_rows", "obstacle_slack",
                   "obstacle_aim", "obstacle_stuck")
#: the event kinds of `ObstacleStep.stuck` turning on and off (``/events/kind``)
STUCK_KIND = "stuck"
UNSTUCK_KIND = "unstuck"
#: the stretch before a stuck event over which its text gives the error's growth, s
STUCK_GROWTH_WINDOW = 5.0


@dataclass
class SimulationResult:
    """A run's time series; row ``k`` refers to ``t_k = k Ts`` (docs/conventions.md#time).

    Attributes
    ----------
    time : (n,) array
        s
    eta, nu : (n, 6) arrays
        The plant's TRUE state ``x(k)``.
    tau : (n, 6) array
        Input applied on ``[t_k, t_{k+1})``, N and N m.
    desired, reachable : (n, 6) arrays
        ``y^d(k)`` and ``r(k)``.
    tau_wave : (n, 6) array
        Wave force at ``t_k``.
    current_body : (n, 6) array
        ``nu_c`` at ``t_k``, m/s.
    step_time : (n,) array
        Controller wall time per step, s.
    solver : dict
        ``solver[qp][field]`` (n,) arrays for ``field`` in `SOLVER_FIELDS`, and
        ``solver[qp]["message"]`` (n,) object array of str (`SolveRecord.message`).
    dnu : (n, N, 6) array
        Predicted ``Delta nu(k+j|k)``.
    degraded : (n,) bool array
    tau_clipped : (n, 6) array or None
        What the clip to ``|tau| <= tau_max`` added to each input (N, N m; at most a
        solver tolerance): ``tau - tau_clipped`` is the input the plan asked for. None
        (logs of schema 1): not recorded.
    complete : bool
        False when the run stopped early.
    stop_reason : str
        ``""`` for a complete run.
    measured_eta, measured_nu : (n, 6) arrays or None
        Measurement ``z(k)`` the estimator or controller got (None: sensors off, it got
        the true state).
    estimated_eta, estimated_nu : (n, 6) arrays or None
        Estimate ``x_hat(k)`` the controller got (None: no estimator).
    estimator_time : (n,) array or None
        Wall time of the estimator's update per step, s (None: no estimator; not logged,
        like the machine it was measured on).
    thrust : (n, m) array or None
        For a vehicle with ``m`` thrusters: the command ``F(k)`` held on
        ``[t_k, t_{k+1})``, N; then ``tau = T F`` (the command: the plant's forces may
        lag, `thrust_actual`) and ``tau_clipped = T thrust_clipped``. None: driven by
        ``tau``.
    thrust_clipped : (n, m) array or None
        What the controller's clip to its thruster bounds added to ``F(k)``, N:
        ``thrust - thrust_clipped`` is the command as planned.
    thrust_actual : (n, m) array or None
        The plant's actual thruster forces at ``t_k`` (after the lags, and a fault of that
        step), N.
    obstacle_slots : (n, K) int array or None
        For a run with obstacles (None without): the obstacle of each of the ``K`` slots
        of the rows' block per step (its index in ``[[obstacles]]``; -1: unused slot).
    obstacle_active_rows : (n, K) int array or None
        Per step and slot, the rows holding with equality in the applied plan.
    obstacle_slack : (n, K) array or None
        Per step and slot, the MPC's slack, m.
    obstacle_aim : (n, 3) array or None
        The position the governor aimed at, m (NED).
    obstacle_stuck : (n,) bool array or None
        The controller's stuck flag per step (`auvctl.obstacles.ObstacleStep.stuck`).
    events : list of Event
        What happened during the run besides the series (thruster faults, the vehicle
        stuck at an obstacle and free again), in order.
    """

    time: Array
    eta: Array
    nu: Array
    tau: Array
    desired: Array
    reachable: Array
    tau_wave: Array
    current_body: Array
    step_time: Array
    solver: dict[str, dict[str, Array]]
    dnu: Array
    degraded: Array
    tau_clipped: Array | None = None
    complete: bool = True
    stop_reason: str = ""
    metadata: dict = field(default_factory=dict)
    measured_eta: Array | None = None
    measured_nu: Array | None = None
    estimated_eta: Array | None = None
    estimated_nu: Array | None = None
    estimator_time: Array | None = None
    thrust: Array | None = None
    thrust_clipped: Array | None = None
    thrust_actual: Array | None = None
    obstacle_slots: Array | None = None
    obstacle_active_rows: Array | None = None
    obstacle_slack: Array | None = None
    obstacle_aim: Array | None = None
    obstacle_stuck: Array | None = None
    events: list[Event] = field(default_factory=list)

    @property
    def n(self) -> int:
        """Number of rows."""
        return len(self.time)

    @property
    def x(self) -> Array:
        """State ``[eta, nu]``, shape (n, 12)."""
        return np.hstack((self.eta, self.nu))

    def _given(self) -> tuple[Array, Array]:
        """The ``(eta, nu)`` series the controller was given: the estimate, else the
        measurement, else the true state."""
        if self.estimated_eta is not None:
            return self.estimated_eta, self.estimated_nu
        if self.measured_eta is not None:
            return self.measured_eta, self.measured_nu
        return self.eta, self.nu

    @property
    def x_given(self) -> Array:
        """What the controller was given as ``x(k)``, shape (n, 12): the estimate, else
        the measurement, else the true state (a replay feeds the controller this)."""
        return np.hstack(self._given())

    def x_given_at(self, k: int) -> Array:
        """Row ``k`` of `x_given` (12,), without stacking the others (the live view asks
        for one row while the run goes)."""
        eta, nu = self._given()
        return np.concatenate((eta[k], nu[k]))

    def fallback_count(self) -> dict[str, int]:
        """Steps on which each QP's answer was replaced by a fallback."""
        return {qp: int(np.count_nonzero(d["fallback"])) for qp, d in self.solver.items()}

    def fallback_steps(self) -> int:
        """"Fallback steps": steps on which ANY QP's answer was replaced by a fallback,
        each step counted once (the summary, the CLI and the tests use this count)."""
        used = np.zeros(self.n, dtype=bool)
        for d in self.solver.values():
            used |= np.asarray(d["fallback"]) != 0
        return int(used.sum())

    @property
    def tau_unclipped(self) -> Array:
        """``tau(k-1) + Delta tau(k|k)`` as the plan asked for it, before the clip of a
        solver-tolerance overshoot (``tau`` itself when the clip was not recorded)."""
        return self.tau if self.tau_clipped is None else self.tau - self.tau_clipped

    @classmethod
    def allocate(cls, n: int, horizon: int, qp_names: tuple[str, ...], *,
                 measured: bool = False, estimated: bool = False,
                 thrusters: int = 0) -> SimulationResult:
        """Arrays of ``n`` rows (NaN, or zero where a step adds nothing); the thruster
        series when ``thrusters`` > 0 (their number)."""
        nan6 = lambda: np.full((n, 6), np.nan)  # noqa: E731
        m = thrusters
        solver = {
            qp: {
                "status": np.full(n, 4, dtype=np.int8),
                "fallback": np.zeros(n, dtype=np.int8),
                "time": np.zeros(n),
                "iterations": np.full(n, -1, dtype=np.int32),
                "objective": np.full(n, np.nan),
                SOLVER_MESSAGE: np.full(n, "", dtype=object),
            }
            for qp in qp_names
        }
        return cls(
            time=np.full(n, np.nan),
            eta=nan6(),
            nu=nan6(),
            tau=nan6(),
            desired=nan6(),
            reachable=nan6(),
            tau_wave=nan6(),
            current_body=nan6(),
            step_time=np.zeros(n),
            solver=solver,
            dnu=np.full((n, horizon, 6), np.nan, dtype=np.float32),
            degraded=np.zeros(n, dtype=bool),
            tau_clipped=np.zeros((n, 6)),
            measured_eta=nan6() if measured else None,
            measured_nu=nan6() if measured else None,
            estimated_eta=nan6() if estimated else None,
            estimated_nu=nan6() if estimated else None,
            estimator_time=np.zeros(n) if estimated else None,
            thrust=np.full((n, m), np.nan) if m else None,
            thrust_clipped=np.zeros((n, m)) if m else None,
            thrust_actual=np.full((n, m), np.nan) if m else None,
        )

    def allocate_obstacles(self, slots: int) -> None:
        """The obstacle series (`OBSTACLE_FIELDS`) for ``slots`` slots per step, on the
        first step that reports obstacles (a row no step filled: slots -1, no active row,
        slack 0, aim NaN, not stuck)."""
        n = self.n
        self.obstacle_slots = np.full((n, slots), -1, dtype=np.int32)
        self.obstacle_active_rows = np.zeros((n, slots), dtype=np.int32)
        self.obstacle_slack = np.zeros((n, slots))
        self.obstacle_aim = np.full((n, 3), np.nan)
        self.obstacle_stuck = np.zeros(n, dtype=bool)

    def truncate(self, n: int) -> None:
        """Keep the first ``n`` rows (after an early stop)."""
        for name in ("time", "eta", "nu", "tau", "desired", "reachable", "tau_wave",
                     "current_body", "step_time", "dnu", "degraded"):
            setattr(self, name, getattr(self, name)[:n])
        for name in ("tau_clipped", "estimator_time", *OBSERVER_FIELDS, *THRUST_FIELDS,
                     *OBSTACLE_FIELDS):
            if getattr(self, name) is not None:
                setattr(self, name, getattr(self, name)[:n])
        for d in self.solver.values():
            for key in d:
                d[key] = d[key][:n]
        last = self.time[n - 1] if n else -math.inf
        self.events = [e for e in self.events if e.time <= last]


StepCallback = Callable[[int, int, float, ControlStep, float], None]
#: ``on_row(result, k)``: row ``k`` of ``result`` is complete (read it, do not change it)
RowCallback = Callable[["SimulationResult", int], None]


def _record(res: SimulationResult, k: int, out: ControlStep,
            thrusters: Thrusters | None) -> tuple[Array, Array]:
    """Record step ``k``'s output; returns ``(u, tau)``: what drives the plant (``tau(k)``,
    or ``F(k)`` for a vehicle with thrusters) and the generalised force commanded."""
    if thrusters is None:
        res.tau[k] = out.tau
        if out.tau_clipped is not None and res.tau_clipped is not None:
            res.tau_clipped[k] = out.tau_clipped
        u = tau = np.asarray(out.tau, dtype=float)
    else:
        u, tau = _record_thrust(res, k, out, thrusters)
    res.desired[k] = out.desired
    res.reachable[k] = out.reachable
    res.degraded[k] = out.degraded
    if out.dnu is not None:
        res.dnu[k] = out.dnu
    for qp, rec in out.solves.items():
        d = res.solver[qp]
        d["status"][k] = int(rec.status)
        d["fallback"][k] = int(rec.fallback)
        d["time"][k] = rec.time
        d["iterations"][k] = rec.iterations
        d["objective"][k] = rec.objective
        d[SOLVER_MESSAGE][k] = rec.message
    if out.obstacles is not None:
        _record_obstacles(res, k, out.obstacles)
    return u, tau


def _record_obstacles(res: SimulationResult, k: int, step: ObstacleStep) -> None:
    """Row ``k`` of the obstacle series (allocated on the first such step), and a stuck or
    unstuck `Event` when ``step.stuck`` differs from row ``k - 1``'s (after the row's
    state and references are recorded: the event's text reads them)."""
    if res.obstacle_slots is None:
        res.allocate_obstacles(len(step.slots))
    res.obstacle_slots[k] = step.slots
    res.obstacle_active_rows[k] = step.active_rows
    res.obstacle_slack[k] = step.slack
    res.obstacle_aim[k] = step.aim
    stuck = bool(step.stuck)
    res.obstacle_stuck[k] = stuck
    if stuck != (k > 0 and bool(res.obstacle_stuck[k - 1])):
        res.events.append(Event(float(res.time[k]), STUCK_KIND if stuck else UNSTUCK_KIND,
                                step.reason or stuck_text(res, k, step)))


def stuck_text(res: SimulationResult, k: int, step: ObstacleStep) -> str:
    """One line on row ``k`` for a stuck or unstuck event whose step gave no reason: the
    speed, the obstacles whose rows are active (or slack), and the position error with its
    growth over the last `STUCK_GROWTH_WINDOW` seconds."""
    speed = float(np.linalg.norm(res.nu[k, :3]))
    pressing = step.pressing
    which = (", ".join(f"obstacles[{o}]" for o in pressing) + " active" if pressing
             else "no obstacle's rows active")
    error = np.linalg.norm(res.eta[: k + 1, :3] - res.desired[: k + 1, :3], axis=1)
    t = res.time[: k + 1]
    j = int(np.searchsorted(t, t[k] - STUCK_GROWTH_WINDOW - 1e-9))
    return (f"speed {speed:.3g} m/s, {which}, position error {error[k]:.3g} m "
            f"({error[k] - error[j]:+.3g} m in {t[k] - t[j]:.3g} s)")


def _record_thrust(res: SimulationResult, k: int, out: ControlStep,
                   thrusters: Thrusters) -> tuple[Array, Array]:
    """`_record`'s part for a vehicle with thrusters: ``F(k)``, and ``tau(k) = T F(k)``
    recorded in place of the controller's ``tau`` (the command's, by construction)."""
    if out.thrust is None or np.shape(out.thrust) != (thrusters.n,):
        raise TypeError(f"the vehicle has {thrusters.n} thrusters: the controller must "
                        f"give their forces (ControlStep.thrust, shape ({thrusters.n},)), "
                        f"not {None if out.thrust is None else np.shape(out.thrust)}")
    F = np.asarray(out.thrust, dtype=float)
    tau = thrusters.T @ F
    res.thrust[k] = F
    res.tau[k] = tau
    if out.thrust_clipped is not None:
        res.thrust_clipped[k] = out.thrust_clipped
        res.tau_clipped[k] = thrusters.T @ np.asarray(out.thrust_clipped, dtype=float)
    return F, tau


class _Faults:
    """A run's thruster faults as they strike (`auvctl.faults`): the plant's bounds, the
    controller's for a known fault, an `Event` each."""

    def __init__(self, faults: Sequence[ThrusterFault], Ts: float, plant: Plant,
                 controller: Controller):
        self.schedule = FaultSchedule(faults, Ts)
        self.plant, self.controller = plant, controller
        thr = plant.vehicle.thrusters
        if self.schedule and thr is None:
            raise ValueError("thruster faults need a vehicle with thrusters")
        if self.schedule.known and getattr(controller, "set_input_bounds", None) is None:
            raise TypeError(f"{type(controller).__name__} cannot be told of a fault (it "
                            "has no set_input_bounds)")
        # what the controller knows: the vehicle's bounds, narrowed by known faults
        self.known = KnownFaults(faults, Ts, thr)

    def strike(self, res: SimulationResult, k: int, t: float) -> None:
        """Apply the faults of step ``k`` (at ``t``, s) before its control step."""
        for f in self.schedule.at(k):
            self.plant.set_thruster_bounds(f.index, f.lo, f.hi)
            res.events.append(Event(t, EVENT_KIND, f.describe()))
        self.known.tell(self.controller, k)


def _observe(res: SimulationResult, k: int, x: Array, tau_prev: Array,
             sensor: MeasurementModel | None, estimator: Estimator | None) -> Array:
    """What the controller gets at step ``k``: ``x_hat(k)``, recording ``z(k)`` and
    ``x_hat(k)`` when they differ from the true state."""
    z = x
    if sensor is not None:
        z = sensor.measure(x)
        res.measured_eta[k], res.measured_nu[k] = z[:6], z[6:]
    if estimator is None:
        return z
    t0 = _time.perf_counter()
    x_hat = np.asarray(estimator.update(k, z, tau_prev), dtype=float)
    res.estimator_time[k] = _time.perf_counter() - t0
    res.estimated_eta[k], res.estimated_nu[k] = x_hat[:6], x_hat[6:]
    return x_hat


def _failed(res: SimulationResult, k: int, what: str, t: float,
            exc: Exception) -> SimulationResult:
    """End the run at row ``k`` (not kept) after the ``what`` failed at ``t`` (s)."""
    res.complete = False
    res.stop_reason = f"{what} failed at t = {t:.3f} s ({type(exc).__name__}: {exc})"
    res.truncate(k)
    return res


def _diverged(x: Array, t: float) -> str:
    """Why the plant's state ``x`` at ``t`` (s) ends the run, or ``""``."""
    if not np.all(np.isfinite(x)):
        return f"non-finite state at t = {t:.3f} s"
    if abs(x[4]) >= PITCH_STOP:
        return f"|theta| reached pi/2 at t = {t:.3f} s"
    return ""


def _record_state(res: SimulationResult, k: int, t: float, x: Array, plant: Plant,
                  faults: _Faults) -> None:
    """Row ``k``'s time, true state and disturbances, after the faults of step ``k``
    struck (so ``thrust_actual`` is the force the interval starts from)."""
    vc = plant.current_ned
    res.time[k] = t
    res.eta[k], res.nu[k] = x[:6], x[6:]
    res.tau_wave[k] = plant.waves.force()
    res.current_body[k] = current_body(x[:6], vc) if vc is not None else 0.0
    if faults.schedule:
        faults.strike(res, k, t)
    if res.thrust_actual is not None:
        res.thrust_actual[k] = plant.thrust_actual


def _notify(on_step: StepCallback | None, on_row: RowCallback | None,
            res: SimulationResult, k: int, t: float, out: ControlStep, dt: float) -> None:
    """Row ``k`` is recorded: the progress callback, then the row's reader."""
    if on_step is not None:
        on_step(k, len(res.time), t, out, dt)
    if on_row is not None:
        on_row(res, k)


def simulate(
    plant: Plant,
    controller: Controller,
    x0: Array,
    Ts: float,
    steps: int,
    substeps: int = 10,
    on_step: StepCallback | None = None,
    *,
    sensor: MeasurementModel | None = None,
    estimator: Estimator | None = None,
    faults: Sequence[ThrusterFault] = (),
    on_row: RowCallback | None = None,
) -> SimulationResult:
    """Close the loop for ``steps`` control intervals.

    Per step ``k`` the plant's TRUE state ``x(k)`` is recorded; the sensor gives
    ``z(k)`` (``x(k)`` itself without one); the estimator, if any, gives
    ``x_hat(k) = estimator.update(k, z(k), tau(k-1))`` (else ``x_hat(k) = z(k)``); the
    controller gets ``x_hat(k)`` and ``x_hat(k-1)``, with ``x_hat(-1) = x_hat(0)``.

    For a vehicle with thrusters (``plant.vehicle.thrusters``) the controller's previous
    input is the previous command ``F(k-1)`` (``F(-1) = 0``), its `ControlStep.thrust`
    drives the plant, ``tau(k) = T F(k)`` is recorded (and given to the estimator), and
    the faults strike at their steps (`auvctl.faults`), before that step's control.

    The result has ``steps + 1`` rows, ``t_k = k Ts`` for ``k = 0..steps``; the input of
    the last row is computed but not applied. The run stops early, cleanly, when the state
    becomes non-finite or ``|theta|`` reaches pi/2, when the controller fails numerically
    (raises ValueError or ArithmeticError) on a state, or on KeyboardInterrupt; then
    ``complete`` is False and ``stop_reason`` says why.

    Parameters
    ----------
    plant : Plant
    controller : Controller
    x0 : (12,) array
        Initial state ``[eta; nu]``.
    Ts : float
        Control step, s.
    steps : int
        Number of control intervals.
    substeps : int
        RK4 steps per interval.
    on_step : callable, optional
        ``on_step(k, n_rows, t_k, control_step, controller_seconds)`` after each step.
    sensor : MeasurementModel, optional
        Measures the true state (default: the controller sees the true state).
    estimator : Estimator, optional
        Estimates the state from the measurements and the applied input.
    faults : sequence of ThrusterFault, optional
        Thruster faults (a vehicle with thrusters only; a known one needs a controller
        with ``set_input_bounds``).
    on_row : callable, optional
        ``on_row(result, k)`` once row ``k`` is recorded, after ``on_step`` (the live
        view reads the row from there; it sees the rows being filled, not a copy).

    Returns
    -------
    SimulationResult

    Raises
    ------
    TypeError
        A known fault and a controller without ``set_input_bounds``; a controller that
        gives no thruster forces for a vehicle with thrusters.
    """
    n = steps + 1
    thrusters = plant.vehicle.thrusters
    res = SimulationResult.allocate(n, controller.horizon, tuple(controller.qp_names),
                                    measured=sensor is not None,
                                    estimated=estimator is not None,
                                    thrusters=0 if thrusters is None else thrusters.n)
    struck = _Faults(faults, Ts, plant, controller)
    x = np.asarray(x0, dtype=float).copy()
    x_hat_prev: Array | None = None  # x_hat(-1) = x_hat(0), docs/conventions.md#time
    tau_prev = np.zeros(6)  # tau(-1), the estimator's
    u_prev = tau_prev if thrusters is None else np.zeros(thrusters.n)  # the controller's
    k = 0
    try:
        for k in range(n):
            t = k * Ts
            _record_state(res, k, t, x, plant, struck)
            try:
                x_hat = _observe(res, k, x, tau_prev, sensor, estimator)
            except (ValueError, ArithmeticError) as exc:  # as for the controller below
                return _failed(res, k, "estimator", t, exc)
            if x_hat_prev is None:
                x_hat_prev = x_hat.copy()
            t0 = _time.perf_counter()
            try:
                out = controller.step(k, t, x_hat, x_hat_prev, u_prev)
            except (ValueError, ArithmeticError) as exc:
                # a numerical failure on this state (e.g. a factorisation of the model of a
                # diverging plant, LinAlgError is a ValueError) ends the run as a diverged
                # plant does: cleanly, keeping the rows so far; a programming error
                # (TypeError, AttributeError...) still raises; row k has a state but no input
                return _failed(res, k, "controller", t, exc)
            dt = _time.perf_counter() - t0
            res.step_time[k] = dt
            u, tau = _record(res, k, out, thrusters)
            _notify(on_step, on_row, res, k, t, out, dt)
            if k == n - 1:
                break
            x_next = plant.advance(x, u, Ts, substeps)
            stop = _diverged(x_next, t + Ts)
            if stop:
                res.complete, res.stop_reason = False, stop
                break
            x_hat_prev, x, u_prev, tau_prev = x_hat, x_next, u, tau
    except KeyboardInterrupt:
        res.complete, res.stop_reason = False, f"interrupted at t = {k * Ts:.3f} s"
        # the row being filled when the interrupt came is not complete
        res.truncate(k)
        return res
    if not res.complete:
        res.truncate(k + 1)
    return res
