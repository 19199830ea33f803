"""Summary numbers of a run: tracking and docking errors, constraint violations, fallbacks
and controller timing.

`summarize` returns a flat dict of plain numbers (one CSV column per key in a sweep);
`UNITS` and `LABELS` say what each key means, `summary_rows` lays them out for a table.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from auvctl.controller.settings import workspace_bounds
from auvctl.kinematics import ETA_COLUMNS, wrap_angle
from auvctl.simulator import SimulationResult

#: the final stretch of a run over which the docking error is averaged, s
DOCKING_WINDOW = 30.0
#: the start-up excluded from the steady-state tracking error, s
STEADY_START = 30.0
#: a reference component "moves" when it changes by more than this between rows (m, rad)
MOVE_TOL = 1e-12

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
    """
    limits = result.metadata["limits"]
    workspace = result.metadata.get("workspace")
    out: dict[str, Any] = {"complete": bool(result.complete)}
    n = result.n
    valid = np.all(np.isfinite(result.eta), axis=1) & np.all(np.isfinite(result.desired), axis=1)
    out["duration"] = float(result.time[-1] - result.time[0]) if n else 0.0

    err = result.eta - result.desired
    err[:, 3:] = wrap_angle(err[:, 3:])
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

    tau_max = np.asarray(limits["tau_max"], dtype=float)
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
    return out


def unit(key: str) -> str:
    """Unit of a `summarize` key (``""`` for counts)."""
    return UNITS.get(key, "")


def label(key: str) -> str:
    """Words for a `summarize` key."""
    if key.startswith("fallbacks_"):
        return f"  fallback steps, {key.removeprefix('fallbacks_')}"
    return LABELS.get(key, key)


def summary_rows(summary: dict[str, Any]) -> list[tuple[str, str, str]]:
    """``(label, value, unit)`` rows of a summary, in a reading order, for a table."""
    order = [k for k in UNITS if k in summary]
    i = order.index("fallbacks") + 1 if "fallbacks" in order else len(order)
    order[i:i] = sorted(k for k in summary if k.startswith("fallbacks_"))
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
