"""The hull as a chain of circles (``vessel.hull = "circles"``): the cover, its sensitivities, the clearances it
reports, the certificate's rows and holds with it, the CasADi modes' rows and margins, and passages it opens."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from shapely.geometry import Point, Polygon

from asv_safety import ConfigError, FallbackWarning, make_controller, scenario_from_dict, simulate
from asv_safety.errors import RobustnessWarning
from asv_safety.hull import Hull
from asv_safety.model import VesselParams

from .conftest import no_budget

V = VesselParams()


def _rectangle(x, y, psi, length=V.length, beam=V.beam):
    c, s = np.cos(psi), np.sin(psi)
    corners = [(a * length / 2, b * beam / 2) for a, b in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
    return Polygon([(x + c * u - s * v, y + s * u + c * v) for u, v in corners])


def test_the_circles_cover_the_hull_and_are_the_least_that_do():
    hull = Hull.of("circles", V.length, V.beam)
    assert hull.n == 3 and not hull.rotation_invariant
    rng = np.random.default_rng(3)
    psi = rng.uniform(-np.pi, np.pi, 400)
    u = rng.uniform(-0.5, 0.5, (400, 2)) * [V.length, V.beam]  # points of the hull, body frame
    p = np.column_stack([np.cos(psi) * u[:, 0] - np.sin(psi) * u[:, 1], np.sin(psi) * u[:, 0] + np.cos(psi) * u[:, 1]])
    q = hull.centres(np.zeros((400, 2)), psi)  # (400, 3, 2)
    inside = np.linalg.norm(p[:, None, :] - q, axis=-1).min(axis=1)
    assert np.all(inside <= hull.radius + 1e-12)
    corner = np.array([V.length / 2, V.beam / 2])  # the bow's corner is exactly on the bow circle
    assert np.linalg.norm(corner - hull.centres(np.zeros(2), 0.0)[2]) == pytest.approx(hull.radius)
    one = Hull.of("circle", V.length, V.beam)
    assert one.rotation_invariant and one.radius == pytest.approx(V.hull_radius)
    with pytest.raises(ConfigError, match="vessel.hull"):
        Hull.of("ellipse", V.length, V.beam)
    with pytest.raises(ConfigError, match="vessel.hull"):
        VesselParams(hull="boxes")


def test_centre_sensitivities_match_finite_differences():
    hull = Hull.of("circles", V.length, V.beam)
    rng = np.random.default_rng(0)
    K, n_s = 4, 5
    S = rng.normal(size=(K, 6, n_s))
    x = rng.normal(size=(K, 6))
    Sq = hull.centre_sensitivities(S, x[:, 2])
    eps = 1e-6
    for j in range(n_s):
        fd = (hull.centres(x[:, :2] + eps * S[:, :2, j], x[:, 2] + eps * S[:, 2, j])
              - hull.centres(x[:, :2] - eps * S[:, :2, j], x[:, 2] - eps * S[:, 2, j])) / (2 * eps)
        np.testing.assert_allclose(Sq[..., j], fd, atol=1e-8)


def test_circle_clearances_never_exceed_the_hulls_and_the_one_circle_ignores_the_heading(paper):
    circles = paper.replace(vessel=paper.vessel.replace(hull="circles")).barrier_set()
    one = paper.replace(vessel=paper.vessel.replace(hull="circle")).barrier_set()
    rng = np.random.default_rng(1)
    P = np.column_stack([rng.uniform(0.0, 25.0, 300), rng.uniform(0.5, 4.5, 300)])
    psi = rng.uniform(-np.pi, np.pi, 300)
    d = circles.clearances(P, psi)
    d_one = one.clearances(P, psi)
    np.testing.assert_array_equal(d_one, one.clearances(P))
    for k in range(300):
        hull = _rectangle(P[k, 0], P[k, 1], psi[k])
        for i, o in enumerate(paper.obstacles):  # both models are conservative: never clearer than the hull
            disc = Point(o.center).buffer(o.radius, 256)
            if hull.intersects(disc):
                assert d[k, i] < 0.0 and d_one[k, i] < 0.0
            else:
                assert max(d[k, i], d_one[k, i]) <= hull.distance(disc) + 1e-3
    beside = np.array([[5.0, 2.0 + 0.4 + 0.3]])  # beside an obstacle (across the hull) the circles are clearer
    assert circles.clearances(beside, 0.0)[0, 0] > one.clearances(beside, 0.0)[0, 0] + 0.3
    h = circles.values(P, psi)
    np.testing.assert_array_equal(np.sign(h), np.sign(d))  # h and the clearance agree on safety, circle by circle


@pytest.fixture(scope="module")
def circles_ctrl(paper):
    sc = paper.replace(vessel=paper.vessel.replace(hull="circles"))
    return sc, make_controller(sc, "filter")


def test_the_certified_plan_keeps_every_circle_clear_on_the_nonlinear_model(circles_ctrl):
    """The rows are per circle and linear; the plan they certify, on the nonlinear model under every corner of
    the box and random sequences, keeps every circle's clearance (less the linearization's room), and its
    hold rows keep each circle's hold disk clear."""
    sc, ctrl = circles_ctrl
    f = ctrl.filter
    x0, w_hat = np.array([3.2, 2.9, 0.0, 0.35, 0.0, 0.0]), np.array([0.4, -0.3])
    res = f.certify(x0, np.tile([0.0, 6.0, 6.0], (f.N, 1)), w_hat, stop=ctrl.stops.tail)
    assert res.rung == "hard" and res.modified > 0.1
    box, bs = sc.disturbance_set(), sc.barrier_set()
    rng = np.random.default_rng(2)
    K = f.N + f.M
    sequences = [np.tile(v, (K, 1)) for v in box.vertices()]
    sequences += [box.lower + (np.array(box.upper) - box.lower) * rng.random((K, 2)) for _ in range(4)]
    for flows in sequences:
        x, least = x0.copy(), np.inf
        for k in range(K):
            u = res.u[k] if k < f.N else f.law.track(x, res.tail.ref[k - f.N], w_ff=res.tail.w_ff)
            x = f.model.step(x, u, flows[k], f.dt)
            least = min(least, float(bs.clearances(x[:2], x[2]).min()))
        assert least >= f.settings.min_margin - 0.02, (flows[0], least)
    psi = float(res.tail.ref[-1, 4])
    q = bs.hull.centres(res.p_star, psi)
    d, _ = bs.distances(q, circles=True)
    R = min(float(f.terminal.radius(psi, offset=o).min()) for o in bs.hull.offsets)
    assert d.min() >= f.settings.min_margin + R - 1e-9


def test_the_hold_radius_of_an_end_circle_bounds_its_excursions(circles_ctrl):
    """The bow circle of a held vessel, on the nonlinear model under every corner of the box: its excursion
    along every direction stays inside the radius the terminal set gives that circle."""
    _, ctrl = circles_ctrl
    f = ctrl.filter
    T, o = f.terminal, f.barriers.hull.offsets[-1]
    psi = float(T.nearest_heading(0.0))
    R = T.radius(psi, directions=T.directions, offset=o)
    ref = np.array([0.0, 0.0, 0.0, 0.0, psi, 0.0, 0.0])
    e0 = o * np.array([np.cos(psi), np.sin(psi)])
    for w in f.disturbance.vertices():
        x, far = np.array([0.0, 0.0, psi, 0.0, 0.0, 0.0]), np.zeros(len(T.directions))
        for _ in range(200):
            x = f.model.step(x, f.law.track(x, ref, w_ff=f.disturbance.center), w, f.dt)
            q = x[:2] + o * np.array([np.cos(x[2]), np.sin(x[2])]) - e0
            far = np.maximum(far, -(T.directions @ q))
        assert np.all(far <= R + 1e-6), (w, (far - R).max())


def test_the_casadi_circles_agree_with_numpy(circles_ctrl):
    sc, _ = circles_ctrl
    bs = sc.barrier_set()
    n_sym = int(bs.symbolic.sum())
    rng = np.random.default_rng(4)
    for _ in range(40):
        pose = np.array([rng.uniform(0.0, 25.0), rng.uniform(0.0, 5.0), rng.uniform(-np.pi, np.pi)])
        h = np.asarray(bs.casadi_hull(pose)).reshape(bs.hull.n, n_sym)
        one = sc.replace(vessel=sc.vessel.replace(hull="circle")).barrier_set()
        np.testing.assert_allclose(h.min(axis=0), bs.values(pose[:2], pose[2])[:n_sym], atol=1e-12)
        assert one.casadi_hull(pose).shape == (n_sym, 1)


def test_the_margins_of_the_circles_cover_the_heading_error(circles_ctrl):
    """kappa sqrt(J P J^T) with J the finite-difference Jacobian of each circle's h in (x, y, psi), the largest
    over the circles: the margins the MPC modes tighten each barrier by."""
    from asv_safety.margins import position_margins

    sc, _ = circles_ctrl
    bs = sc.barrier_set()
    n_sym, n_c = int(bs.symbolic.sum()), bs.hull.n
    rng = np.random.default_rng(5)
    for _ in range(10):
        pose = np.array([rng.uniform(0.0, 25.0), rng.uniform(0.5, 4.5), rng.uniform(-np.pi, np.pi)])
        L = rng.normal(size=(3, 3)) * [0.05, 0.05, 0.03]
        P = L @ L.T
        J = np.zeros((n_c * n_sym, 3))
        for j in range(3):
            dz = np.zeros(3)
            dz[j] = 1e-6
            J[:, j] = (np.asarray(bs.casadi_hull(pose + dz)) - np.asarray(bs.casadi_hull(pose - dz))).ravel() / 2e-6
        expected = 3.0 * np.sqrt(np.einsum("ij,jk,ik->i", J, P, J)).reshape(n_c, n_sym).max(axis=0)
        got = position_margins(bs, pose[:2], P, 3.0, heading=pose[2])[:n_sym]
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-9)
        P[2, :2] = P[:2, 2] = 0.0  # uncorrelated, the heading's error only adds to the position's
        without = position_margins(bs, pose[:2], P[:2, :2], 3.0, heading=pose[2])[:n_sym]
        assert np.all(without <= position_margins(bs, pose[:2], P, 3.0, heading=pose[2])[:n_sym] + 1e-12)


def test_rmpc_hard_keeps_every_circle_on_its_prediction_and_reports_the_least(circles_ctrl):
    """The hard rows of each circle, on the solved nominal prediction: every circle's ``h >= 0``, and the
    reported constraint value of a barrier is its least circle's."""
    sc, _ = circles_ctrl
    ctrl = make_controller(sc, "rmpc-hard")
    bs = sc.barrier_set()
    n_sym, N = int(bs.symbolic.sum()), sc.controller.horizon
    res = ctrl.optimize(np.array([4.0, 2.9, 0.0, 0.35, 0.0, 0.0]), np.array([0.2, -0.3]))
    assert res.found
    h = bs.values(res.x[1:, :2], res.x[1:, 2])[:, :n_sym]
    assert h.min() >= -1e-6 and h.min() < 1.0  # an obstacle is near enough to matter
    np.testing.assert_allclose(res.constraint_values[:N, :n_sym], h, atol=1e-6)


GATE = {
    "name": "gate", "start": {"pose": [0.0, 2.5, 0.0]}, "goal": {"pose": [14.0, 2.5, 0.0], "tolerance": 0.3},
    "border": [{"a": 0.0, "b": 1.0, "c": 0.0}, {"a": 0.0, "b": -1.0, "c": 5.0}],
    # a 1.5 m gate between two obstacles (0.3 m from each bank: no way around)
    "obstacle": [{"center": [7.0, 0.85], "radius": 0.9}, {"center": [7.0, 4.15], "radius": 0.9}],
    "flow": {"field": "paper"}, "simulation": {"t_max": 50.0},
}


# a 1.5 m gap between a large obstacle and the upper bank, about 5 m long: no hold fits inside it
POCKET = {**GATE, "name": "pocket", "start": {"pose": [0.0, 2.0, 0.0]},
          "goal": {"pose": [16.0, 2.0, 0.0], "tolerance": 0.3},
          "obstacle": [{"center": [8.0, 1.5], "radius": 2.0}], "simulation": {"t_max": 60.0}}


def test_the_stop_is_lengthened_to_cross_the_longest_stretch_without_a_hold():
    sc = scenario_from_dict({**POCKET, "vessel": {"hull": "circles"}})
    ctrl = make_controller(sc, "filter")
    stops = ctrl.stops
    assert ctrl.filter.M == stops.steps > sc.filter.backup_steps
    assert stops.steps_to_cross() <= stops.steps
    fixed = scenario_from_dict({**POCKET, "vessel": {"hull": "circles"}, "filter": {"backup_steps_max": 40}})
    with pytest.warns(RobustnessWarning, match="needs 6[0-9] stopping steps; filter.backup_steps_max allows 40"):
        short = make_controller(fixed, "filter").stops
    assert short.steps == 40
    s_ok = short.s[short.ok]
    k = int(np.argmax(np.diff(s_ok)))  # the passage: the longest stretch without a hold
    s0 = s_ok[k] - short.cruise ** 2 / (2.0 * short.decel) + 0.01  # too late to stop before it
    p, ahead = short.route.point(s0), short.route.point(s0 + 0.1)
    x = np.array([p[0], p[1], np.arctan2(*(ahead - p)[::-1]), short.cruise, 0.0, 0.0])
    assert short.tail(x) is None  # the shortest stop cannot cross it
    tail = stops.tail(x)
    assert tail is not None and tail.p_star[0] > 10.0  # the lengthened one crosses it, at the cruise speed
    with pytest.raises(ConfigError, match="backup_steps_max"):
        scenario_from_dict({**POCKET, "filter": {"backup_steps": 50, "backup_steps_max": 40}})


def test_a_hold_beyond_a_passage_the_gentle_profile_cannot_reach_gets_the_brisk_one():
    sc = scenario_from_dict({**POCKET, "vessel": {"hull": "circles"}, "filter": {"backup_steps_max": 40}})
    stops = make_controller(sc, "filter").stops
    passage = (stops.points[:, 0] > 6.1) & (stops.points[:, 0] < 9.9)
    assert passage.sum() > 50 and not np.any(stops.ok[passage])  # no hold in the passage, nor beside it
    inside = stops.points[~stops.ok]
    first = stops.points[stops.ok & (stops.points[:, 0] > 9.9), 0].min()  # the first hold after the passage
    x = np.array([first - 2.7, 4.15, 0.0, 0.4, 0.0, 0.0])  # in the passage, 2.7 m before it
    tail = stops.tail(x)
    assert tail is not None and tail.p_star[0] > inside[:, 0].max()
    speed = np.hypot(tail.ref[:, 2], tail.ref[:, 3])
    assert np.abs(np.diff(speed)).max() / stops.dt > stops.decel + 1e-6  # faster than the gentle rate
    stops.escape_decel = stops.decel
    assert stops.tail(x) is None  # the gentle profile alone does not get past the passage in time


# two 1.7 m gaps at the lower bank with 4 m of open channel between them: the widest route keeps the gaps'
# clearance past the open water too, too close to the bank for a hold on it
TWO_GAPS = {**GATE, "name": "two-gaps", "start": {"pose": [0.0, 1.0, 0.0]},
            "goal": {"pose": [20.0, 1.0, 0.0], "tolerance": 0.3},
            "obstacle": [{"center": [7.0, 3.2], "radius": 1.5}, {"center": [13.0, 3.2], "radius": 1.5}]}


@pytest.mark.parametrize("hull", ["circles", "circle"])
def test_a_route_along_a_bank_past_open_water_has_holds_beside_it(hull):
    sc = scenario_from_dict({**TWO_GAPS, "vessel": {"hull": hull}})
    stops = make_controller(sc, "filter").stops
    beside = np.hypot(stops.shift[:, 0], stops.shift[:, 1]) > 0.0
    between = (stops.points[:, 0] > 9.5) & (stops.points[:, 0] < 10.5)
    assert np.all(beside[between] & stops.ok[between])  # no hold on the route there, but beside it
    gaps = (np.abs(stops.points[:, 0] - 7.0) < 0.5) | (np.abs(stops.points[:, 0] - 13.0) < 0.5)
    assert not np.any(stops.ok[gaps])  # between a bank and an obstacle the pushes cancel
    ok = stops.ok.copy()
    ok[-1] = False  # the goal's own hold point, as clear as it gets
    held = stops.points[ok] + stops.shift[ok]
    bs = sc.barrier_set()
    d = np.array([bs.clearances(p, psi).min() for p, psi in zip(held, stops.hold_psi[ok], strict=True)])
    assert d.min() >= stops.clearance  # every hold, on the route or beside it, keeps the hold clearance
    assert np.hypot(stops.shift[:, 0], stops.shift[:, 1]).max(initial=0.0) <= stops.clearance + 1e-9
    x = np.array([6.5, 0.84, 0.0, 0.4, 0.0, 0.0])  # in the first gap, moving on
    tail = stops.tail(x)
    assert tail is not None and 8.5 < tail.p_star[0] < 11.5  # a hold between the gaps, not after the second
    assert tail.p_star[1] > 0.84 + 0.05  # beside the route, away from the bank
    at_rest = sc.barrier_set().clearances(tail.ref[-1, :2], tail.ref[-1, 4])  # where and how the tail ends
    assert at_rest.min() >= stops.clearance - 0.02
    assert np.allclose(tail.ref[-1, :2], tail.p_star) and np.allclose(tail.ref[-1, 2:4], 0.0)


@pytest.mark.slow
@pytest.mark.parametrize("layout", [GATE, POCKET], ids=["gate", "pocket"])
def test_the_circles_pass_a_passage_of_1_5_m_safely(layout):
    """A 1.5 m passage the one circle (1.29 m across) leaves 0.21 m of: the circles (0.51 m across) pass it, and
    every true pose keeps the hull rectangle clear of the obstacles and banks (measured apart, with shapely)."""
    sc = no_budget(scenario_from_dict({**layout, "vessel": {"hull": "circles"}}))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FallbackWarning)
        res = simulate(sc, mode="filter")
    assert res.reached_goal and res.safe, res.summary()
    discs = [Point(o.center).buffer(o.radius, 256) for o in sc.obstacles]
    for x, y, psi in res.x[:, :3]:
        hull = _rectangle(x, y, psi)
        assert all(not hull.intersects(d) for d in discs)
        ys = np.asarray(hull.exterior.coords)[:, 1]
        assert ys.min() > 0.0 and ys.max() < 5.0
