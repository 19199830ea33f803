"""Random obstacle layouts for a Monte Carlo study (``auvctl montecarlo --layout``).

A layout ``pillars:NMIN-NMAX`` draws, per draw of the study, ``n`` pillars (vertical
cylinders of every depth, ``NMIN <= n <= NMAX``), each of a radius uniform in
``radius = LO-HI`` (m, default 0.5-1.5) with its axis within ``corridor`` (m, default 3)
of the scenario's reference path seen from above (its *xy-track*: the start position,
then ``y^d``'s positions over the run; for the Case 1 spiral, a circle and the docking
line). A pillar's axis is a point of the track chosen uniformly along its length, moved
across the track by an offset uniform in ``[-corridor, corridor]``: its distance from the
track is at most ``corridor``.

A layout whose pillars, grown by ``hull_radius + margin``, hold the start position or the
docking position (`auvctl.obstacles.check_obstacle_poses`) is drawn again from the same
stream, so every layout is a valid scenario. Draw ``i``'s layout comes from
``numpy.random.default_rng([seed, i, LAYOUT_STREAM])``: it depends on the study's seed
and the draw's index only, not on the other drawn keys. The pillars replace the
scenario's own ``[[obstacles]]`` (its ``[avoidance]`` settings stay); positions and
radii are rounded to the millimetre, so a layout's TOML text is short and exact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from auvctl.errors import InputError, Problem
from auvctl.kinematics import Array
from auvctl.obstacles import ObstacleSettings, check_obstacle_poses, reference_path
from auvctl.scenario import Scenario, goal_position
from auvctl.validation import KeyedValueError
from auvctl.vehicle import load_vehicle

#: the scenario key a layout sets (its TOML text is an array of inline tables)
LAYOUT_KEY = "obstacles"
#: the pillars' radii, m, unless the layout says
DEFAULT_RADIUS = (0.5, 1.5)
#: the corridor's half-width round the path's xy-track, m, unless the layout says
DEFAULT_CORRIDOR = 3.0
#: layouts drawn at most per draw before the corridor is called too crowded
MAX_TRIES = 1000
#: the third entry of a layout's seed: its stream is not the other drawn keys'
LAYOUT_STREAM = 1
#: positions and radii are rounded to this many decimals of a metre (1 mm)
DECIMALS = 3
#: the largest move of a pillar's axis by the rounding, m (half a millimetre each way)
ROUND_SHIFT = 0.5e-3 * math.sqrt(2.0)


@dataclass(frozen=True)
class PillarLayout:
    """``pillars:NMIN-NMAX[,radius=LO-HI][,corridor=W]``: how many pillars, how large,
    how far from the path."""

    n_min: int
    n_max: int
    radius: tuple[float, float] = DEFAULT_RADIUS
    """m"""
    corridor: float = DEFAULT_CORRIDOR
    """The corridor's half-width round the path's xy-track, m."""

    @property
    def spec(self) -> str:
        """The layout as ``--layout`` text, every setting spelled out."""
        n = f"{self.n_min}" if self.n_min == self.n_max else f"{self.n_min}-{self.n_max}"
        return (f"pillars:{n},radius={self.radius[0]:g}-{self.radius[1]:g},"
                f"corridor={self.corridor:g}")


def _range(text: str, what: str) -> tuple[float, float]:
    lo, sep, hi = text.partition("-")
    try:
        a = float(lo)
        b = float(hi) if sep else a
    except ValueError:
        raise InputError("--layout", [Problem(what, f"expected LO-HI, got {text!r}")]) from None
    if not (math.isfinite(a) and math.isfinite(b)) or a > b:
        raise InputError("--layout", [Problem(what, f"expected finite LO <= HI, got {text!r}")])
    return a, b


def parse_layout(text: str) -> PillarLayout:
    """Parse ``pillars:NMIN-NMAX[,radius=LO-HI][,corridor=W]`` (``pillars:4``: four).

    Raises
    ------
    InputError
        Another kind than ``pillars``, counts that are not whole numbers ``0 < NMIN <=
        NMAX``, radii that are not ``0 < LO <= HI``, a corridor that is not positive, an
        unknown setting; the message names ``--layout``.
    """
    kind, colon, rest = text.strip().partition(":")
    if kind != "pillars" or not colon:
        raise InputError("--layout", [Problem(text, "expected pillars:NMIN-NMAX"
                                                    "[,radius=LO-HI][,corridor=W]")])
    count, *settings = rest.split(",")
    lo, hi = _range(count, "pillars")
    if lo != int(lo) or hi != int(hi) or lo < 1:
        raise InputError("--layout", [Problem("pillars", f"counts are whole numbers of 1 or "
                                                         f"more, got {count!r}")])
    found: dict[str, Any] = {}
    for item in settings:
        key, eq, value = item.partition("=")
        key = key.strip()
        if key == "radius" and eq:
            found[key] = _range(value, key)
            if found[key][0] <= 0:
                raise InputError("--layout", [Problem(key, "radii are positive")])
        elif key == "corridor" and eq:
            w = _range(value, key)[0]
            if w <= 0:
                raise InputError("--layout", [Problem(key, "the half-width is positive")])
            found[key] = w
        else:
            raise InputError("--layout", [Problem(item, "expected radius=LO-HI or "
                                                        "corridor=W")])
    return PillarLayout(int(lo), int(hi), **found)


@dataclass(frozen=True)
class Corridor:
    """A scenario's path seen from above, and what a layout must keep clear.

    Attributes
    ----------
    track : (P, 2) array
        The xy-track, m: `auvctl.obstacles.reference_path`'s points, repeated ones left
        out.
    length : (P,) array
        The arc length at each point of ``track``, m (0 at the start).
    start, goal : (3,) array, (3,) array or None
        The start and docking positions, m.
    grow : float
        ``hull_radius + margin``, m.
    t_end : float
        The run's last time, s.
    """

    track: Array
    length: Array
    start: Array
    goal: Array | None
    grow: float
    t_end: float

    @classmethod
    def of(cls, s: Scenario) -> Corridor:
        """The corridor of a scenario (its vehicle's ``hull_radius``, its margin).

        Raises
        ------
        InputError
            The vehicle file gives no ``hull_radius``, or the path does not move.
        """
        hull = load_vehicle(s.vehicle).spec.hull_radius
        if hull is None:
            raise InputError("--layout", [Problem("obstacles", f"the vehicle file "
                                                  f"{s.vehicle!r} gives no hull_radius (m)")])
        _, points = reference_path(s)
        xy = points[:, :2]
        keep = np.r_[True, np.any(np.diff(xy, axis=0) != 0.0, axis=1)]
        track = xy[keep]
        if len(track) < 2:
            raise InputError("--layout", [Problem("reference", "the path does not move "
                                                  "horizontally: no corridor to draw in")])
        length = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(track, axis=0), axis=1))]
        sim = s.simulation
        return cls(track, length, np.asarray(s.initial.eta[:3], dtype=float),
                   goal_position(s.reference), hull + s.avoidance.margin,
                   sim.steps * sim.Ts)

    def at(self, arc: float) -> tuple[Array, Array]:
        """The track's point at arc length ``arc`` (m) and its unit normal (left)."""
        i = int(np.clip(np.searchsorted(self.length, arc, side="right") - 1, 0,
                        len(self.track) - 2))
        a, b = self.track[i], self.track[i + 1]
        seg = b - a
        n = float(np.linalg.norm(seg))
        h = (arc - self.length[i]) / n
        return a + h * seg, np.array([-seg[1], seg[0]]) / n

    def distance(self, xy: Array) -> Array:
        """Distance (m) from points ``xy`` (..., 2) to the track."""
        p = np.asarray(xy, dtype=float)[..., None, :]
        a, b = self.track[:-1], self.track[1:]
        seg = b - a
        h = np.clip(np.sum((p - a) * seg, axis=-1) / np.sum(seg * seg, axis=-1), 0.0, 1.0)
        return np.min(np.linalg.norm(p - (a + h[..., None] * seg), axis=-1), axis=-1)

    def blocked(self, records: list[dict[str, Any]]) -> bool:
        """Whether the pillars' inflated solids hold the start or the docking position."""
        try:
            check_obstacle_poses([ObstacleSettings(**r) for r in records], self.start,
                                 self.goal, self.grow, 0.0, self.t_end)
        except KeyedValueError:
            return True
        return False


def _mm(x: float) -> float:
    return round(x, DECIMALS) + 0.0  # + 0.0: no -0.0 in the TOML text


def draw_pillars(layout: PillarLayout, corridor: Corridor,
                 rng: np.random.Generator) -> list[dict[str, Any]]:
    """One layout's pillars as ``[[obstacles]]`` tables, drawn from ``rng`` (not checked
    against the start and the dock)."""
    n = int(rng.integers(layout.n_min, layout.n_max + 1))
    # the offset leaves room for the rounding to the millimetre
    w = max(layout.corridor - ROUND_SHIFT, 0.0)
    out = []
    for _ in range(n):
        point, normal = corridor.at(float(rng.uniform(0.0, corridor.length[-1])))
        axis = point + float(rng.uniform(-w, w)) * normal
        r = min(max(_mm(float(rng.uniform(*layout.radius))), layout.radius[0]),
                layout.radius[1])
        out.append({"shape": "cylinder", "center": [_mm(float(axis[0])),
                                                    _mm(float(axis[1]))], "radius": r})
    return out


def layout_value(layout: PillarLayout, corridor: Corridor, index: int,
                 seed: int) -> list[dict[str, Any]]:
    """Draw ``index``'s layout: the first of its stream that keeps the start and the dock
    clear.

    Raises
    ------
    InputError
        `MAX_TRIES` layouts in a row block the start or the dock (a corridor too crowded
        there).
    """
    rng = np.random.default_rng([seed, index, LAYOUT_STREAM])
    for _ in range(MAX_TRIES):
        records = draw_pillars(layout, corridor, rng)
        if not corridor.blocked(records):
            return records
    raise InputError("--layout", [Problem(layout.spec, f"{MAX_TRIES} layouts of draw {index} "
                                          "all hold the start or the docking position: "
                                          "fewer or smaller pillars, or a wider corridor")])
