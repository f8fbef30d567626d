"""[waterway] in scenarios: the barrier and its contract, the river current, the channel-frame box, routes."""

from __future__ import annotations

import dataclasses
import math

import casadi as ca
import numpy as np
import pytest

from asv_safety import AsvSafetyError, ConfigError, load_scenario, plan_route, scenario_from_dict, simulate
from asv_safety.hull import vessel_hull
from asv_safety.margins import position_margins
from asv_safety.planning import lateral_radius, shrunk_water

from .conftest import CONFIGS

CHANNEL = [[0, -4], [30, -4], [30, 4], [0, 4], [0, -4]]
ISLAND = [[12, -1.2], [16, -1.2], [16, 1.6], [12, 1.6], [12, -1.2]]


def _scenario(**tables):
    data = {"start": {"pose": [1.5, 0.0, 0.0]}, "goal": {"pose": [28.0, 0.0, 0.0]},
            "waterway": {"polygon": CHANNEL, "holes": [ISLAND]}, "flow": {"field": "none"}}
    data.update(tables)
    return scenario_from_dict(data)


@pytest.fixture(scope="module")
def bend():
    return load_scenario(CONFIGS / "bend.toml")


def test_waterway_barrier_is_the_signed_distance_less_the_hull_radius(bend):
    bs = bend.barrier_set()
    assert bs.names == ["waterway"] and not bs.is_obstacle[0] and not bs.symbolic[0]
    p = np.array([[10.0, 2.0], [20.0, 7.0], [40.0, 0.0]])
    r_a = bend.vessel.hull_radius
    np.testing.assert_allclose(bs.values(p)[:, 0], bend.water().signed_distance(p) - r_a)
    g = bs.gradients(p[0])
    np.testing.assert_allclose(g[0], bend.water().gradient(p[0]))
    cov = np.diag([0.01, 0.04])
    assert position_margins(bs, p[0], cov, 3.0)[0] == pytest.approx(3.0 * math.sqrt(g[0] @ cov @ g[0]))


def test_casadi_covers_the_symbolic_barriers_only():
    sc = _scenario(obstacle=[{"center": [22.0, 1.5], "radius": 0.3}], border=[{"a": 0.0, "b": 1.0, "c": 3.9}])
    bs = sc.barrier_set()
    assert bs.names == ["obstacle[0]", "border[0]", "waterway"]
    np.testing.assert_array_equal(bs.symbolic, [True, True, False])
    assert len(bs.gammas) == 3 and bs.casadi.size_out(0) == (2, 1)
    p = np.array([21.0, 0.5])
    np.testing.assert_allclose(bs.casadi(p).full().ravel(), bs.values(p)[:2])  # row i is barrier i
    with pytest.raises(AsvSafetyError, match="no CasADi expression"):
        bs.barriers[2].expr(ca.SX.sym("p", 2), ca)


def test_result_h_and_metrics_include_the_waterway():
    sc = _scenario(controller={"mode": "mpc"}, estimator={"enabled": False})
    r = simulate(sc, mode="mpc", t_max=2.0)
    assert r.barrier_names == ["waterway"] and r.h.shape == (11, 1)
    hull = vessel_hull(sc.vessel)  # the least over the hull's circles, each at its centre
    sd = sc.water().signed_distance(hull.centres(r.x[:, :2], r.x[:, 2]).reshape(-1, 2)).reshape(-1, hull.n)
    np.testing.assert_allclose(r.h[:, 0], sd.min(axis=1) - hull.radius)
    assert r.summary()["min_h_border"] == pytest.approx(r.h.min())


@pytest.mark.parametrize("start, hull, match", [
    ([-1.0, 0.0, 0.0], "circle", r"start.pose \[-1.0, 0.0\] is not inside the waterway"),
    # 0.15 m from the bank: a circle of the three (0.255 m) on it, and the paper's one (0.644 m) far more
    ([5.0, 3.85, 0.0], "circles", r"start.pose \[5.0, 3.85\] is not inside the waterway \(h = -0.105"),
    ([5.0, 3.85, 0.0], "circle", r"start.pose \[5.0, 3.85\] is not inside the waterway \(h = -0.494"),
    ([14.0, 0.0, 0.0], "circle", "is not inside the waterway"),  # on the island
])
def test_start_must_be_in_the_water_with_the_hull_radius(start, hull, match):
    with pytest.raises(ConfigError, match=match):
        _scenario(start={"pose": start}, vessel={"hull": hull})


def test_river_and_channel_frame_need_their_geometry():
    base = {"start": {"pose": [0.0, 2.0, 0.0]}, "goal": {"pose": [20.0, 2.0, 0.0]},
            "border": [{"a": 0.0, "b": 1.0, "c": 0.0}, {"a": 0.0, "b": -1.0, "c": 5.0}]}
    with pytest.raises(ConfigError, match="'river' needs a \\[waterway\\]"):
        scenario_from_dict({**base, "flow": {"field": "river"}})
    with pytest.raises(ConfigError, match="'channel' needs a centre line"):
        scenario_from_dict({**base, "flow": {"bound_frame": "channel"}})
    with pytest.raises(ConfigError, match="flow.bound must be >= 0"):
        scenario_from_dict({**base, "flow": {"bound": [1.0, -0.1]}})
    sc = scenario_from_dict({**base, "flow": {"bound_frame": "channel", "centerline": [[0, 2.5], [20, 2.5]],
                                              "bound": [1.0, 0.3]}})
    ds = sc.disturbance_set()
    assert ds.frame == "channel" and ds.upper == (1.0, 0.3)
    np.testing.assert_allclose(ds.rotation(np.array([5.0, 1.0])), np.eye(2), atol=1e-12)


def test_river_current_follows_the_centre_line_strongest_mid_channel(bend):
    river = bend.flow_field()
    line = bend.centerline()
    mid = line.vertices[20:60]
    w = river(mid)
    np.testing.assert_allclose(np.linalg.norm(w, axis=1), bend.flow.max_force, rtol=1e-9)
    np.testing.assert_allclose(w / bend.flow.max_force, line.tangent(mid), atol=1e-12)
    t = line.tangent(mid)
    normal = np.column_stack([-t[:, 1], t[:, 0]])
    half = line.left[20:60]
    for s in (0.5, 1.0, 1.3):  # parabolic across, zero at the bank and beyond
        got = np.linalg.norm(river(mid + s * half[:, None] * normal), axis=1)
        np.testing.assert_allclose(got, bend.flow.max_force * max(0.0, 1 - s**2), atol=0.03)
    with pytest.raises(AsvSafetyError, match="no CasADi expression"):
        river.expr(ca.SX.sym("p", 2), ca)


def test_channel_frame_box_turns_with_the_centre_line(bend):
    ds = bend.disturbance_set()
    assert ds.frame == "channel" and ds.half_width.tolist() == [1.2, 0.4]
    p = np.array([[10.0, 4.0], [40.0, 0.0], [60.0, -8.0]])
    R = ds.rotation(p)
    assert R.shape == (3, 2, 2)
    np.testing.assert_allclose(np.einsum("kij,kil->kjl", R, R), np.tile(np.eye(2), (3, 1, 1)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0)
    np.testing.assert_allclose(R[:, :, 0], bend.centerline().tangent(p))
    # the river's force lies in the box, in the box frame
    w_box = np.einsum("kji,kj->ki", R, bend.flow_field()(p))
    assert np.all(np.abs(w_box) <= ds.half_width + 1e-12)
    earth = load_scenario(CONFIGS / "paper.toml").disturbance_set()
    np.testing.assert_array_equal(earth.rotation(p), np.tile(np.eye(2), (3, 1, 1)))


def test_the_robust_controllers_take_an_earth_frame_box_that_holds_the_channel_box_everywhere(bend):
    """The rows, the terminal set and the rollouts take earth-frame flows: a channel-frame box is replaced by
    an earth-frame cover, which holds the rotated box at every point near the centre line (and the river)."""
    from asv_safety.control import make_controller

    ds = bend.disturbance_set()
    cover = ds.earth_cover()
    assert cover.frame == "earth" and cover.levels == ds.levels and ds.earth_cover() == cover
    lo, hi = np.array(cover.lower), np.array(cover.upper)
    line = bend.centerline()
    s = np.linspace(0.0, 1.0, 4001)[:, None]
    p = line.vertices[:-1][None] * (1 - s[..., None]) + line.vertices[1:][None] * s[..., None]  # along the line
    p = p.reshape(-1, 2) + np.random.default_rng(0).normal(0.0, 2.0, (p.size // 2, 2))
    corners = np.einsum("kij,vj->kvi", ds.rotation(p), ds.vertices()).reshape(-1, 2)
    assert np.all(corners >= lo - 1e-12) and np.all(corners <= hi + 1e-12)
    w = bend.flow_field()(p)
    assert np.all(w >= lo - 1e-12) and np.all(w <= hi + 1e-12)
    assert np.abs(w[:, 1]).max() > ds.half_width[1], "the river leaves the box read in the earth frame"
    assert np.all(hi - corners.max(axis=0) < 0.02), "and the cover is not much wider than it must be"
    ctrl = make_controller(bend, "filter")
    assert ctrl.filter.disturbance == cover and ctrl.filter.terminal.box == cover
    paper = load_scenario(CONFIGS / "paper.toml").disturbance_set()
    assert paper.earth_cover() is paper


def test_route_around_an_island_stays_inside_the_shrunk_water():
    sc = _scenario()
    route = plan_route(sc)
    pts = route.point(np.arange(0.0, route.length, 0.01))
    keep = lateral_radius(sc) + sc.route.clearance  # how far the hull reaches across the route
    assert sc.water().signed_distance(pts).min() >= keep - 1e-6
    assert shrunk_water(sc, sc.route.clearance).buffer(1e-7).covers(route_line(route))
    at_island = pts[(pts[:, 0] > 12) & (pts[:, 0] < 16)]
    assert np.all(at_island[:, 1] < -1.2 - keep) or np.all(at_island[:, 1] > 1.6 + keep)  # around, one side
    assert route.length < 30.0  # and not a detour


def route_line(route):
    from shapely.geometry import LineString

    return LineString(route.waypoints)


def test_routes_of_the_shipped_waterways_keep_the_clearance():
    for name in ("bend", "harbour"):
        sc = load_scenario(CONFIGS / f"{name}.toml")
        route = plan_route(sc)
        pts = route.point(np.arange(0.0, route.length, 0.02))
        assert sc.water().signed_distance(pts).min() >= lateral_radius(sc) + sc.route.clearance - 1e-6, name
        np.testing.assert_allclose(route.waypoints[[0, -1]], [sc.start.pose[:2], sc.goal.pose[:2]])


def test_blocked_waterway_is_refused():
    with pytest.raises(ConfigError, match="no collision-free route"):
        plan_route(_scenario(waterway={"polygon": CHANNEL, "holes": [[[12, -3.8], [14, -3.8], [14, 3.8],
                                                                      [12, 3.8], [12, -3.8]]]}))


@pytest.mark.parametrize("name", ["bend", "harbour"])
def test_shipped_waterways_run_end_to_end_without_barriers(name):
    sc = load_scenario(CONFIGS / f"{name}.toml")
    sc = sc.replace(controller=dataclasses.replace(sc.controller, realtime=False))
    r = simulate(sc, mode="mpc", t_max=3.0)
    assert r.steps == 15 and r.barrier_names == ["waterway"]
    assert r.x[-1, 0] > r.x[0, 0]  # under way down the reach
