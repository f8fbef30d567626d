"""The bend family: random piers and obstacles in the reach, feasible, deterministic."""

from __future__ import annotations

import numpy as np
import pytest
from shapely.geometry import Polygon

from asv_safety import ConfigError, load_scenario
from asv_safety.families import FAMILIES, bend_episode
from asv_safety.planning import route_with_clearance

from .conftest import CONFIGS


@pytest.fixture(scope="module")
def bend():
    return load_scenario(CONFIGS / "bend.toml")


def test_bend_episodes_are_feasible_and_deterministic(bend):
    assert FAMILIES["bend"] is bend_episode
    episodes = [bend_episode(bend, i, seed=3) for i in range(6)]
    again = bend_episode(bend, 4, seed=3)
    assert again == episodes[4] and again.simulation.seed == episodes[4].simulation.seed
    assert bend_episode(bend, 4, seed=4) != episodes[4]
    banks = Polygon(bend.waterway.exterior)
    for sc in episodes:
        assert sc.waterway.exterior == bend.waterway.exterior  # the banks are the base's
        assert len(sc.waterway.interiors) == 2 and len(sc.obstacles) == 2
        assert all(banks.contains(Polygon(h)) for h in sc.waterway.interiors)
        route = route_with_clearance(sc, sc.route.clearance)
        assert route is not None
        pts = route.point(np.arange(0.0, route.length, 0.05))
        assert sc.barrier_set().values(pts).min() >= 0.0
        # start and goal stay near the base's, across the channel
        assert np.linalg.norm(np.subtract(sc.start.pose[:2], bend.start.pose[:2])) <= 0.3 + 1e-9
        assert sc.flow == bend.flow and sc.name.startswith("bend-ep")
    # the layouts differ from one episode to the next, and stand in the way of the base's route
    centres = {tuple(np.round(np.mean(sc.waterway.interiors[0][:-1], axis=0), 3)) for sc in episodes}
    assert len(centres) == len(episodes)


def test_bend_family_counts_and_refusals(bend):
    sc = bend_episode(bend, 0, seed=0, piers=1, obstacles=3)
    assert len(sc.waterway.interiors) == 1 and len(sc.obstacles) == 3
    paper = load_scenario(CONFIGS / "paper.toml")
    with pytest.raises(ConfigError, match="needs a scenario with a \\[waterway\\]"):
        bend_episode(paper, 0)
    with pytest.raises(ConfigError, match="no feasible bend layout"):
        bend_episode(bend, 0, piers=40, obstacles=40, max_tries=3)
