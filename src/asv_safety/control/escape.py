r"""Out of a stall: the route planned again, round the other side of the obstacle in front.

The certificate keeps the vessel safe, not moving. In front of a passage it cannot certify a way
through (a beam flow that leaves no holdable heading along the route, a passage longer than its
stops), it holds, safe, for as long as the run lasts. :class:`StallEscape` watches the progress
along the route (its arc length, once per control step). When the vessel has gained less than
``progress`` metres in ``after`` seconds, and the goal is more than ``goal_distance`` metres on, it
finds the pinch ahead: the route point within ``lookahead`` metres closest to an obstacle. It
closes that passage with a wall, a :class:`~asv_safety.planning.KeepOut` segment from the
obstacle's centre through the pinch to the first point beyond it inside another barrier (an
obstacle, a bank, the water's edge), and plans the route again from where the vessel is
(:func:`~asv_safety.planning.replan_route`), with the walls of the earlier escapes: the new route
passes that obstacle on its other side (another homotopy class). At most once per obstacle;
without a route the vessel keeps its own (and holds, safe). A wait for traffic
(:meth:`StallEscape.hold`) is not a stall.

Only the reference changes: the certificate (or the OCP's constraints) decides what is safe, on
the new route as on the old one.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

import numpy as np

from ..barriers import BarrierSet
from ..planning import KeepOut, Route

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
    reach : float
        The longest wall (m).
    """

    def __init__(self, replan: Callable[[np.ndarray, tuple[KeepOut, ...]], Route | None], barriers: BarrierSet,
                 dt: float, after: float = 15.0, progress: float = 0.5, lookahead: float = 4.0,
                 goal_distance: float = 1.5, reach: float = 60.0) -> None:
        self.replan, self.barriers = replan, barriers
        self.steps = max(1, int(round(after / dt)))
        self.progress, self.lookahead, self.goal_distance, self.reach = progress, lookahead, goal_distance, reach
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

    def __call__(self, x: np.ndarray, s: float, route: Route) -> Route | None:
        """Record the progress ``s`` (m) along ``route`` at state ``x``; a new route when the vessel is stalled."""
        self._trace.append(float(s))
        if len(self._trace) <= self.steps or s - min(self._trace) >= self.progress:
            return None
        if route.length - s < self.goal_distance:
            return None
        self._trace.clear()
        wall = self._wall(route, s)
        if wall is None:
            return None
        new = self.replan(np.asarray(x[:2], dtype=float), (*self.walls, wall))
        if new is not None:
            self.walls = (*self.walls, wall)
        return new

    def _wall(self, route: Route, s: float) -> KeepOut | None:
        """The wall that closes the passage at the pinch ahead (``None`` without an obstacle left to pass)."""
        shapes = [b.shape for b in self.barriers.barriers]
        left = [i for i in np.flatnonzero(self.barriers.is_obstacle) if int(i) not in self._escaped]
        if not left:
            return None
        along = np.linspace(s, min(s + self.lookahead, route.length), 41)
        pts = route.point(along)
        d = self.barriers.clearances(pts)[:, left]
        k, j = np.unravel_index(int(np.argmin(d)), d.shape)
        i = int(left[j])
        self._escaped.add(i)
        c, rho = np.asarray(shapes[i].center, dtype=float), float(shapes[i].radius)
        u = pts[k] - c
        if float(np.hypot(*u)) < 1e-9:
            return None
        u /= np.hypot(*u)
        t = np.arange(rho, self.reach, 0.05)
        raw = self.barriers.clearances(c + t[:, None] * u) + np.array([b.inflation for b in self.barriers.barriers])
        raw[:, i] = np.inf  # its own obstacle: the wall starts inside it
        inside = np.flatnonzero(raw.min(axis=1) <= 0.0)
        end = float(t[inside[0]]) + 0.1 if inside.size else self.reach
        return KeepOut(tuple(c), tuple(c + end * u), 0.0)
