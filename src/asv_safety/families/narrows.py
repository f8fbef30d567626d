r"""The ``narrows`` family: a narrow gap in the way of the straight route.

Each draw moves the start and the goal across the channel by up to 0.3 m (and the start heading
by up to 0.1 rad), picks a station :math:`x_n` along the channel at least :data:`END_ROOM` from
the start and the goal, a clear gap :math:`g \sim U[1.5, 3.0]` m (free water between edges,
:mod:`~.straight`) and one of two structures with equal probability:

- ``bank``: one obstacle of radius :math:`U[0.3, 0.8]` m whose edge is :math:`g` from one bank
  (drawn at random), measured along that bank's normal; its other side must leave at least
  :math:`g` too, so :math:`g` is the smallest gap;
- ``gate``: two obstacles on the line :math:`x = x_n`, the gap :math:`g` between them, its middle
  drawn across the channel; each reaches into its own bank by an overlap :math:`U[0.05, 0.4]` m
  (which fixes its radius), so the gate's opening is the only passage there.

The structure must stand in the way: the straight segment from start to goal crosses at least
one obstacle inflated by the hull radius. The route planner then has to find a route for the
hull (:func:`~.episode.feasible`): the full ``route.clearance`` needs roughly :math:`2 (r_a +
clearance)` (1.9 m) of gap, so through a narrower gate the route keeps what the gap leaves (the
hull circle alone needs :math:`2 r_a`, 1.29 m); a ``bank`` obstacle's gap is the smaller of its
two, so the route may pass on either side. The base's obstacles are dropped; the flow is the
base's (the paper field for ``configs/paper.toml``), plus the optional uniform offset.
"""

from __future__ import annotations

import math

import numpy as np

from ..barriers import Border, CircleObstacle
from ..scenario import Scenario
from .episode import MAX_TRIES, build, moved_ends, new_simulation, offset_flow, search
from .straight import LOWER, UPPER, band, bank_gap, side_borders, signed_distance

__all__ = ["END_ROOM", "GAP_RANGE", "OVERLAP_RANGE", "RADIUS_RANGE", "narrows_episode"]

GAP_RANGE = (1.5, 3.0)
"""Range (m) of the clear gap."""
RADIUS_RANGE = (0.3, 0.8)
"""Radius range (m) of a ``bank`` obstacle."""
OVERLAP_RANGE = (0.05, 0.4)
"""Range (m) of how far a gate's obstacle reaches into its bank."""
END_ROOM = 4.0
"""Distance (m) along the channel from the start and from the goal to the narrows."""


def _binding(sc: Scenario, side: str, p: np.ndarray) -> Border:
    """The border on ``side`` nearest the point ``p``."""
    return min(side_borders(sc, side), key=lambda b: float(signed_distance(b, p)))


def _normal(b: Border) -> np.ndarray:
    """The unit normal of a border, pointing into the water."""
    return np.array([b.a, b.b]) / math.hypot(b.a, b.b)


def _bank_obstacle(rng: np.random.Generator, base: Scenario, x: float, gap: float) -> list[CircleObstacle] | None:
    """One obstacle at ``x`` whose edge is ``gap`` from one bank, leaving at least as much on its other side."""
    side, other = (LOWER, UPPER) if rng.uniform() < 0.5 else (UPPER, LOWER)
    radius = rng.uniform(*RADIUS_RANGE)
    lo, hi = band(base, x, 0.0)
    foot = np.array([x, lo if side == LOWER else hi])  # on the bank of the gap
    centre = foot + (gap + radius) * _normal(_binding(base, side, foot))
    if bank_gap(base, centre, radius, side) < gap - 1e-9 or bank_gap(base, centre, radius, other) < gap:
        return None
    return [CircleObstacle((float(centre[0]), float(centre[1])), float(radius))]


def _gate(rng: np.random.Generator, base: Scenario, x: float, gap: float) -> list[CircleObstacle] | None:
    """Two obstacles on the line through ``x`` across the channel, ``gap`` between them, each into its bank."""
    lo, hi = band(base, x, 0.0)
    room = OVERLAP_RANGE[1]  # a centre in the water needs the overlap's room between the gap and the bank
    if hi - lo < gap + 2 * room:
        return None
    middle = np.array([x, rng.uniform(lo + 0.5 * gap + room, hi - 0.5 * gap - room)])
    out = []
    for side, sign in ((LOWER, -1.0), (UPPER, 1.0)):
        bank = _binding(base, side, middle)
        k = float(-sign * _normal(bank)[1])  # > 0: how fast the centre approaches the bank along y
        # c = middle + sign (gap / 2 + r) e_y reaches into the bank by the overlap o: d(c) - r = -o
        overlap = rng.uniform(*OVERLAP_RANGE)
        radius = (float(signed_distance(bank, middle)) - 0.5 * gap * k + overlap) / (1.0 + k)
        centre = middle + sign * (0.5 * gap + radius) * np.array([0.0, 1.0])
        if signed_distance(bank, centre) < 0.0:  # a centre on land: the bank itself would be the gate
            return None
        out.append(CircleObstacle((float(centre[0]), float(centre[1])), float(radius)))
    return out


def _in_the_way(start: np.ndarray, goal: np.ndarray, obstacles: list[CircleObstacle], r_a: float) -> bool:
    """True when the segment from start to goal crosses an obstacle inflated by the hull radius."""
    d = goal - start
    for o in obstacles:
        c = np.array(o.center)
        t = float(np.clip(np.dot(c - start, d) / np.dot(d, d), 0.0, 1.0))
        if np.linalg.norm(start + t * d - c) < o.radius + r_a:
            return True
    return False


def narrows_episode(base: Scenario, index: int, seed: int = 0, *, flow_offset: float = 0.0,
                    max_tries: int = MAX_TRIES) -> Scenario:
    """The ``index``-th episode of the ``narrows`` family (deterministic in ``(seed, index)``).

    Raises
    ------
    ConfigError
        When no feasible episode is found in ``max_tries`` draws.
    """
    x0, x1 = sorted((base.start.pose[0], base.goal.pose[0]))

    def draw(rng: np.random.Generator) -> Scenario | None:
        start, goal = moved_ends(rng, base)
        x = rng.uniform(x0 + END_ROOM, x1 - END_ROOM)
        gap = rng.uniform(*GAP_RANGE)
        obstacles = (_gate if rng.uniform() < 0.5 else _bank_obstacle)(rng, base, x, gap)
        if obstacles is None or not _in_the_way(np.array(start.pose[:2]), np.array(goal.pose[:2]), obstacles,
                                                base.vessel.hull_radius):
            return None
        flow = offset_flow(rng, base.flow, flow_offset)
        return build(base, index, start=start, goal=goal, obstacles=tuple(obstacles), flow=flow,
                     simulation=new_simulation(rng, base))

    return search(draw, base, index, seed, "narrows", max_tries)
