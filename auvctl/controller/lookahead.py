"""The governor's aim round obstacles, and the "stuck" status (docs/obstacles.md#aim).

The governor (20) keeps its reachable reference ``r`` outside every inflated obstacle (its
rows), but a target ``y^d`` straight behind an obstacle pulls ``r`` onto the obstacle's
face, where the tangent plane of the rows holds it: the vehicle stalls before it slides
round. `LookAhead` gives the governor another target while an obstacle is in the way: a
point along the tangent from the vehicle to the obstacle's *detour circle* (the inflated
obstacle grown by ``clearance``), on a passing side chosen once per encounter, as far
from the vehicle as ``y^d`` is (at least ``min_distance``), so the vehicle keeps its pace
round the obstacle and aims at ``y^d`` again once the line of sight is clear.

`StuckMonitor` says when the vehicle is slow against an obstacle's rows while its
distance to ``y^d`` does not shrink (a dead end, a blocked corridor): the controller keeps
it at the margin and the run goes on; the status is logged.

Pure numpy: the controller's core without the solver stack.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Sequence

import numpy as np

from auvctl.kinematics import Array
from auvctl.obstacles import ArraysOf, Obstacle, ObstacleArrays

#: how much farther than the rows' inflated surface the detour circle lies, m
DETOUR_CLEARANCE = 0.3
#: the aim lies at least this far from the vehicle, m (it does not stop at a face)
MIN_AIM_DISTANCE = 0.5
#: the aim's lead round an obstacle, in horizons of the reference's own progress
PACE = 1.0
#: while y^d crosses an obstacle: the detour's length over the straight line to its
#: exit (a half circle's is pi/2), the aim's lead per unit of speed (s: the closed loop
#: moves about 0.8 m/s per m of lead) and the least lead, m
DETOUR_FACTOR = 1.3
AIM_LAG = 1.25
MIN_PACE = 0.15
#: how far ahead (steps) and in what strides the reference is searched for a position
#: clear of the obstacles while ``y^d`` lies inside one
GOAL_LOOKAHEAD = 1200
GOAL_STRIDE = 5
#: steps of the reference beyond its exit from an obstacle that the goal is taken at
GOAL_BEYOND = 20
#: an obstacle seen moving across the line of sight faster than this (m/s) is passed
#: behind (on the side it comes from), whatever the geometry says
CROSSING_SPEED = 0.02
#: how many obstacles in a row may deflect the aim (each detour's line is checked again)
MAX_DETOURS = 3


def _norm(v: Array) -> float:
    """``np.linalg.norm`` of a vector (its very number: the root of ``v @ v``), without
    its overhead."""
    return math.sqrt(float(v @ v))


def _unit(v: Array) -> Array | None:
    n = _norm(v)
    return None if n < 1e-9 else v / n


def _row_dots(a: Array, b: Array) -> Array:
    """The dot products of the rows of ``a`` and ``b`` (M, 3), each as ``a[i] @ b[i]``
    (a stacked matrix product: the numbers of the one-obstacle products)."""
    return np.matmul(a[:, None, :], b[:, :, None])[:, 0, 0]


class LookAhead:
    """The governor's target position with obstacles in the way.

    Parameters
    ----------
    obstacles : sequence of Obstacle
        Read at every call (a list replaced in place is followed).
    grow : float
        ``hull_radius + margin``, m: the rows' inflation.
    clearance : float
        m, the detour circle's extra radius beyond the rows' inflated surface.
    min_distance : float
        m, the least distance of the aim from the vehicle.
    horizon_steps : int
        The prediction horizon ``N``: the aim leads the vehicle by at most
        ``min_distance`` plus what the reference covers in ``N`` steps.
    reach : float
        m, how far the vehicle can get in a horizon: within it of an inflated obstacle
        the aim keeps the reference's pace even with nothing in the way.
    """

    def __init__(self, obstacles: Sequence[Obstacle], grow: float,
                 clearance: float = DETOUR_CLEARANCE,
                 min_distance: float = MIN_AIM_DISTANCE, horizon_steps: int = 20,
                 reach: float = 0.0):
        self.obstacles = obstacles
        self.grow, self.clearance, self.min_distance = float(grow), float(clearance), \
            float(min_distance)
        self.horizon_steps = int(horizon_steps)
        self.reach = float(reach)
        #: the passing side per obstacle (its ``id``: the set may change under a ROS node,
        #: and indices with it; a cluster's by its first member's) of the encounter under
        #: way: a unit vector normal to the line of sight, kept until it is left
        self.sides: dict[int, Array] = {}
        #: the clear goal while y^d crosses an obstacle: (its time, its position, the
        #: time y^d gets clear), kept while it stays clear
        self._exit: tuple[float, Array, float] | None = None
        self._arrays_of = ArraysOf()  # the obstacles as arrays, rebuilt when they change
        self._radii: tuple | None = None

    def radius(self, o: Obstacle) -> float:
        """The detour circle's radius for ``o``, m."""
        return o.radius + self.grow + self.clearance

    def aim(self, t: float, p: Array, goal: Array,
            future: Callable[[int], tuple[float, Array]] | None = None) -> Array:
        """The governor's target position (3,), m.

        The goal is ``y^d``'s position, or while it lies inside an obstacle's detour
        circle the first of its future positions that does not (``future``). On the line
        to it, the first obstacle in the way deflects the aim along the tangent to its
        detour circle on the encounter's side (and so on for the next, up to
        `MAX_DETOURS`). The aim lies no farther from the vehicle than ``y^d`` does (at
        least ``min_distance``): the reference's pace.

        Parameters
        ----------
        t : float
            s, the step's time (moving obstacles are taken where they are at ``t``).
        p, goal : (3,) arrays
            The vehicle's position and ``y^d``'s, m (NED).
        future : callable, optional
            ``future(j)`` gives ``(t_j, y^d(t_j)[:3])`` for ``j = 1, 2, ...`` (time s,
            position m); None: ``y^d`` is the goal even inside an obstacle.
        """
        p = np.asarray(p, dtype=float)
        goal = np.asarray(goal, dtype=float)
        target, t_clear = self._clear_goal(t, goal, future)
        blocking: set[int] = set()
        for _ in range(MAX_DETOURS):
            hit = self._first_in_the_way(t, p, target)
            if hit is None:
                break
            target, members = self._detour(t, p, target, hit)
            blocking.update(members)
        self._end_encounters(t, p, blocking)
        # with nothing in the way, the lead may grow beyond the pace one for one with the
        # distance from the obstacles beyond the horizon's reach: near them a vehicle far
        # behind y^d catches up at the reference's pace, not at full speed (with the
        # paper's constant-velocity terminal condition, the momentum of a full-speed
        # catch-up can carry it past the rows); a lead continuous in the position
        room = 0.0
        if not blocking and target is goal:
            room = max(0.0, self._gap(t, p) - self.reach)
            if _norm(goal - p) <= room:
                return goal.copy()
        # the reference's pace: a little more than y^d covers in a horizon (at least
        # min_distance), so that the detour's longer way keeps up without running ahead
        step = 0.0 if future is None else _norm(future(1)[1] - goal)
        pace = max(self.min_distance, PACE * step * self.horizon_steps)
        if t_clear > t:  # y^d is inside an obstacle: reach its exit when y^d does
            need = DETOUR_FACTOR * _norm(target - p) / (t_clear - t)
            pace = float(np.clip(AIM_LAG * need, MIN_PACE, pace))
        lead = pace + room
        d = target - p
        n = _norm(d)
        return target.copy() if n <= lead else p + d * (lead / n)

    def _gap(self, t: float, p: Array) -> float:
        """The distance from ``p`` to the nearest inflated obstacle at ``t`` (s), m
        (horizontal to a pillar within its depths grown by the horizon's reach; inf: no
        obstacle)."""
        arr, _ = self._prepared()
        if not len(arr.radius):
            return np.inf
        p = np.asarray(p, dtype=float)
        d = self._offsets(arr, t, p[None])[0]
        depth = self._in_depth(arr, p[2:3], t, self.grow + self.reach)[0]
        gaps = np.sqrt(_row_dots(d, d)) - arr.radius - self.grow
        return float(np.min(gaps[depth], initial=np.inf))

    def _inside(self, t: float, q: Array) -> bool:
        """Whether ``q`` (m) lies inside a detour circle at time ``t`` (s)."""
        arr, radii = self._prepared()
        if not len(radii):
            return False
        q = np.asarray(q, dtype=float)
        d = self._offsets(arr, t, q[None])[0]
        return bool(np.any(self._in_depth(arr, q[2:3], t)[0]
                           & (np.sqrt(_row_dots(d, d)) < radii)))

    def _prepared(self) -> tuple[ObstacleArrays, Array]:
        """The obstacles as arrays and their detour circles' radii (M,), m (`radius`);
        rebuilt when they change."""
        arr = self._arrays_of(self.obstacles)
        if self._radii is None or self._radii[0] is not arr:
            self._radii = (arr, arr.radius + self.grow + self.clearance)
        return self._radii

    @staticmethod
    def _offsets(arr: ObstacleArrays, t: float, points: Array) -> Array:
        """`Obstacle.offset` of each of ``points`` (P, 3), m, at time ``t`` (s) from every
        obstacle, (P, M, 3)."""
        d = points[:, None, :] - (arr.center + t * arr.velocity)
        d[:, arr.cylinder, 2] = 0.0
        return d

    def _in_depth(self, arr: ObstacleArrays, z: Array, t: float,
                  grow: float | None = None) -> Array:
        """`Obstacle.in_depth` of each of the depths ``z`` (P,), m, at time ``t`` (s), for
        every obstacle (P, M), the spans grown by ``grow`` (m; default the rows'
        inflation)."""
        grow = self.grow if grow is None else grow
        dz = t * arr.velocity[:, 2]
        z = np.asarray(z, dtype=float)[:, None]
        within = ((z >= arr.z_range[:, 0] + dz - grow)
                  & (z <= arr.z_range[:, 1] + dz + grow))
        return within | ~arr.cylinder

    def _clear_goal(self, t: float, goal: Array,
                    future: Callable[[int], tuple[float, Array]] | None
                    ) -> tuple[Array, float]:
        """``goal``, or the first future reference position clear of every detour circle
        (looked for up to `GOAL_LOOKAHEAD` steps ahead, in strides of `GOAL_STRIDE`), a
        little beyond it; and the time (s) y^d gets clear (``t``: it is)."""
        if future is None or not self._inside(t, goal):
            self._exit = None
            return goal, t
        if self._exit is not None and self._exit[0] > t:  # the last step's, if still clear
            tb, q, tj = self._exit
            if not self._inside(tb, q):
                return q.copy(), tj
        for j in range(GOAL_STRIDE, GOAL_LOOKAHEAD + 1, GOAL_STRIDE):
            tj, q = future(j)
            if not self._inside(tj, np.asarray(q, dtype=float)):
                # a little beyond the exit, so the vehicle does not stop at it
                tb, q2 = future(j + GOAL_BEYOND)
                if self._inside(tb, np.asarray(q2, dtype=float)):
                    tb, q2 = tj, q
                self._exit = (tb, np.array(q2, dtype=float), tb)
                return np.array(q2, dtype=float), tb
        return goal, t

    def _first_in_the_way(self, t: float, p: Array, g: Array) -> int | None:
        """The obstacle whose detour circle the segment ``p -> g`` enters first (all
        obstacles at once: the numbers of one at a time, each an IEEE operation)."""
        arr, radii = self._prepared()
        if not len(radii):
            return None
        pg = np.array((p, g), dtype=float)
        D = self._offsets(arr, t, pg)  # from the centres
        d = D[0]
        e = D[1] - d
        ee, de, dd = _row_dots(e, e), _row_dots(d, e), _row_dots(d, d)
        # |d + lam e| = R: the segment's entry into the circle of the detour's inner
        # half (0: it starts inside and heads no farther out)
        R = radii - 0.5 * self.clearance
        disc = de * de - ee * (dd - R * R)
        start_inside = dd < R * R
        enters = ~start_inside & ~(ee < 1e-12) & (disc > 0.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            lam = np.where(enters, (-de - np.sqrt(np.where(enters, disc, 0.0)))
                           / np.where(enters, ee, 1.0), 0.0)
        hit = (self._in_depth(arr, pg[:, 2], t).any(axis=0)
               & ((start_inside & ~(de >= 0.0))
                  | (enters & (lam >= 0.0) & (lam <= 1.0))))
        if not hit.any():
            return None
        idx = np.flatnonzero(hit)
        return int(idx[np.argmin(lam[idx])])

    def _cluster(self, t: float, i: int) -> list[int]:
        """Obstacle ``i`` and every obstacle whose detour circle overlaps its, in a chain
        (horizontally when either is a cylinder): passed round as one (the distances
        from each member to all obstacles at once)."""
        arr, radii = self._prepared()
        centres = arr.center + t * arr.velocity
        out, todo = [i], [i]
        member = np.zeros(len(radii), dtype=bool)
        member[i] = True
        while todo:
            a = todo.pop()
            d = centres - centres[a]
            d[arr.cylinder | arr.cylinder[a], 2] = 0.0
            near = (np.sqrt(_row_dots(d, d)) < radii[a] + radii) & ~member
            for j in np.flatnonzero(near).tolist():
                member[j] = True
                out.append(j)
                todo.append(j)
        return sorted(out)

    def _tangent(self, t: float, p: Array, o: Obstacle, side: Array) -> Array:
        """The unit tangent from ``p`` to ``o``'s detour circle on ``side``."""
        d = -o.offset(p, t)  # from the vehicle to the centre
        u = _unit(d)
        if u is None:  # on the centre (axis): straight away from it is as good as any
            u = np.array([1.0, 0.0, 0.0])
        s = _unit(side - (side @ u) * u)
        if s is None:
            s = _unit(np.cross(np.array([0.0, 0.0, 1.0]), u))
            s = s if s is not None else np.array([0.0, 1.0, 0.0])
        D, R = _norm(d), self.radius(o)
        if D > R:
            a = np.arcsin(R / D)
            return np.cos(a) * u + np.sin(a) * s
        return _unit(s - (R - D) / R * u)  # within the detour circle: round it, and out

    def _detour(self, t: float, p: Array, g: Array, i: int) -> tuple[Array, list[int]]:
        """The aim round obstacle ``i`` and those whose detour circles overlap its (its
        cluster), along the most deflected of their tangents on the encounter's side;
        and the cluster."""
        members = self._cluster(t, i)
        o = self.obstacles[i]
        u = _unit(-o.offset(p, t))
        if u is None:
            u = np.array([1.0, 0.0, 0.0])
        side = self._side(id(self.obstacles[members[0]]), o, u, g - p)
        ahead = _unit(g - p)
        if ahead is not None and o.shape == "cylinder":
            ahead = _unit(np.array([ahead[0], ahead[1], 0.0]))
        lateral = side if ahead is None else _unit(side - (side @ ahead) * ahead)
        lateral = side if lateral is None else lateral
        obs = [self.obstacles[m] for m in members]
        if any(_norm(b.offset(p, t)) < self.radius(b) for b in obs):
            # within the cluster's circles (between two of them, say): round the member that
            # reaches farthest toward the passing side; another's tangent may lead into it
            lead = max(obs, key=lambda b: float(b.center_at(t) @ lateral) + self.radius(b))
            tangent = self._tangent(t, p, lead, side)
        else:  # outside them all: the most deflected tangent is the cluster's hull's
            tangents = [self._tangent(t, p, b, side) for b in obs]
            tangent = max(tangents, key=lambda v: float(v @ lateral))
        out = p + max(_norm(g - p), self.min_distance) * tangent
        if o.shape == "cylinder":  # round a vertical pillar: horizontally, at y^d's depth
            out[2] = g[2]
        return out, members

    def _side(self, i: int, o: Obstacle, u: Array, e: Array) -> Array:
        """The encounter's passing side (unit, normal to ``u``); chosen at its start."""
        if o.shape == "cylinder":
            e = np.array([e[0], e[1], 0.0])
        kept = self.sides.get(i)
        if kept is not None:
            s = _unit(kept - (kept @ u) * u)
            if s is not None:
                self.sides[i] = s
                return s
        s = self._choose_side(o, u, e)
        self.sides[i] = s
        return s

    @staticmethod
    def _choose_side(o: Obstacle, u: Array, e: Array) -> Array:
        """Behind a crossing obstacle; else away from the centre's offset from the line
        of sight to the goal; head on, to starboard of it (a fixed rule)."""
        v = o.velocity.copy()
        if o.shape == "cylinder":
            v[2] = 0.0
        v_perp = v - (v @ u) * u
        if _norm(v_perp) > CROSSING_SPEED:
            return -v_perp / _norm(v_perp)
        eh = _unit(e)
        if eh is not None:
            # the centre's offset from the line p -> goal, as seen from the vehicle
            off = u - (u @ eh) * eh
            s = _unit(-(off - (off @ u) * u))
            if s is not None and _norm(off) > 1e-3:
                return s
        # head on: starboard of the line of sight in the horizontal plane (NED: z down)
        s = _unit(np.cross(np.array([0.0, 0.0, 1.0]), u))
        return s if s is not None else np.array([0.0, 1.0, 0.0])

    def _end_encounters(self, t: float, p: Array, blocking: set[int]) -> None:
        """Forget the side of an obstacle no longer in the way once the vehicle is clear
        of its detour circle by a circle's radius (the encounter is over)."""
        here = {id(o): o for o in self.obstacles}
        near = {id(self.obstacles[i]) for i in blocking}
        for key in list(self.sides):
            o = here.get(key)
            if o is None:  # no longer in the set (a ROS node deleted it)
                del self.sides[key]
            elif key not in near and _norm(o.offset(p, t)) > 2.0 * self.radius(o):
                del self.sides[key]


class StuckMonitor:
    """Whether the vehicle is stuck: slow, against an obstacle's rows, and for
    ``window`` seconds no nearer ``y^d``.

    Parameters
    ----------
    Ts : float
        s
    window : float
        s, how long the conditions must hold.
    speed : float
        m/s, "slow": the vehicle's speed below it.
    progress : float
        m, the error must have shrunk by at least this over the window to count as
        progress.
    """

    def __init__(self, Ts: float, window: float = 10.0, speed: float = 0.05,
                 progress: float = 0.1):
        self.n = max(1, round(window / Ts))
        self.speed, self.progress = float(speed), float(progress)
        self.window = float(window)
        self._errors: deque[float] = deque(maxlen=self.n + 1)
        self._slow = 0
        self.stuck = False
        self.reason = ""

    def update(self, speed: float, error: float, against: Sequence[int]) -> bool:
        """One step: the vehicle's speed (m/s), its distance to ``y^d`` (m) and the
        obstacles (indices) whose rows hold in the plan; returns the status."""
        self._errors.append(float(error))
        slow = speed < self.speed and len(against) > 0
        self._slow = self._slow + 1 if slow else 0
        if self._slow >= self.n and len(self._errors) > self.n:
            gain = self._errors[0] - self._errors[-1]
            if gain < self.progress:
                if not self.stuck:
                    names = ", ".join(f"obstacles[{i}]" for i in against)
                    self.reason = (f"slow ({speed:.3f} m/s) against {names} while the "
                                   f"error went from {self._errors[0]:.2f} m to "
                                   f"{self._errors[-1]:.2f} m in {self.window:g} s")
                self.stuck = True
                return True
        if self.stuck and (not slow or self._errors[0] - self._errors[-1] >= self.progress):
            self.stuck, self.reason = False, ""
        return self.stuck
