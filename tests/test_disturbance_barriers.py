"""Flow fields, the quantized set, and the barrier functions."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from asv_safety import BarrierSet, Border, CircleObstacle, ConfigError, DisturbanceSet
from asv_safety._ops import CASADI
from asv_safety.disturbance import FlowConfig, PaperFlow, make_flow_field


def test_paper_flow_matches_magnitude_and_angle_form():
    rng = np.random.default_rng(0)
    p = rng.uniform(-10, 30, (100, 2))
    w = PaperFlow()(p)
    f = np.sqrt(np.sin(p[:, 0] + p[:, 1]) ** 2 + np.sin(p[:, 0] - p[:, 1]) ** 2)
    beta = np.arctan2(np.sin(p[:, 0] - p[:, 1]), np.sin(p[:, 0] + p[:, 1]))
    np.testing.assert_allclose(w[:, 0], f * np.cos(beta), atol=1e-12)
    np.testing.assert_allclose(w[:, 1], f * np.sin(beta), atol=1e-12)
    sym = ca.Function("w", [ps := ca.SX.sym("p", 2)], [PaperFlow().expr(ps, CASADI)])
    np.testing.assert_allclose(np.array(sym(p[0])).ravel(), w[0], atol=1e-14)


def test_uniform_and_none_fields():
    uniform = make_flow_field(FlowConfig(field="uniform", value=(0.3, -0.2)))
    np.testing.assert_allclose(uniform(np.zeros((4, 2))), [[0.3, -0.2]] * 4)
    np.testing.assert_allclose(make_flow_field(FlowConfig(field="none"))([3.0, 4.0]), [0.0, 0.0])
    with pytest.raises(ConfigError, match="flow.field"):
        FlowConfig(field="tidal")


def test_quantized_set_holds_the_corners():
    W = DisturbanceSet.symmetric(math.sqrt(2), 20)
    grid, verts = W.grid(), W.vertices()
    assert grid.shape == (400, 2) and verts.shape == (4, 2)
    np.testing.assert_allclose(W.axis_levels[0][[0, -1]], [-math.sqrt(2), math.sqrt(2)])
    for v in verts:
        assert np.min(np.linalg.norm(grid - v, axis=1)) == 0.0
    assert W.contains([0.0, 1.4]) and not W.contains([0.0, 1.5])
    with pytest.raises(ConfigError, match="levels"):
        DisturbanceSet.symmetric(1.0, 1)
    with pytest.raises(ConfigError, match="exceeds"):
        DisturbanceSet(lower=(1.0, 0.0), upper=(0.0, 1.0))


@pytest.fixture
def barriers():
    return BarrierSet([CircleObstacle((5.0, 2.0), 0.4)], [Border(0.0, 1.0, 0.0), Border(0.3, -1.0, 5.0)],
                      hull_radius=0.644, gamma_obstacle=0.15, gamma_border=0.9)


def test_barrier_values_on_their_boundaries(barriers):
    # on the inflated circle: h_o = 0
    assert barriers.values(np.array([5.0 + 1.044, 2.0]))[0] == pytest.approx(0.0, abs=1e-12)
    # at distance r_a from the border y = 0: h_b = 0
    assert barriers.values(np.array([3.0, 0.644]))[1] == pytest.approx(0.0, abs=1e-12)
    assert barriers.names == ["obstacle[0]", "border[0]", "border[1]"]
    np.testing.assert_array_equal(barriers.is_obstacle, [True, False, False])


def test_barrier_gradients_and_casadi_agree_with_numpy(barriers):
    rng = np.random.default_rng(3)
    for p in rng.uniform(0, 8, (20, 2)):
        grad = barriers.gradients(p)
        eps = 1e-6
        fd = np.array([(barriers.values(p + e) - barriers.values(p - e)) / (2 * eps)
                       for e in (np.array([eps, 0.0]), np.array([0.0, eps]))]).T
        np.testing.assert_allclose(grad, fd, atol=1e-6)
        np.testing.assert_allclose(np.array(barriers.casadi(p)).ravel(), barriers.values(p), atol=1e-12)


def test_obstacle_barrier_is_convex_so_linearization_is_a_lower_bound(barriers):
    rng = np.random.default_rng(4)
    b = barriers.barriers[0]
    for _ in range(50):
        p0, p1 = rng.uniform(0, 10, 2), rng.uniform(0, 10, 2)
        assert b.value(p1) >= b.value(p0) + b.gradient(p0) @ (p1 - p0) - 1e-12


def test_barrier_validation():
    from asv_safety.control import ControllerConfig

    with pytest.raises(ConfigError, match=r"controller.gamma_obstacle must lie in \(0, 1\]"):
        ControllerConfig(gamma_obstacle=0.0)
    with pytest.raises(ConfigError, match=r"\(a, b\) != \(0, 0\)"):
        Border(0.0, 0.0, 1.0)
    with pytest.raises(ConfigError, match="radius must be positive"):
        CircleObstacle((0.0, 0.0), -0.1)
