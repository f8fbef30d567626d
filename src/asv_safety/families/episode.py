"""What every family shares: the bounded search, the episode's name, noise seed and flow offset.

An episode is drawn from one generator, ``numpy.random.default_rng([seed, index])``: a draw
that does not fit (a layout that leaves no passage, a scenario that does not validate, or one
in which the route planner finds no route for the hull) is replaced by the generator's next
draw, at most ``max_tries`` times. The episode is therefore a deterministic function of the
base scenario, the campaign seed and the episode index.

"A route for the hull" is what :func:`~asv_safety.planning.plan_route` accepts, the planner
every run uses: a route keeping ``route.clearance`` beyond the hull margins, else the widest
route there is. A route exists at all exactly when one exists without clearance, so this is the
acceptance test the campaign has always applied (so the ``paper``
family draws the episodes of before), and it lets the narrow families put a gap narrower than
the full clearance needs on the only way through.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np

from ..disturbance import FlowConfig
from ..errors import ConfigError
from ..planning import plan_route
from ..scenario import Scenario
from ..scenario_tables import GoalConfig, SimulationConfig, StartConfig

__all__ = ["MAX_TRIES", "build", "episode_name", "feasible", "moved_ends", "new_simulation", "offset_flow", "search"]

MAX_TRIES = 200
"""Draws of one episode before it is given up (a :class:`~asv_safety.errors.ConfigError`)."""


def episode_name(base: Scenario, index: int) -> str:
    """``<base name>-ep<index>``, the base name cut so that the whole stays a valid name."""
    suffix = f"-ep{index}"
    return base.name[:200 - len(suffix)] + suffix


def moved_ends(rng: np.random.Generator, base: Scenario) -> tuple[StartConfig, GoalConfig]:
    """The base's start and goal moved across the channel (``y``) by up to 0.3 m, the start heading by up to 0.1 rad."""
    sy = rng.uniform(-0.3, 0.3)
    gy = rng.uniform(-0.3, 0.3)
    start = dataclasses.replace(base.start, pose=(base.start.pose[0], base.start.pose[1] + sy,
                                                  base.start.pose[2] + rng.uniform(-0.1, 0.1)))
    goal = dataclasses.replace(base.goal, pose=(base.goal.pose[0], base.goal.pose[1] + gy, base.goal.pose[2]))
    return start, goal


def new_simulation(rng: np.random.Generator, base: Scenario) -> SimulationConfig:
    """The base's ``[simulation]`` with a new noise seed drawn from ``rng``."""
    return dataclasses.replace(base.simulation, seed=int(rng.integers(0, 2**31 - 1)))


def offset_flow(rng: np.random.Generator, flow: FlowConfig, amplitude: float) -> FlowConfig:
    """``flow`` plus a uniform offset of at most ``amplitude`` (N) per component, inside the box.

    The offset is cut so that the field plus the offset stays inside ``[-bound, bound]``: a
    ``paper`` field keeps ``bound - |scale|`` of room, a ``uniform`` field is clipped to the box,
    ``none`` becomes a ``uniform`` field. Nothing is drawn when ``amplitude`` is 0.
    """
    if amplitude <= 0.0:
        return flow
    bound = min(flow.half_widths)
    room = max(0.0, bound - (abs(flow.scale) if flow.field == "paper" else 0.0))
    amp = min(amplitude, room)
    off = rng.uniform(-amp, amp, 2)
    value = tuple(float(v) for v in (off if flow.field != "uniform" else
                                     np.clip(np.array(flow.value) + off, -bound, bound)))
    field = flow.field if flow.field != "none" else "uniform"
    return dataclasses.replace(flow, field=field, value=value)


def build(base: Scenario, index: int, **changes: Any) -> Scenario | None:
    """The base with ``changes`` and the episode's name, or ``None`` when it does not validate."""
    try:
        return base.replace(name=episode_name(base, index), **changes)
    except ConfigError:
        return None


def feasible(sc: Scenario) -> bool:
    """True when the route planner finds a route for the hull (:func:`~asv_safety.planning.plan_route`)."""
    try:
        plan_route(sc)
    except ConfigError:
        return False
    return True


def search(draw: Callable[[np.random.Generator], Scenario | None], base: Scenario, index: int, seed: int,
           family: str, max_tries: int = MAX_TRIES) -> Scenario:
    """The first feasible draw of episode ``index``: ``draw(rng)`` at most ``max_tries`` times.

    Raises
    ------
    ConfigError
        When none of the draws is feasible (``field = "--family"``).
    """
    rng = np.random.default_rng([seed, index])
    for _ in range(max_tries):
        sc = draw(rng)
        if sc is not None and feasible(sc):
            return sc
    raise ConfigError(f"no feasible {family} layout found for episode {index} in {max_tries} draws "
                      f"(--family {family} on {base.name!r})", field="--family")
