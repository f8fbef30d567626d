r"""Out of a stall: the route planned again, round the other side of the obstacle in front.

The certificate keeps the vessel safe, not moving. In front of a passage it cannot certify a way
through (a beam flow that leaves no holdable heading along the route, a passage longer than its
stops), it holds, safe, for as long as the run lasts. :class:`StallEscape` watches the progress
along the route (its arc length, once per control step). When the vessel has gained less than
``progress`` metres in ``after`` seconds, and the goal is more than ``goal_distance`` metres on, it
finds the pinch ahead: the route point within ``lookahead`` metres closest to an obstacle that
the route passes within ``near`` metres of, ahead of the vessel. It closes that passage with a
wall, a :class:`~asv_safety.keep_out.KeepOut` segment from the obstacle's centre through the
pinch to the first point beyond it inside another barrier (an obstacle, a bank, the water's
edge), and plans the route again from where the vessel is
(:func:`~asv_safety.planning.replan_route`), out of the walls of the earlier escapes and of what
the reference already keeps out of (traffic that will not move): the new route passes that
obstacle on its other side (another homotopy class). The next obstacle is tried when that leaves
no route. An obstacle is passed the other way at most once; without any route the vessel keeps
its own (and holds, safe) and tries again after ``after`` more seconds. A wait for traffic
(:meth:`StallEscape.hold`) is not a stall.

Only the reference changes: the certificate (or the OCP's constraints) decides what is safe, on
the new route as on the old one.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

import numpy as np

from ..barriers import BarrierSet
from ..keep_out import KeepOut
from ..planning import Route

__all__ = ["StallEscape"]


class StallEscape:
    """A stall monitor and its escape (see the module docstring).

    Parameters
    ----------
    replan : callable
        ``replan(start (2,), keep_out) -> Route | None`` (:func:`~asv_safety.planning.replan_route`).
    barriers : BarrierSet
    dt : float
        The control period (s): the monitor is called once per step.
    after : float
        Seconds without ``progress`` metres of progress that make a stall.
    progress : float
        Progress (m, along the route) that is not a stall.
    lookahead : float
        How far ahead (m) along the route the pinch is looked for.
    goal_distance : float
        No escape this close (m, along the route) to the goal: that is the arrival's business.
    near : float
        An obstacle is in the way when the route passes within this hull clearance (m) of it.
    reach : float
        The longest wall (m).
    """

    def __init__(self, replan: Callable[[np.ndarray, tuple[KeepOut, ...]], Route | None], barriers: BarrierSet,
                 dt: float, after: float = 15.0, progress: float = 0.5, lookahead: float = 4.0,
                 goal_distance: float = 1.5, near: float = 1.0, reach: float = 60.0) -> None:
        self.replan, self.barriers = replan, barriers
        self.steps = max(1, int(round(after / dt)))
        self.progress, self.lookahead, self.goal_distance = progress, lookahead, goal_distance
        self.near, self.reach = near, reach
        self.reset()

    def reset(self) -> None:
        """No walls, no obstacle passed the other way yet, the progress forgotten."""
        self.walls: tuple[KeepOut, ...] = ()
        """The walls of the escapes so far."""
        self._escaped: set[int] = set()
        self._trace: deque[float] = deque(maxlen=self.steps + 1)

    def hold(self) -> None:
        """The vessel waits on purpose (for traffic): the progress so far is no stall."""
        self._trace.clear()

    def __call__(self, x: np.ndarray, s: float, route: Route, keep_out: tuple[KeepOut, ...] = ()) -> Route | None:
        """Record the progress and, when the vessel is stalled, plan the route round the obstacle in front.

        Parameters
        ----------
        x : ndarray, shape (6,)
            The state (its position is where a new route starts).
        s : float
            The progress (m) along ``route`` at this step.
        route : Route
            The route the reference follows.
        keep_out : tuple of KeepOut
            What a new route must keep out of besides the walls (the vessels that cannot move that the
            reference planned around).

        Returns
        -------
        Route or None
            The new route, from the vessel to the goal; ``None`` while it is not stalled, near the goal,
            and when no obstacle ahead can be passed on its other side.
        """
        self._trace.append(float(s))
        if len(self._trace) <= self.steps or s - min(self._trace) >= self.progress:
            return None
        if route.length - s < self.goal_distance:
            return None
        self._trace.clear()
        start = np.asarray(x[:2], dtype=float)
        for i, wall in self._walls(route, s, start):
            new = self.replan(start, (*keep_out, *self.walls, wall))
            if new is not None:  # an obstacle counts as passed the other way only once that way exists
                self.walls = (*self.walls, wall)
                self._escaped.add(i)
                return new
        return None

    def _walls(self, route: Route, s: float, start: np.ndarray) -> list[tuple[int, KeepOut]]:
        r"""The walls that close the passages ahead, nearest obstacle first, with the obstacles' indices.

        For an obstacle :math:`(c, \rho)` whose closest point of the route within ``lookahead`` ahead,
        the pinch :math:`p`, lies ahead of the vessel and within ``near`` (m, hull clearance) of it: the
        segment from :math:`c` along :math:`u = (p - c)/\lVert p - c\rVert` to the first point of the ray
        inside another barrier (its raw shape: an obstacle's disc, beyond a bank, out of the water) plus
        0.1 m, or ``reach``. A wall that would cover the vessel itself (nearer than the hull's lateral radius)
        is left out: the new route could not start.
        """
        bars = self.barriers.barriers
        obstacles = [int(i) for i in np.flatnonzero(self.barriers.is_obstacle) if int(i) not in self._escaped]
        along = np.linspace(s, min(s + self.lookahead, route.length), 41)
        if not obstacles or along[-1] - along[0] < 1e-6:
            return []
        pts = route.point(along)
        d = self.barriers.clearances(pts)
        inflation = np.array([b.inflation for b in bars])
        found = []
        for i in obstacles:
            k = int(np.argmin(d[:, i]))
            if k == 0 or d[k, i] > self.near:  # alongside or past it, or not in the way
                continue
            c, rho = np.asarray(bars[i].shape.center, dtype=float), float(bars[i].shape.radius)
            u = (pts[k] - c) / max(float(np.hypot(*(pts[k] - c))), 1e-12)
            t = np.arange(rho, self.reach, 0.05)
            raw = self.barriers.clearances(c + t[:, None] * u) + inflation
            raw[:, i] = np.inf  # its own obstacle: the wall starts inside it
            inside = np.flatnonzero(raw.min(axis=1) <= 0.0)
            end = float(t[inside[0]]) + 0.1 if inside.size else self.reach
            wall = KeepOut(tuple(c), tuple(c + end * u), 0.0)
            if float(wall.distance(start[None, :])[0]) > self.barriers.hull.radius:
                found.append((float(d[k, i]), i, wall))
        return [(i, wall) for _, i, wall in sorted(found, key=lambda f: f[0])]
