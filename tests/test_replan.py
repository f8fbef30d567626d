"""Re-planning around traffic that will not move: a moored pontoon in the passage the route takes north of
an island, the south passage open. The give-way reference plans again around the vessels that cannot
move, only when they alone block every offset, once per set of them; the filter stops along the new
route; a moving vessel is waited for."""

from __future__ import annotations

import numpy as np
import pytest
from shapely.geometry import LineString, Point

from asv_safety import make_controller, simulate
from asv_safety.keep_out import KeepOut
from asv_safety.planning import lateral_radius, plan_route, replan_route
from asv_safety.scenario import read_scenario_data, scenario_from_dict
from asv_safety.traffic import observe_traffic

from .conftest import CONFIGS

ISLAND = [[x, 6.0] for x in (7.0, 9.5, 12.0, 14.5, 17.0)]
"""Overlapping circles of radius 2.2: an island 14 m long, 3.8 m of water either side in a 12 m channel."""
PONTOON = {"name": "pontoon", "waypoints": [[12.0, 10.1]], "length": 3.0, "beam": 3.0}
"""Moored (one waypoint) in the north passage, 0.3 m of water either side of its circles."""


def _island(traffic=(PONTOON,), mode="filter"):
    data = read_scenario_data(CONFIGS / "paper.toml")
    data["name"] = "island"
    data["start"]["pose"], data["goal"]["pose"] = [0.0, 6.6, 0.0], [25.0, 6.6, 0.0]
    data["border"][1]["c"] = 12.0
    data["obstacle"] = [{"center": c, "radius": 2.2} for c in ISLAND]
    data["traffic"] = [dict(t) for t in traffic]
    data["controller"]["mode"] = mode
    data["simulation"]["t_max"] = 90.0
    return scenario_from_dict(data)


def _give_way(sc):
    controller = make_controller(sc, "filter")
    return controller, controller.nominal.reference


def _window(gw, x):
    s0 = gw.route.project(x[:2])
    return np.arange(s0, min(s0 + gw.window, gw.route.length) + 1e-9, gw.spacing)


def test_a_replanned_route_starts_where_asked_and_keeps_out_of_the_capsules():
    """``replan_route`` from a given start keeps every capsule's radius plus the hull's lateral radius (the
    polygons are circumscribed), and without capsules from the scenario's start it is ``plan_route``'s."""
    sc = _island(traffic=())
    assert np.allclose(replan_route(sc, None).waypoints, plan_route(sc).waypoints)
    start = np.array([3.0, 8.0])
    capsules = (KeepOut((11.0, 10.1), (13.0, 10.1), 1.2), KeepOut((20.0, 4.0), (20.0, 4.0), 0.3))
    route = replan_route(sc, start, capsules)
    assert np.allclose(route.waypoints[0], start) and np.allclose(route.waypoints[-1], sc.goal.pose[:2])
    path = LineString(route.waypoints)
    r = lateral_radius(sc)
    for k in capsules:
        shape = Point(k.a) if k.a == k.b else LineString([k.a, k.b])
        assert path.distance(shape) >= k.radius + r - 1e-9
    assert np.all(route.waypoints[1:-1, 1] < 6.0)  # the north passage is closed: south of the island


def test_a_moored_vessel_that_blocks_every_offset_is_planned_around_once():
    """The pontoon blocks every offset of the planned route's window; the reference re-plans from the vessel
    south of the island, where an offset clears the window, and does not plan again for the same pontoon."""
    sc = _island()
    _, gw = _give_way(sc)
    x = np.array([2.0, 7.4, 0.3, 0.3, 0.0, 0.0])
    forecast = make_controller(sc, "filter").traffic.forecast(observe_traffic(sc.traffic, 0.0))
    planned = gw.route
    assert not gw._clear(_window(gw, x), forecast).all(axis=0).any()  # blocked: the deadlock without a re-plan
    calls = []
    replan = gw.replan
    gw.replan = lambda *a: calls.append(a) or replan(*a)
    ref = gw(x, forecast)
    assert len(gw.routes) == 2 and gw.route is gw.routes[1] is gw.reference.route
    assert np.allclose(gw.route.waypoints[0], x[:2]) and np.all(gw.route.waypoints[1:-1, 1] < 6.0)
    assert gw._clear(_window(gw, x), forecast).all(axis=0).any()  # the new route's window has a clear offset
    assert ref.shape == (sc.controller.horizon + 1, 6) and ref[-1, 1] < ref[0, 1]  # heading south of the island
    gw(x, forecast)
    assert len(calls) == 1 and len(gw.routes) == 2
    gw.reset()
    assert gw.route is planned is gw.reference.route and gw.routes == [planned]


def test_a_moving_vessel_is_waited_for_and_no_way_round_keeps_the_route():
    """A slow vessel in the passage blocks every offset too, but it will be gone: no re-plan. With both
    passages closed by moored pontoons there is no route: the planned one stays, and it is tried once."""
    slow = dict(PONTOON, waypoints=[[12.0, 10.1], [40.0, 10.1]], speed=0.05)
    sc = _island(traffic=(slow,))
    controller, gw = _give_way(sc)
    x = np.array([2.0, 7.4, 0.3, 0.3, 0.0, 0.0])
    forecast = controller.traffic.forecast(observe_traffic(sc.traffic, 1.0))
    assert not gw._clear(_window(gw, x), forecast).all(axis=0).any()
    gw(x, forecast)
    assert len(gw.routes) == 1
    south = dict(PONTOON, name="south", waypoints=[[12.0, 1.9]])
    sc = _island(traffic=(PONTOON, south))
    controller, gw = _give_way(sc)
    forecast = controller.traffic.forecast(observe_traffic(sc.traffic, 0.0))
    calls = []
    replan = gw.replan
    gw.replan = lambda *a: calls.append(a) or replan(*a)
    for _ in range(3):
        gw(x, forecast)
    assert len(calls) == 1 and gw.routes == [gw.planned]


@pytest.mark.slow
def test_the_filter_replans_around_a_moored_pontoon_and_reaches_the_goal_safe():
    """Closed loop, estimator on: the filter's certificate stops along the re-planned route, the vessel
    passes south of the island and reaches the goal with every barrier (the pontoon's too) kept on the
    true trajectory."""
    sc = _island()
    res = simulate(sc, mode="filter")
    assert res.reached_goal and res.safe and len(res.replanned) == 1 and res.summary()["replans"] == 1
    assert float(np.min(res.h)) >= 0.0 and float(np.min(res.traffic_h)) >= 0.0
    near = np.abs(res.x[:, 0] - 12.0) < 2.0
    assert np.all(res.x[near, 1] < 6.0)  # south of the island


def test_the_fallback_shield_of_an_ocp_mode_stops_along_the_mode_s_replanned_route():
    """``controller.fallback = "shield"``: the shield's certificate takes its stops along the route the mode's
    reference follows, the re-planned one too, not along the route planned once."""
    sc = _island(mode="mpc-cbf")
    controller = make_controller(sc, "mpc-cbf")
    shield = controller.fallback_shield
    x = np.array([2.0, 7.4, 0.3, 0.3, 0.0, 0.0])
    controller.step(x, np.zeros(2), traffic=observe_traffic(sc.traffic, 0.0))
    assert len(controller.reference.routes) == 2
    shield.filter(x, np.zeros(2), np.zeros(3), traffic=observe_traffic(sc.traffic, 0.0))
    assert shield.controller.stops.source is controller.reference.route


def test_a_keep_out_is_validated_and_measures_its_distance():
    from asv_safety.errors import ConfigError

    for bad in (dict(a=(float("nan"), 0.0), b=(1.0, 0.0), radius=0.5), dict(a=(0.0, 0.0), b=(1.0, 0.0), radius=-0.1),
                dict(a=(0.0,), b=(1.0, 0.0), radius=0.1)):
        with pytest.raises(ConfigError, match="keep_out"):
            KeepOut(**bad)
    k = KeepOut((0.0, 0.0), (2.0, 0.0), 0.5)
    pts = np.array([[1.0, 2.0], [-3.0, 4.0], [1.0, 0.25]])
    expected = [LineString([k.a, k.b]).distance(Point(p)) - 0.5 for p in pts]
    assert np.allclose(k.distance(pts), expected)
    assert k.polygon(0.3, 4).contains(Point(1.0, 0.79)) and not k.polygon(0.3, 4).contains(Point(1.0, 0.9))
