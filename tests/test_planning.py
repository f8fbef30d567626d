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


@pytest.mark.parametrize("hull", ["circle", "circles"])
def test_the_route_takes_the_wider_of_two_passages_when_the_clearance_does_not_fit(hull):
    """A 1.5 m passage above an obstacle (on the straight line) and a 1.7 m one below it: with either hull
    the full clearance fits neither, and the route goes through the wider one, keeping the most clearance
    that leaves a route (to 1/32 of ``route.clearance``)."""
    from asv_safety.planning import ROUTE_BISECTIONS, route_with_clearance

    data = {"start": {"pose": [0.0, 4.0, 0.0]}, "goal": {"pose": [16.0, 4.0, 0.0]},
            "border": [{"a": 0.0, "b": 1.0, "c": 0.0}, {"a": 0.0, "b": -1.0, "c": 5.2}],
            "obstacle": [{"center": [8.0, 2.7], "radius": 1.0}], "vessel": {"hull": hull}}
    sc = scenario_from_dict(data)
    assert route_with_clearance(sc, sc.route.clearance) is None
    route = plan_route(sc)
    pts = _densify(route)
    assert np.interp(8.0, pts[:, 0], pts[:, 1]) < 1.7  # below the obstacle, through the 1.7 m passage
    above = route_with_clearance(sc, 0.0)  # the shortest route without clearance goes above it
    assert np.interp(8.0, _densify(above)[:, 0], _densify(above)[:, 1]) > 3.7
    d = sc.barrier_set().distances(pts, circles=hull == "circles")[0].min()  # the clearance it keeps
    step = sc.route.clearance / 2**ROUTE_BISECTIONS
    assert route_with_clearance(sc, d + step + 1e-3) is None  # no route keeps much more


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
