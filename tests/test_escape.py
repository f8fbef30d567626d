"""The stall escape: with no progress along the route for ``route.escape_after`` seconds, the route is
planned again round the other side of the obstacle in front. Its trigger, its wall, and the
closed loop of a `crossflow` episode that holds in front of an obstacle until ``t_max`` without it."""

from __future__ import annotations

import dataclasses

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
STALLED_RADIUS = 0.7
"""That obstacle's radius (m) in the closed-loop tests: with its drawn 0.4 m the filter now passes north of it
(the stop as the second backup), with 0.7 m it holds in front of it until ``t_max`` without the escape."""


@pytest.fixture(scope="module")
def stalled(paper):
    family, index = STALLED
    return generate_episode(paper, index, 0, family=family)


@pytest.fixture(scope="module")
def stalled_loop(stalled):
    obstacles = list(stalled.obstacles)
    obstacles[1] = dataclasses.replace(obstacles[1], radius=STALLED_RADIUS)
    return stalled.replace(obstacles=tuple(obstacles))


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


def test_no_escape_near_the_goal_alongside_an_obstacle_nor_round_the_same_obstacle_twice(stalled):
    gw = make_reference(stalled)
    escape, route = gw.escape, gw.route
    calls = []
    replan = escape.replan
    escape.replan = lambda *a: calls.append(a) or replan(*a)
    end = route.length - 0.5 * escape.goal_distance
    x = np.concatenate([route.point(end), [0.0, 0.0, 0.0, 0.0]])
    assert all(escape(x, end, route) is None for _ in range(3 * escape.steps)) and not calls
    escape.hold()
    beside = route.project(np.asarray(stalled.obstacles[1].center))  # alongside obstacle 1: it is not ahead
    x = np.concatenate([route.point(beside), [0.0, 0.0, 0.0, 0.0]])
    walls = escape._walls(route, beside, x[:2])
    assert all(i != 1 for i, _ in walls)  # obstacle[1] is the first barrier
    escape.hold()
    x = np.array([9.4, 2.8, 1.3, 0.0, 0.0, 0.0])
    s = route.project(x[:2])
    new = [escape(x, s, route) for _ in range(escape.steps + 1)][-1]
    assert new is not None and escape._escaped == {1} and len(calls) == 1
    assert all(i != 1 for i, _ in escape._walls(route, s, x[:2]))  # stalled there again: not passed again


def test_a_wall_that_leaves_no_route_does_not_use_the_obstacle_up(stalled):
    gw = make_reference(stalled)
    escape, route = gw.escape, gw.route
    escape.replan = lambda *a: None
    x = np.array([9.4, 2.8, 1.3, 0.0, 0.0, 0.0])
    s = route.project(x[:2])
    assert [escape(x, s, route) for _ in range(escape.steps + 1)][-1] is None
    assert escape._escaped == set() and escape.walls == ()


def test_a_wait_for_moving_traffic_is_no_stall_and_the_escape_keeps_the_moored_capsules():
    """A vessel that can move blocking the window makes the reference forget the progress; a re-plan around a
    moored pontoon hands its capsules to every later escape."""
    from asv_safety.traffic import observe_traffic

    from .test_replan import PONTOON, _give_way, _island

    slow = dict(PONTOON, waypoints=[[12.0, 10.1], [40.0, 10.1]], speed=0.05)
    sc = _island(traffic=(slow,))
    controller, gw = _give_way(sc)
    x = np.array([2.0, 7.4, 0.3, 0.0, 0.0, 0.0])
    forecast = controller.traffic.forecast(observe_traffic(sc.traffic, 1.0))
    for _ in range(3 * gw.escape.steps):
        gw(x, forecast)
    assert len(gw.routes) == 1 and len(gw.escape._trace) <= 1
    sc = _island()
    controller, gw = _give_way(sc)
    forecast = controller.traffic.forecast(observe_traffic(sc.traffic, 0.0))
    gw(x, forecast)
    assert len(gw.routes) == 2 and len(gw._kept) >= 1  # the pontoon (one capsule per circle of its cover)
    seen = []
    escape = gw.escape
    replan = escape.replan
    escape.replan = lambda start, keep_out: seen.append(keep_out) or replan(start, keep_out)
    s = gw.route.project(x[:2])
    for _ in range(escape.steps + 1):
        escape(x, s, gw.route, gw._kept)
    assert seen and all(set(gw._kept) <= set(k) for k in seen)


def test_escape_after_zero_keeps_the_plain_route_reference(stalled):
    from asv_safety.planning import PathReference
    from asv_safety.scenario import scenario_from_dict, scenario_to_dict

    data = scenario_to_dict(stalled)
    data["route"]["escape_after"] = 0.0
    assert isinstance(make_reference(scenario_from_dict(data)), PathReference)
    data["route"]["escape_after"] = 15.0
    data["controller"]["reference"] = "goal"
    assert not hasattr(make_reference(scenario_from_dict(data)), "escape")
    data["route"]["escape_after"] = -1.0
    with pytest.raises(ConfigError, match="route.escape_after"):
        scenario_from_dict(data)


def test_only_the_filter_escapes_the_ocp_modes_and_their_shield_follow_the_planned_route(stalled):
    """A new route is safe to follow where a certificate with a backup decides what is safe: the OCP modes
    (which can lose feasibility on the way to it) and their fallback shield keep the planned route."""
    from asv_safety import make_controller
    from asv_safety.planning import PathReference

    assert make_controller(stalled, "filter").nominal.reference.escape is not None
    for mode in ("mpc-cbf", "rmpc-cbf"):
        ctrl = make_controller(stalled, mode)
        assert isinstance(ctrl.reference, PathReference), mode
        assert isinstance(ctrl.fallback_shield.controller.nominal.reference, PathReference), mode


@pytest.mark.slow
def test_the_stalled_crossflow_episode_escapes_and_reaches_the_goal_safe(stalled_loop):
    """Closed loop, estimator on: the vessel that held in front of the obstacle until ``t_max`` plans the
    route again once and reaches the goal, every barrier kept on the true trajectory."""
    res = simulate(stalled_loop, mode="filter")
    assert res.reached_goal and res.safe and len(res.replanned) == 1
    assert float(np.min(res.h)) >= 0.0
    assert res.summary()["replans"] == 1


@pytest.mark.slow
def test_a_controller_run_twice_gives_the_same_run_and_a_saved_run_keeps_its_routes(stalled_loop, tmp_path):
    """The escape's walls, the re-planned route and the filter's stops go back to the planned ones on reset;
    the re-planned routes are saved with the run and read back."""
    from asv_safety import make_controller
    from asv_safety.result import Result

    controller = make_controller(stalled_loop, "filter")
    short = 45.0  # past the escape, not to the goal
    first = simulate(stalled_loop, controller=controller, t_max=short)
    assert len(first.replanned) == 1
    second = simulate(stalled_loop, controller=controller, t_max=short)
    assert np.array_equal(first.x, second.x) and len(second.replanned) == 1
    first.save(tmp_path / "run")
    loaded = Result.load(tmp_path / "run")
    assert loaded.summary()["replans"] == 1
    assert np.allclose(loaded.replanned[0].waypoints, first.replanned[0].waypoints)
