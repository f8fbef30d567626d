r"""Where a certified plan may stop: stopping references along the route.

The certificate's plan ends with a policy that tracks a reference along the route
and comes to rest at a hold point :math:`p^\star`, around which a disk of radius
:math:`\rho_{hold}` must be clear (:mod:`asv_safety.control.hold`). Passing an
obstacle, a vessel can rarely stop beside it; it can commit to passing if it can
stop safely after it. :class:`StopPlanner` therefore looks along the route for the
first point, beyond the distance needed to brake, where a hold disk fits, and
builds the reference that cruises there and stops:

.. math::

    s^\star = \min\{ s \ge s_N + v_N^2 / (2 a) : d_i(\gamma(s)) \ge \rho_{hold} + \mu\ \forall i \},

with :math:`\gamma` the route, :math:`s_N` the projection of the plan's last free
state and :math:`v_N` its speed along the route; the speed profile accelerates (or
keeps its speed) at most to the cruise speed and brakes at :math:`a` to rest at
:math:`s^\star`, early enough to settle before the plan ends (when it cannot get there in time,
the same profile at the brisker ``escape_decel``). A goal too close to a bank
for a hold disk gets its own hold point, moved away from the bank just enough.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from ..barriers import BarrierSet
from ..model import NU
from ..planning import Route
from ..traffic_forecast import TrafficForecast
from .hold import HoldLaw
from .rollout import Tail

__all__ = ["StopPlanner", "hold_tail", "stop_here"]

_AIM = 5e-3
"""A hold point pushed off the route aims this far (m) beyond the hold clearance: a push makes up half of
what each clearance lacks, so alone against one barrier it would reach the clearance only in the limit."""


class StopPlanner:
    """Stopping references along a route.

    Parameters
    ----------
    route : Route
    barriers : BarrierSet
    clearance : float
        Least clearance (m) of a hold point: the hold radius plus the margin.
    dt : float
    steps : int
        Steps of the tail (its reference has one point per step).
    cruise_speed : float
        Top speed of the reference (m/s).
    decel : float
        Braking (and accelerating) rate of the reference (m/s^2).
    settle : float
        Time at rest the reference keeps at its end (s).
    spacing : float
        Arc length (m) between the route points where a hold may be.
    hold_heading : callable, optional
        ``hold_heading(psi, w_hat=None)``: the heading (rad) to come to rest at, given the heading
        ``psi`` and the flow estimate (:meth:`TerminalSet.nearest_heading
        <asv_safety.control.terminal.TerminalSet.nearest_heading>`).
    lateral_decel : float
        Braking rate (m/s^2) of the velocity across the route.
    escape_decel : float
        The rate (m/s^2) of a reference to a hold point that ``decel`` does not reach in time: a
        narrow passage with no room for a hold inside it must be crossed in one plan. The
        reference is only a proposal: the policy tracks it within the thrust bounds, and the
        certificate checks the states it gives (the nonlinear check included), not the reference.
    """

    def __init__(self, route: Route, barriers: BarrierSet, clearance: float, dt: float, steps: int,
                 cruise_speed: float, decel: float = 0.2, settle: float = 1.6, spacing: float = 0.05,
                 hold_heading: Callable[..., float] | None = None, lateral_decel: float = 0.03,
                 escape_decel: float = 0.4) -> None:
        self.source = route
        """The route it was built along (its own ``route`` ends at the goal's hold point)."""
        self._settings = dict(barriers=barriers, clearance=clearance, dt=dt, steps=steps, cruise_speed=cruise_speed,
                              decel=decel, settle=settle, spacing=spacing, hold_heading=hold_heading,
                              lateral_decel=lateral_decel, escape_decel=escape_decel)
        self.dt, self.steps, self.cruise, self.decel, self.settle = dt, steps, cruise_speed, decel, settle
        self.escape_decel = max(float(escape_decel), float(decel))
        self.lateral_decel = lateral_decel
        self.hold_heading = (lambda psi, w_hat=None: psi) if hold_heading is None else hold_heading
        goal_hold = self._clear_point(route.waypoints[-1], barriers, clearance)
        pts = np.vstack([route.waypoints, goal_hold[None, :]])
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        keep = np.concatenate([[True], seg > 1e-9])
        self.route = Route(waypoints=pts[keep])
        L = self.route.length
        self.s = np.linspace(0.0, L, max(2, int(math.ceil(L / spacing)) + 1))
        self.points = self.route.point(self.s)
        ahead = self.route.point(np.minimum(self.s + spacing, L)) - self.route.point(np.maximum(self.s - spacing, 0.0))
        self.heading = np.arctan2(ahead[:, 1], ahead[:, 0])
        self.barriers, self.clearance = barriers, clearance
        self.hold_psi = np.array([self.hold_heading(float(h)) for h in self.heading])
        self.ok = self._hold_distances(self.points, self.hold_psi)[0].min(axis=1, initial=np.inf) >= clearance
        self.ok[-1] = True  # the goal's own hold point is clear by construction (or as clear as it gets)
        self.shift = np.zeros_like(self.points)
        off = ~self.ok
        if np.any(off) and len(barriers):
            self.shift[off], self.ok[off] = self._shifted_holds(off)

    @property
    def goal_hold(self) -> np.ndarray:
        """The goal's hold point (2,): the route's end moved away from the barriers until its hold disk fits
        (or as far as it gets), the last point of :attr:`route`.
        """
        return self.route.waypoints[-1].copy()

    def along(self, route: Route) -> StopPlanner:
        """The same planner along another route (a re-planned one: :mod:`~asv_safety.control.give_way`)."""
        return StopPlanner(route, **self._settings)

    def steps_to_cross(self) -> int:
        r"""Tail steps the stopping reference needs to cross the route's longest stretch without a hold.

        A plan whose tail starts at the cruise speed :math:`v` less than a braking distance
        :math:`v^2 / (2 a)` before the last hold of a stretch of length :math:`G` (arc length between
        consecutive hold points; :math:`a` = ``decel``, the gentle rate) can no longer stop there and
        must end at the first hold after it, :math:`D = G + v^2 / (2 a)` ahead. At the brisk rate
        :math:`a_e` (``escape_decel``), cruising, braking and settling take

        .. math::

            T = \frac{D - v^2 / (2 a_e)}{v} + \frac{v}{a_e} + t_{settle}, \qquad
            M = \lceil T / \Delta t \rceil .

        Returns
        -------
        int
            :math:`M`, the tail steps (the goal's hold point counts as a hold; a stretch before the
            first hold of the route does not).
        """
        s_ok = self.s[self.ok]
        gap = float(np.max(np.diff(s_ok), initial=0.0))
        v, a = self.cruise, self.escape_decel
        distance = gap + v * v / (2.0 * self.decel)
        t = max(distance - v * v / (2.0 * a), 0.0) / v + v / a + self.settle
        return int(math.ceil(t / self.dt - 1e-9))

    def _hold_distances(self, points: np.ndarray, psi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:func:`_hull_distances` of the planner's barriers."""
        return _hull_distances(self.barriers, points, psi)

    def _shifted_holds(self, which: np.ndarray, iterations: int = 40) -> tuple[np.ndarray, np.ndarray]:
        r"""Hold points beside the route where it passes too close to a barrier for a hold on it.

        Each route point of ``which`` (a mask) is pushed across the route (along its normal :math:`n`)
        by the gradients of the clearances it lacks,

        .. math::

            q \leftarrow q + n n^\top \tfrac12 \sum_i g_i \max(0, c + \epsilon - d_i(q)),

        over every barrier and hull circle :math:`i` (:math:`\epsilon` = :data:`_AIM`), so that a route
        that keeps only a passage's clearance past a wider stretch of water still has holds there.
        Against one barrier a push makes up half of the lack; the circles of a hull beside a bank
        each add theirs, and the point may overshoot a little (it is checked where it lands). A
        point qualifies when the hold clearance :math:`c` is reached within a shift of :math:`c`;
        between two barriers closer than that (inside the passage) the pushes cancel and it does not.

        Returns
        -------
        shift : ndarray, shape (K, 2)
            The shift to the hold beside each point (zero where there is none).
        ok : ndarray, shape (K,)
        """
        p0, psi = self.points[which], self.hold_psi[which]
        normal = np.column_stack([-np.sin(self.heading[which]), np.cos(self.heading[which])])
        q = p0.copy()
        for _ in range(iterations):
            d, g = self._hold_distances(q, psi)
            lack = np.maximum(self.clearance + _AIM - d, 0.0)
            if not np.any(lack > 0.0):
                break
            push = 0.5 * (g * lack[..., None]).sum(axis=1)
            q = q + np.sum(push * normal, axis=1, keepdims=True) * normal  # across the route only
        d = self._hold_distances(q, psi)[0].min(axis=1)
        shift = q - p0
        ok = (d >= self.clearance) & (np.hypot(shift[:, 0], shift[:, 1]) <= self.clearance)
        return np.where(ok[:, None], shift, 0.0), ok

    @staticmethod
    def _clear_point(p: np.ndarray, barriers: BarrierSet, clearance: float, iterations: int = 20,
                     forecast: TrafficForecast | None = None, tau: float = 0.0, psi: float | None = None
                     ) -> np.ndarray:
        """``p`` moved away from the barriers (and the traffic's courses, for a hold reached ``tau`` s ahead)
        until its clearance reaches ``clearance`` (or as far as it gets): of each of the hull's circles at
        rest with heading ``psi``, or of the enclosing circle when no heading is given.
        """
        q = np.asarray(p, dtype=float).copy()
        if not len(barriers) and forecast is None:
            return q
        hull = barriers.hull
        circles = psi is not None and not hull.rotation_invariant
        for _ in range(iterations):  # a circle's clearance moves with the hold point at a fixed heading
            d, g = _hull_distances(barriers, q[None, :], np.array([psi])) if circles else barriers.distances(q[None, :])
            if forecast is not None:
                dt_, gt = (forecast.hull_distances(hull, q[None, :], np.array([psi]), tau, hold=True) if circles
                           else forecast.hold_distances(q[None, :], tau))
                d = np.concatenate([d, dt_.reshape(1, -1)], axis=1)
                g = np.concatenate([g, gt.reshape(1, -1, 2)], axis=1)
            lack = clearance - d[0]
            if np.all(lack <= 0.0):
                break
            q += 0.5 * (g[0] * np.maximum(lack, 0.0)[:, None]).sum(axis=0)
        return q

    def _profile(self, distance: float, v0: float, a: float) -> np.ndarray | None:
        """Arc length covered at the end of each tail step, at rate ``a``: to rest at ``distance``, or None if too
        far.
        """
        vmax = max(self.cruise, v0)
        t = self.dt * np.arange(1, self.steps + 1)
        t_avail = self.steps * self.dt - self.settle
        if distance <= v0 * v0 / (2.0 * a) + 1e-9:  # brake at once, a little harder if needed
            a_b = v0 * v0 / (2.0 * max(distance, 1e-9)) if v0 > 0 else a
            t_stop = v0 / a_b if a_b > 0 else 0.0
            tt = np.minimum(t, t_stop)
            return np.minimum(v0 * tt - 0.5 * a_b * tt * tt, distance)
        # accelerate (or keep v0) to v_peak, then brake to rest at ``distance``
        v_peak = math.sqrt(a * distance + 0.5 * v0 * v0)
        if v_peak > vmax:
            v_peak = vmax
        t1 = (v_peak - v0) / a
        d1 = v0 * t1 + 0.5 * a * t1 * t1
        t3 = v_peak / a
        d3 = 0.5 * v_peak * t3
        t2 = max(distance - d1 - d3, 0.0) / v_peak
        if t1 + t2 + t3 > t_avail:
            return None
        out = np.where(t <= t1, v0 * t + 0.5 * a * t * t, 0.0)
        mid = (t > t1) & (t <= t1 + t2)
        out = np.where(mid, d1 + v_peak * (t - t1), out)
        brk = t > t1 + t2
        tb = np.clip(t - t1 - t2, 0.0, t3)
        out = np.where(brk, d1 + v_peak * t2 + v_peak * tb - 0.5 * a * tb * tb, out)
        return np.minimum(out, distance)

    def tail(self, x: np.ndarray, forecast: TrafficForecast | None = None, tau: float = 0.0,
             w_hat: np.ndarray | None = None) -> Tail | None:
        """The stopping reference for a tail that starts at state ``x`` (6,), or None when no hold point
        ahead is reachable in time.

        It comes to rest at the heading ``hold_heading`` gives for the flow estimate ``w_hat`` (2,).

        With a traffic ``forecast`` (the tail ending ``tau`` s ahead), a hold point on a traffic
        vessel's course is moved off it (and the reference towards it, progressively): stopping in
        the way of a vessel that keeps its course is never safe.
        """
        tail = self._along_route(x, w_hat)
        if tail is None or forecast is None:
            return tail
        q = self._clear_point(tail.p_star, self.barriers, self.clearance, forecast=forecast, tau=tau,
                              psi=float(tail.ref[-1, 4]))
        shift = q - tail.p_star
        if float(np.hypot(*shift)) < 1e-6:
            return tail
        ref = tail.ref.copy()
        ref[:, 0:2] += tail.alpha[:, None] * shift[None, :]
        return Tail(ref=ref, alpha=tail.alpha, p_star=q)

    def _along_route(self, x: np.ndarray, w_hat: np.ndarray | None = None) -> Tail | None:
        """:meth:`tail` without traffic."""
        p = x[:2]
        k0 = int(np.argmin(np.sum((self.points - p) ** 2, axis=1)))
        s0 = self.s[k0]
        c, s_ = math.cos(x[2]), math.sin(x[2])
        vel0 = np.array([c * x[3] - s_ * x[4], s_ * x[3] + c * x[4]])
        t0 = np.array([math.cos(self.heading[k0]), math.sin(self.heading[k0])])
        v0 = max(float(vel0 @ t0), 0.0)
        s_min = s0 + v0 * v0 / (2.0 * self.decel)
        cand = np.flatnonzero(self.ok & (self.s >= s_min - 1e-9))
        if not len(cand):
            return None
        s_star = self.s[cand[0]]
        for a in (self.decel, self.escape_decel):  # the gentle profile; if it cannot get there in time, the brisk one
            prof = self._profile(s_star - s0, v0, a)
            if prof is not None:
                break
        if prof is None:
            return None
        s_k = s0 + prof
        speed = np.diff(np.concatenate([[s0], s_k])) / self.dt
        pos = self.route.point(s_k)
        idx = np.clip(np.searchsorted(self.s, s_k), 0, len(self.s) - 1)
        tangent_heading = self.heading[idx]
        tangent = np.column_stack([np.cos(tangent_heading), np.sin(tangent_heading)])
        vel = tangent * speed[:, None]
        # brake where the vessel is, parallel to the route: pulling it back to the route would ask for
        # sway, which the thrusters give least of (the certificate checks the clearance either way);
        # its velocity across the route brakes gently (sway is weak), drifting on meanwhile
        normal = np.array([-t0[1], t0[0]])
        v_lat = float(vel0 @ normal)
        t = self.dt * np.arange(1, self.steps + 1)
        tt = np.minimum(t, abs(v_lat) / self.lateral_decel)
        drift = np.sign(v_lat) * (abs(v_lat) * tt - 0.5 * self.lateral_decel * tt * tt)
        pos = pos + (p - self.points[k0]) + drift[:, None] * normal
        vel = vel + (np.sign(v_lat) * (abs(v_lat) - self.lateral_decel * tt))[:, None] * normal
        acc = np.diff(np.vstack([vel[:1], vel]), axis=0) / self.dt
        alpha = np.clip(prof / max(s_star - s0, 1e-9), 0.0, 1.0)
        # the heading turns smoothly, as the vessel slows down, from its own to the nearest one at which
        # the thrusters hold every flow of the box, and the estimated one with thrust to spare (the
        # route's corners would ask for yaw jumps)
        psi_hold = self.hold_heading(float(x[2]), w_hat)
        heading = x[2] + alpha * (psi_hold - x[2])
        k_star = int(cand[0])
        if np.any(self.shift[k_star]):  # a hold beside the route: the reference ends there, progressively
            # (positions only, as for a hold moved off a traffic vessel's course: the policy's feedback
            # answers the difference, and the certificate checks the states it gives)
            pos = pos + alpha[:, None] * (self.points[k_star] + self.shift[k_star] - pos[-1])[None, :]
        ref = np.column_stack([pos, vel, heading, acc])
        ref[-1, 2:4] = 0.0
        ref[-1, 5:7] = 0.0
        return Tail(ref=ref, alpha=alpha, p_star=pos[-1].copy())


def hold_tail(x: np.ndarray, steps: int, psi_hold: float | None = None) -> Tail:
    """A reference of ``steps`` points at rest where the state ``x`` (6,) is, turning to ``psi_hold``."""
    psi = np.linspace(x[2], x[2] if psi_hold is None else psi_hold, steps)
    ref = np.tile(np.array([x[0], x[1], 0.0, 0.0, x[2], 0.0, 0.0]), (steps, 1))
    ref[:, 4] = psi
    return Tail(ref=ref, alpha=np.ones(steps), p_star=np.asarray(x[:2], dtype=float).copy())


def stop_here(law: HoldLaw, nearest_heading: Callable[..., float], x: np.ndarray, w_hat: np.ndarray,
              N: int, M: int, dt: float) -> tuple[np.ndarray, Tail]:
    """Free inputs (N, 3) and reference (M steps) that stop the vessel where it is, with ``law``.

    The plan of last resort: the policy brakes over the free steps too (holding the present
    position), then holds where the vessel came to rest, turning to the holdable heading
    ``nearest_heading(psi, w_hat)`` gives.
    """
    x = np.asarray(x, dtype=float)
    hold = hold_tail(x, N, float(x[2]))
    V, xk = np.empty((N, NU)), x.copy()
    for k in range(N):
        V[k] = law.track(xk, hold.ref[0], w_ff=w_hat)
        xk = law.model.step(xk, V[k], w_hat, dt)
    return V, hold_tail(xk, M, nearest_heading(float(xk[2]), w_hat))


def _hull_distances(barriers: BarrierSet, points: np.ndarray, psi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Clearances (K, m) and gradients (K, m, 2) of the hull at rest at ``points`` (K, 2) with headings
    ``psi`` (K,): of the one hull circle to every barrier (``m = n_b``), or of each circle to every
    barrier (``m = n_c n_b``).
    """
    hull, K = barriers.hull, len(points)
    if not len(barriers):
        return np.zeros((K, 0)), np.zeros((K, 0, 2))
    if hull.rotation_invariant:
        return barriers.distances(points)
    d, g = barriers.distances(hull.centres(points, psi).reshape(-1, 2), circles=True)
    return d.reshape(K, -1), g.reshape(K, -1, 2)
