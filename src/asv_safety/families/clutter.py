r"""The ``clutter`` family: one or two clusters of small obstacles, each with a passage beside it.

Each draw moves the start and the goal across the channel by up to 0.3 m (and the start heading
by up to 0.1 rad) and draws 1 or 2 clusters (equally likely). The stretch from
:data:`END_ROOM` plus :data:`SPREAD` ``[0]`` after the start to as much before the goal is cut
into equal slots, one per cluster; a cluster's centre stands in the middle half of its slot
along the channel, and two clusters' centres are at least ``2 SPREAD[0] +`` :data:`SEPARATION`
apart. A cluster holds 3 to 6 obstacles (uniform), of radii :math:`U[0.2, 0.5]` m, their
centres uniform within :math:`\pm` ``SPREAD`` of the cluster's centre (along, across the
channel) and apart (no two overlap). The cluster keeps a passage of at least
:data:`MIN_PASSAGE` of clear gap (:mod:`~.straight`) to the bank on one side, drawn at random:
its centre across the channel is drawn uniformly among the positions where every obstacle keeps
that gap to the passage bank and has its centre in the water. The route planner must then find
a route for the hull, around or through each cluster (:func:`~.episode.feasible`). The base's obstacles are dropped;
the flow is the base's, plus the optional uniform offset.
"""

from __future__ import annotations

import math

import numpy as np

from ..barriers import CircleObstacle
from ..scenario import Scenario
from .episode import MAX_TRIES, build, moved_ends, new_simulation, offset_flow, search
from .straight import LOWER, UPPER, side_borders

__all__ = ["CLUSTER_SIZES", "END_ROOM", "MIN_PASSAGE", "RADII", "SEPARATION", "SPREAD", "clutter_episode"]

CLUSTER_SIZES = (3, 6)
"""Least and most obstacles of a cluster."""
RADII = (0.2, 0.5)
"""Range (m) of the obstacles' radii."""
SPREAD = (0.8, 0.7)
"""Half extents (m) along and across the channel of a cluster's obstacle centres."""
SEPARATION = 2.0
"""Least distance (m) along the channel between obstacle centres of different clusters."""
MIN_PASSAGE = 1.5
"""Least clear gap (m) between a cluster and the bank on its passage side."""
END_ROOM = 3.0
"""Distance (m) along the channel kept free of clusters after the start and before the goal."""


def _offsets(rng: np.random.Generator, size: int) -> list[tuple[float, float, float]] | None:
    """``(dx, dy, r)`` of a cluster's obstacles around its centre, none overlapping another."""
    out: list[tuple[float, float, float]] = []
    for _ in range(size):
        for _ in range(50):
            dx, dy = rng.uniform(-SPREAD[0], SPREAD[0]), rng.uniform(-SPREAD[1], SPREAD[1])
            r = rng.uniform(*RADII)
            if all(math.hypot(dx - ox, dy - oy) >= r + orad for ox, oy, orad in out):
                out.append((float(dx), float(dy), float(r)))
                break
        else:
            return None
    return out


def _across(base: Scenario, x: float, offsets: list[tuple[float, float, float]], passage: str
            ) -> tuple[float, float]:
    """The range of the cluster centre's ``y`` keeping the passage and every centre in the water.

    Each condition is linear in ``y``: ``(a x_j + b (y + dy_j) + c) / |n| >= m`` with ``m`` the
    passage's clear gap plus ``r_j`` for the passage bank's borders, 0 for the others.
    """
    lo, hi = -math.inf, math.inf
    keep = {id(b) for b in side_borders(base, passage)}
    for dx, dy, r in offsets:
        for b in base.borders:
            norm = math.hypot(b.a, b.b)
            need = MIN_PASSAGE + r if id(b) in keep else 0.0
            const = (b.a * (x + dx) + b.b * dy + b.c) / norm
            slope = b.b / norm
            if abs(slope) < 1e-12:
                if const < need:
                    return math.inf, -math.inf
            elif slope > 0:
                lo = max(lo, (need - const) / slope)
            else:
                hi = min(hi, (need - const) / slope)
    return lo, hi


def _stations(rng: np.random.Generator, base: Scenario) -> list[float] | None:
    """The clusters' centres along the channel."""
    n = int(rng.integers(1, 3))
    x0, x1 = sorted((base.start.pose[0], base.goal.pose[0]))
    edges = np.linspace(x0 + END_ROOM + SPREAD[0], x1 - END_ROOM - SPREAD[0], n + 1)
    xs = [float(rng.uniform(e0 + 0.25 * (e1 - e0), e1 - 0.25 * (e1 - e0)))
          for e0, e1 in zip(edges[:-1], edges[1:], strict=True)]
    if n == 2 and xs[1] - xs[0] < 2.0 * SPREAD[0] + SEPARATION:
        return None
    return xs


def _clusters(rng: np.random.Generator, base: Scenario) -> list[CircleObstacle] | None:
    stations = _stations(rng, base)
    if stations is None:
        return None
    obstacles = []
    for x in stations:
        offsets = _offsets(rng, int(rng.integers(CLUSTER_SIZES[0], CLUSTER_SIZES[1] + 1)))
        if offsets is None:
            return None
        lo, hi = _across(base, x, offsets, LOWER if rng.uniform() < 0.5 else UPPER)
        if not lo <= hi:
            return None
        y = rng.uniform(lo, hi)
        obstacles += [CircleObstacle((x + dx, float(y + dy)), r) for dx, dy, r in offsets]
    return obstacles


def clutter_episode(base: Scenario, index: int, seed: int = 0, *, flow_offset: float = 0.0,
                    max_tries: int = MAX_TRIES) -> Scenario:
    """The ``index``-th episode of the ``clutter`` family (deterministic in ``(seed, index)``).

    Raises
    ------
    ConfigError
        When no feasible episode is found in ``max_tries`` draws (e.g. a channel too narrow).
    """

    def draw(rng: np.random.Generator) -> Scenario | None:
        start, goal = moved_ends(rng, base)
        obstacles = _clusters(rng, base)
        if obstacles is None:
            return None
        flow = offset_flow(rng, base.flow, flow_offset)
        return build(base, index, start=start, goal=goal, obstacles=tuple(obstacles), flow=flow,
                     simulation=new_simulation(rng, base))

    return search(draw, base, index, seed, "clutter", max_tries)
