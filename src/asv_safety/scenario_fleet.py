"""A scenario's fleet: each member as a scenario of its own, its controller's view, and their checks.

Kept apart from :mod:`asv_safety.scenario` (which calls these on construction) so that the
scenario module stays one concept: the tables and their loading.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from typing import TYPE_CHECKING

from .errors import ConfigError
from .traffic import TrafficVessel

if TYPE_CHECKING:
    from .scenario import Scenario

__all__ = ["check_fleet", "fleet_member", "member_view"]

MAX_FLEET = 8
"""Most vessels of ours in one scenario (the scenario's own one included)."""


def fleet_member(sc: Scenario, i: int) -> Scenario:
    """Member ``i`` alone (``0``: the scenario's vessel), named ``<scenario>-<member>``."""
    if i == 0:
        return sc.replace(fleet=())
    fv = sc.fleet[i - 1]
    return sc.replace(name=f"{sc.name[:150]}-{sc.member_name(i)}"[:200], start=fv.start, goal=fv.goal, fleet=())


def member_view(sc: Scenario, i: int) -> Scenario:
    """Member ``i`` with every other member as a traffic vessel of our hull at its start (after the scenario's)."""
    v = sc.vessel
    others = tuple(TrafficVessel(waypoints=(tuple(m.start.pose[:2]),), heading=m.start.pose[2], name=sc.member_name(j),
                                 length=v.length, beam=v.beam)
                   for j, m in enumerate([sc, *sc.fleet]) if j != i)
    return dataclasses.replace(fleet_member(sc, i), traffic=sc.traffic + others)


def check_fleet(sc: Scenario) -> None:
    """Every member's start and goal valid (a scenario of its own), names unique, starts and goals apart.

    Raises
    ------
    ConfigError
        Naming ``fleet[i]``.
    """
    if not sc.fleet:
        return
    if len(sc.fleet) + 1 > MAX_FLEET:
        raise ConfigError(f"fleet has {len(sc.fleet)} vessels besides ours, over the limit of {MAX_FLEET - 1}",
                          field="fleet")
    names = [sc.member_name(i) for i in range(len(sc.fleet) + 1)]
    for i in range(1, len(names)):
        if names[i] in names[:i] or names[i] in {tv.name for tv in sc.traffic}:
            raise ConfigError(f"fleet[{i - 1}].name {names[i]!r} is used twice", field=f"fleet[{i - 1}].name")
        try:
            fleet_member(sc, i)
        except ConfigError as exc:
            raise ConfigError(f"fleet[{i - 1}]: {exc}", field=f"fleet[{i - 1}]") from None
    members = [sc, *sc.fleet]
    gap = 2.0 * sc.vessel.hull_radius
    for (i, a), (j, b) in itertools.combinations(enumerate(members), 2):
        for what in ("start", "goal"):
            pa, pb = getattr(a, what).pose, getattr(b, what).pose
            if math.hypot(pa[0] - pb[0], pa[1] - pb[1]) <= gap:
                raise ConfigError(f"the {what}s of {names[i]} and {names[j]} are closer than two hull radii "
                                  f"({gap:.3f} m)", field=f"fleet[{max(i, j) - 1}].{what}")
