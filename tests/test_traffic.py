"""Traffic: the motion a scenario defines, its forecast, the moving barriers in the OCP and the filter."""

from __future__ import annotations

import csv
import dataclasses
import math

import casadi as ca
import numpy as np
import pytest
from shapely import affinity
from shapely.geometry import Point, box

from asv_safety import ConfigError, load_scenario, simulate
from asv_safety.control import make_controller
from asv_safety.control.factory import make_reference
from asv_safety.control.filter_mode import RECHECK_TOL
from asv_safety.control.nonlinear_check import nonlinear_clearance
from asv_safety.control.traffic_ocp import TrafficParameters
from asv_safety.scenario import read_scenario_data, scenario_from_dict
from asv_safety.traffic import TrafficObservation, TrafficVessel, observe_traffic, traffic_clearances, traffic_poses
from asv_safety.traffic_forecast import REST_SPEED, TrafficModel, cover

from .conftest import CONFIGS


def reference_position(waypoints, speed, start_time, t):
    """Position along a polyline at constant speed after ``start_time``, by arc-length interpolation."""
    pts = np.asarray(waypoints, dtype=float)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    s = min(max(0.0, t - start_time) * speed, arc[-1])
    return np.array([np.interp(s, arc, pts[:, 0]), np.interp(s, arc, pts[:, 1])])


def with_traffic(path, *traffic, **controller):
    data = read_scenario_data(path)
    data["traffic"] = list(traffic)
    data.setdefault("controller", {}).update(controller)
    return scenario_from_dict(data)


def test_motion_follows_the_polyline_at_its_speed():
    wp = [[20.0, 3.0], [12.0, 3.0], [8.0, 1.0]]
    tv = TrafficVessel(waypoints=wp, speed=0.3, start_time=4.0)
    for t in np.linspace(0.0, 120.0, 241):
        x, y, psi, vx, vy = tv.pose(float(t))
        assert np.allclose([x, y], reference_position(wp, 0.3, 4.0, t), atol=1e-12)
        moving = 4.0 <= t and (t - 4.0) * 0.3 < 8.0 + math.hypot(4.0, 2.0)
        assert math.isclose(math.hypot(vx, vy), 0.3 if moving else 0.0, abs_tol=1e-12)
        if moving:  # heading along the segment it is on
            assert math.isclose(math.atan2(vy, vx), psi, abs_tol=1e-12)


@pytest.mark.parametrize(("entry", "field"), [
    ({"waypoints": [[5.0, 3.0]], "speed": -0.1}, "traffic[0].speed"),
    ({"waypoints": [[5.0, 3.0], [5.0, 3.0]], "speed": 0.1}, "traffic[0].waypoints"),
    ({"waypoints": [], "speed": 0.1}, "traffic[0].waypoints"),
    ({"waypoints": [["5", 3.0]], "speed": 0.1}, "traffic[0].waypoints[0]"),
    ({"waypoints": [[5.0, 3.0]], "length": 0.0}, "traffic[0].length"),
    ({"waypoints": [[5.0, 3.0]], "colour": "red"}, "traffic[0]"),
    ({"waypoints": [[0.5, 2.0]]}, "traffic[0]"),  # on top of our start
])
def test_bad_traffic_is_refused_naming_the_field(entry, field):
    with pytest.raises(ConfigError) as err:
        with_traffic(CONFIGS / "paper.toml", entry)
    assert err.value.field is not None and err.value.field.startswith(field), err.value.field


def test_forecast_gradient_matches_finite_differences_and_covers_a_slower_vessel():
    tv = [TrafficVessel(waypoints=((12.0, 3.0), (0.0, 3.0)), speed=0.3)]
    fc = TrafficModel(1, 0.644, margin=0.0, rate=0.0).forecast(observe_traffic(tv, 0.0))
    rng = np.random.default_rng(3)
    pts = rng.uniform([0.0, 0.0], [14.0, 5.0], (50, 2))
    tau = rng.uniform(0.0, 20.0, 50)
    d, g = fc.distances(pts, tau)
    eps = 1e-6
    for i in range(2):
        e = np.zeros(2)
        e[i] = eps
        fd = (fc.distances(pts + e, tau)[0] - fc.distances(pts - e, tau)[0]) / (2 * eps)
        assert np.allclose(fd[:, 0], g[:, 0, i], atol=1e-5)
    # a vessel that slows down on its course stays inside the swept segment: clearance 0 there
    for tau_k in (2.0, 8.0, 15.0):
        slower = np.array([[12.0 - s * 0.3 * tau_k, 3.0] for s in np.linspace(0, 1, 11)])
        d_on, _ = fc.distances(slower, np.full(len(slower), tau_k))
        assert np.allclose(d_on + 0.644 + tv[0].radius, 0.0, atol=1e-9)


def test_a_vessel_at_rest_is_forecast_to_leave_along_its_heading():
    """The departure allowance covers a waiting ferry that leaves at any moment, and fades out continuously."""
    ferry = TrafficVessel(waypoints=((10.0, -1.0), (10.0, 6.0)), speed=0.3, start_time=20.0)
    obs = observe_traffic([ferry], 0.0)
    assert math.isclose(float(obs.heading[0]), math.pi / 2)
    stays = TrafficModel(1, 0.644, margin=0.0, rate=0.0, departure=0.0).forecast(obs)
    leaves = TrafficModel(1, 0.644, margin=0.0, rate=0.0, departure=0.4).forecast(obs)
    # wherever it is tau s later, leaving at any time at up to 0.4 m/s, it is inside the forecast
    for t_dep in (0.0, 3.0, 9.0):
        for tau in (2.0, 10.0, 15.0):
            c = np.array([10.0, -1.0 + 0.3 * max(0.0, tau - t_dep)])
            d, _ = leaves.distances(c[None, :], np.array([tau]))
            assert d[0, 0] + 0.644 + ferry.radius <= 1e-9
    ahead = np.array([[10.0, 2.0]])
    assert stays.distances(ahead, np.array([10.0]))[0][0, 0] > 0.0 > leaves.distances(ahead, np.array([10.0]))[0][0, 0]
    # the OCP's parameters carry the same swept velocity as the NumPy forecast
    assert np.allclose(leaves.parameters()[0, 2:4], [0.0, 0.4], atol=1e-12)
    # moving at REST_SPEED or faster: its own velocity; slower: the allowance is continuous in the speed
    cases = ((REST_SPEED, REST_SPEED), (2 * REST_SPEED, 2 * REST_SPEED), (REST_SPEED / 2, 0.2 + REST_SPEED / 2))
    for speed, expected in cases:
        moving = TrafficVessel(waypoints=((10.0, -1.0), (10.0, 6.0)), speed=speed)
        fc = TrafficModel(1, 0.644, departure=0.4).forecast(observe_traffic([moving], 1.0))
        assert math.isclose(float(np.hypot(*fc.sweep_velocity()[0])), expected, rel_tol=1e-9)
    # velocity noise does not hide a vessel at rest: its speed is read less three sigmas
    noisy = dataclasses.replace(obs, velocity=np.array([[0.06, 0.0]]), sigma=np.array([[0.0, 0.02]]))
    assert np.hypot(*TrafficModel(1, 0.644, departure=0.4).forecast(noisy).sweep_velocity()[0]) > 0.3
    # moored (a single waypoint, or past its last one), or told it may not leave (a fleet member): no allowance
    moored = [TrafficVessel(waypoints=((10.0, 1.0),)), dataclasses.replace(ferry, start_time=0.0)]
    assert not observe_traffic(moored, 40.0).may_leave.any() and observe_traffic(moored, 0.0).may_leave[1]
    for bare in (dataclasses.replace(obs, heading=None), dataclasses.replace(obs, may_leave=np.zeros(1, bool))):
        assert np.allclose(TrafficModel(1, 0.644, departure=0.4).forecast(bare).sweep_velocity(), 0.0)
    for key, bad in (("heading", np.array([np.inf])), ("heading", np.array([0.0, 1.0])),
                     ("heading", np.array(["north"])), ("heading", np.array([np.nan])), ("may_leave", np.ones(1))):
        with pytest.raises(ConfigError, match=key):
            TrafficModel(1, 0.644).forecast(dataclasses.replace(obs, **{key: bad}))


def test_three_circles_cover_the_hull_rectangle_and_are_narrower_across_it():
    """Every point of the rectangle lies in one of the cover's circles; across the hull they reach less far."""
    rng = np.random.default_rng(7)
    for _ in range(20):
        L, B, psi = rng.uniform(0.5, 3.0), rng.uniform(0.2, 0.8), rng.uniform(-math.pi, math.pi)
        tv = TrafficVessel(waypoints=((5.0, 2.0), (5.0 + 10 * math.cos(psi), 2.0 + 10 * math.sin(psi))),
                           speed=0.2, length=L, beam=B)
        obs = observe_traffic([tv], 1.0)
        cov = cover(obs, 3)
        assert len(cov) == 3 and cov.names == (tv.name,) * 3 and np.allclose(cov.velocity, obs.velocity)
        u, v = rng.uniform(-0.5, 0.5, (2, 400))
        axis, side = np.array([math.cos(psi), math.sin(psi)]), np.array([-math.sin(psi), math.cos(psi)])
        pts = obs.position[0] + np.outer(u * L, axis) + np.outer(v * B, side)
        inside = np.linalg.norm(pts[:, None, :] - cov.position[None], axis=-1) <= cov.radius[None] + 1e-12
        assert inside.any(axis=1).all()
        assert cov.radius[0] < tv.radius and math.isclose(cov.radius[0], math.hypot(L / 6, B / 2))
    # unknown size (a fleet member): its one circle, repeated; one circle per vessel: unchanged
    bare = dataclasses.replace(obs, size=np.full((1, 2), np.nan))
    assert np.allclose(cover(bare, 3).position, obs.position) and np.allclose(cover(bare, 3).radius, tv.radius)
    assert cover(obs, 1) is obs
    with pytest.raises(ConfigError, match="size"):
        TrafficModel(1, 0.644).forecast(dataclasses.replace(obs, size=np.array([[-1.0, 0.3]])))


def test_the_traffic_verdict_is_the_distance_to_the_hull_rectangle():
    """Against shapely's distance from our centre to the rotated rectangle, less our hull radius."""
    tv = [TrafficVessel(waypoints=((5.0, 2.0), (9.0, 5.0)), speed=0.3, length=1.6, beam=0.4),
          TrafficVessel(waypoints=((1.0, 1.0),), heading=0.4, length=1.0, beam=0.3)]
    rng = np.random.default_rng(2)
    t = rng.uniform(0.0, 20.0, 40)
    poses = np.array([traffic_poses(tv, tk) for tk in t])
    ours = rng.uniform([-1.0, -1.0], [10.0, 6.0], (40, 2))
    h, clearance = traffic_clearances(tv, poses, ours, 0.644)
    for k in range(40):
        for j, v in enumerate(tv):
            x, y, psi = poses[k, j, :3]
            rect = affinity.rotate(box(x - v.length / 2, y - v.beam / 2, x + v.length / 2, y + v.beam / 2),
                                   psi, origin=(x, y), use_radians=True)
            d = rect.distance(Point(*ours[k]))
            assert math.isclose(clearance[k, j], d - 0.644, abs_tol=1e-9)
            assert (h[k, j] >= 0.0) == (d >= 0.644)


def test_ocp_rows_agree_with_the_forecast_and_their_jacobian_with_finite_differences():
    tv = [TrafficVessel(waypoints=((12.0, 3.0), (0.0, 3.5)), speed=0.4, position_sigma=0.02)]
    fc = TrafficModel(1, 0.644).forecast(observe_traffic(tv, 3.0))
    tp = TrafficParameters(1, 0.2)
    p = ca.SX.sym("p", 2)
    h_sym = tp.barrier(0, p, 1.0)  # one second ahead
    f = ca.Function("h", [p, tp.symbol], [h_sym, ca.jacobian(h_sym, p)])
    par = tp.values(fc)
    R = fc.inflation(np.array([1.0]))[0, 0]
    for q in np.random.default_rng(0).uniform([0.0, 0.0], [14.0, 5.0], (30, 2)):
        h, J = (np.array(v).ravel() for v in f(q, par))
        d, g = fc.distances(q[None, :], np.array([1.0]))
        assert math.isclose(float(h[0]), ((d[0, 0] + R) / R) ** 2 - 1.0, rel_tol=1e-9, abs_tol=1e-9)
        eps = 1e-6
        fd = [(float(f(q + e, par)[0]) - float(f(q - e, par)[0])) / (2 * eps) for e in (np.r_[eps, 0], np.r_[0, eps])]
        assert np.allclose(J, fd, atol=1e-5)


def test_a_controller_built_for_traffic_asks_for_the_observation():
    sc = with_traffic(CONFIGS / "paper.toml", {"waypoints": [[20.0, 3.0], [0.0, 3.0]], "speed": 0.3},
                      mode="mpc-cbf")
    ctl = make_controller(sc)
    with pytest.raises(ConfigError, match="traffic"):
        ctl.step(sc.x0, np.zeros(2))
    with pytest.raises(ConfigError, match="2 vessels"):
        two = observe_traffic([sc.traffic[0], TrafficVessel(waypoints=((9.0, 1.0),))], 0.0)
        ctl.step(sc.x0, np.zeros(2), traffic=two)


def test_the_filter_gives_way_to_a_vessel_cutting_in_front():
    """A ferry crosses just ahead: the certificate moves the nominal plan; without it, it does not."""
    base = with_traffic(CONFIGS / "paper.toml", mode="filter")
    sc = with_traffic(CONFIGS / "paper.toml", {"waypoints": [[4.0, 5.5], [4.0, -1.0]], "speed": 0.4},
                      mode="filter")
    x = np.array([0.5, 2.0, 0.0, 0.3, 0.0, 0.0])
    obs = observe_traffic(sc.traffic, 0.0)
    F_free, info_free = make_controller(base).step(x, np.zeros(2))
    ctl = make_controller(sc)
    F, info = ctl.step(x, np.zeros(2), traffic=obs)
    assert info_free.fallback is None and info.fallback is None
    assert np.max(np.abs(F_free - info_free.extras["nominal_u"])) < 1e-6, "without traffic the nominal is safe"
    assert np.max(np.abs(F - info.extras["nominal_u"])) > 0.1, "the crossing vessel must change the input"
    fr = ctl.last_result
    fc = ctl.traffic.forecast(obs)
    d, _ = fc.distances(fr.x[1:, :2], 0.2 * np.arange(1, len(fr.x)))
    assert fr.rung == "hard" and d.min() >= -1e-2  # the certified plan keeps the forecast (linearization error)


def test_the_fallback_drops_a_stored_plan_that_new_traffic_runs_into():
    """A vessel appears at rest on the certified plan's path: the next fallback is no longer that plan."""
    sc = with_traffic(CONFIGS / "paper.toml", {"waypoints": [[4.0, 5.5], [4.0, 9.0]], "speed": 0.2}, mode="filter")
    ctl = make_controller(sc)
    x, w = np.array([0.5, 2.0, 0.0, 0.3, 0.0, 0.0]), np.zeros(2)
    far = observe_traffic(sc.traffic, 0.0)
    ctl.step(x, w, traffic=far)
    fr = ctl.last_result
    assert fr.rung == "hard"
    x1 = ctl.model.step(x, fr.u[0], w, ctl.dt)
    f = ctl.filter

    def clearance(plan, fc):
        V, tail = plan
        return nonlinear_clearance(f.rollouts, f.barriers, f.disturbance, x1, V, tail, fc)

    candidate = ctl._candidate(x1, w)
    assert ctl._safest(x1, w, candidate, fr, ctl.traffic.forecast(far))[1] == "backup", "it still keeps clear"
    # a vessel now at rest, moored, where the plan goes; the step cannot certify a plan there
    p_hit = fr.x[len(fr.x) // 3, :2]
    sitting = TrafficObservation(p_hit[None, :], np.zeros((1, 2)), far.radius, far.sigma, far.names,
                                 np.zeros(1), np.zeros(1, bool))
    fc = ctl.traffic.forecast(sitting)
    assert clearance(candidate, fc) < -RECHECK_TOL
    certify = ctl.filter.certify
    ctl.filter.certify = lambda *a, **k: dataclasses.replace(certify(*a, **k), rung="relaxed")  # nothing certified
    F, info = ctl.step(x1, w, traffic=sitting)
    assert info.fallback is not None and info.fallback.rung in ("relaxed-plan", "stop-here"), info.fallback
    assert "no longer keeps clear" in info.fallback.detail
    stored = ctl._stored
    assert np.allclose(F, stored[0][0]) and clearance(stored, fc) > clearance(candidate, fc)
    # the replacement is not called a certified backup in the steps that continue it
    F2, info2 = ctl.step(ctl.model.step(x1, F, w, ctl.dt), w, traffic=sitting)
    assert info2.fallback is not None and info2.fallback.rung != "backup"
    ctl.reset()
    assert ctl._stored is None and ctl._backup is None and ctl._provenance == "backup"


def test_traffic_csv_holds_the_motion_and_safe_includes_traffic(tmp_path):
    wp = [[4.0, 2.0], [-2.0, 2.0]]
    sc = with_traffic(CONFIGS / "paper.toml", {"name": "ram", "waypoints": wp, "speed": 0.6}, mode="mpc")
    res = simulate(sc, t_max=6.0)
    res.save(tmp_path, plot=False)
    with open(tmp_path / "traffic.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == len(res.t) and {r["name"] for r in rows} == {"ram"}
    for r in rows:
        assert np.allclose([float(r["x"]), float(r["y"])], reference_position(wp, 0.6, 0.0, float(r["t"])), atol=1e-12)
    # the vessel that runs straight at our start meets us: the run is unsafe, and says so
    assert res.traffic_clearance.min() < 0.0 and not res.safe and res.summary()["min_clearance_traffic"] < 0.0
    assert "clearance_traffic=" in res.headline()
    res.plot(tmp_path / "trajectory.png")
    assert res.animate(tmp_path / "run.gif", max_frames=5).stat().st_size > 0


def test_shipped_traffic_scenarios_load():
    for name in ("oncoming", "crossing", "overtake"):
        sc = load_scenario(CONFIGS / f"{name}.toml")
        assert len(sc.traffic) >= 1


@pytest.mark.parametrize(("passing", "side"), [("any", 1.0), ("starboard", -1.0)])
def test_the_reference_gives_way_on_the_side_the_rule_asks(passing, side):
    """An oncoming vessel below the route: the nearest clear side is port (up), the rule's is starboard."""
    data = read_scenario_data(CONFIGS / "paper.toml")
    data["obstacle"] = []
    data["start"]["pose"], data["goal"]["pose"] = [0.0, 3.0, 0.0], [25.0, 3.0, 0.0]
    data["traffic"] = [{"waypoints": [[10.0, 2.5], [0.0, 2.5]], "speed": 0.3}]
    data["controller"].update(mode="mpc-cbf", passing=passing)
    sc = scenario_from_dict(data)
    ref = make_reference(sc)
    x = sc.x0.copy()
    obs = observe_traffic(sc.traffic, 0.0)
    fc = TrafficModel(1, sc.vessel.hull_radius).forecast(obs)
    plain = ref.reference(x).copy()
    out = ref(x, fc)
    assert side * ref.delta > 1.0, ref.delta
    assert np.all(side * (out[:, 1] - plain[:, 1]) > 0.0), "every reference point moves to that side"
    # off the vessel's course by the clearance, and inside the banks by the margin
    d, _ = fc.hold_distances(out[:, :2], 0.0)
    assert d.min() >= ref.clearance - 1e-9 and sc.barrier_set().distances(out[:, :2])[0].min() >= ref.margin - 1e-9
    # without traffic the reference is the route's
    ref.reset()
    assert np.allclose(ref(x, None), ref.reference(x))


def test_the_reference_stops_before_a_crossing_nobody_can_clear():
    data = read_scenario_data(CONFIGS / "paper.toml")
    data["obstacle"] = []
    data["traffic"] = [{"waypoints": [[3.0, 6.0], [3.0, -1.0]], "speed": 0.2}]
    data["controller"].update(mode="mpc-cbf")
    sc = scenario_from_dict(data)
    ref = make_reference(sc)
    x = sc.x0.copy()
    x[3] = 0.5
    fc = TrafficModel(1, sc.vessel.hull_radius).forecast(observe_traffic(sc.traffic, 0.0))
    out = ref(x, fc)
    d, _ = fc.hold_distances(out[:, :2], 0.0)
    assert out[-1, 3] == 0.0 and d.min() >= 0.0, "it waits before the ferry's course"


def test_the_reference_does_not_wait_for_a_moored_vessel_but_waits_for_one_that_may_leave():
    """A vessel at rest in mid-channel, too wide for any offset to clear: moored (a single waypoint), the
    wait would never end, so the reference goes on; the same vessel scripted to leave later stops it."""
    data = read_scenario_data(CONFIGS / "paper.toml")
    data["obstacle"] = []
    data["start"]["pose"], data["goal"]["pose"] = [4.5, 1.5, 0.0], [25.0, 1.5, 0.0]
    data["controller"].update(mode="mpc-cbf")
    outs = {}
    for kind, vessel in (("moored", {"waypoints": [[8.0, 2.5]], "heading": 0.0, "length": 3.0, "beam": 1.0}),
                         ("leaves later", {"waypoints": [[8.0, 2.5], [20.0, 2.5]], "speed": 0.3, "start_time": 60.0,
                                          "length": 3.0, "beam": 1.0})):
        sc = scenario_from_dict({**data, "traffic": [vessel]})
        ref = make_reference(sc)
        x = sc.x0.copy()
        x[3] = 0.5
        obs = observe_traffic(sc.traffic, 0.0)
        assert bool(obs.may_leave[0]) is (kind != "moored")
        fc = TrafficModel(1, sc.vessel.hull_radius).forecast(obs)
        beside = np.array([ref.route.project(np.array([8.0, 2.5]))])
        assert not ref._clear(beside, fc).any(), "no offset clears the point beside the vessel"
        outs[kind] = ref(x, fc)
    assert outs["leaves later"][-1, 3] == 0.0 and outs["leaves later"][-1, 0] < 8.0, "it waits before the vessel"
    assert outs["moored"][-1, 3] > 0.0 and outs["moored"][-1, 0] > outs["leaves later"][-1, 0]


def test_traffic_family_episodes_are_valid_deterministic_and_take_the_kinds_in_turn():
    from asv_safety.families import generate
    from asv_safety.families.traffic import GIVE_WAY_ROOM, KINDS, OBSTACLE_GAP

    base = load_scenario(CONFIGS / "paper.toml")
    for i in range(6):
        sc = generate(base, i, 3, family="traffic")
        assert sc == generate(base, i, 3, family="traffic")
        (tv,) = sc.traffic
        assert tv.name == KINDS[i % 3]
        a, b = (np.asarray(p) for p in (tv.waypoints[0], tv.waypoints[-1]))
        for o in sc.obstacles:  # the course keeps its hull off every obstacle
            c = np.asarray(o.center)
            s = np.clip((c - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
            assert np.linalg.norm(c - a - s * (b - a)) >= o.radius + tv.radius + OBSTACLE_GAP - 1e-9
        if tv.name != "crossing":  # water to give way in beside the lane, along the whole channel
            lo, hi = 0.0, 5.0
            room = max(hi - (tv.waypoints[0][1] + tv.radius), tv.waypoints[0][1] - tv.radius - lo)
            assert room >= 2 * sc.vessel.hull_radius + GIVE_WAY_ROOM
