r"""The ``traffic`` family: the paper slots with one other vessel, oncoming, ahead or crossing.

Each draw takes the ``paper`` family's start, goal and obstacles (:func:`~.paper.draw_slots`;
no obstacles with a vessel along the channel, see below) and adds one traffic vessel (length
:math:`U[1, 2]` m, beam :math:`U[0.25, 0.5]` m) of one of three kinds, in turn (episode ``i`` has
kind ``i mod 3``):

- ``oncoming``: from 1 m beyond the goal down the channel to 2 m before the start, at
  :math:`U[0.15, 0.35]` m/s, in a lane drawn across the channel;
- ``ahead``: a slower vessel in the same direction, starting :math:`U[3, 6]` m ahead of our start,
  at :math:`U[0.1, 0.2]` m/s, in a lane drawn across the channel;
- ``crossing``: across the channel at an abscissa :math:`U[5, L-5]` m along it, from bank to
  bank (either way) at :math:`U[0.15, 0.3]` m/s, leaving after :math:`U[0, 30]` s.

A lane along the channel keeps the vessel's hull circle inside the banks, and on one side of it
at least :data:`ROOM` m of water beyond our hull's diameter; at every abscissa along it some point
keeps :data:`GIVE_WAY_ROOM` of hull clearance from every barrier and from the vessel's hull (water
to give way in: an obstacle beside the lane must leave it). A
course must keep its hull circle :data:`OBSTACLE_GAP` m clear of every obstacle (the traffic does
not steer around them), and the vessel must not overlap our hull at the start. The flow is the
base's, plus the optional uniform offset; the noise seed is new.
"""

from __future__ import annotations

import math

import numpy as np

from .._ops import NUMPY
from ..scenario import Scenario
from ..traffic import TrafficVessel
from ..traffic_forecast import segment_residual
from .episode import MAX_TRIES, build, new_simulation, offset_flow, search
from .paper import draw_slots
from .straight import band

__all__ = ["GIVE_WAY_ROOM", "KINDS", "OBSTACLE_GAP", "ROOM", "traffic_episode"]

KINDS = ("oncoming", "ahead", "crossing")
"""The kinds of traffic vessel, one after the other along the episodes."""
ROOM = 1.5
"""Water (m) beyond our hull's diameter that a lane leaves on one side of the traffic's hull."""
GIVE_WAY_ROOM = 0.75
"""Hull clearance (m) of the water to give way in (about a hold's radius and margins)."""
OBSTACLE_GAP = 0.1
"""Least clearance (m) of a traffic course's hull circle from every obstacle."""


def _course_clear(points: np.ndarray, radius: float, obstacles: tuple) -> bool:
    """Whether the straight course through ``points`` (2, 2) keeps ``radius + OBSTACLE_GAP`` from every obstacle."""
    a, b = points
    for o in obstacles:
        if math.hypot(*segment_residual(np.asarray(o.center, dtype=float), a, b - a, NUMPY)) < \
                o.radius + radius + OBSTACLE_GAP:
            return False
    return True


def _room_clear(sc: Scenario, tv: TrafficVessel) -> bool:
    """Whether at every abscissa along the lane there is water to give way in: a point whose hull
    clearance from every barrier and from the traffic's hull circle is at least :data:`GIVE_WAY_ROOM`.
    """
    (xa, y_t), (xb, _) = tv.waypoints[0], tv.waypoints[-1]
    barriers = sc.barrier_set()
    lo, hi = band(sc, 0.5 * (xa + xb), 0.0)
    xs = np.arange(max(min(xa, xb), -1e3), min(max(xa, xb), 1e3), 0.5)
    ys = np.arange(lo, hi, 0.05)
    P = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
    d = barriers.distances(P)[0].min(axis=1) if len(barriers) else np.full(len(P), np.inf)
    gap = np.abs(P[:, 1] - y_t) - tv.radius - sc.vessel.hull_radius
    ok = (d >= GIVE_WAY_ROOM) & (gap >= GIVE_WAY_ROOM)
    return bool(ok.reshape(len(xs), len(ys)).any(axis=1).all())


def _vessel(rng: np.random.Generator, base: Scenario, x0: float, x1: float, kind: str) -> TrafficVessel | None:
    """One traffic vessel of ``kind`` between our start ``x0`` and goal ``x1`` (along ``x``)."""
    length, beam = float(rng.uniform(1.0, 2.0)), float(rng.uniform(0.25, 0.5))
    r_t, r_a = math.hypot(length, beam) / 2.0, base.vessel.hull_radius
    sign = 1.0 if x1 >= x0 else -1.0
    if kind == "crossing":
        xc = float(rng.uniform(min(x0, x1) + 5.0, max(x0, x1) - 5.0))
        lo, hi = band(base, xc, 0.0)
        ends = [[xc, hi + r_t + 0.5], [xc, lo - r_t - 0.5]]
        if rng.uniform() < 0.5:
            ends.reverse()
        return TrafficVessel(waypoints=tuple(map(tuple, ends)), speed=float(rng.uniform(0.15, 0.3)), length=length,
                             beam=beam, start_time=float(rng.uniform(0.0, 30.0)), name="crossing")
    xs = [x0 + sign * rng.uniform(3.0, 6.0), x1 + sign * 30.0] if kind == "ahead" else [x1 + sign, x0 - 2.0 * sign]
    lo, hi = band(base, xs[0], r_t)  # lanes inside the banks, with room beside the hull on one side
    need = 2.0 * r_a + ROOM
    width = max(0.0, hi - need - lo)
    if width <= 0.0:
        return None
    u = float(rng.uniform(0.0, 2.0 * width))
    y = lo + u if u < width else lo + need + (u - width)
    speed = float(rng.uniform(0.1, 0.2) if kind == "ahead" else rng.uniform(0.15, 0.35))
    return TrafficVessel(waypoints=((float(xs[0]), y), (float(xs[1]), y)), speed=speed, length=length, beam=beam,
                         name=kind)


def traffic_episode(base: Scenario, index: int, seed: int = 0, *, flow_offset: float = 0.0,
                    max_tries: int = MAX_TRIES) -> Scenario:
    """The ``index``-th episode of the ``traffic`` family (deterministic in ``(seed, index)``).

    Raises
    ------
    ConfigError
        When no feasible episode is found in ``max_tries`` draws.
    """
    kind = KINDS[index % len(KINDS)]
    # along the channel, the water to give way in must be free at every abscissa: in a channel as
    # narrow as the paper's (5 m, hull circles of 0.6-1 m) no obstacle leaves it, so there are none
    slot_base = base if kind == "crossing" else base.replace(obstacles=())

    def draw(rng: np.random.Generator) -> Scenario | None:
        slots = draw_slots(rng, slot_base)
        if slots is None:
            return None
        start, goal, obstacles = slots
        tv = _vessel(rng, base, start.pose[0], goal.pose[0], kind)
        if tv is None or not _course_clear(np.array([tv.waypoints[0], tv.waypoints[-1]]), tv.radius,
                                           tuple(obstacles)):
            return None
        sc = build(base, index, start=start, goal=goal, obstacles=tuple(obstacles), traffic=(tv,),
                   flow=offset_flow(rng, base.flow, flow_offset), simulation=new_simulation(rng, base))
        if sc is None or (tv.name != "crossing" and not _room_clear(sc, tv)):
            return None
        return sc

    return search(draw, base, index, seed, "traffic", max_tries)
