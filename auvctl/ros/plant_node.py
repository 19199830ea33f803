"""The node ``auvctl_plant``: the project's plant (current, waves) in lock-step over ROS 2.

The loop is `auvctl.simulator.simulate`'s own: `run_plant` hands ``run_scenario`` a
`LockStepController` whose ``step`` publishes ``/clock`` and the odometry of ``x(k)``
stamped ``k Ts``, waits for the wrench stamped the same, and returns it; the simulator then
integrates one interval, logs the row and goes on. So the log and the summary are those of
``auvctl simulate`` (plus the desired and reachable references and the QP records that the
controller node publishes on ``reference``, ``reachable`` and ``diagnostics``).

A wrench that does not come within ``wrench_timeout`` s (the first one: ``startup_timeout``,
which covers the controller's first solve and discovery; step 0's odometry is re-sent every
`RESEND` s meanwhile, since discovery may match one direction late) holds the last applied
input; a non-finite wrench is rejected and the last valid one held. Both are counted,
logged by the node's logger and written as root attributes of the HDF5 log
(``ros_wrench_timeouts``, ``ros_wrench_rejected``; ``ros_step0_resends`` counts the re-sends).

A vehicle with thrusters is driven, as in ``simulate``, by the thruster forces ``F(k)``
(clipped to the plant's bounds, through their lags, after the scenario's faults: the
simulator's `auvctl.simulator.Plant`), which the controller node reports in the step's
diagnostics (``thrust``, stamped as the wrench, bit for bit); the log then has the same
thruster series, ``/thrusters`` and ``/events`` as ``simulate``'s. A controller that
publishes a wrench without them (no diagnostics) has it allocated to the plant's thrusters
by the minimum-norm ``T^+ tau``, counted (``ros_thrust_allocated``). A late or rejected
step holds the last valid forces.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, WrenchStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rosgraph_msgs.msg import Clock

from auvctl.controller.base import ControlStep, SolveRecord
from auvctl.kinematics import Array
from auvctl.ros import wire
from auvctl.ros.controller_node import STEP_STATUS, qos
from auvctl.scenario import LoadedScenario
from auvctl.simulator import SimulationResult, StepCallback
from auvctl.thrusters import Thrusters

NODE_NAME = "auvctl_plant"
#: the controller's record topics the plant logs from, besides its wrenches
RECORD_TOPICS = ("reference", "reachable", "diagnostics")
#: how long (s) the plant waits, once a controller is there, for its records' publishers
RECORDS_GRACE = 2.0
#: s between re-sends of step 0's odometry while its wrench has not come
RESEND = 1.0


def qp_names_of(loaded: LoadedScenario) -> tuple[str, ...]:
    """The QPs the scenario's controller solves (its class's ``qp_names``), for the log."""
    if loaded.scenario.controller.type == "pid":
        from auvctl.controller.pid import PIDController

        return PIDController.qp_names
    if loaded.scenario.controller.type == "baseline":
        from auvctl.controller.baseline import BaselineMPC

        return BaselineMPC.qp_names
    from auvctl.controller.velocity_mpc import VelocityFormMPC

    return VelocityFormMPC.qp_names


@dataclass
class LockStepStats:
    """What the lock-step saw, per step ``k`` (s)."""

    round_trip: list[float] = field(default_factory=list)
    controller: list[float] = field(default_factory=list)
    timeouts: list[int] = field(default_factory=list)
    rejected: list[int] = field(default_factory=list)
    #: times step 0's odometry was re-sent while its wrench had not come
    resends: int = 0
    #: steps whose thruster forces were allocated from the wrench (None: no thrusters)
    allocated: list[int] | None = None

    def latency(self) -> dict[str, float]:
        """Median and p99 of the odometry-to-wrench round trip and of the part the loop adds
        (round trip less the controller node's own step time), s."""
        rt = np.asarray(self.round_trip)
        ct = np.asarray(self.controller)
        n = min(len(rt), len(ct))
        added = rt[:n] - ct[:n]
        out = {"steps": float(len(rt))}
        for name, a in (("round_trip", rt), ("added", added)):
            if len(a):
                out[f"{name}_median"] = float(np.median(a))
                out[f"{name}_p99"] = float(np.percentile(a, 99))
        return out


class LockStepController(Node):
    """A `Controller` for `simulate` whose ``step`` goes over ROS (module docstring).

    ROS parameters: ``frames``, ``world_frame``, ``body_frame``, ``topics.<role>``,
    ``wrench_timeout`` (s, default 2), ``startup_timeout`` (s, default 60),
    ``startup_subscribers`` (default 1: the controller; more when a recorder or a viewer
    must see the run from its first step).

    Parameters
    ----------
    qp_names : tuple of str
        The QPs of the scenario's controller (the log's solver groups).
    horizon : int
        Its prediction horizon (rows of the log's prediction).
    Ts : float
        Control step, s.
    thrusters : Thrusters, optional
        The plant's thrusters: ``step`` then returns their forces (module docstring).
    """

    def __init__(self, qp_names: tuple[str, ...], horizon: int, Ts: float,
                 thrusters: Thrusters | None = None):
        super().__init__(NODE_NAME)
        self.qp_names, self.horizon, self.Ts = qp_names, horizon, Ts
        self.thrusters = thrusters
        self.w = wire.declare_wire(self)
        wire.declare_fixed(self, "Ts", Ts, any_type=True)  # see ControllerNode
        self.wrench_timeout = float(wire.declare_fixed(self, "wrench_timeout", 2.0))
        self.startup_timeout = float(wire.declare_fixed(self, "startup_timeout", 60.0))
        self.startup_subscribers = wire.declare_fixed(self, "startup_subscribers", 1)
        if not isinstance(self.startup_subscribers, int) or self.startup_subscribers < 1:
            raise ValueError("ROS parameter startup_subscribers: must be an integer >= 1, not "
                             f"{self.startup_subscribers!r}")
        t = self.w.topics
        self.pub_clock = self.create_publisher(Clock, "/clock", qos())
        self.pub_odom = self.create_publisher(Odometry, t["odometry"], qos())
        # each keyed by stamp (ns); only the current step's are kept
        self.inbox: dict[str, dict[int, object]] = {r: {} for r in
                                                    ("wrench", "reference", "reachable",
                                                     "diagnostics")}
        self.create_subscription(WrenchStamped, t["wrench"], self._keep("wrench"), qos())
        self.create_subscription(PoseStamped, t["reference"], self._keep("reference"), qos())
        self.create_subscription(PoseStamped, t["reachable"], self._keep("reachable"), qos())
        self.create_subscription(DiagnosticArray, t["diagnostics"],
                                 self._keep("diagnostics"), qos())
        self.stats = LockStepStats(allocated=None if thrusters is None else [])
        # the last valid input: tau, or the thrusters' forces F
        self.last_valid = np.zeros(6 if thrusters is None else thrusters.n)
        self.ns = -1

    def _keep(self, role: str):
        def keep(m) -> None:
            ns = wire.ns_of_stamp(m.header.stamp)
            if ns < self.ns:
                return  # a late answer to a step already done
            if role == "diagnostics" and not any(s.name == STEP_STATUS for s in m.status):
                return  # the controller's error reports; the step's own array follows
            self.inbox[role][ns] = m
        return keep

    def _spin_until(self, done: Callable[[], bool], seconds: float) -> bool:
        """Spin until ``done()`` or ``seconds`` pass; whether it was done. Ctrl-C or SIGTERM
        raise KeyboardInterrupt: the simulator then ends the run as interrupted and keeps
        the rows so far."""
        end = time.monotonic() + seconds
        while not done():
            left = end - time.monotonic()
            if left <= 0:
                return False
            with wire.shutdown_as_interrupt():
                rclpy.spin_once(self, timeout_sec=min(left, 0.05))
        return True

    def _wait(self, role: str, ns: int, timeout: float) -> object | None:
        box = self.inbox[role]
        return box[ns] if self._spin_until(lambda: ns in box, timeout) else None

    def wait_for_controller(self) -> bool:
        """Wait (``startup_timeout``) until a controller subscribes odometry and publishes
        wrenches, so that step 0 is not lost to discovery (with ``startup_subscribers``
        > 1, until that many nodes take the odometry: in lock-step, simulated time runs far
        ahead of discovery, and a subscriber matched late misses the run's start, or all of
        it); then up to `RECORDS_GRACE` for
        its records' publishers (references, diagnostics), which discovery may bring a
        moment later: step 0's records would otherwise be NaN in the log. A controller
        that publishes only wrenches pays that grace once."""
        t = self.w.topics
        need = self.startup_subscribers
        if not self._spin_until(lambda: (self.count_subscribers(t["odometry"]) >= need
                                         and self.count_publishers(t["wrench"]) > 0),
                                self.startup_timeout):
            return False
        self._spin_until(lambda: all(self.count_publishers(t[r]) > 0 for r in RECORD_TOPICS),
                         RECORDS_GRACE)
        return True

    def set_input_bounds(self, lo: Array, hi: Array) -> None:
        """Nothing to do: the controller node tells its controller of the scenario's known
        faults itself, at their steps, from its own copy of the scenario (the plant's
        bounds change in `auvctl.simulator.simulate`)."""

    def step(self, k: int, t: float, x: Array, x_prev: Array, u_prev: Array) -> ControlStep:
        """Publish ``/clock`` and the odometry of step ``k``; return the input of the wrench
        stamped ``k Ts`` (``tau``, or with thrusters the forces reported with it), or hold
        the last valid input, counted, when it is late or non-finite."""
        wire.check_interrupt()  # Ctrl-C during the plant's part of the last step
        ns = wire.ns_of_time(k * self.Ts)
        self.ns = ns
        for box in self.inbox.values():
            for old in [s for s in box if s < ns]:
                del box[old]
        timeout = self.startup_timeout if k == 0 else self.wrench_timeout
        m, t0 = self._exchange(k, x, ns, timeout)
        out = self._control_step(self.last_valid.copy())
        if m is None:
            self.stats.timeouts.append(k)
            self.get_logger().warning(f"step {k}: no wrench within {timeout:g} s; "
                                      "the last input is held")
            return out
        self.stats.round_trip.append(time.perf_counter() - t0)
        values = self._records(ns, x, out)
        u = self._input(k, wire.tau_of_wrench(m, self.w.frames), values)
        if u is None:
            self.stats.rejected.append(k)
            self.get_logger().error(f"step {k}: non-finite wrench rejected; the last valid "
                                    "one is held")
            return out
        self.last_valid = u
        self._set_input(out, u, values.get("thrust_clipped"))
        return out

    def _exchange(self, k: int, x: Array, ns: int, timeout: float) -> tuple[object | None, float]:
        """Publish ``/clock`` and the odometry of step ``k`` and wait up to ``timeout`` s
        for its wrench; the wrench (None: none came) and when the odometry went out."""
        clock, odom = Clock(clock=wire.stamp(ns)), wire.odometry_msg(x, ns, self.w)
        with wire.shutdown_as_interrupt():  # the context may be going down
            self.pub_clock.publish(clock)
            t0 = time.perf_counter()
            self.pub_odom.publish(odom)
        if k != 0:
            return self._wait("wrench", ns, timeout), t0
        # the graph may show the controller's endpoints before discovery has matched them
        # both ways (or a recorder counted as the subscriber): step 0 is re-sent until its
        # wrench comes; the controller answers a repeat without a new step
        end = time.monotonic() + timeout
        while (m := self._wait("wrench", ns, min(RESEND, end - time.monotonic()))) is None:
            if time.monotonic() >= end:
                break
            self.stats.resends += 1
            with wire.shutdown_as_interrupt():
                self.pub_clock.publish(clock)
                self.pub_odom.publish(odom)
        return m, t0

    def _control_step(self, u: Array) -> ControlStep:
        """A step of input ``u`` (``tau``, or the forces ``F``) and no records yet (NaN
        references, every QP unsolved)."""
        nan6 = np.full(6, np.nan)
        out = ControlStep(tau=u, desired=nan6, reachable=nan6,
                          solves={qp: SolveRecord() for qp in self.qp_names})
        self._set_input(out, u, None)
        return out

    def _plan(self, text: str | None) -> Array | None:
        """The plan ``Delta nu(k+j|k)`` (N, 6) of the step status's ``dnu``
        (`wire.floats_text`), or None (none sent, or not N x 6 numbers)."""
        if text is None:
            return None
        try:
            d = wire.floats_of_text(text)
        except ValueError:
            return None
        return d.reshape(self.horizon, 6) if d.size == 6 * self.horizon else None

    def _set_input(self, out: ControlStep, u: Array, clipped: str | None) -> None:
        """Put the input ``u`` into ``out``: ``tau``, or the forces with ``tau = T F``
        and the controller's clip (``clipped``: its `wire.floats_text`, or None)."""
        if self.thrusters is None:
            out.tau = u
            return
        out.thrust, out.tau = u, self.thrusters.T @ u
        if clipped is not None:
            c = wire.floats_of_text(clipped)
            out.thrust_clipped = c if c.shape == u.shape else None

    def _input(self, k: int, tau: Array, values: dict[str, str]) -> Array | None:
        """The step's input from its wrench ``tau`` and step status ``values``: ``tau``,
        or the forces of ``values["thrust"]`` (without them, allocated from ``tau``);
        None when it is not finite (rejected)."""
        if not np.all(np.isfinite(tau)):
            return None
        if self.thrusters is None:
            return tau
        text = values.get("thrust")
        if text is None:
            if not self.stats.allocated:
                self.get_logger().warning(
                    f"step {k}: a wrench without thruster forces (no step diagnostics "
                    "from the controller); its minimum-norm allocation T^+ tau drives the "
                    "thrusters")
            self.stats.allocated.append(k)
            return self.thrusters.pinv @ tau
        try:
            F = wire.floats_of_text(text)
        except ValueError:
            return None
        return F if F.shape == (self.thrusters.n,) and np.all(np.isfinite(F)) else None

    def _records(self, ns: int, x: Array, out: ControlStep) -> dict[str, str]:
        """The controller node's records of this step into ``out``, when it publishes them
        (a node that publishes only wrenches is served too: the log then has NaN
        references); the values of its step status (empty without one)."""
        t = self.w.topics
        # reliable QoS: a record whose topic has a publisher is on its way; under load it may
        # come well after the wrench (a short grace left NaN references in the log)
        grace = self.wrench_timeout
        for role, attr in (("reference", "desired"), ("reachable", "reachable")):
            if self.count_publishers(t[role]) > 0:
                p = self._wait(role, ns, grace)
                if p is not None:
                    setattr(out, attr, wire.eta_of_pose(p, self.w.frames, float(x[5])))
        step: dict[str, str] = {}
        if self.count_publishers(t["diagnostics"]) > 0:
            d = self._wait("diagnostics", ns, grace)
            if d is not None:
                for s in d.status:
                    qp = s.name.removeprefix(wire.DIAG_PREFIX)
                    if qp in out.solves:
                        out.solves[qp] = wire.solve_record(s)
                    elif s.name == STEP_STATUS:
                        step = wire.values(s)
                        out.degraded = step.get("degraded") == "True"
                        out.dnu = self._plan(step.get("dnu"))
                        if "step_time" in step:  # not on a failed step's report
                            self.stats.controller.append(float(step["step_time"]))
        return step


def annotate_log(path: str | Path, stats: LockStepStats) -> None:
    """Add the lock-step's counts and latency to the log's root attributes."""
    import h5py

    with h5py.File(path, "a") as f:
        f.attrs["ros_wrench_timeouts"] = len(stats.timeouts)
        f.attrs["ros_wrench_rejected"] = len(stats.rejected)
        f.attrs["ros_step0_resends"] = stats.resends
        if stats.allocated is not None:  # a vehicle with thrusters
            f.attrs["ros_thrust_allocated"] = len(stats.allocated)
        for key, value in stats.latency().items():
            f.attrs[f"ros_latency_{key}" if key != "steps" else "ros_steps"] = value


def _plant_thrusters(loaded: LoadedScenario) -> Thrusters | None:
    """The thrusters of the scenario's plant (`auvctl.run.plant_vehicle`), or None."""
    from auvctl.run import plant_vehicle
    from auvctl.vehicle import load_vehicle

    s = loaded.scenario
    return plant_vehicle(s, load_vehicle(s.vehicle)).thrusters


def run_plant(loaded_for: Callable[[float | None], LoadedScenario], ros_args: list[str],
              on_step: StepCallback | None = None) -> tuple[SimulationResult | None, LockStepStats]:
    """Run the scenario's plant in lock-step with a controller node.

    Parameters
    ----------
    loaded_for : callable
        ``loaded_for(Ts)``: the scenario, with ``simulation.Ts = Ts`` when the ROS parameter
        ``Ts`` is given (None otherwise).
    ros_args : list of str
        The ``--ros-args ...`` part of the command line.
    on_step : callable, optional
        Progress callback of `auvctl.simulator.simulate`.

    Returns
    -------
    (SimulationResult, LockStepStats) or (None, LockStepStats)
        None when no controller appeared within ``startup_timeout``.
    """
    from auvctl.run import run_scenario

    with wire.ros_session(ros_args, NODE_NAME) as ts:
        loaded = loaded_for(ts)
        s = loaded.scenario
        # the PID predicts nothing: its log's horizon is empty, as in `simulate`
        horizon = 0 if s.controller.type == "pid" else s.controller.N
        node = LockStepController(qp_names_of(loaded), horizon, s.simulation.Ts,
                                  _plant_thrusters(loaded))
        try:
            if not node.wait_for_controller():
                return None, node.stats
            res = run_scenario(loaded, on_step=on_step, controller=node)
            res.metadata["controller"] = f"{s.controller.type} (ROS 2, {node.w.frames})"
            return res, node.stats
        finally:
            node.destroy_node()
