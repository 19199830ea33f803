"""The node ``auvctl_controller``: the scenario's controller behind ROS 2 topics.

One step per accepted odometry message (see `ControllerNode.on_odometry` for what is
accepted); the reference is the scenario's, indexed by the odometry's time, until a ``goal``
redirects it (`auvctl.reference.redirect`). All control is the controller object's
(``VelocityFormMPC.step``, or that of the scenario's ``controller.type``: the same one
``auvctl simulate`` uses); this node only converts.

Time and steps. The first accepted odometry stamp is ``t = 0`` of the scenario; a message
stamped ``t`` is step ``k = round(t / Ts)``. Then:

- the odometry of the step just answered, again (the same stamp and state: a plant's
  retransmission, as the lock-step plant re-sends step 0 until it has its wrench, since
  discovery may match one direction late) is answered again with the same messages,
  without a new step (counted as ``repeated``);
- any other stamp not after the last accepted one (backwards, or repeated with another
  state) is rejected (ERROR);
- a stamp more than ``grid_tolerance`` Ts off the grid is stepped as ``k`` with a WARN;
- a stamp of the step already done (faster odometry than Ts) is skipped with a WARN;
- a stamp that skips steps (late, or messages lost) is stepped with a WARN, with
  ``x(k-1)`` re-initialised to ``x(k)`` (the velocity form's increments must span one Ts).

Watchdog. When no valid odometry arrives for ``watchdog_timeout`` s (default 5 Ts) of the
node's clock (sim time under ``use_sim_time``), the node publishes ``safe_wrench`` (default
zero) every Ts with an ERROR; the next odometry resumes with ``x(k-1) = x(k)`` and
``tau(k-1) = safe_wrench`` (what the vehicle was given), never the state before the gap.

A vehicle with thrusters. The controller's input is the thruster forces ``F``: the node
passes its own previous command ``F(k-1)`` (``ControlStep.thrust``; ``F(-1) = 0``), and
publishes ``F(k)`` on ``thrust`` (std_msgs/Float64MultiArray, the vehicle file's order)
beside the wrench ``tau(k) = T F(k)``, and in the step's diagnostics (``thrust``,
``thrust_clipped``: text that reads back bit for bit, stamped as the odometry, which the
lock-step plant drives its thrusters with). The safe command is the forces
``clip(T^+ safe_wrench)`` to the thrusters' bounds (zero for the default zero wrench),
and the wrench published then is ``T`` times them; after it the next step resumes from
those forces. The scenario's known faults (``[[faults]]`` with ``known = true``) are told
to the controller at their steps, as ``simulate`` does (`auvctl.faults.KnownFaults`).

Obstacles (docs/ros.md#obstacles). With ``take_obstacles`` (default: whether the scenario
has ``[[obstacles]]``) the controller is built with the obstacles' rows, empty until
markers come on ``obstacles`` (`on_obstacles`, `auvctl.ros.markers`); each changed set
replaces the rows' list before the next step (`ObstacleRows.set_obstacles`: nothing is
recompiled) and is published grown by ``hull_radius + margin`` on ``obstacles/inflated``
(latched). Without it the controller is the one ``simulate`` builds, as before.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, WrenchStamped
from nav_msgs.msg import Odometry, Path
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray, Header
from visualization_msgs.msg import Marker, MarkerArray

from auvctl.controller.base import ControlStep
from auvctl.controller.factory import build_controller, check_solver
from auvctl.controller.lpv import lpv_model, predicted_outputs
from auvctl.faults import KnownFaults
from auvctl.obstacles import obstacles_from
from auvctl.reference import Docking, Waypoints, redirect
from auvctl.ros import frames as fr
from auvctl.ros import markers, wire
from auvctl.run import Run, build_reference, build_run
from auvctl.scenario import LoadedScenario, Scenario
from auvctl.vehicle import load_vehicle

NODE_NAME = "auvctl_controller"
STEP_STATUS = wire.DIAG_PREFIX + "step"
INPUT_STATUS = wire.DIAG_PREFIX + "input"
WATCHDOG_STATUS = wire.DIAG_PREFIX + "watchdog"
GOAL_STATUS = wire.DIAG_PREFIX + "goal"
OBSTACLE_STATUS = wire.DIAG_PREFIX + "obstacles"


def qos(depth: int = 10) -> QoSProfile:
    """Reliable, keep-last QoS: a lost wrench would be a timed-out step in lock-step."""
    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE)


def _xyz(p: np.ndarray) -> list[float]:
    """A position for a message: mm, and no negative zero (an ENU conversion's)."""
    return (np.round(np.asarray(p, dtype=float), 3) + 0.0).tolist()


def latched() -> QoSProfile:
    """Reliable and transient-local, depth 1: a late subscriber gets the last message."""
    return QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def check_takes_obstacles(s: Scenario) -> None:
    """What the obstacles' rows need of the scenario (as ``[[obstacles]]`` do).

    Raises
    ------
    ValueError
        The controller is not the proposed one, or the vehicle file gives no
        ``hull_radius``.
    """
    if s.controller.type != "velocity":
        why = ('the obstacles are avoided by the proposed controller only '
               '(controller.type = "velocity")')
    elif load_vehicle(s.vehicle).spec.hull_radius is None:
        why = (f"the vehicle file {s.vehicle!r} gives no hull_radius (m), the size kept "
               "clear of obstacles")
    else:
        return
    raise ValueError(f"ROS parameter take_obstacles: {why}")


def build_node_run(loaded: LoadedScenario, take_obstacles: bool) -> Run:
    """`build_run`, with the obstacles' rows in the controller when the node takes
    obstacles though the scenario has none (empty until a marker comes)."""
    s = loaded.scenario
    if not take_obstacles or s.obstacles:
        return build_run(loaded)
    check_solver(s, loaded.origin)  # build_run checks it only for its own controller
    controller = build_controller(s, load_vehicle(s.vehicle), build_reference(s),
                                  take_obstacles=True)
    return build_run(loaded, controller)


class ControllerNode(Node):
    """``auvctl_controller`` for one loaded scenario (see the module docstring).

    ROS parameters: ``frames``, ``world_frame``, ``body_frame``, ``topics.<role>``
    (`auvctl.ros.wire`), ``Ts`` (read before the scenario is built: `wire.startup_Ts`),
    ``watchdog_timeout`` (s, default 5 Ts), ``safe_wrench`` (6 floats, N and N m, FRD),
    ``grid_tolerance`` (fraction of Ts, default 0.25), ``goal_speed`` (m/s, default the
    scenario's docking speed), ``take_obstacles`` (bool, default whether the scenario has
    ``[[obstacles]]``: see `on_obstacles`).
    """

    def __init__(self, loaded: LoadedScenario):
        super().__init__(NODE_NAME)
        self.w = wire.declare_wire(self)
        self.take_obstacles = bool(wire.declare_fixed(self, "take_obstacles",
                                                      bool(loaded.scenario.obstacles)))
        if self.take_obstacles:
            check_takes_obstacles(loaded.scenario)
        run = build_node_run(loaded, self.take_obstacles)
        s = run.scenario
        self.run, self.controller, self.vehicle = run, run.controller, run.vehicle
        self.Ts = s.simulation.Ts
        # read by wire.startup_Ts before the scenario was built; declared here so that
        # `ros2 param get` shows the period in use (and `set` is refused)
        wire.declare_fixed(self, "Ts", self.Ts, any_type=True)

        def p(name, default):
            return wire.declare_fixed(self, name, default)

        self.watchdog_timeout = float(p("watchdog_timeout", 5.0 * self.Ts))
        safe = [float(v) for v in p("safe_wrench", [0.0] * 6)]
        if len(safe) != 6 or not all(math.isfinite(v) for v in safe):
            raise ValueError("ROS parameter safe_wrench: must be 6 finite numbers (N, N m)")
        self.thrusters = run.vehicle.thrusters
        self.known = KnownFaults(s.faults, self.Ts, self.thrusters)
        self.safe_request = np.asarray(safe)
        if self.thrusters is None:
            tmax = np.asarray(s.limits.tau_max, dtype=float)
            self.safe_wrench = np.clip(self.safe_request, -tmax, tmax)
        self.grid_tolerance = float(p("grid_tolerance", 0.25))
        # the scenario's docking speed, else its waypoints' speed, else the parameter
        dock = s.reference.docking
        speed = dock.speed if dock is not None else getattr(s.reference, "speed", math.nan)
        self.goal_speed = float(p("goal_speed", float(speed)))
        box = s.workspace.bounds() if s.workspace is not None else (
            np.full(3, -np.inf), np.full(3, np.inf))
        self.box_lo, self.box_hi = box
        t = self.w.topics
        self.pub_wrench = self.create_publisher(WrenchStamped, t["wrench"], qos())
        self.pub_ref = self.create_publisher(PoseStamped, t["reference"], qos())
        self.pub_reach = self.create_publisher(PoseStamped, t["reachable"], qos())
        self.pub_path = self.create_publisher(Path, t["predicted_path"], qos())
        self.pub_diag = self.create_publisher(DiagnosticArray, t["diagnostics"], qos())
        self.pub_thrust = (None if self.thrusters is None else
                           self.create_publisher(Float64MultiArray, t["thrust"], qos()))
        self.create_subscription(Odometry, t["odometry"], self.on_odometry, qos())
        self.create_subscription(PoseStamped, t["goal"], self.on_goal, qos())
        self.create_timer(self.Ts, self.on_watchdog)
        # loop state
        self.t0_ns: int | None = None
        self.last_ns: int | None = None
        self.k_last: int | None = None
        self.x_prev: np.ndarray | None = None
        # the controller's previous input: tau(k-1), or the forces F(k-1) with thrusters
        self.u_prev = np.zeros(6 if self.thrusters is None else self.thrusters.n)
        self.last_rx = None  # node-clock time of the last valid odometry
        self.stale = False
        self.pending_goal: np.ndarray | None = None
        # the last step's stamp, state and what was published for it: a retransmission of
        # that odometry is answered with the same messages (module docstring)
        self.answer: tuple[int, np.ndarray, list[tuple[object, object]]] | None = None
        self.counts = {"steps": 0, "rejected": 0, "skipped": 0, "off_grid": 0, "late": 0,
                       "watchdog": 0, "goals": 0, "goals_rejected": 0, "repeated": 0}
        self._init_obstacles(s, t)

    # -- publishing ---------------------------------------------------------------------
    def _diag(self, header: Header, statuses: list) -> DiagnosticArray:
        m = wire.diagnostics_msg(header, statuses)
        self.pub_diag.publish(m)
        return m

    def _error(self, header: Header, name: str, message: str,
               **values: object) -> DiagnosticArray:
        self.get_logger().error(message)
        return self._diag(header, [wire.status(name, wire.ERROR, message, **values)])

    # -- odometry -------------------------------------------------------------------------
    def on_odometry(self, m: Odometry) -> None:
        """Check the message, place it on the grid, step the controller, publish."""
        t_start = time.perf_counter()
        h = m.header
        ns = wire.ns_of_stamp(h.stamp)
        x = self._accepted_state(m, ns)
        if x is None:
            return
        placed = self._place_on_grid(h, ns, x)
        if placed is None:
            return
        k, x_prev, notes = placed
        if self.pending_goal is not None:
            self._apply_goal(x, k)
        if self.obstacles_pending:
            self._install_obstacles()
        self.known.tell(self.controller, k)
        try:
            out = self.controller.step(k, k * self.Ts, x, x_prev, self.u_prev)
        except (ValueError, ArithmeticError) as exc:
            self._answer_failed_step(h, ns, x, k, exc)
            return
        self._answer_step(h, ns, x, x_prev, k, out, notes, t_start)

    def _accepted_state(self, m: Odometry, ns: int) -> np.ndarray | None:
        """The odometry's state, or None when the message ends here: unreadable or not
        after the last stamp (rejected, ERROR), or the last step's odometry again (a
        retransmission: answered again with the same messages)."""
        h = m.header
        psi_prev = None if self.x_prev is None else float(self.x_prev[5])
        try:
            x = wire.state_of_odometry(m, self.w.frames, psi_prev)
        except ValueError as exc:
            self.counts["rejected"] += 1
            self._error(h, INPUT_STATUS, f"odometry rejected: {exc}")
            return None
        if self.answer is not None and ns == self.answer[0] and np.array_equal(x, self.answer[1]):
            self.counts["repeated"] += 1
            for pub, msg in self.answer[2]:
                pub.publish(msg)
            return None
        if self.last_ns is not None and ns <= self.last_ns:
            self.counts["rejected"] += 1
            self._error(h, INPUT_STATUS,
                        f"odometry rejected: stamp {ns * 1e-9:.9f} s is not after the last "
                        f"one, {self.last_ns * 1e-9:.9f} s")
            return None
        return x

    def _place_on_grid(self, h: Header, ns: int,
                       x: np.ndarray) -> tuple[int, np.ndarray, list[str]] | None:
        """Step ``k`` of an accepted stamp, the ``x(k-1)`` to step with and the notes of
        the step (off the grid, steps missed, back after the watchdog); None when step
        ``k`` is done already (skipped, WARN)."""
        self.last_ns = ns
        self.last_rx = self.get_clock().now()
        if self.t0_ns is None:
            self.t0_ns = ns
        rel = (ns - self.t0_ns) * 1e-9
        k = round(rel / self.Ts)
        notes = []
        if self.k_last is not None and k <= self.k_last:
            self.counts["skipped"] += 1
            self._diag(h, [wire.status(INPUT_STATUS, wire.WARN,
                                       f"odometry at t = {rel:.4f} s skipped: step {k} "
                                       "is done (odometry faster than Ts)")])
            return None
        off = rel - k * self.Ts
        if abs(off) > self.grid_tolerance * self.Ts:
            self.counts["off_grid"] += 1
            notes.append(f"off the grid by {off:+.4f} s, stepped as k = {k}")
        reinit = self.x_prev is None or self.stale
        if self.k_last is not None and k > self.k_last + 1:
            self.counts["late"] += 1
            notes.append(f"{k - self.k_last - 1} step(s) missed; x(k-1) re-initialised")
            reinit = True
        if self.stale:
            notes.append("odometry back after the watchdog; x(k-1) re-initialised")
        return k, (x if reinit else self.x_prev), notes

    def _safe_command(self) -> tuple[np.ndarray, np.ndarray | None]:
        """The safe wrench and, for a vehicle with thrusters, its forces: ``T^+
        safe_wrench`` clipped to the bounds the controller knows (the vehicle's, narrowed
        by known faults), the wrench then ``T`` times them."""
        if self.thrusters is None:
            return self.safe_wrench.copy(), None
        thr = self.thrusters
        F = np.clip(thr.pinv @ self.safe_request, self.known.lo, self.known.hi)
        return thr.T @ F, F

    def _publish_input(self, tau: np.ndarray, F: np.ndarray | None,
                       header: Header) -> list[tuple[object, object]]:
        """Publish the wrench ``tau`` (body frame, ``header``'s stamp) and, with thrusters,
        the forces ``F`` on ``thrust``; the input becomes the controller's previous one."""
        body = Header(stamp=header.stamp, frame_id=self.w.body_frame)
        sent = [(self.pub_wrench, wire.wrench_msg(tau, body, self.w.frames))]
        if F is not None:
            sent.append((self.pub_thrust, wire.thrust_msg(F)))
        for pub, m in sent:
            pub.publish(m)
        self.u_prev = (tau if F is None else F).copy()
        return sent

    @staticmethod
    def _thrust_values(F: np.ndarray | None, clipped: np.ndarray | None) -> dict[str, str]:
        """The step status's ``thrust`` and ``thrust_clipped`` (N, `wire.floats_text`);
        nothing without thrusters."""
        if F is None:
            return {}
        out = {"thrust": wire.floats_text(F)}
        if clipped is not None:
            out["thrust_clipped"] = wire.floats_text(clipped)
        return out

    def _answer_failed_step(self, h: Header, ns: int, x: np.ndarray, k: int,
                            exc: Exception) -> None:
        """A numerical failure on this state: the safe command, and a fresh start."""
        self.stale = True
        tau, F = self._safe_command()
        sent = self._publish_input(tau, F, h)
        diag = self._error(h, STEP_STATUS, f"controller failed at step {k}: {exc}",
                           **self._thrust_values(F, None))
        self.answer = (ns, x, [*sent, (self.pub_diag, diag)])

    def _answer_step(self, h: Header, ns: int, x: np.ndarray, x_prev: np.ndarray, k: int,
                     out: ControlStep, notes: list[str], t_start: float) -> None:
        """Publish step ``k``'s wrench first (the plant waits for it; with thrusters their
        forces next), then its reference, reachable pose, predicted path and diagnostics;
        keep them for a retransmission."""
        tau = np.asarray(out.tau, dtype=float)
        F = None if self.thrusters is None else np.asarray(out.thrust, dtype=float)
        sent = self._publish_input(tau, F, h)
        step_time = time.perf_counter() - t_start
        self.x_prev, self.k_last, self.stale = x, k, False
        # silence is counted from when the node is ready again: a long solve (the first
        # one compiles) is not a missing odometry
        self.last_rx = self.get_clock().now()
        self.counts["steps"] += 1
        published = len(sent)
        hdr = Header(stamp=h.stamp, frame_id=self.w.world_frame)
        sent += [(self.pub_ref, wire.pose_msg(out.desired, hdr, self.w.frames)),
                 (self.pub_reach, wire.pose_msg(out.reachable, hdr, self.w.frames))]
        if out.dnu is not None:
            ys = predicted_outputs(lpv_model(self.vehicle, x, self.Ts), x, x_prev, out.dnu)
            sent.append((self.pub_path, wire.path_msg(ys, hdr, self.w.frames)))
        for pub, m_out in sent[published:]:
            pub.publish(m_out)
        statuses = [wire.solve_status(qp, rec) for qp, rec in out.solves.items()]
        level = wire.ERROR if out.degraded else (wire.WARN if notes else wire.OK)
        held = "tau(k-1)" if F is None else "F(k-1)"
        msg = "; ".join(notes) or (f"degraded: no plan left, {held} held"
                                   if out.degraded else "ok")
        # the plan too, so that the lock-step plant's log has it (and its export a path)
        plan = {} if out.dnu is None else {"dnu": wire.floats_text(out.dnu)}
        statuses.append(wire.status(STEP_STATUS, level, msg, k=k, degraded=out.degraded,
                                    step_time=step_time, **self.counts,
                                    **self._thrust_values(F, out.thrust_clipped), **plan))
        sent.append((self.pub_diag, self._diag(h, statuses)))
        self.answer = (ns, x, sent)

    # -- goal -----------------------------------------------------------------------------
    def on_goal(self, m: PoseStamped) -> None:
        """Check a goal pose; it takes effect at the next step (it needs the position)."""
        try:
            pose = wire.eta_of_pose(m, self.w.frames)
        except ValueError as exc:
            self.counts["goals_rejected"] += 1
            self._error(m.header, GOAL_STATUS, f"goal rejected: {exc}")
            return
        if not (self.goal_speed > 0):
            self.counts["goals_rejected"] += 1
            self._error(m.header, GOAL_STATUS, "goal rejected: the scenario has no docking "
                        "or waypoint speed; set the ROS parameter goal_speed (m/s)")
            return
        if np.any(pose[:3] < self.box_lo) or np.any(pose[:3] > self.box_hi):
            # rejected, not clipped: a clipped goal docks somewhere nobody asked for
            self.counts["goals_rejected"] += 1
            self._error(m.header, GOAL_STATUS,
                        f"goal rejected: position {pose[:3].tolist()} m (NED) is outside "
                        f"the workspace box {self.box_lo.tolist()} .. {self.box_hi.tolist()}")
            return
        held = None if self.rows is None else self._obstacle_holding(pose[:3])
        if held is not None:
            self.counts["goals_rejected"] += 1
            self._error(m.header, GOAL_STATUS,
                        f"goal rejected: position {_xyz(pose[:3])} m (NED) lies inside "
                        f"the obstacle {held[0]!r}/{held[1]} grown by hull_radius + margin "
                        f"= {self.rows.grow:g} m")
            return
        self.pending_goal = pose

    def _apply_goal(self, x: np.ndarray, k: int) -> None:
        goal, self.pending_goal = self.pending_goal, None
        goal = goal.copy()
        goal[5] = goal[5] + 2 * math.pi * round((x[5] - goal[5]) / (2 * math.pi))
        self.controller.reference = redirect(x[:3], Docking(goal, self.goal_speed), k,
                                             self.Ts)
        self.counts["goals"] += 1
        self.get_logger().info(f"goal {goal.round(3).tolist()} (NED): docking from step {k}")

    # -- obstacles ------------------------------------------------------------------------
    def _init_obstacles(self, s: Scenario, t: dict[str, str]) -> None:
        """The book of obstacles (from the scenario's ``[[obstacles]]``), the subscription
        to ``obstacles`` and, when the controller has the rows, the latched inflated ones."""
        self.rows = getattr(getattr(self.controller, "options", None), "obstacles", None)
        self.book = markers.ObstacleBook(
            obstacles_from(s.obstacles) if self.rows is not None else None)
        self.obstacles_pending = False  # a new set for the controller at the next step
        self.obstacle_counts = {"taken": 0, "deleted": 0, "rejected": 0}
        self.create_subscription(MarkerArray, t["obstacles"], self.on_obstacles, qos())
        self.pub_inflated = None
        if self.rows is not None:
            self.pub_inflated = self.create_publisher(MarkerArray, t["inflated_obstacles"],
                                                      latched())
            self._publish_inflated()

    def on_obstacles(self, m: MarkerArray) -> None:
        """Take a MarkerArray's obstacles (`auvctl.ros.markers`), each marker on its own:
        ADD/MODIFY puts the obstacle ``(ns, id)``, DELETE removes it, DELETEALL clears
        (the namespace's, or all with an empty ``ns``); a marker rejected (ERROR, with the
        reason) changes nothing. A changed set goes to the controller at the next step,
        and out on ``obstacles/inflated``."""
        statuses, changed = [], False
        for marker in m.markers:
            try:
                changed = self._take_marker(marker) or changed
            except ValueError as exc:
                self.obstacle_counts["rejected"] += 1
                text = f"obstacle {marker.ns!r}/{marker.id} rejected: {exc}"
                self.get_logger().error(text)
                statuses.append(wire.status(OBSTACLE_STATUS, wire.ERROR, text,
                                            ns=marker.ns, id=marker.id))
        if changed:
            self.obstacles_pending = True
            self._publish_inflated()
            velocities = {f"velocity {k[0]}/{k[1]}": wire.floats_text(
                fr.position_to_wire(e.obstacle.velocity, self.w.frames))  # a world vector
                for k, e in self.book.entries.items()}
            statuses.append(wire.status(
                OBSTACLE_STATUS, wire.OK, f"{len(self.book.entries)} obstacle(s) in use",
                obstacles=len(self.book.entries), **self.obstacle_counts, **velocities))
        if statuses:
            now = self.get_clock().now().to_msg()
            self._diag(Header(stamp=now, frame_id=self.w.world_frame), statuses)

    def _take_marker(self, marker: Marker) -> bool:
        """Apply one marker to the book; True when the set changed.

        Raises
        ------
        ValueError
            The node takes no obstacles, another action, a marker that is no obstacle
            (`markers.sighting_of_marker`), a stamp not after the last sighting's, or an
            obstacle holding the vehicle or the goal (`_check_clear`).
        """
        if not self.take_obstacles:
            raise ValueError("this node takes no obstacles: start it with the ROS parameter "
                             "take_obstacles:=true")
        key = (marker.ns, int(marker.id))
        if marker.action == Marker.DELETEALL:
            gone = self.book.delete_all(marker.ns)
        elif marker.action == Marker.DELETE:
            gone = int(self.book.delete(key))
        elif marker.action != Marker.ADD:
            raise ValueError(f"action {marker.action}: ADD/MODIFY ({Marker.ADD}), DELETE "
                             f"({Marker.DELETE}) or DELETEALL ({Marker.DELETEALL})")
        else:
            sighting = markers.sighting_of_marker(marker, self.w.frames, self.w.world_frame,
                                                  wire.ns_of_stamp(marker.header.stamp))
            entry = self.book.proposed(key, sighting)
            if entry is None:
                return False  # the last sighting again
            self._check_clear(entry)
            self.book.put(key, entry)
            self.obstacle_counts["taken"] += 1
            return True
        self.obstacle_counts["deleted"] += gone
        return gone > 0

    def _since(self, ref_ns: int | None) -> float:
        """Seconds from an obstacle's ``t = 0`` (the stamp ``ref_ns``; None: the
        scenario's) to the last step (0 before the first)."""
        if self.k_last is None:
            return 0.0
        t_step = self.k_last * self.Ts
        return t_step if ref_ns is None else (self.t0_ns - ref_ns) * 1e-9 + t_step

    def _goal_position(self) -> np.ndarray | None:
        """Where the vehicle comes to rest (m, NED): the goal (taken or pending), the
        docking pose, a waypoint reference's held last point; None for a spiral."""
        if self.pending_goal is not None:
            return self.pending_goal[:3].copy()
        ref = self.controller.reference
        if ref.docking is not None:
            return np.asarray(ref.docking.pose[:3], dtype=float)
        if isinstance(ref.trajectory, Waypoints):
            return np.asarray(ref.p_t[:3], dtype=float)
        return None

    def _check_clear(self, entry: markers.Entry) -> None:
        """Raise ValueError when the obstacle grown by ``hull_radius + margin`` holds the
        vehicle's position (the last step's) or the goal, at the last step's time."""
        o, grow, since = entry.obstacle, self.rows.grow, self._since(entry.ref_ns)
        for what, p in (("the vehicle's position", None if self.x_prev is None
                         else self.x_prev[:3]), ("the goal", self._goal_position())):
            if p is not None and float(o.distance(p, since)) < grow:
                raise ValueError(f"{what} {_xyz(p)} m (NED) lies inside "
                                 f"the obstacle grown by hull_radius + margin = {grow:g} m")

    def _obstacle_holding(self, p: np.ndarray) -> markers.Key | None:
        """The first obstacle whose inflated solid holds ``p`` (m, NED) now, or None."""
        for key, e in self.book.entries.items():
            if float(e.obstacle.distance(p, self._since(e.ref_ns))) < self.rows.grow:
                return key
        return None

    def _install_obstacles(self) -> None:
        """Give the controller the book's obstacles (the first odometry has set the
        scenario's clock): the same row block, nothing recompiled."""
        self.rows.set_obstacles(self.book.obstacles(self.t0_ns))
        self.obstacles_pending = False

    def _publish_inflated(self) -> None:
        """The obstacles grown by ``hull_radius + margin`` (ns ``inflated/<ns>``), each at
        its last sighting (a scenario's at its ``t = 0``), after a DELETEALL: the array is
        the whole set."""
        world = self.w.world_frame
        out = [Marker(header=Header(frame_id=world), action=Marker.DELETEALL)]
        for key, e in self.book.entries.items():
            ns = e.ref_ns if e.ref_ns is not None else (self.t0_ns or 0)
            out.append(markers.marker_of_obstacle(
                e.obstacle, 0.0, self.w.frames, Header(stamp=wire.stamp(ns), frame_id=world),
                (markers.INFLATED_NS + key[0], key[1]), grow=self.rows.grow,
                unbounded_height=markers.UNBOUNDED_HEIGHT, color=markers.INFLATED_COLOR))
        self.pub_inflated.publish(MarkerArray(markers=out))

    # -- watchdog -------------------------------------------------------------------------
    def on_watchdog(self) -> None:
        if self.last_rx is None:
            return  # not started: nothing to guard yet
        silent = (self.get_clock().now() - self.last_rx).nanoseconds * 1e-9
        if silent <= self.watchdog_timeout:
            return
        self.stale = True
        self.counts["watchdog"] += 1
        now = self.get_clock().now().to_msg()
        h = Header(stamp=now, frame_id=self.w.body_frame)
        self._publish_input(*self._safe_command(), h)
        self._error(h, WATCHDOG_STATUS,
                    f"no odometry for {silent:.2f} s (> {self.watchdog_timeout:g} s): "
                    "safe wrench published", silent=silent)


def run_controller(loaded_for: Callable[[float | None], LoadedScenario],
                   ros_args: list[str]) -> int:
    """Spin ``auvctl_controller`` until shut down (Ctrl-C).

    Parameters
    ----------
    loaded_for : callable
        ``loaded_for(Ts)`` loads the scenario, with ``simulation.Ts = Ts`` when the ROS
        parameter ``Ts`` is given (None otherwise).
    ros_args : list of str
        The ``--ros-args ...`` part of the command line.
    """
    with wire.ros_session(ros_args, NODE_NAME) as ts:
        node = ControllerNode(loaded_for(ts))
        try:
            with wire.shutdown_as_interrupt():
                rclpy.spin(node)
        except KeyboardInterrupt:
            pass  # Ctrl-C or SIGTERM: rclpy's handler has shut the context down
        finally:
            node.destroy_node()
    return 0
