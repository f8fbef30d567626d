r"""A route reference that gives way to traffic: a lateral offset, or a stop before the conflict.

The route is planned once, without traffic (:mod:`asv_safety.planning`). :class:`GiveWay` wraps
the route's reference and, at every step, looks ``preview`` seconds ahead along the route. A
route point :math:`\gamma(s)` shifted by :math:`\delta` along the route's left normal
:math:`n(s)` is *clear* when it keeps

- ``clearance`` (m) beyond every traffic vessel's forecast course
  (:meth:`~asv_safety.traffic_forecast.TrafficForecast.hold_distances`: where a stopped vessel would not
  be run into by one that keeps its course), and
- ``margin`` (m) from every scenario barrier (hull-inflated obstacles, banks), or as much as the
  route itself keeps there (the route is planned around them; an offset must not make it worse).

Both are of the hull's enclosing circle, or (``circles``, the filter's: its certificate keeps the
traffic and the barriers circle by circle) of each of the hull's circles with the heading along
the route. A certified plan comes to rest at a holdable heading near its own (under a cross-flow,
a crab angle), not exactly along the route: the test guides, the certificate decides.

The offset :math:`\delta` is the one, on a grid over ``[-width, width]``, that keeps the whole
preview window clear, preferring the current offset (no dithering between sides), then with
``passing = "starboard"`` the starboard side (:math:`\delta \le 0`, to the right of the route's
direction) of an oncoming vessel, then the smallest :math:`|\delta|`. When no offset clears the
whole window, the reference keeps the offset that clears the longest stretch and stops
``standoff`` metres before the first point that none clears: it waits there, beside the route,
until the traffic has passed. A member of our fleet that shares its plan
(``controller.share_plans``) is forecast along it here too. It does not stop when no vessel
can move (every one at rest and not allowed to leave: moored, or a member of our fleet that has
reached its goal): that wait
would never end, and the certificate keeps the distance. Near the goal the offset fades out (the
goal is where it is).

**Re-planning.** When no offset clears the window and the vessels that cannot move block it by
themselves (tested with the others left out), the route is planned again (``replan``: from where
the vessel is to the goal, :func:`~asv_safety.planning.replan_route`) around a
:class:`~asv_safety.keep_out.KeepOut` capsule per vessel that cannot move: the segment its
forecast holds (:meth:`~asv_safety.traffic_forecast.TrafficForecast.hold_distances`), grown by
what this test asks beyond it, so that the new route is clear of them for the same test. That
route may pass the obstacles on other sides (another homotopy class). The reference follows it
from then on, and so does the filter's certificate, whose stops are rebuilt along it. A vessel
that moves is waited for, never planned around (it will be gone). A re-plan is tried once per
set of vessels that cannot move (positions within ``0.5`` m of a set tried before), found or not:
a route that does not exist is not searched for at every step. :attr:`GiveWay.routes` lists the routes taken, the
planned one first; :meth:`GiveWay.reset` goes back to it.

**A stall** (``escape``, :class:`~.escape.StallEscape`, with or without traffic): when the vessel
makes no progress along the route for a while, the route is planned again round the other side
of the obstacle in front, out of the capsules of the vessels it was planned around. A wait for
traffic is not a stall: while the vessels that can move block some offset of the window by
themselves (the reference stops for them, or the certificate may), the progress is forgotten.

The reference only guides: the safety comes from the certificate (``filter``) or the constraints
(the OCP modes), which hold the traffic's barriers whatever the reference asks.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from ..barriers import BarrierSet
from ..keep_out import KeepOut
from ..planning import Route
from ..traffic import TrafficObservation
from ..traffic_forecast import REST_SPEED, TrafficForecast
from .escape import StallEscape

__all__ = ["GiveWay"]


class GiveWay:
    """A traffic-aware wrapper of a route reference (see the module docstring).

    Parameters
    ----------
    reference : callable
        ``reference(x) -> (N+1, 6)`` along ``route``, with ``reset()`` and ``progress`` (arc length).
    route : Route
    barriers : BarrierSet
    clearance : float
        Clearance (m) kept beyond every traffic vessel's course.
    margin : float
        Clearance (m) kept from every barrier.
    speed : float
        The reference's cruise speed (m/s): the preview window is ``speed * preview`` long.
    passing : {"any", "starboard"}
    preview : float
        How far ahead (s) conflicts are looked for.
    width : float
        The largest offset (m) either side.
    standoff : float
        How far (m) before a conflict nobody can clear the reference stops.
    spacing : float
        Arc length (m) between the points tested in the window.
    circles : bool
        Test the hull's circles (``barriers.hull``) along the route's direction, as the filter's
        certificate does, instead of its enclosing circle (which the OCP modes' constraints keep).
    replan : callable, optional
        ``replan(start (2,), keep_out) -> Route | None``: a route from ``start`` to the goal out of the
        :class:`~asv_safety.keep_out.KeepOut` capsules (module docstring, *Re-planning*); ``None``: never
        re-plan. Needs a wrapped reference with a ``route`` attribute.
    escape : StallEscape, optional
        What plans the route again when the vessel stalls (module docstring); needs ``replan``.
    """

    gives_way = True

    def __init__(self, reference: Callable[[np.ndarray], np.ndarray], route: Route, barriers: BarrierSet,
                 clearance: float, margin: float, speed: float, passing: str = "any", preview: float = 20.0,
                 width: float = 4.0, standoff: float = 1.5, spacing: float = 0.25, circles: bool = False,
                 replan: Callable[[np.ndarray, tuple[KeepOut, ...]], Route | None] | None = None,
                 escape: StallEscape | None = None) -> None:
        self.reference, self.route, self.barriers, self.planned = reference, route, barriers, route
        self.replan = replan if hasattr(reference, "route") else None
        self.escape = escape if self.replan is not None else None
        self.clearance, self.margin, self.passing = float(clearance), float(margin), passing
        self.window = max(float(speed) * float(preview), 1.0)
        self.offsets = np.linspace(-width, width, int(round(2 * width / 0.1)) + 1)
        self.standoff, self.spacing = float(standoff), float(spacing)
        self.circles = bool(circles)
        self.reset()

    def reset(self) -> None:
        """Back to no offset and the planned route, and the wrapped reference to its start."""
        self.delta = 0.0
        self.routes: list[Route] = [self.planned]
        """The routes taken, the planned one first (a re-plan appends its route)."""
        self._tried: list[np.ndarray] = []  # where the vessels that cannot move were at each re-plan tried
        self._kept: tuple[KeepOut, ...] = ()  # the capsules of the vessels the route was planned around
        self._follow(self.planned)
        if self.escape is not None:
            self.escape.reset()
        if hasattr(self.reference, "reset"):
            self.reference.reset()

    def _follow(self, route: Route) -> None:
        """Take ``route`` (the wrapped reference too, from its start)."""
        self.route = route
        if self.replan is not None:
            self.reference.route = route

    def _take(self, route: Route) -> None:
        """Follow a re-planned ``route`` from here (its start): no offset, the progress from the start again."""
        self._follow(route)
        self.reference.reset()
        self.routes.append(route)
        self.delta = 0.0
        if self.escape is not None:
            self.escape.hold()

    def __call__(self, x: np.ndarray, forecast: TrafficForecast | None = None) -> np.ndarray:
        """Reference states (N+1, 6): the route's, shifted by the offset, or stopping before a conflict."""
        ref = self.reference(x)
        if self.escape is not None:
            stalled = self.escape(x, float(getattr(self.reference, "progress", 0.0)), self.route, self._kept)
            if stalled is not None:
                self._take(stalled)
                ref = self.reference(x)
        if forecast is None or not len(forecast):
            self.delta = 0.0
            return ref
        s0 = float(getattr(self.reference, "progress", self.route.project(x[:2])))
        s = np.arange(s0, min(s0 + self.window, self.route.length) + 1e-9, self.spacing)
        clear = self._clear(s, forecast)  # (n_s, n_offsets)
        blocked = ~clear.all(axis=0)
        if self.escape is not None and blocked.any() and self._moving_blocks(s, forecast, blocked):
            self.escape.hold()  # waiting for traffic (here or at the certificate) is no stall
        ok = np.flatnonzero(~blocked)
        if not ok.size and self.replan is not None and self._replanned(x, s, forecast):
            return self(x, forecast)  # once: the new route keeps out of what blocked this one
        if ok.size:
            j, s_stop = self._choose(ok, x, forecast), None
        else:  # the offset that clears the longest stretch; stop before its first conflict
            reach = np.where(clear.all(axis=0), len(s), np.argmin(clear, axis=0))
            j = int(np.argmax(reach - 1e-3 * np.abs(self.offsets)))
            s_stop = None if _none_can_move(forecast) else s[min(int(reach[j]), len(s) - 1)] - self.standoff
        self.delta = float(self.offsets[j])
        return self._shifted(ref, s0, s_stop)

    def _replanned(self, x: np.ndarray, s: np.ndarray, forecast: TrafficForecast) -> bool:
        """Re-plan around the vessels that cannot move, if they alone block the window ``s``; True when the
        route changed.
        """
        fixed = _cannot_move(forecast)
        if not fixed.any():
            return False
        still = _subset(forecast, fixed)
        if self._clear(s, still).all(axis=0).any():  # they leave a way: what blocks moves, and is waited for
            return False
        where = still.observation.position
        if any(t.shape == where.shape and np.allclose(t, where, atol=0.5) for t in self._tried):
            return False
        self._tried.append(where.copy())
        walls = () if self.escape is None else self.escape.walls
        capsules = self._keep_out(still)
        route = self.replan(np.asarray(x[:2], dtype=float), capsules + walls)
        if route is None:
            return False
        self._kept = capsules
        self._take(route)
        return True

    def _moving_blocks(self, s: np.ndarray, forecast: TrafficForecast, blocked: np.ndarray) -> bool:
        """Whether the vessels that can move block some offset of the window ``s`` by themselves (``blocked``:
        the offsets every vessel blocks, which is the answer when all of them can move).
        """
        moving = ~_cannot_move(forecast)
        if not moving.any():
            return False
        if moving.all():
            return bool(blocked.any())
        return bool((~self._clear(s, _subset(forecast, moving)).all(axis=0)).any())

    def _keep_out(self, still: TrafficForecast) -> tuple[KeepOut, ...]:
        r"""A capsule per circle of ``still``: its held segment :math:`[c_0, c_0 + \bar v_0 T_{hold}]`, and the
        radius at which a route point keeps :meth:`_clear`'s clearance of it, less what the planner adds
        (the hull's lateral radius): :math:`R_0 - r_a + r_{own} - r + c`, with :math:`r_{own}` the circle
        tested (one of the hull's, or its enclosing one) and :math:`r` the lateral radius.
        """
        hull = self.barriers.hull
        own = hull.radius if self.circles else still.hull_radius
        r0 = still.growth()[0] - still.hull_radius + own - hull.radius + self.clearance
        a = still.observation.position
        b = a + still.sweep_velocity() * still.hold_time
        return tuple(KeepOut(tuple(a[i]), tuple(b[i]), float(r0[i])) for i in range(len(a)))

    def _clear(self, s: np.ndarray, forecast: TrafficForecast) -> np.ndarray:
        """Whether each route point, shifted by each offset, is clear: shape (n_s, n_offsets)."""
        base, n = self._frame(s)
        psi = np.arctan2(-n[:, 0], n[:, 1])  # along the route: the left normal turned back by a quarter turn
        pts = base[:, None, :] + self.offsets[None, :, None] * n[:, None, :]
        flat, psi_flat = pts.reshape(-1, 2), np.repeat(psi, len(self.offsets))
        hull = self.barriers.hull if self.circles else None
        if hull is None:
            d_t = forecast.hold_distances(flat, 0.0)[0]
        else:
            d_t = forecast.hull_distances(hull, flat, psi_flat, 0.0, hold=True)[0].reshape(len(flat), -1)
        ok = d_t.min(axis=1) >= self.clearance
        ok = ok.reshape(len(s), len(self.offsets))
        if len(self.barriers):  # an offset may not take the route closer to a barrier than margin, or than it is
            at, along = (psi_flat, psi) if self.circles else (None, None)  # no heading: the enclosing circle
            d_b = self.barriers.clearances(flat, at).min(axis=1).reshape(len(s), len(self.offsets))
            d_0 = self.barriers.clearances(base, along).min(axis=1)
            ok &= d_b >= np.minimum(self.margin, d_0)[:, None] - 1e-9
        return ok

    def _frame(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Route points (n, 2) and their left unit normals (n, 2)."""
        p = self.route.point(s)
        t = self.route.point(np.minimum(s + 0.1, self.route.length)) - self.route.point(np.maximum(s - 0.1, 0.0))
        t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
        return p, np.column_stack([-t[:, 1], t[:, 0]])

    def _choose(self, ok: np.ndarray, x: np.ndarray, forecast: TrafficForecast) -> int:
        """Among the offsets that clear the window: the current one, else the preferred side's smallest."""
        current = int(np.argmin(np.abs(self.offsets - self.delta)))
        if current in ok:
            return current
        if self.passing == "starboard" and self._oncoming(x, forecast):
            starboard = ok[self.offsets[ok] <= 0.0]
            if starboard.size:
                ok = starboard
        return int(ok[np.argmin(np.abs(self.offsets[ok]))])

    def _oncoming(self, x: np.ndarray, forecast: TrafficForecast) -> bool:
        """Some traffic vessel ahead comes towards us (its velocity against the route's direction)."""
        s0 = self.route.project(x[:2])
        _, n = self._frame(np.array([s0]))
        t = np.array([n[0, 1], -n[0, 0]])
        obs = forecast.observation
        ahead = (obs.position - x[:2]) @ t > 0.0
        return bool(np.any(ahead & (obs.velocity @ t < -0.05)))

    def _shifted(self, ref: np.ndarray, s0: float, s_stop: float | None) -> np.ndarray:
        """``ref`` moved by the offset along the normal (fading out near the goal), and held at ``s_stop``."""
        out = ref.copy()
        s = np.array([self.route.project(p, s0 - 0.5, s0 + 5.0) for p in ref[:, :2]])
        if s_stop is not None and np.any(s > s_stop):
            s_hold = max(s_stop, s0)
            beyond = s > s_hold
            out[beyond, 0:2] = self.route.point(np.full(int(beyond.sum()), s_hold))
            out[beyond, 3] = 0.0
            s = np.minimum(s, s_hold)
        _, n = self._frame(s)
        fade = np.clip((self.route.length - s) / max(self.window / 4.0, 1.0), 0.0, 1.0)
        out[:, 0:2] += (self.delta * fade)[:, None] * n
        return out


def _cannot_move(forecast: TrafficForecast) -> np.ndarray:
    """Which vessels of the forecast are at rest and may not leave (moored, or a fleet's member at its goal); at
    rest: the observed speed less three standard deviations of its noise under :data:`REST_SPEED`, as in the
    forecast's departure allowance.
    """
    obs = forecast.observation
    if obs.may_leave is None:
        return np.zeros(len(obs), dtype=bool)
    speed = np.maximum(0.0, np.linalg.norm(obs.velocity, axis=1) - 3.0 * np.asarray(obs.sigma, dtype=float)[:, 1])
    return (speed < REST_SPEED) & ~np.asarray(obs.may_leave, dtype=bool)


def _subset(forecast: TrafficForecast, mask: np.ndarray) -> TrafficForecast:
    """The forecast of the vessels of ``mask`` only (the same margins)."""
    obs, idx = forecast.observation, np.flatnonzero(mask)

    def pick(a: np.ndarray | None) -> np.ndarray | None:
        return None if a is None else np.asarray(a)[idx]

    sub = TrafficObservation(pick(obs.position), pick(obs.velocity), pick(obs.radius), pick(obs.sigma),
                             tuple(obs.names[i] for i in idx), pick(obs.heading), pick(obs.may_leave), pick(obs.size),
                             None if obs.plans is None else tuple(obs.plans[i] for i in idx))
    return dataclasses.replace(forecast, observation=sub)


def _none_can_move(forecast: TrafficForecast) -> bool:
    """Every vessel of the forecast is at rest and may not leave (the departure allowance is for the others)."""
    fixed = _cannot_move(forecast)
    return bool(fixed.size and fixed.all())
