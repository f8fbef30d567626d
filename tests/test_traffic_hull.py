"""Our hull's circles against the traffic: the forecast's clearance of one circle, the reference and the
certificate that use them, and an overtake that the enclosing circle does not leave room for."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from shapely.geometry import Point, Polygon

from asv_safety import FallbackWarning, make_controller, simulate
from asv_safety.hull import Hull
from asv_safety.model import VesselParams
from asv_safety.scenario import read_scenario_data, scenario_from_dict
from asv_safety.traffic import TrafficObservation, observe_traffic
from asv_safety.traffic_forecast import TrafficModel

from .conftest import CONFIGS

V = VesselParams()
SLOWER = {"name": "ahead", "waypoints": [[3.7, 3.9], [40.0, 3.9]], "speed": 0.1, "length": 2.0, "beam": 0.3}


def _rectangle(x, y, psi, length=V.length, beam=V.beam):
    c, s = np.cos(psi), np.sin(psi)
    corners = [(a * length / 2, b * beam / 2) for a, b in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
    return Polygon([(x + c * u - s * v, y + s * u + c * v) for u, v in corners])


def _overtake(hull="circles"):
    """The paper channel without obstacles, a slower vessel ahead near the upper bank, the goal past it."""
    data = read_scenario_data(CONFIGS / "paper.toml")
    data["obstacle"] = []
    data["start"]["pose"], data["goal"]["pose"] = [0.0, 2.2, 0.0], [12.0, 2.5, 0.0]
    data["traffic"] = [dict(SLOWER)]
    data["controller"]["mode"] = "filter"
    data["vessel"]["hull"] = hull
    return scenario_from_dict(data)


def test_a_circle_of_ours_is_cleared_by_the_difference_of_the_radii_and_the_circles_cover_the_hull():
    """``radius`` shifts the clearance by ``r_a - radius`` exactly; the circles' least clearance never exceeds
    the hull rectangle's true distance to the traffic's circle, and abeam a vessel it gains ``r_a - rho``."""
    hull = Hull.of("circles", V.length, V.beam)
    r_a = hull.enclosing
    rng = np.random.default_rng(4)
    c0, r_t = np.array([[5.0, 3.0]]), 0.6
    obs = TrafficObservation(c0, np.array([[0.3, 0.0]]), np.array([r_t]), np.zeros((1, 2)), ("v",), np.zeros(1))
    fc = TrafficModel(1, r_a, margin=0.0, rate=0.0, departure=0.0).forecast(obs)
    P = c0 + rng.uniform(-3.0, 3.0, (200, 2))
    psi = rng.uniform(-np.pi, np.pi, 200)
    d0, g0 = fc.distances(P, np.zeros(200))
    d1, g1 = fc.distances(P, np.zeros(200), radius=0.1)
    assert np.allclose(d1, d0 + r_a - 0.1, atol=1e-12) and np.allclose(g1, g0)
    h0, _ = fc.hold_distances(P, 2.0)
    h1, _ = fc.hold_distances(P, 2.0, radius=hull.radius)
    assert np.allclose(h1, h0 + r_a - hull.radius, atol=1e-12)
    d, _ = fc.hull_distances(hull, P, psi, np.zeros(200))
    assert d.shape == (200, 3, 1)
    for k in range(200):  # the vessel at tau = 0 is its circle at c0
        true = _rectangle(*P[k], psi[k]).distance(Point(*c0[0])) - r_t
        assert d[k].min() <= true + 1e-9, (P[k], psi[k])
        q = hull.centres(P[k], psi[k])
        assert np.allclose(d[k, :, 0], np.linalg.norm(q - c0, axis=1) - r_t - hull.radius, atol=1e-9)
    one = Hull.of("circle", V.length, V.beam)
    assert np.allclose(fc.hull_distances(one, P, psi, np.zeros(200))[0][:, 0], d0, atol=1e-12)
    abeam = np.array([[5.0, 1.0]])  # heading along x, the vessel 2 m below the traffic's centre
    assert fc.hull_distances(hull, abeam, np.zeros(1), np.zeros(1))[0].min() == pytest.approx(
        fc.distances(abeam, np.zeros(1))[0][0, 0] + r_a - hull.radius, abs=1e-9)


@pytest.mark.parametrize(("hull", "waits"), [("circle", True), ("circles", False)])
def test_beside_a_slower_vessel_the_filters_reference_waits_only_with_the_enclosing_circle(hull, waits):
    """Overtaking a slower vessel near the other bank: the water beside it holds a stopped vessel's circles,
    not its enclosing circle. The reference that gives way stops behind it with the circle and passes it with
    the circles, keeping its clearance from the course circle by circle and its margin from the banks."""
    sc = _overtake(hull)
    ctl = make_controller(sc)
    ref = ctl.nominal.reference
    t = 10.0
    fc = ctl.traffic.forecast(observe_traffic(sc.traffic, t))
    x = np.array([3.3, 1.8, 0.0, 0.2, 0.0, 0.0])
    out = ref(x, fc)
    assert ref.circles == (hull == "circles")
    assert (out[-1, 3] == 0.0 and out[-1, 0] < 5.0) == waits, out[-1]
    if not waits:
        psi = out[:, 2]
        d = fc.hull_distances(sc.barrier_set().hull, out[:, :2], psi, 0.0, hold=True)[0]
        assert d.min() >= ref.clearance - 1e-9
        assert sc.barrier_set().clearances(out[:, :2], psi).min() >= ref.margin - 1e-9
        assert ref.delta < 0.0, "beside the vessel, away from its side"


@pytest.mark.slow
def test_the_filter_overtakes_a_slower_vessel_safely_with_its_circles():
    """Closed loop: past the slower vessel to the goal 8 m beyond it, every barrier and the traffic's hull
    kept on the true trajectory (the one circle follows it at its speed: the goal is out of reach in 40 s)."""
    sc = _overtake()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FallbackWarning)
        res = simulate(sc, t_max=40.0)
    assert res.reached_goal and res.safe, res
    assert res.traffic_clearance.min() > 0.0 and res.summary()["slack_steps"] == 0
    passed = np.flatnonzero(res.x[:, 0] > 3.7 + 0.1 * res.t + V.length)  # our centre a hull length past its
    assert len(passed) and res.t[passed[0]] < 30.0


def _head_on(gap, kept="circles"):
    """Our pose, and a 2 m by 0.3 m vessel's pose, head on along x, ``gap`` (m) apart as a certificate keeps
    them: our bow circle from its enclosing circle (``kept="circles"``, the filter's), or our enclosing
    circle from its rectangle (``"circle"``, the OCP modes' with the traffic's rectangle)."""
    hull = Hull.of("circles", V.length, V.beam)
    ours = np.array([0.0, 0.0, 0.0])
    reach = hull.offsets[-1] + hull.radius + np.hypot(2.0, 0.3) / 2.0 if kept == "circles" else hull.enclosing + 1.0
    return hull, ours, np.array([reach + gap, 0.0, np.pi])


@pytest.mark.parametrize("kept", ["circles", "circle"])
@pytest.mark.parametrize("gap", [0.0, 0.02, 0.3])
def test_the_runs_clearance_to_traffic_is_a_lower_bound_of_the_hulls_distance_and_takes_the_better_cover(gap, kept):
    """Head on, ``gap`` apart as a certificate keeps them: the run's clearance is never more than the
    rectangles' true distance, is the better of the two covers', and is not negative (the end circles
    reach past the enclosing circle along the centre line, so the circles' alone would be)."""
    from asv_safety.traffic import TrafficVessel, traffic_clearances

    hull, ours, theirs = _head_on(gap, kept)
    tv = TrafficVessel(waypoints=((float(theirs[0]), 0.0),), speed=0.0, length=2.0, beam=0.3, heading=np.pi)
    poses = np.array([[[theirs[0], theirs[1], theirs[2], 0.0, 0.0]]])
    h, d = traffic_clearances([tv], poses, ours[None, :2], hull.enclosing, hull, ours[None, 2])
    true = _rectangle(*ours).distance(_rectangle(*theirs, length=2.0, beam=0.3))
    them = _rectangle(*theirs, length=2.0, beam=0.3)
    enclosing = Point(*ours[:2]).distance(them) - hull.enclosing
    circles = min(Point(*q).distance(them) for q in hull.centres(ours[:2], ours[2])) - hull.radius
    assert d[0, 0] == pytest.approx(max(enclosing, circles), abs=1e-9) and d[0, 0] <= true + 1e-9
    assert d[0, 0] >= 0.0 and (h[0, 0] >= 0.0) == (d[0, 0] >= 0.0)


@pytest.mark.parametrize("kept", ["circles", "circle"])
@pytest.mark.parametrize("gap", [0.0, 0.02, 0.3])
def test_a_fleet_pairs_separation_is_a_lower_bound_of_the_hulls_distance(gap, kept):
    """Two of our vessels head on, ``gap`` apart as the rows between members keep them: one's bow circle from
    the other's enclosing circle (``filter``), or the two enclosing circles (the OCP modes). The pair's
    separation is at least 0 and at most the true distance."""
    from types import SimpleNamespace

    from asv_safety.fleet import _separation

    hull, ours, _ = _head_on(gap)
    reach = hull.offsets[-1] + hull.radius if kept == "circles" else hull.enclosing
    other = np.array([reach + hull.enclosing + gap, 0.0, np.pi])
    results = [SimpleNamespace(t=np.zeros(1), x=np.concatenate([p, np.zeros(3)])[None, :]) for p in (ours, other)]
    sep = _separation(results, hull)[0, 0]
    true = _rectangle(*ours).distance(_rectangle(*other))
    assert 0.0 <= sep <= true + 1e-9


def test_the_filters_traffic_columns_are_per_circle_and_match_finite_differences():
    """Along the free steps of a plan beside the slower vessel, each hull circle has its own traffic column:
    its clearance is the forecast's of a circle of radius rho at the circle's centre, and its row (gradient
    times the centre's sensitivity) matches central differences of the nonlinear prediction."""
    from asv_safety.control.rows import _column_groups, _Moving

    sc = _overtake()
    ctl = make_controller(sc)
    f, hull = ctl.filter, sc.barrier_set().hull
    fc = ctl.traffic.forecast(observe_traffic(sc.traffic, 8.0))
    x, w = np.array([4.0, 2.6, 0.2, 0.3, 0.0, 0.05]), np.array([0.2, 0.1])
    V, tail = f.stop_here(x, w)
    V = V + np.array([1.0, 0.5, 0.3])
    lin = f.linearize(x, V, tail.p_star, w, tail)
    groups = _column_groups(lin, f.barriers, _Moving(fc, f.dt))
    assert len(groups) == hull.n  # one group per circle, the traffic's column last in each
    dV, eps = np.random.default_rng(0).normal(size=V.shape), 1e-5

    def clearance(Vv, k):
        X = f.linearize(x, Vv, tail.p_star, w, tail).X[k]
        return fc.hull_distances(hull, X[None, :2], X[None, 2], np.array([k * f.dt]))[0][0, :, 0]

    for k in (1, 5, f.N):
        fd = (clearance(V + eps * dV, k) - clearance(V - eps * dV, k)) / (2 * eps)
        rows = [(g[k - 1, -1] @ Sq[k - 1][:, lin.cols_v]) @ dV.ravel() for _, g, _, Sq in groups]
        values = [d[k - 1, -1] for d, _, _, _ in groups]
        assert np.allclose(values, clearance(V, k), atol=1e-12)
        assert np.allclose(rows, fd, rtol=1e-5, atol=1e-8), (k, rows, fd)
    ends = clearance(V, f.N)
    assert np.ptp(ends) > 0.1, "the circles along the hull see the vessel at different clearances"
