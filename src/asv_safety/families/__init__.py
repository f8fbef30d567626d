"""Families of randomized campaign episodes.

A family turns a base scenario, a campaign seed and an episode index into a new, validated
scenario, deterministically: the same ``(base, seed, index)`` always gives the same episode.
Every episode is valid: start and goal keep the hull clear of everything, and the route
planner finds a route for the hull (:func:`~asv_safety.planning.plan_route`; ``bend`` asks for
the full ``route.clearance``). A draw that is not is replaced by the next one of the episode's
generator, at most ``max_tries`` times, then a :class:`~asv_safety.errors.ConfigError`
(:mod:`.episode`). The Campaigns section of ``docs/reliability.md`` describes each family.
:data:`FAMILIES` lists them; :func:`generate` draws an episode of any of them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from .. import _checks as check
from ..errors import ConfigError
from ..scenario import Scenario
from .bend import bend_episode
from .clutter import clutter_episode
from .crossflow import crossflow_episode, crossflow_misfit
from .episode import MAX_TRIES
from .narrows import narrows_episode
from .paper import paper_episode, paper_misfit
from .start_state import start_state_episode
from .straight import misfit as straight_misfit
from .traffic import traffic_episode

__all__ = ["ALIASES", "DEFAULT_FAMILY", "FAMILIES", "Family", "bend_episode", "canonical_family", "check_family",
           "clutter_episode", "crossflow_episode", "family_lines", "generate", "narrows_episode", "paper_episode",
           "paper_misfit", "start_state_episode", "traffic_episode"]


def _bend_misfit(base: Scenario) -> str | None:
    return None if base.waterway is not None else f"{base.name!r} has no [waterway] (polygon banks)"


def _crossflow_misfit(base: Scenario) -> str | None:
    return straight_misfit(base) or crossflow_misfit(base)


@dataclass(frozen=True)
class Family:
    """A family of episodes: its name, one line about it, its generator and what it needs."""

    name: str
    summary: str
    """One line: what is random."""
    generate: Callable[..., Scenario]
    """``generate(base, index, seed, *, [flow_offset,] max_tries) -> Scenario``."""
    misfit: Callable[[Scenario], str | None]
    """Why a base scenario does not fit the family (``None`` when it does)."""
    flow_offset: bool = True
    """Whether the family takes ``flow_offset`` (those that draw their own flow do not)."""


FAMILIES: dict[str, Family] = {f.name: f for f in (
    Family("paper", "the base's obstacles, one per slot along the channel; start and goal moved across it",
           paper_episode, paper_misfit),
    Family("crossflow", "paper slots in a steady uniform flow of random direction and strength inside the flow "
           "box; 30 % of goals 0.6 m off the bank it pushes to", crossflow_episode, _crossflow_misfit,
           flow_offset=False),
    Family("narrows", "a clear gap of 1.5-3 m (an obstacle off a bank, or a gate of two) in the way of the "
           "straight route", narrows_episode, straight_misfit),
    Family("clutter", "1-2 clusters of 3-6 obstacles (radii 0.2-0.5 m), each with a passage of at least 1.5 m "
           "beside it", clutter_episode, straight_misfit),
    Family("start-state", "paper slots; under way at the start: heading within 45 degrees of the channel, surge "
           "up to 0.5 m/s, small sway and yaw rate", start_state_episode, straight_misfit),
    Family("bend", "polygon waterways: new piers and obstacles along the reach, in the way of its route",
           bend_episode, _bend_misfit, flow_offset=False),
    Family("traffic", "paper slots and one other vessel: oncoming, slower ahead, or crossing the channel",
           traffic_episode, straight_misfit),
)}
"""The families by name."""
ALIASES = {"slots": "paper"}
"""Former names of families (``slots``: the name the first campaign manifests recorded)."""
DEFAULT_FAMILY = "paper"
"""The family of a campaign that names none."""


def canonical_family(name: str) -> str:
    """The family's name (an alias resolved).

    Raises
    ------
    ConfigError
        For an unknown name (``field = "--family"``), with the closest one.
    """
    name = ALIASES.get(name, name) if isinstance(name, str) else name
    return check.choice("--family", name, list(FAMILIES))


def check_family(base: Scenario, name: str, flow_offset: float = 0.0) -> str:
    """The family's name, once it is known to fit ``base`` (and ``flow_offset``).

    Raises
    ------
    ConfigError
        For an unknown family, a base it does not fit (``field = "--family"``), or a flow offset
        with a family that draws its own flow (``field = "--flow-offset"``).
    """
    name = canonical_family(name)
    family = FAMILIES[name]
    why = family.misfit(base)
    if why is not None:
        raise ConfigError(f"--family {name} does not fit this scenario: {why}", field="--family")
    if flow_offset > 0.0 and not family.flow_offset:
        takes = ", ".join(n for n, f in FAMILIES.items() if f.flow_offset)
        raise ConfigError(f"--flow-offset applies to the families {takes}, not to --family {name}",
                          field="--flow-offset")
    return name


def generate(base: Scenario, index: int, seed: int = 0, *, family: str = DEFAULT_FAMILY, flow_offset: float = 0.0,
             max_tries: int = MAX_TRIES) -> Scenario:
    """The ``index``-th episode of ``family`` on ``base`` (deterministic in ``(base, seed, index)``).

    Raises
    ------
    ConfigError
        When the family is unknown or does not fit (:func:`check_family`), or when no feasible
        episode is found in ``max_tries`` draws.
    """
    name = check_family(base, family, flow_offset)
    if FAMILIES[name].flow_offset:
        return FAMILIES[name].generate(base, index, seed, flow_offset=flow_offset, max_tries=max_tries)
    return FAMILIES[name].generate(base, index, seed, max_tries=max_tries)


def family_lines() -> list[str]:
    """One line per family: ``name  what is random``."""
    width = max(len(n) for n in FAMILIES)
    return [f"{f.name:<{width}}  {f.summary}" for f in FAMILIES.values()]
