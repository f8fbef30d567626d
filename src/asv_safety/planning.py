"""The route through the channel, planned once, and the reference along it.

The navigable water is the box spanned by the scenario (or, with a
``[waterway]``, the water polygon with its holes, shrunk by the hull's lateral radius
:math:`r` (:func:`lateral_radius`: one circle's radius) plus a clearance), cut by every
border's half-plane shrunk by :math:`r` plus a clearance, minus every obstacle inflated
by ``r_i + r + clearance``.
Obstacles are approximated by *circumscribed* polygons, and the shrunk water by
a buffer whose rounded corners are circumscribed too, so the polygonal free
space lies inside the true one. The route is the shortest path of the
visibility graph (start, goal, the obstacle polygons' corners and the shrunk
water's concave corners; an edge wherever the segment stays in free space),
found with networkx. When no route exists with the requested clearance, the
route is the widest one (the largest clearance below it that leaves a route, by
bisection); without any route the scenario is refused.

:func:`replan_route` plans again from where the vessel is, out of further
:class:`~asv_safety.keep_out.KeepOut` capsules
(a vessel that will not move; a wall that closes a passage the vessel stalled in front of).

:class:`PathReference` turns the route into the tracking MPC's reference: it
projects the vessel onto the route, walks ahead at the cruise speed (slowing
down to rest at the goal) and points the heading along the route.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING

import networkx as nx
import numpy as np
import shapely
from shapely.geometry import Point, Polygon, box
from shapely.geometry.polygon import orient

from . import _checks as check
from .errors import ConfigError
from .hull import vessel_hull
from .keep_out import KeepOut
from .model import wrap_angle

if TYPE_CHECKING:
    from .scenario import Scenario

__all__ = ["RouteConfig", "Route", "plan_route", "replan_route", "route_with_clearance", "free_space",
           "shrunk_water", "PathReference", "GoalReference"]


@dataclass(frozen=True)
class RouteConfig:
    """``[route]``: the collision-free route planned once per scenario."""

    clearance: float = 0.6
    """Extra distance (m) kept from every inflated obstacle and border when possible (where the water
    is narrower, the widest route: :func:`plan_route`): room for the filter to stop and hold on the route."""
    corner_points: int = 16
    """Vertices of the polygon approximating each inflated obstacle circle."""
    escape_after: float = 15.0
    """Seconds without progress before the route goes round the obstacle ahead (``control.escape``; 0: never)."""

    def __post_init__(self) -> None:
        check.set_field(self, "clearance", check.nonnegative("route.clearance", self.clearance))
        check.set_field(self, "corner_points", check.integer("route.corner_points", self.corner_points, 6, 256))
        check.set_field(self, "escape_after", check.nonnegative("route.escape_after", self.escape_after, maximum=1e4))


@dataclass(frozen=True)
class Route:
    """A polyline route.

    Attributes
    ----------
    waypoints : ndarray, shape (M, 2)
        From start to goal.
    """

    waypoints: np.ndarray

    def __repr__(self) -> str:
        return f"Route({len(self.waypoints)} waypoints, {self.length:.2f} m)"

    @cached_property
    def arc(self) -> np.ndarray:
        """Cumulative arc length at each waypoint, shape (M,)."""
        seg = np.linalg.norm(np.diff(self.waypoints, axis=0), axis=1)
        return np.concatenate([[0.0], np.cumsum(seg)])

    @property
    def length(self) -> float:
        """Total length (m)."""
        return float(self.arc[-1])

    def point(self, s: np.ndarray | float) -> np.ndarray:
        """Positions at arc lengths ``s`` (clipped to the route), shape (..., 2)."""
        s = np.clip(np.asarray(s, dtype=float), 0.0, self.length)
        return np.stack([np.interp(s, self.arc, self.waypoints[:, 0]),
                         np.interp(s, self.arc, self.waypoints[:, 1])], axis=-1)

    def project(self, p: np.ndarray, s_lo: float = 0.0, s_hi: float = math.inf) -> float:
        """Arc length of the point of the route nearest ``p`` within ``[s_lo, s_hi]`` (``s_lo`` when no
        segment reaches into it; the first segment of a tie).
        """
        a, d, s0, s1 = self._segments
        use = ~((s1 < s_lo) | (s0 > s_hi) | (s1 <= s0))
        if not use.any():
            return float(s_lo)
        a, d, s0, s1 = a[use], d[use], s0[use], s1[use]
        p = np.asarray(p, dtype=float)
        t = np.clip(((p - a) * d).sum(axis=1) / (d * d).sum(axis=1), 0.0, 1.0)
        s = np.clip(s0 + t * (s1 - s0), np.maximum(s0, s_lo), np.minimum(s1, s_hi))
        q = a + ((s - s0) / (s1 - s0))[:, None] * d
        i = int(np.argmin(np.hypot(*(p - q).T)))
        return float(s[i])

    @cached_property
    def _segments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Each segment's start, direction, and arc lengths at both ends, (M-1, 2) x 2 and (M-1,) x 2."""
        w = self.waypoints
        return w[:-1], np.diff(w, axis=0), self.arc[:-1], self.arc[1:]


def _half_plane(a: float, b: float, c: float, margin: float, size: float) -> Polygon:
    n = np.array([a, b]) / math.hypot(a, b)
    d = np.array([-n[1], n[0]])
    p0 = n * (margin - c / math.hypot(a, b))
    return Polygon([p0 - size * d, p0 + size * d, p0 + size * d + size * n, p0 - size * d + size * n])


def lateral_radius(scenario: Scenario) -> float:
    """How far the hull reaches across the route (m): its circle, or one of its circles (``vessel.hull``).

    The circles lie along the heading; on a route along a convex obstacle or a straight bank, with
    the heading along the route, the end circles are no closer than the middle one.
    """
    return vessel_hull(scenario.vessel).radius


def shrunk_water(scenario: Scenario, clearance: float, corner_points: int = 16) -> Polygon | None:
    """The scenario's water polygon shrunk by ``r + clearance`` (``None`` without a waterway), with ``r``
    the hull's :func:`lateral_radius`.

    Each arc of the buffer's rounded corners is drawn through points slightly beyond the
    circle, so that its chords never come closer than ``r + clearance`` to the banks.
    """
    water = scenario.water()
    if water is None:
        return None
    quad = max(2, corner_points // 4)
    distance = (lateral_radius(scenario) + clearance) / math.cos(math.pi / (4 * quad))
    shrunk = water.polygon.buffer(-distance, quad_segs=quad)
    return shrunk if isinstance(shrunk, Polygon) else max(shapely.get_parts(shrunk), key=lambda g: g.area,
                                                          default=Polygon())


def concave_corners(free: Polygon) -> list[tuple[float, float]]:
    """Corners of ``free`` where the free space turns around land (the shortest path bends only there)."""
    out = []
    rings = [r for part in shapely.get_parts(free) for r in (lambda o: [o.exterior, *o.interiors])(
        orient(part, sign=1.0))]
    for ring in rings:
        c = np.asarray(ring.coords)[:-1]
        if len(c) < 3:
            continue
        before, after = c - np.roll(c, 1, axis=0), np.roll(c, -1, axis=0) - c
        turn = before[:, 0] * after[:, 1] - before[:, 1] * after[:, 0]
        out += [tuple(p) for p in c[turn < 0.0]]  # right turns with the free space on the left
    return out


def free_space(scenario: Scenario, clearance: float, corner_points: int = 16, start: np.ndarray | None = None,
               keep_out: tuple[KeepOut, ...] = ()) -> tuple[Polygon, list[Polygon]]:
    """The polygonal navigable water and the inflated obstacle polygons (with the ``keep_out`` capsules'; the
    region around ``start`` instead of the scenario's start).
    """
    r_a = lateral_radius(scenario)
    first = scenario.start.pose[:2] if start is None else tuple(start)
    pts = [first, scenario.goal.pose[:2]] + [o.center for o in scenario.obstacles] + [k.a for k in keep_out]
    arr = np.array(pts)
    pad = 10.0 + max([o.radius for o in scenario.obstacles], default=0.0)
    region: Polygon = box(arr[:, 0].min() - pad, arr[:, 1].min() - pad, arr[:, 0].max() + pad, arr[:, 1].max() + pad)
    water = shrunk_water(scenario, clearance, corner_points)
    if water is not None:
        region = water
        arr = np.vstack([arr, np.asarray(water.exterior.coords)]) if not water.is_empty else arr
    size = 10.0 * (np.ptp(arr, axis=0).max() + 2 * pad)
    for bd in scenario.borders:
        region = region.intersection(_half_plane(bd.a, bd.b, bd.c, r_a + clearance, size))
    quad = max(2, corner_points // 4)
    discs = tuple(KeepOut(o.center, o.center, o.radius) for o in scenario.obstacles)  # circumscribed, like the rest
    obstacles = [k.polygon(r_a + clearance, quad) for k in discs + tuple(keep_out)]
    free = region
    for poly in obstacles:
        free = free.difference(poly)
    return free, obstacles


def _visibility_path(free: Polygon, obstacles: list[Polygon], start: np.ndarray, goal: np.ndarray,
                     corners: list[tuple[float, float]] = ()) -> np.ndarray | None:
    tol_free = free.buffer(1e-7)
    s_pt, g_pt = Point(start), Point(goal)
    if not (tol_free.covers(s_pt) and tol_free.covers(g_pt)):
        return None
    nodes = [tuple(start), tuple(goal)]
    for poly in obstacles:
        for xy in np.asarray(poly.exterior.coords)[:-1]:
            if tol_free.covers(Point(xy)):
                nodes.append(tuple(xy))
    nodes += [xy for xy in dict.fromkeys(corners) if tol_free.covers(Point(xy))]
    graph = nx.Graph()
    graph.add_nodes_from(range(len(nodes)))
    shapely.prepare(tol_free)
    pts = np.array(nodes, dtype=float)
    ii, jj = np.triu_indices(len(nodes), k=1)  # row by row: the edges in the order of a double loop
    segments = shapely.linestrings(np.stack([pts[ii], pts[jj]], axis=1))
    visible = shapely.covers(tol_free, segments)
    lengths = shapely.length(segments)
    graph.add_weighted_edges_from((int(i), int(j), float(w)) for i, j, w in
                                  zip(ii[visible], jj[visible], lengths[visible], strict=True))
    try:
        idx = nx.shortest_path(graph, 0, 1, weight="weight")
    except nx.NetworkXNoPath:
        return None
    return np.array([nodes[i] for i in idx])


def route_with_clearance(scenario: Scenario, clearance: float, start: np.ndarray | None = None,
                         keep_out: tuple[KeepOut, ...] = ()) -> Route | None:
    """The visibility-graph route keeping ``clearance`` (m) beyond the hull margins, or ``None`` (from ``start``,
    by default the scenario's, and out of ``keep_out``).

    A given ``start`` (a vessel re-planning where it is, maybe closer to an obstacle than ``clearance``)
    connects at its own clearance: within ``1.5 clearance`` of it the free space is the one without
    clearance, so that the route keeps ``clearance`` everywhere else.
    """
    first = np.array(scenario.start.pose[:2] if start is None else start, dtype=float)
    free, obstacles = free_space(scenario, clearance, scenario.route.corner_points, first, keep_out)
    if start is not None and clearance > 0.0:
        near = free_space(scenario, 0.0, scenario.route.corner_points, first, keep_out)[0]
        free = free.union(near.intersection(Point(first).buffer(1.5 * clearance)))
    if free.is_empty:
        return None
    corners = concave_corners(free) if scenario.waterway is not None else []
    path = _visibility_path(free, obstacles, first, np.array(scenario.goal.pose[:2]), corners)
    return None if path is None else Route(waypoints=path)


ROUTE_BISECTIONS = 5
"""Halvings of the clearance interval when ``route.clearance`` leaves no route (to 1/32 of it)."""


def plan_route(scenario: Scenario) -> Route:
    """Plan the collision-free route of a scenario (visibility graph).

    The clearance is ``route.clearance`` if a route keeps it; otherwise the widest route: the
    shortest one at the largest clearance below it that leaves a route (found by bisection, to
    1/32 of ``route.clearance``). Of two passages the narrower is taken only when it is wide enough
    and the wider is not: a controller that must hold or turn inside a passage needs its width.

    Raises
    ------
    ConfigError
        When no route exists even without clearance.
    """
    route = replan_route(scenario, None)
    if route is None:
        raise ConfigError(f"scenario {scenario.name!r}: no collision-free route from start to goal for the hull")
    return route


def replan_route(scenario: Scenario, start: np.ndarray | None, keep_out: tuple[KeepOut, ...] = ()) -> Route | None:
    """:func:`plan_route` from ``start`` (m; ``None``: the scenario's) out of ``keep_out``, or ``None`` without
    a route (the same clearance and bisection).
    """
    c0 = scenario.route.clearance
    route = route_with_clearance(scenario, c0, start, keep_out)
    if route is not None:
        return route
    best = route_with_clearance(scenario, 0.0, start, keep_out) if c0 > 0.0 else None
    if best is None:
        return None
    lo, hi = 0.0, c0
    for _ in range(ROUTE_BISECTIONS):
        mid = 0.5 * (lo + hi)
        found = route_with_clearance(scenario, mid, start, keep_out)
        lo, hi, best = (mid, hi, found) if found is not None else (lo, mid, best)
    return best


class GoalReference:
    """The paper's reference: the goal pose at rest at every prediction step."""

    def __init__(self, goal: np.ndarray, horizon: int) -> None:
        self.goal = np.asarray(goal, dtype=float)
        self.horizon = horizon

    def reset(self) -> None:
        """Nothing to forget."""

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Reference states, shape (N+1, 6), heading unwrapped near ``x``."""
        ref = np.tile(self.goal, (self.horizon + 1, 1))
        ref[:, 2] = x[2] + wrap_angle(ref[:, 2] - x[2])
        return ref


DECEL = 0.08
"""Deceleration (m/s^2) of the route reference's speed profile before the goal."""


def braking_distance(cruise_speed: float, decel: float = DECEL) -> float:
    """How far (m) before the goal the route reference starts to slow down: ``v^2 / (2 a)``."""
    return cruise_speed**2 / (2.0 * decel)


class PathReference:
    """Reference states along a :class:`Route` at a cruise speed.

    Parameters
    ----------
    route : Route
    goal : ndarray, shape (6,)
    cruise_speed : float
        Surge speed along the route (m/s).
    dt : float
    horizon : int
    decel : float
        Deceleration of the speed profile before the goal (m/s^2):
        ``v(s) = min(cruise_speed, sqrt(2 decel (L - s)))``.
    heading_lookahead : float
        The heading points at the route ``heading_lookahead`` metres ahead,
        which rounds the corners of the polyline.
    """

    def __init__(self, route: Route, goal: np.ndarray, cruise_speed: float, dt: float, horizon: int,
                 decel: float = DECEL, heading_lookahead: float = 1.0) -> None:
        self.route = route
        self.goal = np.asarray(goal, dtype=float)
        self.cruise_speed = cruise_speed
        self.dt = dt
        self.horizon = horizon
        self.decel = decel
        self.heading_lookahead = heading_lookahead
        self.reset()

    def reset(self) -> None:
        """Start again from the beginning of the route."""
        self.progress = 0.0

    def speed(self, s: np.ndarray | float) -> np.ndarray:
        """Reference speed at arc length ``s``."""
        remaining = np.maximum(self.route.length - np.asarray(s, dtype=float), 0.0)
        return np.minimum(self.cruise_speed, np.sqrt(2.0 * self.decel * remaining))

    def _speed_at(self, s: float) -> float:
        """:meth:`speed` of one arc length (the same operations on floats, for the horizon's recursion)."""
        return min(self.cruise_speed, math.sqrt(2.0 * self.decel * max(self.route.length - s, 0.0)))

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Reference states, shape (N+1, 6), starting at the vessel's projection."""
        L = self.route.length
        # Search near the previous progress so a weaving route is not short-cut; fall back to
        # the whole route when the vessel is far from that window (a reset, a jump, a big push).
        near = self.route.project(x[:2], self.progress - 0.5, self.progress + 2.0)
        anywhere = self.route.project(x[:2])
        d_near = np.linalg.norm(self.route.point(near) - x[:2])
        d_any = np.linalg.norm(self.route.point(anywhere) - x[:2])
        self.progress = near if d_near <= d_any + 1.0 else anywhere
        s = np.empty(self.horizon + 1)
        s[0] = self.progress
        for k in range(self.horizon):
            # trapezoid on the speed profile keeps the last steps from overshooting the goal
            v0 = self._speed_at(s[k])
            s[k + 1] = min(L, s[k] + self.dt * 0.5 * (v0 + self._speed_at(s[k] + v0 * self.dt)))
        pos = self.route.point(s)
        ahead = self.route.point(s + self.heading_lookahead)
        # At the goal the lookahead point collapses onto the goal: blend into the goal heading.
        d = ahead - pos
        path_heading = np.arctan2(d[:, 1], d[:, 0])
        blend = np.clip((L - s) / self.heading_lookahead, 0.0, 1.0)
        heading = self.goal[2] + blend * wrap_angle(path_heading - self.goal[2])
        heading = np.where(np.linalg.norm(d, axis=1) > 1e-9, heading, self.goal[2])
        ref = np.zeros((self.horizon + 1, 6))
        ref[:, 0:2] = pos
        ref[:, 2] = x[2] + wrap_angle(heading - x[2])
        ref[:, 3] = self.speed(s)
        return ref
