"""Obstacles in the water: a scenario's ``[[obstacles]]`` tables and ``[avoidance]``
settings (docs/obstacles.md), their geometry, and the checks before a run.

An obstacle is a sphere or a vertical cylinder (optionally cut to a depth range
``z_range``) that moves at a constant velocity (default at rest). The controller keeps
the vehicle's *hull sphere* (radius ``hull_radius`` of the vehicle file, centred on the
body origin, the point ``eta[:3]`` the controller tracks) outside the obstacle grown by
``hull_radius + margin``: the *inflated* obstacle. `auvctl.controller.obstacle_rows`
turns that into the QPs' rows.

The signed clearance of a position is the distance from the hull sphere to the
obstacle's surface (negative: in contact).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Annotated, Literal, NamedTuple

import numpy as np
from pydantic import Field, NonNegativeFloat, PositiveFloat, PositiveInt, model_validator

from auvctl.kinematics import Array
from auvctl.validation import KeyedValueError, StrictModel, Vec3

if TYPE_CHECKING:
    from auvctl.scenario import Scenario

#: the default margin between the hull sphere and an obstacle, m
DEFAULT_MARGIN = 0.3


class ObstacleSettings(StrictModel):
    """One ``[[obstacles]]`` table of a scenario."""

    shape: Literal["sphere", "cylinder"]
    """A sphere, or a vertical cylinder (its axis along NED z)."""
    center: Annotated[list[float], Field(min_length=2, max_length=3)]
    """m, NED, at ``t = 0``: a sphere's centre (3 entries); a cylinder's axis ``[x, y]``
    (a third entry, if given, is not used)."""
    radius: PositiveFloat
    """m"""
    velocity: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    """m/s, NED, constant (a cylinder's vertical entry moves its ``z_range``)."""
    z_range: Annotated[list[float], Field(min_length=2, max_length=2)] | None = None
    """``[z_top, z_bottom]``, m (NED, ``z_top < z_bottom``): the depths a cylinder spans;
    none: every depth. Only for a cylinder."""

    @model_validator(mode="after")
    def _shape_keys(self) -> ObstacleSettings:
        if self.shape == "sphere" and len(self.center) != 3:
            raise KeyedValueError("center", "a sphere's centre has three entries [x, y, z] m")
        if self.z_range is not None:
            if self.shape != "cylinder":
                raise KeyedValueError("z_range", "only for a cylinder")
            if not self.z_range[0] < self.z_range[1]:
                raise KeyedValueError("z_range", f"{self.z_range}: [z_top, z_bottom] with "
                                      "z_top < z_bottom (NED: z grows downwards)")
        return self


class AvoidanceSettings(StrictModel):
    """``[avoidance]``: how the QPs keep clear of the ``[[obstacles]]`` (read only when
    there are obstacles)."""

    margin: NonNegativeFloat = DEFAULT_MARGIN
    """m, kept between the hull sphere and every obstacle's surface."""
    max_in_reach: PositiveInt = 4
    """The row block's size: at most this many obstacles (the nearest in reach within
    the horizon) carry rows in a step; a fixed size, so no problem is recompiled."""
    slack_weight: PositiveFloat = 1e3
    """The exact L1 penalty on each obstacle's slack, per m, in the QPs' scaled costs
    (docs/obstacles.md#slack): larger than any multiplier of the rows."""
    slack_quadratic: PositiveFloat = 1.0
    """The small quadratic penalty on each slack, per m^2, in the same units (keeps the
    Hessian positive definite)."""


@dataclass(frozen=True)
class Obstacle:
    """An obstacle as the controller and the metrics use it.

    Attributes
    ----------
    shape : {"sphere", "cylinder"}
    center : (3,) array
        m, NED, at ``t = 0`` (a cylinder's z entry is 0 and unused).
    radius : float
        m
    velocity : (3,) array
        m/s, NED.
    z_range : (2,) array
        ``[z_top, z_bottom]`` of a cylinder at ``t = 0``, m (``[-inf, inf]``: every
        depth); unused for a sphere.
    """

    shape: str
    center: Array
    radius: float
    velocity: Array
    z_range: Array

    @classmethod
    def from_settings(cls, o: ObstacleSettings) -> Obstacle:
        c = np.zeros(3)
        c[: 3 if o.shape == "sphere" else 2] = o.center[: 3 if o.shape == "sphere" else 2]
        z = (np.array([-np.inf, np.inf]) if o.z_range is None
             else np.asarray(o.z_range, dtype=float))
        return cls(o.shape, c, float(o.radius), np.asarray(o.velocity, dtype=float), z)

    @property
    def moving(self) -> bool:
        return bool(np.any(self.velocity != 0.0))

    def center_at(self, t: float | Array) -> Array:
        """The centre at time(s) ``t`` (s): (3,), or (len(t), 3)."""
        t = np.asarray(t, dtype=float)
        return self.center + t[..., None] * self.velocity

    def offset(self, p: Array, t: float | Array) -> Array:
        """``p - c(t)`` (m), horizontal only for a cylinder; ``p``: (..., 3)."""
        d = np.asarray(p, dtype=float) - self.center_at(t)
        if self.shape == "cylinder":
            d = d.copy()
            d[..., 2] = 0.0
        return d

    def in_depth(self, z: float | Array, t: float | Array, grow: float) -> Array:
        """Whether depth ``z`` (m) lies within a cylinder's span grown by ``grow`` (m) at
        both ends (always True for a sphere or an unbounded cylinder)."""
        if self.shape == "sphere":
            return np.ones(np.shape(z), dtype=bool)
        dz = np.asarray(t, dtype=float) * self.velocity[2]
        return ((np.asarray(z) >= self.z_range[0] + dz - grow)
                & (np.asarray(z) <= self.z_range[1] + dz + grow))

    def distance(self, p: Array, t: float | Array) -> Array:
        """Signed distance (m) from ``p`` to the surface (negative inside). For a cylinder
        cut to a depth range, the distance to the finite solid."""
        d = np.linalg.norm(self.offset(p, t), axis=-1) - self.radius
        if self.shape == "sphere" or not np.all(np.isfinite(self.z_range)):
            return d
        dz = np.asarray(t, dtype=float) * self.velocity[2]
        z = np.asarray(p, dtype=float)[..., 2]
        # beyond the caps: the distance to the disc, inside: the larger of the two
        h = np.maximum(self.z_range[0] + dz - z, z - self.z_range[1] - dz)
        outside = np.hypot(np.maximum(d, 0.0), np.maximum(h, 0.0))
        return np.where((d > 0) | (h > 0), outside, np.maximum(d, h))


@dataclass(frozen=True)
class ObstacleStep:
    """What the controller did about the obstacles at one step (`ControlStep.obstacles`).

    Attributes
    ----------
    slots : (K,) int array
        The obstacle (its index in ``[[obstacles]]``) of each slot of the row block, -1 for
        an unused slot (``K = avoidance.max_in_reach``).
    active_rows : (K,) int array
        Per slot, how many of its ``N`` rows hold with equality (within 1e-6 m) in the
        applied plan: the stages at which the plan touches the inflated obstacle.
    slack : (K,) array
        The MPC's slack per slot, m (0 for an unused slot).
    aim : (3,) array
        The position the governor aimed at, m (NED): ``y^d``'s, or the look-ahead point
        round an obstacle in the way.
    stuck : bool
        The vehicle is slow against an obstacle's rows while its error does not shrink.
    reason : str
        Why it is stuck (``""``: it is not).
    """

    slots: Array
    active_rows: Array
    slack: Array
    aim: Array
    stuck: bool = False
    reason: str = ""

    @property
    def pressing(self) -> list[int]:
        """The obstacles (indices) whose rows hold in the plan (`pressing_obstacles`)."""
        return pressing_obstacles(self.slots, self.active_rows, self.slack)


#: a slot's slack above this (m) counts its obstacle as pressing on the plan
PRESSING_SLACK = 1e-6


def pressing_obstacles(slots: Array, active_rows: Array, slack: Array) -> list[int]:
    """The obstacles (their indices) of the used slots whose rows hold with equality in a
    plan or carry a slack above `PRESSING_SLACK` (``slots``, ``active_rows``, ``slack``:
    (K,) each, as `ObstacleStep`'s)."""
    return [int(i) for i, a, s in zip(slots, active_rows, slack, strict=True)
            if i >= 0 and (a > 0 or s > PRESSING_SLACK)]


class ObstacleArrays(NamedTuple):
    """The obstacles as arrays (``M`` = their number)."""

    #: centres at ``t = 0`` (M, 3), m (a cylinder's z entry 0)
    center: Array
    #: velocities (M, 3), m/s
    velocity: Array
    #: radii (M,), m
    radius: Array
    #: True for a vertical cylinder (M,)
    cylinder: Array
    #: a cylinder's depth span at ``t = 0`` (M, 2), m
    z_range: Array


def obstacle_arrays(obstacles: Sequence[Obstacle]) -> ObstacleArrays:
    """``obstacles`` as `ObstacleArrays` (C-contiguous float64, the flags bool)."""
    obs = list(obstacles)
    return ObstacleArrays(np.array([o.center for o in obs], dtype=float).reshape(-1, 3),
                          np.array([o.velocity for o in obs], dtype=float).reshape(-1, 3),
                          np.array([o.radius for o in obs], dtype=float).reshape(-1),
                          np.array([o.shape == "cylinder" for o in obs], dtype=bool
                                   ).reshape(-1),
                          np.array([o.z_range for o in obs], dtype=float).reshape(-1, 2))


class ArraysOf:
    """`obstacle_arrays` of a list of obstacles, rebuilt when the list's contents change
    (the set may be replaced at run time, in place or by another list; the obstacles
    keyed on are held, so their identities cannot be reused)."""

    def __init__(self) -> None:
        self._held: tuple[Obstacle, ...] = ()
        self._ids: list[int] = []
        self._arrays: ObstacleArrays | None = None

    def __call__(self, obstacles: Sequence[Obstacle]) -> ObstacleArrays:
        ids = list(map(id, obstacles))
        if self._arrays is None or ids != self._ids:
            self._held, self._ids = tuple(obstacles), ids
            self._arrays = obstacle_arrays(self._held)
        return self._arrays


def obstacles_from(records: Sequence[ObstacleSettings]) -> list[Obstacle]:
    """The obstacles of ``[[obstacles]]`` tables."""
    return [Obstacle.from_settings(o) for o in records]


def clearance(obstacles: Sequence[Obstacle], positions: Array, t: Array,
              hull_radius: float) -> Array:
    """Signed clearance (m) of the hull sphere at ``positions`` (T, 3) at times ``t``
    (T,), s, from each obstacle: (T, n_obstacles); negative is contact."""
    out = np.empty((len(positions), len(obstacles)))
    for i, o in enumerate(obstacles):
        out[:, i] = o.distance(positions, t) - hull_radius
    return out


def _closest_time(o: Obstacle, p: Array, t_end: float) -> float:
    """The time in ``[0, t_end]`` (s) at which the moving obstacle's centre comes
    nearest ``p`` (horizontally for a cylinder)."""
    v = o.velocity.copy()
    if o.shape == "cylinder":
        v[2] = 0.0
    vv = float(v @ v)
    if vv == 0.0:
        return 0.0
    return float(np.clip(-(o.offset(p, 0.0) @ v) / vv, 0.0, t_end))


def check_obstacle_poses(obstacles: Sequence[ObstacleSettings], start: Array,
                         goal: Array | None, hull_radius: float, margin: float,
                         t_end: float) -> None:
    """Raise a `KeyedValueError` naming the first obstacle whose inflated solid holds
    the start position (at ``t = 0``) or the docking position ``goal`` (at any time of
    the run, ``[0, t_end]`` s: the vehicle rests there).

    Parameters
    ----------
    obstacles : sequence of ObstacleSettings
    start : (3,) array
        The initial position, m.
    goal : (3,) array or None
        The docking pose's (or the held last waypoint's) position, m; None: none.
    hull_radius, margin : float
        m
    t_end : float
        The run's last time, s.
    """
    grow = hull_radius + margin
    for i, s in enumerate(obstacles):
        o = Obstacle.from_settings(s)
        if float(o.distance(start, 0.0)) < grow:
            raise KeyedValueError(f"obstacles[{i}]", "the start position "
                                  f"{_xyz(start)} m lies inside the obstacle grown by "
                                  f"hull_radius + margin = {grow:g} m")
        if goal is None:
            continue
        times = np.linspace(0.0, t_end, max(2, math.ceil(t_end / 0.1) + 1))
        tc = _closest_time(o, goal, t_end)
        d = float(np.min(o.distance(np.broadcast_to(goal, (len(times) + 1, 3)),
                                    np.append(times, tc))))
        if d < grow:
            when = "" if not o.moving else " at some time of the run"
            raise KeyedValueError(f"obstacles[{i}]", f"the docking position {_xyz(goal)} m "
                                  f"lies inside the obstacle grown by hull_radius + margin "
                                  f"= {grow:g} m{when}: the dock is blocked")


def _xyz(p: Array) -> str:
    return "[" + ", ".join(f"{v:g}" for v in np.asarray(p, dtype=float)) + "]"


# ---------------------------------------------------------------------------------------
# Gaps narrower than the vehicle on its path (a warning before a run)


#: path points (s) either side of a sampled time that a moving obstacle's gap is held to
GAP_WINDOW = 10.0


@dataclass(frozen=True)
class _Gap:
    """Where two solids (or a solid and a box face) come closest, at each of T times.

    The gap is the set of points ``q`` with ``|q_xy - mid_xy| <= rho`` and ``zlo <= q_z
    <= zhi``: a point (``rho = 0, zlo = zhi``), a vertical segment between two pillars,
    or a disc between a cut pillar's cap and a horizontal face.
    """

    width: Array  # (T,) m, surface to surface
    mid: Array  # (T, 3) m
    zlo: Array  # (T,) m
    zhi: Array  # (T,) m
    rho: Array  # (T,) m


def _span(o: Obstacle, t: Array) -> tuple[Array, Array]:
    """A cylinder's ``[z_top, z_bottom]`` at times ``t`` (every depth: +-inf)."""
    dz = t * o.velocity[2]
    return o.z_range[0] + dz, o.z_range[1] + dz


def _closest_on(o: Obstacle, p: Array, t: Array) -> Array:
    """The point of ``o``'s solid nearest ``p`` (T, 3) outside it, at times ``t``."""
    c = o.center_at(t)
    d = o.offset(p, t)
    n = np.linalg.norm(d, axis=-1, keepdims=True)
    q = c + d * np.minimum(1.0, o.radius / np.where(n > 0, n, 1.0))
    if o.shape == "cylinder":
        top, bottom = _span(o, t)
        q[:, 2] = np.clip(p[:, 2], top, bottom)
    return q


def _pair_gap(a: Obstacle, b: Obstacle, t: Array) -> _Gap:
    """The gap between obstacles ``a`` and ``b`` at times ``t`` (T,)."""
    zero = np.zeros(len(t))
    if a.shape == "cylinder" and b.shape == "cylinder":
        d = b.offset(a.center_at(t), t)  # horizontal, from b's axis to a's
        dist = np.linalg.norm(d, axis=-1)
        u = -d / np.where(dist > 0, dist, 1.0)[:, None]
        w_h = dist - a.radius - b.radius
        mid = a.center_at(t) + u * (a.radius + 0.5 * w_h)[:, None]
        (ta, ba), (tb, bb) = _span(a, t), _span(b, t)
        zlo, zhi = np.maximum(ta, tb), np.minimum(ba, bb)
        apart = zlo > zhi  # one above the other: the gap is vertical too
        width = np.where(apart, np.hypot(np.maximum(w_h, 0.0), zlo - zhi), w_h)
        zmid = 0.5 * (np.where(apart, zlo, 0.0) + np.where(apart, zhi, 0.0))
        zlo, zhi = np.where(apart, zmid, zlo), np.where(apart, zmid, zhi)
        return _Gap(width, mid, zlo, zhi, zero)
    if a.shape != "sphere":
        a, b = b, a
    c = a.center_at(t) + zero[:, None]
    q = _closest_on(b, c, t)
    d = q - c
    dist = np.linalg.norm(d, axis=-1)
    width = dist - a.radius
    mid = c + d / np.where(dist > 0, dist, 1.0)[:, None] * (a.radius + 0.5 * width)[:, None]
    return _Gap(width, mid, mid[:, 2], mid[:, 2], zero)


def _face_gap(o: Obstacle, axis: int, bound: float, inward: float, t: Array) -> _Gap | None:
    """The gap between ``o`` and the workspace face ``x_axis = bound`` (the box on its
    side ``inward``: +1 above the bound, -1 below) at times ``t``; negative where the
    obstacle is outside the box or crosses the face; None for a pillar of every depth and
    a z face (it crosses every one)."""
    zero = np.zeros(len(t))
    c = o.center_at(t) + zero[:, None]
    mid = c.copy()
    if axis < 2 or o.shape == "sphere":
        width = inward * (c[:, axis] - bound) - o.radius
        mid[:, axis] = bound + inward * 0.5 * width
        if o.shape == "sphere" or axis == 2:
            return _Gap(width, mid, mid[:, 2], mid[:, 2], zero)
        top, bottom = _span(o, t)
        return _Gap(width, mid, top + zero, bottom + zero, zero)
    top, bottom = _span(o, t)
    if not (np.all(np.isfinite(top)) and np.all(np.isfinite(bottom))):
        return None
    # a cut pillar's cap against a horizontal face: a disc of the pillar's radius
    width = inward * ((top if inward > 0 else bottom) - bound)
    mid[:, 2] = bound + inward * 0.5 * width
    return _Gap(width, mid, mid[:, 2], mid[:, 2], zero + o.radius)


def _gap_distance(gap: _Gap, k: int, p: Array) -> Array:
    """Distance (m) from points ``p`` (P, 3) to the gap at its ``k``-th time."""
    h = np.linalg.norm(p[:, :2] - gap.mid[k, :2], axis=-1) - gap.rho[k]
    v = np.maximum(gap.zlo[k] - p[:, 2], p[:, 2] - gap.zhi[k])
    return np.hypot(np.maximum(h, 0.0), np.maximum(v, 0.0))


def _narrowest_near(gap: _Gap, t: Array, points: Array, times: Array, need: float,
                    moving: bool) -> tuple[int, Array] | None:
    """The first time index at which the gap is below ``need`` (m) and within ``need`` of
    a path point (a moving gap: of one within `GAP_WINDOW` s of that time), and where it
    is (its point nearest the path); None when there is none."""
    best: tuple[int, Array] | None = None
    for k in np.flatnonzero((gap.width > 0.0) & (gap.width < need)):
        near = points if not moving else points[np.abs(times - t[k]) <= GAP_WINDOW]
        if not len(near):
            continue
        d = _gap_distance(gap, k, near)
        if d.min() <= need:
            p = near[int(np.argmin(d))]
            at = gap.mid[k].copy()
            at[2] = np.clip(p[2], gap.zlo[k], gap.zhi[k])
            best = (int(k), at)
            break
    return best


def narrow_gaps(obstacles: Sequence[Obstacle], path_points: Array, times: Array,
                hull_radius: float, margin: float,
                workspace: tuple[Array, Array] | None = None) -> list[str]:
    """The gaps narrower than the vehicle on its path, one line each.

    A gap is where two obstacles' surfaces (or an obstacle's and a face of the workspace
    box) come closest. It is reported when it is narrower than ``2 (hull_radius +
    margin)``, the width the inflated hull sphere needs to pass, and lies within that
    width of some path point. Obstacles that overlap (no gap) are not reported. A pair
    in which an obstacle moves is checked at every time of ``times`` against the path
    points within `GAP_WINDOW` s of it; the first such time is reported.

    Parameters
    ----------
    obstacles : sequence of Obstacle
    path_points : (T, 3) array
        The reference path (and the start), m, NED.
    times : (T,) array
        When the reference is at each point, s.
    hull_radius, margin : float
        m
    workspace : ((3,), (3,)) arrays, optional
        The workspace box's lower and upper bounds (``-inf``/``inf``: none on an axis).

    Returns
    -------
    list of str
        ``"obstacles[0] and obstacles[2]: a gap of 1.8 m at [x, y, z] m, narrower than
        2 (hull_radius + margin) = 3.4 m: the vehicle cannot pass between them"``.
    """
    points = np.asarray(path_points, dtype=float)
    times = np.asarray(times, dtype=float)
    need = 2.0 * (hull_radius + margin)
    fixed = np.zeros(1)
    faces = [] if workspace is None else [
        (axis, float(bound), inward) for axis in range(3)
        for bound, inward in ((workspace[0][axis], 1.0), (workspace[1][axis], -1.0))
        if math.isfinite(bound)]
    pairs: list[tuple[str, Obstacle, Obstacle | tuple[int, float, float]]] = []
    for i, a in enumerate(obstacles):
        pairs += [(f"obstacles[{i}] and obstacles[{j}]", a, b)
                  for j, b in enumerate(obstacles) if j > i]
        pairs += [(f"obstacles[{i}] and the workspace face {'xyz'[f[0]]} = {f[1]:g} m", a, f)
                  for f in faces]
    out = []
    for what, a, b in pairs:
        moving = a.moving or (isinstance(b, Obstacle) and b.moving)
        t = times if moving else fixed
        gap = _pair_gap(a, b, t) if isinstance(b, Obstacle) else _face_gap(a, *b, t)
        found = None if gap is None else _narrowest_near(gap, t, points, times, need, moving)
        if found is None:
            continue
        k, at = found
        when = f" at t = {t[k]:g} s" if moving else ""
        out.append(f"{what}: a gap of {gap.width[k]:.3g} m at {_short_xyz(at)} m{when}, "
                   f"narrower than 2 (hull_radius + margin) = {need:.3g} m: the vehicle "
                   "cannot pass between them")
    return out


def _short_xyz(p: Array) -> str:
    return "[" + ", ".join(f"{round(float(v), 2):g}" for v in p) + "]"


def reference_path(s: Scenario) -> tuple[Array, Array]:
    """The path a scenario's vehicle is asked to follow: its start position at ``t = 0``,
    then ``y^d(k)``'s position at every control step of the run.

    Returns
    -------
    times : (T,) array
        s
    points : (T, 3) array
        m, NED
    """
    from auvctl.run import build_reference  # the run's module imports the scenario's

    sim = s.simulation
    steps = sim.steps + 1
    points = build_reference(s).sample(steps)[:, :3]
    start = np.asarray(s.initial.eta[:3], dtype=float)
    times = np.arange(steps) * sim.Ts
    return np.append(0.0, times), np.vstack((start, points))


def gap_warnings(s: Scenario) -> list[str]:
    """`narrow_gaps` of a scenario's obstacles on its `reference_path` (and its workspace
    box's faces); none without obstacles or without the vehicle's ``hull_radius``."""
    if not s.obstacles:
        return []
    from auvctl.vehicle import load_vehicle

    hull = load_vehicle(s.vehicle).spec.hull_radius
    if hull is None:
        return []
    times, points = reference_path(s)
    box = None if s.workspace is None else s.workspace.bounds()
    return narrow_gaps(obstacles_from(s.obstacles), points, times, hull,
                       s.avoidance.margin, box)
