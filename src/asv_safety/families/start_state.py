r"""The ``start-state`` family: the paper slots, and a vessel already under way at the start.

Each draw takes the ``paper`` family's start, goal and obstacles (:func:`~.paper.draw_slots`),
then draws the start state: the heading within :data:`MAX_HEADING_OFFSET` of the channel's
direction (towards the goal along ``x``), the surge speed :math:`u \sim U[0, 0.5]` m/s, the
sway speed :math:`v \sim U[-0.05, 0.05]` m/s and the yaw rate :math:`r \sim U[-0.1, 0.1]` rad/s.
The start must stay clear: besides the checks of every family (the hull clear of everything,
a route for the hull), the point the start velocity reaches in
:data:`LOOKAHEAD` seconds,

.. math::

    p_0 + R(\psi_0) \begin{bmatrix} u_0 \\ v_0 \end{bmatrix} T ,

must keep the hull clear of every barrier too, so that the vessel has time to brake.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..scenario import Scenario
from .episode import MAX_TRIES, build, new_simulation, offset_flow, search
from .paper import draw_slots
from .straight import channel_direction

__all__ = ["LOOKAHEAD", "MAX_HEADING_OFFSET", "MAX_SURGE", "MAX_SWAY", "MAX_YAW_RATE", "start_state_episode"]

MAX_HEADING_OFFSET = math.pi / 4
"""Largest start heading (rad) away from the channel's direction."""
MAX_SURGE = 0.5
"""Largest start surge speed (m/s); it is drawn in ``[0, MAX_SURGE]``."""
MAX_SWAY = 0.05
"""Largest start sway speed (m/s) in magnitude."""
MAX_YAW_RATE = 0.1
"""Largest start yaw rate (rad/s) in magnitude."""
LOOKAHEAD = 1.0
"""Time (s) over which the start velocity must keep the hull clear."""


def _ahead(pose: tuple[float, float, float], velocity: tuple[float, float, float]) -> np.ndarray:
    """Where the start velocity carries the vessel in :data:`LOOKAHEAD` seconds, shape (2,)."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    u, v = velocity[0], velocity[1]
    return np.array([pose[0] + LOOKAHEAD * (c * u - s * v), pose[1] + LOOKAHEAD * (s * u + c * v)])


def start_state_episode(base: Scenario, index: int, seed: int = 0, *, flow_offset: float = 0.0,
                        max_tries: int = MAX_TRIES) -> Scenario:
    """The ``index``-th episode of the ``start-state`` family (deterministic in ``(seed, index)``).

    Raises
    ------
    ConfigError
        When no feasible episode is found in ``max_tries`` draws.
    """
    heading = channel_direction(base)

    def draw(rng: np.random.Generator) -> Scenario | None:
        slots = draw_slots(rng, base)
        if slots is None:
            return None
        start, goal, obstacles = slots
        psi = heading + rng.uniform(-MAX_HEADING_OFFSET, MAX_HEADING_OFFSET)
        velocity = (float(rng.uniform(0.0, MAX_SURGE)), float(rng.uniform(-MAX_SWAY, MAX_SWAY)),
                    float(rng.uniform(-MAX_YAW_RATE, MAX_YAW_RATE)))
        start = dataclasses.replace(start, pose=(start.pose[0], start.pose[1], float(psi)), velocity=velocity)
        flow = offset_flow(rng, base.flow, flow_offset)
        sc = build(base, index, start=start, goal=goal, obstacles=tuple(obstacles), flow=flow,
                   simulation=new_simulation(rng, base))
        if sc is None or np.min(sc.barrier_set().values(_ahead(start.pose, velocity))) < 0.0:
            return None
        return sc

    return search(draw, base, index, seed, "start-state", max_tries)
