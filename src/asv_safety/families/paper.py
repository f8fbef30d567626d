"""The ``paper`` family: the base's obstacles moved to new slots along a straight channel.

Each draw moves the start and the goal across the channel by up to 0.3 m (and the start heading
by up to 0.1 rad), and places as many obstacles as the base has (radii drawn from the base's),
one per slot: the stretch from 3 m after the start to 3 m before the goal is cut into equal
slots, each obstacle stands in the middle half of its slot along the channel and anywhere across
it where its centre keeps the hull margin from the banks, and it must leave a passage of two hull
beams beyond the hull margins above or below it. The flow is the base's, plus an optional
uniform offset (:func:`~asv_safety.families.episode.offset_flow`), and the noise seed is new.

These are the draws campaigns made before there were families, in the same order from the same
generator, kept by the same test (:func:`~.episode.feasible`): a campaign of the ``paper`` family
repeats, episode by episode, any campaign run before. For the same reason the family takes any
base the campaign took, a polygon waterway too (without obstacles only the start and the goal
move); it refuses only obstacles without a bank on each side, across which no slot is bounded
(:func:`paper_misfit`).

:func:`draw_slots` is shared by the families built on these slots (``crossflow``,
``start-state``).
"""

from __future__ import annotations

import numpy as np

from ..barriers import CircleObstacle
from ..scenario import Scenario
from ..scenario_tables import GoalConfig, StartConfig
from .episode import MAX_TRIES, build, moved_ends, new_simulation, offset_flow, search
from .straight import LOWER, UPPER, band, side_borders

__all__ = ["SLOT_END_ROOM", "draw_slots", "paper_episode", "paper_misfit"]

SLOT_END_ROOM = 3.0
"""Distance (m) along the channel kept free of slot obstacles after the start and before the goal."""

Slots = tuple[StartConfig, GoalConfig, list[CircleObstacle]]


def paper_misfit(base: Scenario) -> str | None:
    """Why the slots cannot be drawn on ``base`` (``None`` when they can)."""
    if base.obstacles and not (side_borders(base, LOWER) and side_borders(base, UPPER)):
        return f"{base.name!r} has obstacles but lacks a [[border]] bank below and one above to draw their slots across"
    return None


def draw_slots(rng: np.random.Generator, base: Scenario) -> Slots | None:
    """Start, goal and obstacles of one draw, or ``None`` when an obstacle leaves no passage."""
    r_a = base.vessel.hull_radius
    n_obs = len(base.obstacles)
    radii = [o.radius for o in base.obstacles] or [0.4]
    x0, x1 = base.start.pose[0], base.goal.pose[0]
    start, goal = moved_ends(rng, base)
    obstacles = []
    if n_obs:
        edges = np.linspace(min(x0, x1) + SLOT_END_ROOM, max(x0, x1) - SLOT_END_ROOM, n_obs + 1)
        for i in range(n_obs):
            r = float(rng.choice(radii))
            width = edges[i + 1] - edges[i]
            cx = rng.uniform(edges[i] + 0.25 * width, edges[i + 1] - 0.25 * width)
            lo, hi = band(base, cx, r_a)
            cy = rng.uniform(lo, hi)
            # a passage of two hull beams above or below the hull-inflated circle
            above, below = hi - (cy + r + r_a), (cy - r - r_a) - lo
            if max(above, below) < 2.0 * base.vessel.beam:
                return None
            obstacles.append(CircleObstacle((float(cx), float(cy)), r))
    return start, goal, obstacles


def paper_episode(base: Scenario, index: int, seed: int = 0, *, flow_offset: float = 0.0,
                  max_tries: int = MAX_TRIES) -> Scenario:
    """The ``index``-th episode of the ``paper`` family (deterministic in ``(seed, index)``).

    Parameters
    ----------
    base : Scenario
        A straight channel of borders along ``x``.
    index, seed : int
        Episode index and campaign seed.
    flow_offset : float
        Amplitude (N) of a uniform flow offset per component, kept inside the flow box.
    max_tries : int
        Draws before giving up.

    Raises
    ------
    ConfigError
        When no feasible layout is found in ``max_tries`` draws.
    """

    def draw(rng: np.random.Generator) -> Scenario | None:
        slots = draw_slots(rng, base)
        if slots is None:
            return None
        start, goal, obstacles = slots
        flow = offset_flow(rng, base.flow, flow_offset)
        return build(base, index, start=start, goal=goal, obstacles=tuple(obstacles), flow=flow,
                     simulation=new_simulation(rng, base))

    return search(draw, base, index, seed, "paper", max_tries)
