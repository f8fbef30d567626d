"""The stall escape: with no progress along the route for ``route.escape_after`` seconds, the route is
planned again round the other side of the obstacle in front. Its trigger, its wall, and the
closed loop of the `crossflow` episode that held in front of an obstacle until ``t_max`` without it."""

from __future__ import annotations

import numpy as np
import pytest
from shapely.geometry import LineString, Point

from asv_safety import simulate
from asv_safety.campaign import generate_episode
from asv_safety.control.factory import make_reference
from asv_safety.errors import ConfigError
from asv_safety.planning import lateral_radius

STALLED = ("crossflow", 134)
"""A beam flow of 1.5 N toward the lower bank; the route passes north of the obstacle at (10.3, 2.5)."""


@pytest.fixture(scope="module")
def stalled(paper):
    family, index = STALLED
    return generate_episode(paper, index, 0, family=family)


def _side(route, centre):
    """Where the route passes the obstacle: +1 north of its centre, -1 south (at the centre's x)."""
    line = LineString(route.waypoints)
    cut = line.intersection(LineString([(centre[0], -100.0), (centre[0], 100.0)]))
    return float(np.sign(np.asarray(cut.coords)[0][1] - centre[1]))


def test_no_progress_plans_the_route_round_the_other_side_of_the_obstacle_in_front(stalled):
    gw = make_reference(stalled)
    escape, route = gw.escape, gw.route
    assert escape is not None and escape.steps == round(stalled.route.escape_after / stalled.controller.dt)
    obstacle = stalled.obstacles[1]
    x = np.array([9.4, 2.8, 1.3, 0.0, 0.0, 0.0])
    s = route.project(x[:2])
    assert _side(route, obstacle.center) > 0.0
    for _ in range(escape.steps):  # one step short of the window: no stall yet
        assert escape(x, s, route) is None
    escape.hold()  # a wait for traffic forgets the progress
    for _ in range(escape.steps):
        assert escape(x, s, route) is None
    new = escape(x, s, route)
    assert new is not None and np.allclose(new.waypoints[0], x[:2])
    assert _side(new, obstacle.center) < 0.0  # the other side
    (wall,) = escape.walls
    assert np.allclose(wall.a, obstacle.center)
    # the wall reaches from inside the obstacle to the bank it faces across the route: the passage is closed
    assert wall.b[1] >= 5.0 - 1e-9 or np.hypot(*(np.subtract(wall.b, wall.a))) >= 50.0
    r = lateral_radius(stalled)
    assert LineString(new.waypoints).distance(LineString([wall.a, wall.b])) >= r - 1e-9
    for o in stalled.obstacles:  # and the new route keeps clear of every obstacle as the first did
        assert LineString(new.waypoints).distance(Point(o.center)) >= o.radius + r - 1e-9


def test_no_escape_near_the_goal_nor_round_the_same_obstacle_twice(stalled):
    gw = make_reference(stalled)
    escape, route = gw.escape, gw.route
    end = route.length - 0.5 * escape.goal_distance
    x = np.concatenate([route.point(end), [0.0, 0.0, 0.0, 0.0]])
    assert all(escape(x, end, route) is None for _ in range(3 * escape.steps))
    escape.hold()
    x = np.array([9.4, 2.8, 1.3, 0.0, 0.0, 0.0])
    s = route.project(x[:2])
    new = [escape(x, s, route) for _ in range(escape.steps + 1)][-1]
    assert new is not None and len(escape.walls) == 1
    wall = escape.walls[0]
    for _ in range(escape.steps + 1):  # stalled again in front of it: that obstacle is not passed again
        escape(x, s, route)
    assert all(not np.allclose(w.a, wall.a) for w in escape.walls[1:])


def test_escape_after_zero_keeps_the_plain_route_reference(stalled):
    from asv_safety.planning import PathReference
    from asv_safety.scenario import scenario_from_dict, scenario_to_dict

    data = scenario_to_dict(stalled)
    data["route"]["escape_after"] = 0.0
    assert isinstance(make_reference(scenario_from_dict(data)), PathReference)
    data["route"]["escape_after"] = -1.0
    with pytest.raises(ConfigError, match="route.escape_after"):
        scenario_from_dict(data)


@pytest.mark.slow
def test_the_stalled_crossflow_episode_escapes_and_reaches_the_goal_safe(stalled):
    """Closed loop, estimator on: the vessel that held in front of the obstacle until ``t_max`` plans the
    route again once and reaches the goal, every barrier kept on the true trajectory."""
    res = simulate(stalled, mode="filter")
    assert res.reached_goal and res.safe and len(res.replanned) == 1
    assert float(np.min(res.h)) >= 0.0
    assert res.summary()["replans"] == 1
