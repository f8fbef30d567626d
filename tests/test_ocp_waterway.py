"""The waterway in the OCP modes: per-step half-planes as parameters, their rows, a closed loop."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from asv_safety import DimensionError, SolveStatus, load_scenario, make_controller, scenario_from_dict, simulate
from asv_safety.control.banks import DISABLED_PLANE, BankPlanes
from asv_safety.hull import Hull, vessel_hull
from asv_safety.model import VesselParams
from asv_safety.waterway import Waterway

from .conftest import CONFIGS

# an L-shaped reach: east along y in [-2, 2], then north along x in [8, 12]; the concave
# corner (8, 2) is the inside of the bend, the straight line from start to goal crosses land
L_REACH = [[0, -2], [12, -2], [12, 10], [8, 10], [8, 2], [0, 2], [0, -2]]
R_A = VesselParams().hull_radius
RHO, THIRD = vessel_hull(VesselParams()).radius, vessel_hull(VesselParams()).offsets[-1]  # the default hull's


def _scenario(mode: str, hull: str = "circles", **tables):
    return scenario_from_dict({
        "start": {"pose": [2.0, 0.0, 0.0]}, "goal": {"pose": [10.0, 8.0, 1.5708]},
        "waterway": {"polygon": L_REACH}, "flow": {"field": "uniform", "value": [0.2, 0.1], "bound": 0.4},
        "estimator": {"enabled": False}, "controller": {"mode": mode, "reference": "goal"},
        "vessel": {"hull": hull}, **tables})


def _centres(hull, X):
    """The hull's circle centres (M, n, 2) of the states X (M, 6)."""
    return hull.centres(X[:, :2], X[:, 2])


def _numpy_planes(water, hull, X):
    """The planes an independent caller gets for the states X (N, 6): two separating planes per circle
    centre, circle-major, a twin disabled -> (N, 2 n, 3)."""
    P = water.nearest_half_planes(_centres(hull, X).reshape(-1, 2), 2, kind="separating")
    twin = np.all(np.abs(P[:, 1] - P[:, 0]) <= 1e-12, axis=-1)
    P[twin, 1] = DISABLED_PLANE
    return P.reshape(len(X), -1, 3)


def _plane_rows(planes, X, hull, gamma=None):
    """Rows h(x_{k+1}) [- (1 - gamma) h(x_k)] of planes (N, 2 n, 3) on the states X (N+1, 6), in NumPy."""
    def h(Xs):
        q = np.repeat(_centres(hull, Xs), 2, axis=1)  # each circle's centre for its two planes
        return np.einsum("kjc,kjc->kj", planes[..., :2], q) + planes[..., 2] - hull.radius

    h1 = h(X[1:])
    return h1 if gamma is None else h1 - (1.0 - gamma) * h(X[:-1])


def _hull_sd(polygon, hull, X):
    """The least over the hull's circles of the true signed distance of the centre less the radius, per state."""
    return _true_sd(polygon, _centres(hull, X).reshape(-1, 2)).reshape(len(X), -1).min(axis=1) - hull.radius


@pytest.fixture(scope="module", params=["circle", "circles"])
def mpc_cbf(request):
    sc = _scenario("mpc-cbf", request.param)
    return sc, make_controller(sc, "mpc-cbf")


def test_half_planes_are_the_numpy_planes_at_the_shifted_previous_plan(mpc_cbf):
    sc, ctrl = mpc_cbf
    ctrl.reset()
    water, N, hull = sc.water(), sc.controller.horizon, vessel_hull(sc.vessel)
    x, w = np.array([5.0, 0.6, 0.5, 0.5, 0.0, 0.0]), np.array([0.2, 0.1])
    first = ctrl.optimize(x, w)
    assert first.found and first.half_planes.shape == (1, N, 2 * hull.n, 3)
    # the first solve has no previous plan: its zero-input rollout from x
    rollout = [x]
    for _ in range(N):
        rollout.append(ctrl.model.step(rollout[-1], np.zeros(3), w, sc.controller.dt))
    np.testing.assert_allclose(first.half_planes[0], _numpy_planes(water, hull, np.array(rollout)[1:]), atol=1e-12)
    ctrl.commit(x, first.u[0])
    x1 = first.x[1]
    second = ctrl.optimize(x1, w)
    shifted = np.concatenate([first.x[2:], first.x[-1:]])  # states 1..N of the shifted plan
    np.testing.assert_allclose(second.half_planes[0], _numpy_planes(water, hull, shifted), atol=1e-12)
    # the rows the NLP reports are the NumPy rows of those planes on its plan
    rows = _plane_rows(second.half_planes[0], second.x, hull, sc.controller.gamma_border)
    np.testing.assert_allclose(second.plane_values, rows, atol=1e-7)
    np.testing.assert_allclose(second.constraint_values[:, -1], rows.min(axis=1), atol=1e-7)


def test_a_twin_plane_is_disabled_for_its_own_circle():
    sc = _scenario("mpc-cbf")
    ctrl = make_controller(sc, "mpc-cbf")
    assert vessel_hull(sc.vessel).n == 3
    # circle 0 beside the vertex (8, 2) of two segments; circles 1 and 2 nearest one bank each
    centres = np.array([[9.0, 1.0], [5.0, 0.5], [10.5, 6.0]])
    planes = ctrl.problem.banks.values(np.broadcast_to(centres, (1, sc.controller.horizon, 3, 2)))
    np.testing.assert_allclose(planes[0, 0, 0, :2], np.array([1.0, -1.0]) / np.sqrt(2.0))  # the vertex's tangent
    np.testing.assert_array_equal(planes[0, 0, 1], DISABLED_PLANE)
    np.testing.assert_allclose(planes[0, 0, 2], [0.0, -1.0, 2.0], atol=1e-12)  # y <= 2, then y >= -2
    np.testing.assert_allclose(planes[0, 0, 3], [0.0, 1.0, 2.0], atol=1e-12)
    np.testing.assert_allclose(planes[0, 0, 4], [-1.0, 0.0, 12.0], atol=1e-12)  # x <= 12, then x >= 8
    np.testing.assert_allclose(planes[0, 0, 5], [1.0, 0.0, -8.0], atol=1e-12)
    with pytest.raises(DimensionError, match="centres has shape"):
        ctrl.problem.banks.values(np.zeros((1, sc.controller.horizon, 2)))  # positions, not the three centres


def test_closed_loop_stays_in_the_water_where_the_goal_is_behind_the_bend():
    mpc = simulate(_scenario("mpc"), mode="mpc", t_max=5.0)
    assert mpc.h[:, -1].min() < -0.5  # without the banks the vessel heads straight over the land
    sc = _scenario("mpc-cbf")
    r = simulate(sc, mode="mpc-cbf", t_max=5.0)
    assert r.barrier_names == ["waterway"]
    sd = _hull_sd(sc.water().polygon, vessel_hull(sc.vessel), r.x)
    np.testing.assert_allclose(sd, r.h[:, -1], atol=1e-9)
    assert sd.min() >= -1e-6
    assert r.x[-1, 0] > r.x[0, 0] + 2.0  # under way along the bank


@pytest.mark.parametrize("hull", ["circle", "circles"])
def test_obstacles_and_borders_beside_the_waterway_keep_their_own_rows(hull):
    sc = _scenario("mpc-cbf", hull, obstacle=[{"center": [4.5, -0.8], "radius": 0.3}],
                   border=[{"a": -1.0, "b": 0.0, "c": 11.9}])
    ctrl = make_controller(sc, "mpc-cbf")
    x = np.array([2.5, 0.0, -0.3, 0.5, 0.0, 0.0])
    res = ctrl.optimize(x, np.array([0.2, 0.1]))
    assert res.found and res.constraint_values.shape == (sc.controller.horizon, 3)
    # the obstacle and the border per hull circle, written out here: |q - c|^2 / (r + rho)^2 - 1 and 11.9 - q_x - rho
    shape = vessel_hull(sc.vessel)
    q = _centres(shape, res.x)  # (N+1, n, 2)
    h = np.stack([np.sum((q - [4.5, -0.8]) ** 2, axis=-1) / (0.3 + shape.radius) ** 2 - 1.0,
                  11.9 - q[..., 0] - shape.radius], axis=-1)  # (N+1, n, 2)
    gammas = sc.barrier_set().gammas[:2]
    dcbf = (h[1:] - (1.0 - gammas) * h[:-1]).min(axis=1)  # a barrier's least circle
    np.testing.assert_allclose(res.constraint_values[:, :2], dcbf, atol=1e-7)
    rows = _plane_rows(res.half_planes[0], res.x, shape, sc.controller.gamma_border)
    np.testing.assert_allclose(res.constraint_values[:, 2], rows.min(axis=1), atol=1e-7)  # then the waterway
    assert res.constraint_values.min() >= -1e-6


# -- the half-planes against an independent geometry ---------------------------------------------------


def _segment_distances(polygon, points):
    """Distance (M, S) from every point to every boundary segment, straight from the rings' coordinates."""
    rings = [np.asarray(r.coords) for r in [polygon.exterior, *polygon.interiors]]
    a = np.concatenate([r[:-1] for r in rings])
    d = np.concatenate([np.diff(r, axis=0) for r in rings])
    rel = points[:, None, :] - a[None]
    t = np.clip(np.einsum("msj,sj->ms", rel, d) / np.einsum("sj,sj->s", d, d), 0.0, 1.0)
    return np.linalg.norm(rel - t[..., None] * d[None], axis=-1)


def _true_sd(polygon, points):
    """Signed distance by shapely: to the boundary, positive where the polygon contains the point."""
    d = shapely.distance(polygon.boundary, shapely.points(points))
    return np.where(shapely.contains_xy(polygon, points[:, 0], points[:, 1]), d, -d)


def _plane_values(planes, points):
    """``n^T x + c`` of each point's planes (M, K, 3) at its samples (M, J, 2) -> (M, J, K)."""
    return np.einsum("mkc,mjc->mjk", planes[..., :2], points) + planes[:, None, :, 2]


WATERS = {"harbour": load_scenario(CONFIGS / "harbour.toml").water(),
          "bend": load_scenario(CONFIGS / "bend.toml").water(),
          "L-reach": Waterway(L_REACH)}


def _near_the_banks(water, rng, n, lo, hi):
    """``n`` points of the water whose clearance lies in [lo, hi] (m)."""
    x0, y0, x1, y1 = water.polygon.bounds
    p = rng.uniform([x0, y0], [x1, y1], (40 * n, 2))
    sd = _true_sd(water.polygon, p)
    return p[(sd >= lo) & (sd <= hi)][:n]


@pytest.mark.parametrize("name", list(WATERS))
def test_bank_planes_at_their_point_are_the_two_nearest_segment_distances(name):
    water = WATERS[name]
    rng = np.random.default_rng(14)
    p = np.concatenate([_near_the_banks(water, rng, 300, 0.0, 2.0), water.a + [[0.3, 0.2]]])  # also beside vertices
    p = p[_true_sd(water.polygon, p) > 1e-3]
    planes = BankPlanes(water, Hull((0.0,), 0.5, 0.5), len(p), 1).values(p[None])[0]  # (M, 2, 3): step k holds point k
    own = np.einsum("mkc,mc->mk", planes[..., :2], p) + planes[..., 2]
    d = np.sort(_segment_distances(water.polygon, p), axis=1)
    np.testing.assert_allclose(own[:, 0], d[:, 0], atol=1e-9)
    np.testing.assert_allclose(own[:, 0], _true_sd(water.polygon, p), atol=1e-9)
    twin = np.all(planes[:, 1] == DISABLED_PLANE, axis=1)
    np.testing.assert_allclose(own[~twin, 1], d[~twin, 1], atol=1e-9)
    # a twin is the second segment of the nearest vertex: the same distance, the same plane
    np.testing.assert_allclose(d[twin, 1], d[twin, 0], atol=1e-9)
    assert 0 < twin.sum() < len(p)


@pytest.mark.parametrize("name", list(WATERS))
@pytest.mark.parametrize("r", [0.0, R_A])
def test_bank_planes_bound_the_true_clearance_near_their_point(name, r):
    """Within ``d_3(p) - r`` of the point ``p`` (``d_3``: its third-nearest segment), a position that
    keeps every plane at ``r`` is at least ``r`` from the true boundary; within ``(d_3 - d_1) / 2`` the
    least plane value never exceeds the true clearance. The nearest plane alone does not do it."""
    water = WATERS[name]
    rng = np.random.default_rng(7)
    p = _near_the_banks(water, rng, 400, r, r + 1.5)
    d = np.sort(_segment_distances(water.polygon, p), axis=1)
    planes = BankPlanes(water, Hull((0.0,), 0.5, 0.5), len(p), 1).values(p[None])[0]
    step = rng.normal(size=(len(p), 60, 2))
    step *= rng.uniform(0.0, 1.0, (len(p), 60, 1)) / np.linalg.norm(step, axis=-1, keepdims=True)
    x = p[:, None] + step * (d[:, 2] - r)[:, None, None]
    sd = _true_sd(water.polygon, x.reshape(-1, 2)).reshape(x.shape[:2])
    values = _plane_values(planes, x)
    held = values.min(axis=-1) >= r
    assert held.mean() > 0.3 and not held.all()
    assert sd[held].min() >= r - 1e-9
    near = np.linalg.norm(x - p[:, None], axis=-1) <= ((d[:, 2] - d[:, 0]) / 2)[:, None]
    inside = near & (sd >= 0.0)
    assert np.all(values.min(axis=-1)[inside] <= sd[inside] + 1e-9)
    if name != "L-reach":  # the L-reach's two corners are too few for the sampled points to meet one
        nearest = values[..., 0] >= r
        assert sd[nearest].min() < r - 0.05


def test_the_planes_are_parameters_of_one_nlp(mpc_cbf):
    sc, ctrl = mpc_cbf
    ctrl.reset()
    solver, N, nb = ctrl.problem.solver, sc.controller.horizon, 1
    # x0, w, ref, F_prev, psi_prev, margins, the planes, then the flow along the horizon (dw, 2 per stage)
    n_c = vessel_hull(sc.vessel).n  # two planes per hull circle and step
    assert solver.size_in("p") == (6 + 2 + 6 * (N + 1) + 3 + 1 + nb + N * 2 * n_c * 3 + 2 * N, 1)
    w, x = np.array([0.2, 0.1]), np.array([7.6, 0.6, 0.6, 0.5, 0.0, 0.0])  # rounding the inner corner
    seen = []
    for _ in range(4):
        res = ctrl.optimize(x, w)
        assert res.found and ctrl.problem.solver is solver
        seen.append(res.half_planes)
        ctrl.commit(x, res.u[0])
        x = ctrl.model.step(x, res.u[0], w, sc.controller.dt)
    assert not np.allclose(seen[0], seen[-1])  # re-chosen as the plan moves, the same NLP


CORNERS = {  # "beside a bank": the bow circle 0.1 m from the bank y = 2, heading toward it
    "beside a bank": np.array([6.0, 2.0 - RHO - 0.1 - THIRD * np.sin(0.3), 0.3, 0.5, 0.0, 0.0]),
    "into the inner corner": np.array([7.0, 0.9, 0.6, 0.5, 0.0, 0.0]),  # (8, 2): the water's angle is 270°
    "into the outer corner": np.array([10.6, -0.8, -0.6, 0.5, 0.0, 0.0]),  # (12, -2): 90°
}


@pytest.fixture(scope="module")
def ocp_modes():
    """One controller per OCP mode on the L-reach, built once (each test resets it)."""
    return {mode: make_controller(_scenario(mode), mode) for mode in ("mpc-cbf", "rmpc-hard", "rmpc-cbf")}


@pytest.mark.parametrize("mode", ["mpc-cbf", "rmpc-hard", "rmpc-cbf"])
@pytest.mark.parametrize("where", list(CORNERS))
def test_a_plan_from_near_a_bank_or_a_corner_is_in_the_water(ocp_modes, mode, where):
    sc, ctrl = _scenario(mode), ocp_modes[mode]
    ctrl.reset()
    hull, gamma = vessel_hull(sc.vessel), sc.controller.gamma_border
    res = ctrl.optimize(CORNERS[where], np.array([0.2, 0.1]))
    assert res.status is SolveStatus.OPTIMAL
    X, _, _, Xv = ctrl.problem.layout.split(ctrl.problem._z0)
    np.testing.assert_allclose(X, res.x)
    assert res.half_planes.shape[0] == 1 + len(Xv) == (1 if mode == "mpc-cbf" else 5)
    for planes, Xp in zip(res.half_planes, [X, *Xv], strict=True):
        assert _plane_rows(planes, Xp, hull, None if mode == "rmpc-hard" else gamma).min() >= -1e-6
        assert _hull_sd(sc.water().polygon, hull, Xp).min() >= -1e-6  # every circle, so the hull, in the water


def test_mpc_cbf_closed_loop_goes_round_the_harbour_jetty():
    """From north-west of the jetty tip with the berth behind it, the goal reference points over the jetty.

    With the one circle. With the circles the plan turns hard along the jetty, the stern circle swings
    toward it, and ``mpc-cbf`` (no terminal set) becomes infeasible and drifts 8 cm onto it after its
    fallbacks: ``docs/reliability.md`` reports it.
    """
    tables = ["start.pose=[31.0, 3.0, -0.6]", "estimator.enabled=false", 'controller.reference="goal"',
              'vessel.hull="circle"']
    sc = load_scenario(CONFIGS / "harbour.toml", tables)
    hull, poly = vessel_hull(sc.vessel), sc.water().polygon
    plain = simulate(sc, mode="mpc", t_max=8.0)
    assert _hull_sd(poly, hull, plain.x).min() < -0.5  # without the banks: onto the jetty
    r = simulate(sc, mode="mpc-cbf", t_max=8.0)
    sd = _hull_sd(poly, hull, r.x)
    assert sd.min() >= -1e-6
    assert np.abs(plain.x[:, :2] - r.x[:, :2]).max() > 0.5
