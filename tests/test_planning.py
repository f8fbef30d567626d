"""The route planner: collision-free, weaving, refusing blocked channels."""

from __future__ import annotations

import numpy as np
import pytest

from asv_safety import ConfigError, plan_route, scenario_from_dict
from asv_safety.model import wrap_angle
from asv_safety.planning import PathReference


def _densify(route, step=0.02):
    s = np.arange(0.0, route.length + step, step)
    return route.point(s)


def test_route_is_collision_free_and_weaves(paper):
    route = plan_route(paper)
    np.testing.assert_allclose(route.waypoints[0], paper.start.pose[:2])
    np.testing.assert_allclose(route.waypoints[-1], paper.goal.pose[:2])
    pts = _densify(route)
    h = paper.barrier_set().values(pts)
    assert h.min() > 0.0
    # above the first and third obstacle, below the second and fourth (the paper's layout)
    for (ox, oy), above in zip([o.center for o in paper.obstacles], [True, False, True, False], strict=True):
        y_at = np.interp(ox, pts[:, 0], pts[:, 1])
        assert (y_at > oy) == above


def test_blocked_channel_is_refused():
    data = {"start": {"pose": [0.0, 2.0, 0.0]}, "goal": {"pose": [20.0, 2.0, 0.0]},
            "border": [{"a": 0.0, "b": 1.0, "c": 0.0}, {"a": 0.0, "b": -1.0, "c": 4.0}],
            "obstacle": [{"center": [10.0, 2.0], "radius": 1.5}]}
    with pytest.raises(ConfigError, match="no collision-free route"):
        plan_route(scenario_from_dict(data))


def test_path_reference_walks_ahead_and_stops_at_goal(paper):
    route = plan_route(paper)
    ref = PathReference(route, paper.x_goal, cruise_speed=0.5, dt=0.2, horizon=10)
    r = ref(paper.x0)
    assert r.shape == (11, 6)
    steps = np.linalg.norm(np.diff(r[:, :2], axis=0), axis=1)
    assert np.all(steps <= 0.5 * 0.2 + 1e-9) and np.all(steps > 0)
    at_goal = ref(paper.x_goal)
    np.testing.assert_allclose(at_goal[:, :2], np.tile(paper.goal.pose[:2], (11, 1)), atol=1e-9)
    np.testing.assert_allclose(at_goal[:, 3], 0.0, atol=1e-9)
    assert np.all(np.abs(wrap_angle(at_goal[:, 2] - paper.goal.pose[2])) < 1e-9)
