"""Summary numbers of a run: tracking and docking errors, constraint violations, fallbacks
and controller timing; for a vehicle with thrusters their bounds, saturation, chatter and
effort, and the transient after each thruster fault; for a run with obstacles the
clearance, the time inside the margin, the slack, the stalls near obstacles, the path's
length and whether the vehicle ended stuck.

`summarize` returns a flat dict of plain numbers (one CSV column per key in a sweep);
`UNITS` and `LABELS` say what each key means, `summary_rows` lays them out for a table.
"""

from __future__ import annotations

import math
import re
from typing import Any

import numpy as np

from auvctl.controller.settings import workspace_bounds
from auvctl.kinematics import ETA_COLUMNS, wrap_angle
from auvctl.obstacles import Obstacle, ObstacleSettings, clearance, obstacles_from
from auvctl.simulator import STUCK_KIND, UNSTUCK_KIND, SimulationResult

#: the final stretch of a run over which the docking error is averaged, s
DOCKING_WINDOW = 30.0
#: the start-up excluded from the steady-state tracking error, s
STEADY_START = 30.0
#: a reference component "moves" when it changes by more than this between rows (m, rad)
MOVE_TOL = 1e-12
#: a thruster is "at a bound" within this fraction of its range ``f_max - f_min`` (9 mN
#: for -40..50 N): an interior-point solver's answer on an active bound is that close
AT_BOUND_TOL = 1e-4
#: within this clearance of an obstacle the vehicle is "near" it: an encounter is a
#: maximal stretch of rows near one obstacle, m
NEAR_CLEARANCE = 1.5
#: below this speed ``|nu[:3]|`` the vehicle "stalls" (near an obstacle, away from its
#: reference: farther than `STALL_LAG` from ``y^d``; at rest on it, it has arrived), m/s
STALL_SPEED = 0.1
STALL_LAG = 0.1
#: the rows keep the hull at the margin to solver accuracy: "inside the margin" is more
#: than this inside it, m
MARGIN_TOL = 1e-3

_POS = ETA_COLUMNS[:3]
_DOF = ETA_COLUMNS
_DOF_UNITS = ("m", "m", "m", "rad", "rad", "rad")
_TAU = ("X", "Y", "Z", "K", "M", "N")
_TAU_UNITS = ("N", "N", "N", "N m", "N m", "N m")

UNITS: dict[str, str] = {
    "duration": "s",
    "tracking_steps": "",
    "rms_error": "m",
    **{f"rms_error_{a}": "m" for a in _POS},
    "rms_error_steady": "m",
    **{f"rms_error_steady_{a}": "m" for a in _POS},
    **{f"docking_error_{d}": u for d, u in zip(_DOF, _DOF_UNITS, strict=True)},
    **{f"input_rate_{d}": u for d, u in zip(_TAU, _TAU_UNITS, strict=True)},
    "violation_tau_force": "N",
    "violation_tau_moment": "N m",
    "violation_velocity": "m/s",
    "violation_theta": "rad",
    "violation_workspace": "m",
    # a run with obstacles only (`obstacle_metrics`)
    "clearance_min": "m",
    "violation_margin": "m",
    "time_in_margin": "s",
    "slack_max": "m",
    "stall_time": "s",
    "stall_time_encounter_max": "s",
    "encounters": "",
    "path_length": "m",
    "path_length_reference": "m",
    "path_length_extra": "m",
    "path_length_extra_share": "",
    "stuck_time": "s",
    "stuck_events": "",
    "obstacle_status": "",
    # a vehicle with thrusters only (`thruster_metrics`)
    "violation_thrust": "N",
    "thrust_saturated": "",
    "thrust_energy": "N s",
    "final_position_error": "m",
    "final_attitude_error": "rad",
    "fallbacks": "",
    "degraded_steps": "",
    "step_time_median": "ms",
    "step_time_p99": "ms",
}

LABELS: dict[str, str] = {
    "duration": "simulated time",
    "tracking_steps": "steps with a moving reference",
    "rms_error": "RMS position error while tracking",
    **{f"rms_error_{a}": f"  RMS error in {a}" for a in _POS},
    "rms_error_steady": f"RMS position error, {STEADY_START:g} s to the reference's end",
    **{f"rms_error_steady_{a}": f"  steady RMS error in {a}" for a in _POS},
    **{f"docking_error_{d}": f"mean |error| in {d}, final {DOCKING_WINDOW:g} s" for d in _DOF},
    **{f"input_rate_{d}": f"mean |tau_{d}(k) - tau_{d}(k-1)|, final {DOCKING_WINDOW:g} s"
       for d in _TAU},
    "violation_tau_force": "largest violation of |X|,|Y|,|Z| <= tau_max",
    "violation_tau_moment": "largest violation of |K|,|M|,|N| <= tau_max",
    "violation_velocity": "largest violation of |u|,|v|,|w| <= velocity_max",
    "violation_theta": "largest violation of |theta| <= theta_max",
    "violation_workspace": "largest distance of the position outside the workspace",
    "clearance_min": "smallest clearance, hull sphere to an obstacle's surface",
    "violation_margin": "largest intrusion into the margin (margin - clearance)",
    "time_in_margin": f"time more than {MARGIN_TOL * 1e3:g} mm inside the margin",
    "slack_max": "largest slack of the obstacle rows",
    "stall_time": f"time below {STALL_SPEED:g} m/s within {NEAR_CLEARANCE:g} m of an "
                  f"obstacle, {STALL_LAG:g} m or more from y^d",
    "stall_time_encounter_max": "  the most in one encounter",
    "encounters": f"encounters (stretches within {NEAR_CLEARANCE:g} m of an obstacle)",
    "path_length": "path length",
    "path_length_reference": "  the reference's (y^d)",
    "path_length_extra": "  extra path length (path - reference)",
    "path_length_extra_share": "  extra path length, share of the reference's",
    "stuck_time": "time flagged stuck at an obstacle",
    "stuck_events": "stuck events",
    "obstacle_status": "obstacles: status at the end",
    "violation_thrust": "largest violation of the thruster bounds the controller had",
    "thrust_saturated": "share of steps with a thruster at a bound",
    "thrust_energy": "sum of |F_i(k)| Ts over thrusters and steps",
    "final_position_error": "position error (distance to y^d) at the last step",
    "final_attitude_error": "attitude error at the last step (norm, angles wrapped)",
    "fallbacks": "fallback steps, all QPs",
    "degraded_steps": "degraded steps (input held)",
    "step_time_median": "controller step time, median",
    "step_time_p99": "controller step time, 99th percentile",
}


def _excess(values: np.ndarray, bound: np.ndarray) -> float:
    """Largest ``|values| - bound`` over rows and columns, 0 when within (NaN rows ignored)."""
    over = np.abs(values) - bound
    over = over[np.isfinite(over)]
    return float(max(0.0, over.max())) if over.size else 0.0


def tracking_rows(desired: np.ndarray) -> np.ndarray:
    """Rows ``k >= 1`` where the desired output changed since row ``k - 1``.

    Parameters
    ----------
    desired : (n, 6) array
        ``y^d(k)``, m and rad.

    Returns
    -------
    (n,) bool array
    """
    moving = np.zeros(len(desired), dtype=bool)
    if len(desired) > 1:
        moving[1:] = np.any(np.abs(np.diff(desired, axis=0)) > MOVE_TOL, axis=1)
    return moving


def steady_rows(time: np.ndarray, desired: np.ndarray) -> np.ndarray:
    """Rows from `STEADY_START` seconds after the start until the last row on which the
    reference moves (`tracking_rows`: the docking transition counts as moving).

    Parameters
    ----------
    time : (n,) array
        s.
    desired : (n, 6) array
        ``y^d(k)``, m and rad.

    Returns
    -------
    (n,) bool array
        All False when the reference never moves after `STEADY_START`.
    """
    moving = tracking_rows(desired)
    rows = np.zeros(len(desired), dtype=bool)
    if moving.any():
        last = int(np.flatnonzero(moving)[-1])
        rows[: last + 1] = True
        rows &= time >= time[0] + STEADY_START - 1e-9
    return rows


def _rms(pos: np.ndarray) -> tuple[float, np.ndarray]:
    """RMS of the Euclidean distance and per axis of (m, 3) errors (NaN when m = 0)."""
    if not len(pos):
        return math.nan, np.full(3, np.nan)
    return float(np.sqrt(np.mean(np.sum(pos**2, axis=1)))), np.sqrt(np.mean(pos**2, axis=0))


def pose_errors(result: SimulationResult,
                rows: slice = slice(None)) -> tuple[np.ndarray, np.ndarray]:
    """``eta - y^d`` (n, 6), m and rad, angles wrapped, and the rows where both are finite
    (n,) bool; of the rows ``rows`` only when given (the live view asks for one)."""
    eta, desired = result.eta[rows], result.desired[rows]
    valid = np.all(np.isfinite(eta), axis=1) & np.all(np.isfinite(desired), axis=1)
    err = eta - desired
    err[:, 3:] = wrap_angle(err[:, 3:])
    return err, valid


def summarize(result: SimulationResult) -> dict[str, Any]:
    """Summary numbers of one run.

    Parameters
    ----------
    result : SimulationResult
        With ``metadata["limits"]`` (``tau_max``, ``velocity_max``, ``theta_max``) and
        ``metadata["workspace"]`` (or None) as `auvctl.run.run_scenario` and
        `auvctl.log.read_log` fill them.

    Returns
    -------
    dict
        Keys of `UNITS`, plus ``fallbacks_<qp>`` per QP and ``complete``:

        - ``rms_error`` and ``rms_error_{x,y,z}``: RMS of the position error
          ``eta - y^d`` over the rows where the reference moves (`tracking_rows`), m;
          ``rms_error`` is the RMS of the Euclidean distance. NaN if the reference never
          moves.
        - ``rms_error_steady`` and ``rms_error_steady_{x,y,z}``: the same over every row
          from `STEADY_START` s after the start until the reference stops moving
          (`steady_rows`), the TRUE position against ``y^d``, m; NaN if there are none.
        - ``docking_error_{x..psi}``: mean ``|eta - y^d|`` over the final
          `DOCKING_WINDOW` seconds (angles wrapped), m and rad.
        - ``input_rate_{X..N}``: mean ``|tau(k) - tau(k-1)|`` over the rows of the final
          `DOCKING_WINDOW` seconds (``tau(-1) = 0``), N and N m: the input chatter.
        - ``violation_*``: largest amount by which a bound is exceeded, 0 when within;
          the input groups are forces and moments, the workspace one is the vehicle
          position outside the box (NaN when the scenario has no box).
        - ``fallbacks``: steps on which any QP's answer was replaced, each counted once
          (`SimulationResult.fallback_steps`); ``fallbacks_<qp>``: per QP.
        - ``violation_tau_*`` use the planned input ``tau - tau_clipped``.
        - ``degraded_steps``: steps with no plan left (input held).
        - ``step_time_median``, ``step_time_p99``: controller wall time per step, ms.
        - for a vehicle with thrusters, `thruster_metrics` (``violation_tau_*`` are then
          NaN: no box on ``tau`` applies).
        - for a run with obstacles (``metadata["obstacles"]``), `obstacle_metrics`.
    """
    limits = result.metadata["limits"]
    workspace = result.metadata.get("workspace")
    out: dict[str, Any] = {"complete": bool(result.complete)}
    n = result.n
    err, valid = pose_errors(result)
    out["duration"] = float(result.time[-1] - result.time[0]) if n else 0.0

    moving = tracking_rows(result.desired) & valid
    out["tracking_steps"] = int(moving.sum())
    out["rms_error"], rms = _rms(err[moving, :3])
    for a, v in zip(_POS, rms, strict=True):
        out[f"rms_error_{a}"] = float(v)
    steady = steady_rows(result.time, result.desired) & valid if n else valid
    out["rms_error_steady"], rms = _rms(err[steady, :3])
    for a, v in zip(_POS, rms, strict=True):
        out[f"rms_error_steady_{a}"] = float(v)

    final = valid & (result.time >= result.time[-1] - DOCKING_WINDOW) if n else valid
    dock = np.mean(np.abs(err[final]), axis=0) if final.any() else np.full(6, np.nan)
    for d, v in zip(_DOF, dock, strict=True):
        out[f"docking_error_{d}"] = float(v)

    dtau = np.abs(np.diff(result.tau, axis=0, prepend=np.zeros((1, 6))))
    rows = final & np.all(np.isfinite(dtau), axis=1)
    rate = np.mean(dtau[rows], axis=0) if rows.any() else np.full(6, np.nan)
    for d, v in zip(_TAU, rate, strict=True):
        out[f"input_rate_{d}"] = float(v)

    # none with thrusters (auvctl.run.limits_metadata): their bounds, thruster_metrics
    tau_max = np.asarray(limits.get("tau_max", [math.inf] * 6), dtype=float)
    # the input as planned, before the clip of a solver-tolerance overshoot
    tau = result.tau_unclipped
    out["violation_tau_force"] = _excess(tau[:, :3], tau_max[:3])
    out["violation_tau_moment"] = _excess(tau[:, 3:], tau_max[3:])
    out["violation_velocity"] = _excess(result.nu[:, :3],
                                        np.asarray(limits["velocity_max"], dtype=float))
    out["violation_theta"] = _excess(result.eta[:, 4:5], float(limits["theta_max"]))
    if workspace is None:
        out["violation_workspace"] = math.nan
    else:
        lo, hi = workspace_bounds(workspace)
        p = result.eta[valid, :3]
        outside = np.maximum(lo - p, p - hi)  # > 0 on the wrong side of a face
        out["violation_workspace"] = float(max(0.0, outside.max())) if len(p) else 0.0

    counts = result.fallback_count()
    out["fallbacks"] = result.fallback_steps()
    for qp, c in counts.items():
        out[f"fallbacks_{qp}"] = c
    out["degraded_steps"] = int(np.count_nonzero(result.degraded))

    st = np.asarray(result.step_time, dtype=float) * 1e3
    out["step_time_median"] = float(np.median(st)) if n else math.nan
    out["step_time_p99"] = float(np.percentile(st, 99)) if n else math.nan
    if result.thrust is not None:
        out["violation_tau_force"] = out["violation_tau_moment"] = math.nan
        out.update(thruster_metrics(result))
        out.update(fault_metrics(result, err, valid))
    if (result.metadata or {}).get("obstacles"):
        out.update(obstacle_metrics(result))
    return out


def run_obstacles(result: SimulationResult) -> tuple[list[Obstacle], float, float] | None:
    """A run's obstacles, hull radius and margin (m) from ``metadata["obstacles"]``
    (`auvctl.run.obstacle_metadata`, or a log's ``/obstacles``); None without."""
    meta = (result.metadata or {}).get("obstacles")
    if not meta:
        return None
    settings = [ObstacleSettings.model_validate(o) for o in meta["obstacles"]]
    return obstacles_from(settings), float(meta["hull_radius"]), float(meta["margin"])


def run_clearance(result: SimulationResult) -> np.ndarray:
    """Signed clearance (m) of the hull sphere from each obstacle per row, (n, o)
    (`auvctl.obstacles.clearance`; NaN on a row without a finite position)."""
    obstacles, hull, _ = run_obstacles(result)
    return clearance(obstacles, result.eta[:, :3], result.time, hull)


def path_length(positions: np.ndarray) -> float:
    """``sum_k |p(k) - p(k-1)|`` (m) over the finite rows of ``positions`` (n, 3)."""
    p = positions[np.all(np.isfinite(positions), axis=1)]
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def stretches(rows: np.ndarray) -> list[slice]:
    """The maximal runs of True in a (n,) bool array."""
    edges = np.diff(np.concatenate(([0], rows.astype(np.int8), [0])))
    return [slice(a, b) for a, b in zip(np.flatnonzero(edges == 1),
                                        np.flatnonzero(edges == -1), strict=True)]


def obstacle_metrics(result: SimulationResult) -> dict[str, Any]:
    """The summary numbers of a run with obstacles (`summarize` adds them).

    Parameters
    ----------
    result : SimulationResult
        With ``metadata["obstacles"]`` (`run_obstacles`) and ``metadata["Ts"]``; the
        obstacle series and the stuck events when the controller reported them.

    Returns
    -------
    dict
        - ``clearance_min``: the smallest signed clearance over rows and obstacles
          (`run_clearance`), m; negative: contact. ``violation_margin``: ``margin -
          clearance_min`` when positive, else 0, m.
        - ``time_in_margin``: ``Ts`` times the rows with some clearance more than
          `MARGIN_TOL` below the margin, s.
        - ``slack_max``: the largest slack of the obstacle rows, m (NaN: not recorded).
        - ``stall_time``: ``Ts`` times the rows with ``|nu[:3]|`` below `STALL_SPEED`
          within `NEAR_CLEARANCE` of some obstacle and at least `STALL_LAG` from ``y^d``'s
          position, s; ``encounters``: the maximal
          stretches of rows within `NEAR_CLEARANCE` of one obstacle (each obstacle's
          counted apart); ``stall_time_encounter_max``: the stall time of the encounter
          with the most, s.
        - ``path_length``, ``path_length_reference``: `path_length` of ``eta[:, :3]`` and
          of ``y^d``'s position, m; ``path_length_extra``: their difference, m;
          ``path_length_extra_share``: that over the reference's.
        - ``stuck_time``: ``Ts`` times the rows flagged stuck, s (NaN: not recorded);
          ``stuck_events``: the stuck events; ``obstacle_status``: ``"stuck since t = ..
          s"`` when the last stuck event was not followed by an unstuck one, else
          ``"clear"``; ``stuck_reason``: that event's text (``""`` when clear; in the
          summary's dict and CSV, not its table: the CLI prints the events below it).
    """
    _, _, margin = run_obstacles(result)
    Ts = float(result.metadata["Ts"])
    c = run_clearance(result)
    nearest = np.min(c, axis=1) if c.shape[1] else np.full(result.n, np.inf)
    finite = nearest[np.isfinite(nearest)]
    out: dict[str, Any] = {"clearance_min": float(finite.min()) if finite.size else math.nan}
    out["violation_margin"] = (max(0.0, margin - out["clearance_min"]) if finite.size
                               else math.nan)
    out["time_in_margin"] = Ts * int(np.count_nonzero(finite < margin - MARGIN_TOL))
    slack = result.obstacle_slack
    out["slack_max"] = (float(max(0.0, np.nanmax(slack))) if slack is not None and slack.size
                        else math.nan)
    lag = np.linalg.norm(result.desired[:, :3] - result.eta[:, :3], axis=1)
    slow = ((np.linalg.norm(result.nu[:, :3], axis=1) < STALL_SPEED)  # NaN rows: False
            & (lag >= STALL_LAG))
    near = c < NEAR_CLEARANCE
    out["stall_time"] = Ts * int(np.count_nonzero(slow & near.any(axis=1)))
    stalls = [int(np.count_nonzero(slow[run])) for i in range(c.shape[1])
              for run in stretches(near[:, i])]
    out["stall_time_encounter_max"] = Ts * max(stalls, default=0)
    out["encounters"] = len(stalls)
    out["path_length"] = path_length(result.eta[:, :3])
    out["path_length_reference"] = path_length(result.desired[:, :3])
    out["path_length_extra"] = out["path_length"] - out["path_length_reference"]
    ref = out["path_length_reference"]
    out["path_length_extra_share"] = out["path_length_extra"] / ref if ref > 0 else math.nan
    stuck = result.obstacle_stuck
    out["stuck_time"] = Ts * int(np.count_nonzero(stuck)) if stuck is not None else math.nan
    out.update(stuck_status(result))
    return out


def stuck_status(result: SimulationResult) -> dict[str, Any]:
    """``stuck_events``, ``obstacle_status`` and ``stuck_reason`` (`obstacle_metrics`)
    from the run's stuck and unstuck events."""
    events = [e for e in result.events if e.kind in (STUCK_KIND, UNSTUCK_KIND)]
    last = events[-1] if events else None
    stuck = last is not None and last.kind == STUCK_KIND
    return {"stuck_events": sum(e.kind == STUCK_KIND for e in events),
            "obstacle_status": f"stuck since t = {last.time:g} s" if stuck else "clear",
            "stuck_reason": last.text if stuck else ""}


def controller_bounds(result: SimulationResult) -> tuple[np.ndarray, np.ndarray]:
    """The thruster bounds the controller had on each row, (n, m) arrays, N: the vehicle
    file's (``metadata["thrusters"]``), narrowed from its step on by each known fault
    (``metadata["faults"]``)."""
    from auvctl.faults import faults_from

    table = result.metadata["thrusters"]
    n = result.n
    lo = np.tile(np.asarray(table["f_min"], dtype=float), (n, 1))
    hi = np.tile(np.asarray(table["f_max"], dtype=float), (n, 1))
    Ts = float(result.metadata["Ts"])
    for f in faults_from(result.metadata.get("faults", [])):
        if f.known:
            rows = np.arange(n) >= f.step(Ts)
            lo[rows, f.index], hi[rows, f.index] = f.lo, f.hi
    return lo, hi


def thruster_metrics(result: SimulationResult) -> dict[str, Any]:
    """The summary numbers of a run with thrusters (`summarize` adds them, and
    `fault_metrics`).

    Parameters
    ----------
    result : SimulationResult
        With ``thrust``, and ``metadata`` holding ``thrusters``, ``faults`` and ``Ts``.

    Returns
    -------
    dict
        - ``violation_thrust``: largest amount by which the planned command
          ``thrust - thrust_clipped`` exceeds the bounds the controller had
          (`controller_bounds`), N; 0 when within.
        - ``thrust_saturated``: share of the rows with a thruster within `AT_BOUND_TOL`
          of its range from one of those bounds (a thruster whose bounds are one point,
          a dead one, does not count).
        - ``thrust_rate_T1..Tn``: mean ``|F_i(k) - F_i(k-1)|`` over the run
          (``F(-1) = 0``), N.
        - ``thrust_energy``: ``sum_k sum_i |F_i(k)| Ts``, N s.
    """
    F = np.asarray(result.thrust, dtype=float)
    table = result.metadata["thrusters"]
    rows = np.all(np.isfinite(F), axis=1)
    lo, hi = controller_bounds(result)
    planned = F if result.thrust_clipped is None else F - result.thrust_clipped
    over = np.maximum(planned - hi, lo - planned)[rows]
    out: dict[str, Any] = {"violation_thrust": float(max(0.0, over.max())) if over.size
                           else 0.0}
    at = _at_bound(result, F, lo, hi)
    out["thrust_saturated"] = (float(np.mean(np.any(at[rows], axis=1))) if rows.any()
                               else math.nan)
    rate = _mean_increment(F, np.ones(len(F), dtype=bool))
    for name, v in zip(table["names"], rate, strict=True):
        out[f"thrust_rate_{name}"] = float(v)
    out["thrust_energy"] = float(np.abs(F[rows]).sum() * float(result.metadata["Ts"]))
    return out


def _at_bound(result: SimulationResult, F: np.ndarray, lo: np.ndarray, hi: np.ndarray
              ) -> np.ndarray:
    """(n, m) bool: thruster ``i`` within `AT_BOUND_TOL` of its range from one of the
    bounds ``lo``, ``hi`` the controller had on that row (not when they are one point)."""
    table = result.metadata["thrusters"]
    tol = AT_BOUND_TOL * (np.asarray(table["f_max"]) - np.asarray(table["f_min"]))
    return ((np.abs(F - lo) <= tol) | (np.abs(F - hi) <= tol)) & (hi > lo)


def _mean_increment(F: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Mean ``|F_i(k) - F_i(k-1)|`` (``F(-1) = 0``) over the given rows with finite
    increments, per column; NaN where there are none."""
    dF = np.abs(np.diff(F, axis=0, prepend=np.zeros((1, F.shape[1]))))
    ok = rows & np.all(np.isfinite(dF), axis=1)
    return dF[ok].mean(axis=0) if ok.any() else np.full(F.shape[1], np.nan)


def window_metrics(result: SimulationResult, t0: float, t1: float = math.inf
                   ) -> dict[str, float]:
    """Errors and thruster activity over the rows with ``t0 <= t_k <= t1``: a stretch of a
    run chosen by the reader (the steady part of a trajectory, the final seconds of a hold),
    where `summarize` has fixed windows.

    Parameters
    ----------
    result : SimulationResult
        For the thruster keys, with ``thrust`` and ``metadata`` as `thruster_metrics`
        needs (without thrusters they are left out).
    t0, t1 : float
        The window, s (within 1e-9 s: a time written in decimal keeps its row).

    Returns
    -------
    dict
        NaN where the window has no valid row:

        - ``rms_position_error``: RMS of the distance ``|eta_xyz - y^d_xyz|``, m (TRUE
          position);
        - ``max_position_error``, ``max_attitude_error``: the largest distance, m, and
          the largest norm of the wrapped angle errors, rad (as `fault_metrics`' keys);
        - ``mean_error_{x..psi}``, ``max_error_{x..psi}``: mean and largest
          ``|eta - y^d|`` per degree of freedom (angles wrapped), m and rad;
        - ``thrust_rate_max``: the largest over thrusters of the mean
          ``|F_i(k) - F_i(k-1)|`` over the window's rows (``F(-1) = 0``), N;
        - ``thrust_saturated``: share of the window's rows with a thruster at a bound the
          controller had (as `thruster_metrics`' key of that name).
    """
    err, valid = pose_errors(result)
    rows = (result.time >= t0 - 1e-9) & (result.time <= t1 + 1e-9)
    e = np.abs(err[rows & valid])
    out: dict[str, float] = {"rms_position_error": _rms(err[rows & valid, :3])[0]}
    for what, cols in (("position", slice(0, 3)), ("attitude", slice(3, 6))):
        out[f"max_{what}_error"] = (float(np.linalg.norm(e[:, cols], axis=1).max())
                                    if len(e) else math.nan)
    for j, d in enumerate(_DOF):
        out[f"mean_error_{d}"] = float(e[:, j].mean()) if len(e) else math.nan
        out[f"max_error_{d}"] = float(e[:, j].max()) if len(e) else math.nan
    if result.thrust is not None:
        F = np.asarray(result.thrust, dtype=float)
        rate = _mean_increment(F, rows)
        out["thrust_rate_max"] = float(np.max(rate))
        lo, hi = controller_bounds(result)
        at = np.any(_at_bound(result, F, lo, hi), axis=1)[rows & np.all(np.isfinite(F),
                                                                        axis=1)]
        out["thrust_saturated"] = float(np.mean(at)) if at.size else math.nan
    return out


def fault_metrics(result: SimulationResult, err: np.ndarray, valid: np.ndarray
                  ) -> dict[str, float]:
    """The transient after each thruster fault (``metadata["faults"]``) and the final
    error; empty without faults.

    Parameters
    ----------
    result : SimulationResult
    err : (n, 6) array
        ``eta - y^d``, angles wrapped, m and rad.
    valid : (n,) bool array
        Rows with a finite state and reference.

    Returns
    -------
    dict
        ``fault<j>_max_position_error``, ``fault<j>_max_attitude_error`` for the ``j``-th
        fault (from 1, the scenario's order): the largest position error (the distance
        of ``eta_xyz`` to ``y^d_xyz``, m) and attitude error (the norm of the wrapped
        angle errors, rad) from the step it struck on; ``final_position_error``,
        ``final_attitude_error`` on the last valid row.
    """
    from auvctl.faults import faults_from

    faults = faults_from(result.metadata.get("faults", []))
    if not faults:
        return {}
    pos = np.linalg.norm(err[:, :3], axis=1)
    att = np.linalg.norm(err[:, 3:], axis=1)
    Ts = float(result.metadata["Ts"])
    out: dict[str, float] = {}
    for j, f in enumerate(faults, start=1):
        after = valid & (np.arange(result.n) >= f.step(Ts))
        for what, e in (("position", pos), ("attitude", att)):
            out[f"fault{j}_max_{what}_error"] = float(e[after].max()) if after.any() \
                else math.nan
    last = np.flatnonzero(valid)
    out["final_position_error"] = float(pos[last[-1]]) if last.size else math.nan
    out["final_attitude_error"] = float(att[last[-1]]) if last.size else math.nan
    return out


#: ``fault<j>_<what>``: the per-fault keys of `thruster_metrics`
_FAULT_KEY = re.compile(r"fault(\d+)_max_(position|attitude)_error")


def unit(key: str) -> str:
    """Unit of a `summarize` key (``""`` for counts)."""
    if key.startswith("thrust_rate_"):
        return "N"
    m = _FAULT_KEY.fullmatch(key)
    if m:
        return "m" if m.group(2) == "position" else "rad"
    return UNITS.get(key, "")


def label(key: str) -> str:
    """Words for a `summarize` key."""
    if key.startswith("fallbacks_"):
        return f"  fallback steps, {key.removeprefix('fallbacks_')}"
    if key.startswith("thrust_rate_"):
        name = key.removeprefix("thrust_rate_")
        return f"  mean |F_{name}(k) - F_{name}(k-1)|"
    m = _FAULT_KEY.fullmatch(key)
    if m:
        return f"largest {m.group(2)} error after fault {m.group(1)}"
    return LABELS.get(key, key)


def _insert_after(order: list[str], key: str, extra: list[str]) -> None:
    """Put ``extra`` right after ``key`` in ``order`` (at the end when it is absent)."""
    i = order.index(key) + 1 if key in order else len(order)
    order[i:i] = extra


def summary_rows(summary: dict[str, Any]) -> list[tuple[str, str, str]]:
    """``(label, value, unit)`` rows of a summary, in a reading order, for a table."""
    order = [k for k in UNITS if k in summary]
    # the keys named per thruster, per fault, per QP, after their fixed neighbour
    _insert_after(order, "thrust_saturated",
                  [k for k in summary if k.startswith("thrust_rate_")])
    _insert_after(order, "thrust_energy", [k for k in summary if _FAULT_KEY.fullmatch(k)])
    _insert_after(order, "fallbacks", sorted(k for k in summary if k.startswith("fallbacks_")))
    rows = []
    for key in order:
        v = summary[key]
        if isinstance(v, float) and math.isnan(v):
            text = "—"
        elif isinstance(v, float):
            text = f"{v:.4g}" if v != 0 else "0"
        else:
            text = str(v)
        rows.append((label(key), text, unit(key)))
    return rows
