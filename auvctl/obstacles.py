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
from typing import Annotated, Literal

import numpy as np
from pydantic import Field, NonNegativeFloat, PositiveFloat, PositiveInt, model_validator

from auvctl.kinematics import Array
from auvctl.validation import KeyedValueError, StrictModel, Vec3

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
