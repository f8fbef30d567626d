"""Families of randomized campaign episodes on polygon waterways.

An episode generator takes a base scenario, an episode index and a campaign seed and
returns a new, validated scenario, deterministically in ``(seed, index)``.

``bend`` (:func:`bend_episode`): the base's banks and flow, with new piers (rectangular holes
aligned with the current) and new circular obstacles placed along the reach, each within 1.5 m
across the channel of the base scenario's route (so that they stand in the way), start and goal
moved across the channel, and a new noise seed. The layout is feasible by construction: one
item per slot along the centre line (slots do not overlap), each leaving a passage of at least
two hull beams on one side beyond the hull margins, and the scenario is kept only when the route
planner finds a route with its full clearance.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from .barriers import CircleObstacle
from .errors import ConfigError
from .planning import plan_route, route_with_clearance
from .scenario import Scenario
from .waterway import WaterwayConfig

__all__ = ["bend_episode", "FAMILIES"]

END_ROOM = 6.0
"""Arc length (m) kept free of piers and obstacles after the start and before the goal."""
BANK_GAP = 0.3
"""Least gap (m) between a pier and the bank (a pier touching the bank would be part of it)."""


def _slot_item(rng: np.random.Generator, base: Scenario, s: float, kind: str, radii: list[float], near: float
               ) -> tuple[np.ndarray, float] | None:
    """A pier (rectangle ring) or an obstacle (centre, radius) at arc ``s``, within 1.5 m of the
    offset ``near`` across the channel, or ``None`` if it does not fit.
    """
    line = base.water().centerline()  # type: ignore[union-attr]
    c = np.array([np.interp(s, line.arc, line.vertices[:, j]) for j in range(2)])
    t = line.tangent(c)
    n = np.array([-t[1], t[0]])
    left = float(np.interp(s, line.arc, line.left))
    right = float(np.interp(s, line.arc, line.right))
    half = 0.5 * rng.uniform(0.6, 1.2) if kind == "pier" else float(rng.choice(radii))
    lo, hi = -right + half + BANK_GAP, left - half - BANK_GAP
    if hi <= lo:
        return None
    off = float(np.clip(near + rng.uniform(-1.5, 1.5), lo, hi))
    passage = max(left - (off + half), (off - half) + right) - 2.0 * base.vessel.hull_radius
    if passage < 2.0 * base.vessel.beam:
        return None
    centre = c + off * n
    if kind == "obstacle":
        return centre, half
    length = rng.uniform(1.5, 3.0)
    corners = [centre + a * 0.5 * length * t + b * half * n for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    return np.array(corners + corners[:1]), 0.0


def _moved(pose: tuple[float, float, float], normal: np.ndarray, shift: float, turn: float
           ) -> tuple[float, float, float]:
    return (float(pose[0] + shift * normal[0]), float(pose[1] + shift * normal[1]), float(pose[2] + turn))


def _route_offsets(base: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """Arc along the centre line and offset across it of the base's planned route (where traffic goes)."""
    line = base.water().centerline()  # type: ignore[union-attr]
    route = plan_route(base)
    seg, tau, _, offset = line.project(route.point(np.arange(0.0, route.length, 0.25)))
    arc = line.arc[seg] + tau * np.diff(line.arc)[seg]
    order = np.argsort(arc)
    return arc[order], offset[order]


def _layout(rng: np.random.Generator, base: Scenario, n_piers: int, n_obstacles: int,
            traffic: tuple[np.ndarray, np.ndarray]) -> tuple[list[Any], list[CircleObstacle]] | None:
    line = base.water().centerline()  # type: ignore[union-attr]
    s_a = float(line.arc[line.project(np.array(base.start.pose[:2]))[0]])
    s_b = float(line.arc[line.project(np.array(base.goal.pose[:2]))[0]])
    s_a, s_b = sorted((s_a, s_b))
    kinds = list(rng.permutation(["pier"] * n_piers + ["obstacle"] * n_obstacles))
    edges = np.linspace(s_a + END_ROOM, s_b - END_ROOM, len(kinds) + 1)
    radii = [o.radius for o in base.obstacles] or [0.3, 0.4, 0.5]
    piers, obstacles = [], []
    for kind, e0, e1 in zip(kinds, edges[:-1], edges[1:], strict=True):
        width = e1 - e0
        s = rng.uniform(e0 + 0.25 * width, e1 - 0.25 * width)
        item = _slot_item(rng, base, s, str(kind), radii, float(np.interp(s, *traffic)))
        if item is None:
            return None
        if kind == "pier":
            piers.append([[float(x), float(y)] for x, y in item[0]])
        else:
            obstacles.append(CircleObstacle((float(item[0][0]), float(item[0][1])), float(item[1])))
    return piers, obstacles


def bend_episode(base: Scenario, index: int, seed: int = 0, *, piers: int | None = None,
                 obstacles: int | None = None, max_tries: int = 200) -> Scenario:
    """The ``index``-th randomized episode of the ``bend`` family (deterministic in ``(seed, index)``).

    Parameters
    ----------
    base : Scenario
        With a ``[waterway]`` (its exterior ring is kept, its holes replaced).
    index, seed : int
        Episode index and campaign seed.
    piers, obstacles : int, optional
        How many of each; by default as many piers as the base has holes (at least one) and
        as many obstacles as the base has (two when it has none).
    max_tries : int
        Layouts drawn before giving up.

    Raises
    ------
    ConfigError
        Without a waterway, or when no feasible layout is found in ``max_tries`` draws.
    """
    if base.waterway is None:
        raise ConfigError(f"the bend family needs a scenario with a [waterway]; {base.name!r} has none",
                          field="waterway")
    rng = np.random.default_rng([seed, index])
    n_piers = max(1, len(base.waterway.interiors)) if piers is None else int(piers)
    n_obstacles = (len(base.obstacles) or 2) if obstacles is None else int(obstacles)
    line = base.water().centerline()  # type: ignore[union-attr]
    traffic = _route_offsets(base)
    for _ in range(max_tries):
        layout = _layout(rng, base, n_piers, n_obstacles, traffic)
        if layout is None:
            continue
        ends = []
        for pose in (base.start.pose, base.goal.pose):
            t = line.tangent(np.array(pose[:2]))
            ends.append(_moved(pose, np.array([-t[1], t[0]]), rng.uniform(-0.3, 0.3), rng.uniform(-0.1, 0.1)))
        try:
            sc = base.replace(
                name=f"{base.name}-ep{index}",
                start=dataclasses.replace(base.start, pose=ends[0]),
                goal=dataclasses.replace(base.goal, pose=(ends[1][0], ends[1][1], base.goal.pose[2])),
                waterway=WaterwayConfig(polygon=[list(p) for p in base.waterway.exterior], holes=layout[0]),
                obstacles=tuple(layout[1]),
                simulation=dataclasses.replace(base.simulation, seed=int(rng.integers(0, 2**31 - 1))))
        except ConfigError:
            continue
        if route_with_clearance(sc, sc.route.clearance) is not None:
            return sc
    raise ConfigError(f"no feasible bend layout found for episode {index} in {max_tries} draws")


FAMILIES = {"bend": bend_episode}
"""Episode generators by family name."""
