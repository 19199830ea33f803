"""The bench's own cases among obstacles: Case 1 with pillars placed so that a given
number of them is within reach of the horizon at most steps.

``case1_pillars3`` and ``case1_pillars10`` are ``case1_obstacles`` (the spiral, the
docking) with its obstacles replaced by vertical pillars spanning every depth:

- a ring about the spiral's axis, inside its circle (radius 10 m) by 4.5 m (3) or 4 m
  (10), of equal spacing: the vehicle on the circle has the pillars within
  ``D = reach + hull_radius + margin + radius`` of its position in reach (``reach``: the
  horizon at the norm of the velocity bounds, 3.74 m), which on the ring is an arc of
  angle ``W = 2 acos((10^2 + r^2 - D^2) / (2 10 r))``; the ring holds ``round(2 pi n / W)``
  pillars, so that ``W`` spans ``n`` spacings;
- ``n`` pillars round the docking pose, 4.5 m from it on the half circle beyond it (away
  from the spiral's end it comes from), for the approach's last metres and the hold.

The pillars stay clear of the path (the ring 2.3 m or 2.0 m of clearance beyond the
inflated surface; the docking line passes between the pose's pillars), so the runs do
what Case 1 does and the rows are mostly inactive: the step times show what the rows cost.
``avoidance.max_in_reach`` is 4 (the default) for 3 and 10 for 10; the solver is the
default (Clarabel on the sparse QPs through CVXPY; ``--set solver.preset=fast`` or the
bench's variants for the others). `auvctl.bench.run.in_reach_counts` counts, per replayed
row, how many obstacles are in reach.
"""

from __future__ import annotations

import math

import numpy as np

from auvctl.scenario import LoadedScenario, resolve_scenario_path, scenario_from_dict
from auvctl.validation import read_toml

#: the cases: name -> (pillars in reach, the ring's radius (m), the pillars' radius (m))
PILLAR_CASES: dict[str, tuple[int, float, float]] = {
    "case1_pillars3": (3, 5.5, 0.5),
    "case1_pillars10": (10, 6.0, 0.3),
}
#: the scenario the cases are made from
BASE = "case1_obstacles"
#: the spiral's radius about its axis (x = y = 0), m
SPIRAL_RADIUS = 10.0
#: the pose's pillars' distance from the docking pose, m
POSE_DISTANCE = 4.5


def _ring(n: int, ring: float, D: float) -> list[list[float]]:
    """The ring's pillars' centres (x, y), m: ``n`` spacings in the arc within ``D``."""
    R = SPIRAL_RADIUS
    W = 2.0 * math.acos((R * R + ring * ring - D * D) / (2.0 * R * ring))
    count = round(2.0 * math.pi * n / W)
    a = 2.0 * math.pi * np.arange(count) / count
    return np.round(np.column_stack((ring * np.sin(a), ring * np.cos(a))), 4).tolist()


def _round_the_pose(n: int, pose: np.ndarray, start: np.ndarray) -> list[list[float]]:
    """``n`` pillars' centres (x, y), m, on the half circle beyond the docking ``pose``
    (from the side away from ``start``), `POSE_DISTANCE` from it."""
    u = pose - start
    u /= np.linalg.norm(u)
    v = np.array([-u[1], u[0]])
    angles = np.linspace(-0.5 * math.pi, 0.5 * math.pi, n) if n > 1 else np.zeros(1)
    pts = pose + POSE_DISTANCE * (np.cos(angles)[:, None] * u + np.sin(angles)[:, None] * v)
    return np.round(pts, 4).tolist()


def pillar_case(name: str, overrides: list[str] | None = None) -> LoadedScenario:
    """The bench case ``name`` (`PILLAR_CASES`) with ``overrides`` on top.

    Raises
    ------
    KeyError
        ``name`` is not a case.
    """
    n, ring, radius = PILLAR_CASES[name]
    data = read_toml(resolve_scenario_path(BASE))
    base = scenario_from_dict(data, BASE).scenario
    ref = base.reference
    # the spiral's end (t_end) and the docking pose: the line the vehicle docks along
    a_end = ref.omega * ref.t_end
    start = SPIRAL_RADIUS * np.array([math.sin(a_end), math.cos(a_end)])
    pose = np.asarray(ref.docking.pose[:2], dtype=float)
    from auvctl.vehicle import load_vehicle

    hull = float(load_vehicle(base.vehicle).spec.hull_radius)
    reach = (base.controller.N * base.simulation.Ts
             * float(np.linalg.norm(base.limits.velocity_max)))
    D = reach + hull + base.avoidance.margin + radius
    centres = _ring(n, ring, D) + _round_the_pose(n, pose, start)
    avoidance = dict(data.get("avoidance", {}))
    data["name"] = name
    data["description"] = (f"Case 1 among {len(centres)} pillars, {n} of them in reach at "
                           "most steps (the bench's case, auvctl.bench.cases)")
    data["obstacles"] = [{"shape": "cylinder", "center": c, "radius": radius}
                         for c in centres]
    avoidance["max_in_reach"] = max(4, n)
    data["avoidance"] = avoidance
    return scenario_from_dict(data, f"{name} (the bench's case from {BASE})", overrides or [])
