"""Water a re-planned route keeps out of, besides the scenario's obstacles.

A :class:`KeepOut` is a capsule: the points within ``radius`` of a segment. The route planner
(:func:`~asv_safety.planning.replan_route`) grows it like an obstacle, by the hull's lateral
radius and the route's clearance. Two things make one: a traffic vessel that will not move (the
segment its forecast holds, :mod:`asv_safety.control.give_way`) and a wall that closes a passage
the vessel stalled in front of (:mod:`asv_safety.control.escape`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from shapely.geometry import LineString, Point, Polygon

from . import _checks as check

__all__ = ["KeepOut"]


@dataclass(frozen=True)
class KeepOut:
    """The points within ``radius`` (m, >= 0) of the segment from ``a`` to ``b`` (m; a point when they meet).

    Raises
    ------
    ConfigError
        On a point that is not two finite numbers, or a negative or non-finite radius.
    """

    a: tuple[float, float]
    b: tuple[float, float]
    radius: float

    def __post_init__(self) -> None:
        # finite numbers, not the scenario's coordinate bound: a wall may reach past the scenario's points
        # (to the next barrier), and a capsule is made inside the loop, where a bound would stop the run
        check.set_field(self, "a", check.vector("keep_out.a", tuple(np.asarray(self.a, dtype=float)), 2))
        check.set_field(self, "b", check.vector("keep_out.b", tuple(np.asarray(self.b, dtype=float)), 2))
        check.set_field(self, "radius", check.nonnegative("keep_out.radius", self.radius))

    def polygon(self, extra: float, quad: int) -> Polygon:
        """The capsule grown by ``extra`` (m), its round ends circumscribed by ``4 quad`` chords per turn (the
        chords stay outside the true capsule; the route planner's obstacle discs are capsules of one point).
        """
        inflate = 1.0 / math.cos(math.pi / (4 * quad))
        a, b = np.asarray(self.a, dtype=float), np.asarray(self.b, dtype=float)
        shape = Point(a) if float(np.hypot(*(b - a))) < 1e-9 else LineString([a, b])
        return shape.buffer((self.radius + extra) * inflate, quad_segs=quad)

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Distances (m) of ``points`` (K, 2) to the capsule (negative inside), shape (K,)."""
        p = np.asarray(points, dtype=float).reshape(-1, 2)
        a, b = np.asarray(self.a, dtype=float), np.asarray(self.b, dtype=float)
        d = b - a
        t = np.clip((p - a) @ d / max(float(d @ d), 1e-24), 0.0, 1.0)
        return np.linalg.norm(p - (a + t[:, None] * d), axis=1) - self.radius
