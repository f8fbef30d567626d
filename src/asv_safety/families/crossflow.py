r"""The ``crossflow`` family: a steady uniform flow of random direction and strength, on the paper slots.

Each draw takes the ``paper`` family's start, goal and obstacles (:func:`~.paper.draw_slots`)
and replaces the flow by a ``uniform`` field. Its direction :math:`\theta` is uniform on
:math:`[-\pi, \pi)`; its strength is a fraction :math:`\lambda \sim U[0.3, 1]` of the largest
force along :math:`\theta` whose components stay inside the flow box
:math:`[-b_x, b_x] \times [-b_y, b_y]`:

.. math::

    w = \lambda\, s(\theta) (\cos\theta, \sin\theta), \qquad
    s(\theta) = \min\left(\frac{b_x}{|\cos\theta|}, \frac{b_y}{|\sin\theta|}\right),

so the flow lies in the box the robust controllers assume. With probability 0.3 the goal is
moved across the channel to :data:`GOAL_CLEARANCE` of hull clearance from the bank the flow
pushes towards (the lower bank when :math:`w_y < 0`, else the upper one). The box must be in
the earth frame with both half-widths positive.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..scenario import Scenario
from .episode import MAX_TRIES, build, new_simulation, search
from .paper import draw_slots
from .straight import band

__all__ = ["GOAL_AT_BANK", "GOAL_CLEARANCE", "MIN_STRENGTH", "crossflow_episode", "crossflow_misfit",
           "largest_force"]

MIN_STRENGTH = 0.3
"""Least strength of the flow, as a fraction of the largest force in the box along its direction."""
GOAL_AT_BANK = 0.3
"""Probability that the goal is moved towards the bank the flow pushes to."""
GOAL_CLEARANCE = 0.6
"""Hull clearance (m) of a goal moved towards that bank."""


def largest_force(theta: float, half_widths: tuple[float, float]) -> float:
    """The largest force (N) along ``theta`` whose components stay within ``half_widths``."""
    c, s = abs(math.cos(theta)), abs(math.sin(theta))
    return min(half_widths[0] / c if c > 1e-12 else math.inf, half_widths[1] / s if s > 1e-12 else math.inf)


def crossflow_misfit(base: Scenario) -> str | None:
    """Why the base's flow box cannot bound a random uniform flow (``None`` when it can)."""
    if base.flow.bound_frame != "earth":
        return f"{base.name!r} bounds its flow in the {base.flow.bound_frame} frame (crossflow needs earth)"
    if min(base.flow.half_widths) <= 0.0:
        return f"{base.name!r} has no flow bound (flow.bound = {base.flow.bound!r})"
    return None


def crossflow_episode(base: Scenario, index: int, seed: int = 0, *, max_tries: int = MAX_TRIES) -> Scenario:
    """The ``index``-th episode of the ``crossflow`` family (deterministic in ``(seed, index)``).

    Raises
    ------
    ConfigError
        When no feasible episode is found in ``max_tries`` draws.
    """
    margin = base.vessel.hull_radius + GOAL_CLEARANCE

    def draw(rng: np.random.Generator) -> Scenario | None:
        slots = draw_slots(rng, base)
        if slots is None:
            return None
        start, goal, obstacles = slots
        theta = rng.uniform(-math.pi, math.pi)
        strength = rng.uniform(MIN_STRENGTH, 1.0) * largest_force(theta, base.flow.half_widths)
        value = (float(strength * math.cos(theta)), float(strength * math.sin(theta)))
        if rng.uniform() < GOAL_AT_BANK:
            lo, hi = band(base, goal.pose[0], margin)
            y = lo if value[1] < 0.0 else hi
            goal = dataclasses.replace(goal, pose=(goal.pose[0], float(y), goal.pose[2]))
        flow = dataclasses.replace(base.flow, field="uniform", value=value)
        return build(base, index, start=start, goal=goal, obstacles=tuple(obstacles), flow=flow,
                     simulation=new_simulation(rng, base))

    return search(draw, base, index, seed, "crossflow", max_tries)

