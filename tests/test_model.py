"""The vessel model: one expression, two evaluators, and physics checks."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from asv_safety import ConfigError, CyberShipII, DimensionError, VesselParams
from asv_safety._ops import NUMPY
from asv_safety.model import coriolis_force, damping_force

MODEL = CyberShipII()
FUN = MODEL.continuous

finite = st.floats(-3.0, 3.0, allow_nan=False)
vec = lambda n, lo=-3.0, hi=3.0: st.lists(st.floats(lo, hi, allow_nan=False), min_size=n, max_size=n)  # noqa: E731


@settings(max_examples=200, deadline=None)
@given(x=vec(6), F=vec(3, -8, 8), w=vec(2, -2, 2))
def test_numpy_and_casadi_dynamics_agree(x, F, w):
    num = MODEL.derivatives(x, F, w)
    sym = np.array(FUN(x, F, w)).ravel()
    np.testing.assert_allclose(num, sym, rtol=0, atol=1e-10)


def test_batched_numpy_equals_loop():
    rng = np.random.default_rng(0)
    X, F, W = rng.normal(size=(50, 6)), rng.uniform(-8, 8, (50, 3)), rng.normal(size=(50, 2))
    batch = MODEL.derivatives(X, F, W)
    loop = np.array([MODEL.derivatives(a, b, c) for a, b, c in zip(X, F, W, strict=True)])
    np.testing.assert_allclose(batch, loop, atol=1e-14)


def _fd_jacobian(f, z, eps=1e-6):
    cols = []
    for i in range(len(z)):
        e = np.zeros(len(z))
        e[i] = eps
        cols.append((f(z + e) - f(z - e)) / (2 * eps))
    return np.array(cols).T


def test_continuous_jacobians_match_finite_differences():
    rng = np.random.default_rng(1)
    x, F, w = sym = ca.SX.sym("x", 6), ca.SX.sym("F", 3), ca.SX.sym("w", 2)
    jac = ca.Function("j", list(sym), [ca.jacobian(FUN(x, F, w), x), ca.jacobian(FUN(x, F, w), F),
                                       ca.jacobian(FUN(x, F, w), w)])
    for _ in range(10):
        # away from u = v = r = 0, where |.| is not differentiable
        xv = np.concatenate([rng.normal(size=3), rng.uniform(0.1, 1.0, 3) * rng.choice([-1, 1], 3)])
        Fv, wv = rng.uniform(-8, 8, 3), rng.normal(size=2)
        A, B, E = (np.array(m) for m in jac(xv, Fv, wv))
        np.testing.assert_allclose(A, _fd_jacobian(lambda z: MODEL.derivatives(z, Fv, wv), xv), atol=1e-6)
        np.testing.assert_allclose(B, _fd_jacobian(lambda z: MODEL.derivatives(xv, z, wv), Fv), atol=1e-6)
        np.testing.assert_allclose(E, _fd_jacobian(lambda z: MODEL.derivatives(xv, Fv, z), wv), atol=1e-6)


def test_discrete_jacobians_match_finite_differences():
    fj = MODEL.discrete_jacobians(0.2)
    rng = np.random.default_rng(2)
    xv = np.array([1.0, 2.0, 0.3, 0.5, -0.2, 0.3])
    Fv, wv = rng.uniform(-8, 8, 3), rng.normal(size=2)
    xn, A, B, E = (np.array(m) for m in fj(xv, Fv, wv))
    np.testing.assert_allclose(xn.ravel(), MODEL.step(xv, Fv, wv, 0.2), atol=1e-12)
    np.testing.assert_allclose(A, _fd_jacobian(lambda z: MODEL.step(z, Fv, wv, 0.2), xv), atol=1e-6)
    np.testing.assert_allclose(B, _fd_jacobian(lambda z: MODEL.step(xv, z, wv, 0.2), Fv), atol=1e-6)
    np.testing.assert_allclose(E, _fd_jacobian(lambda z: MODEL.step(xv, Fv, z, 0.2), wv), atol=1e-6)


@settings(max_examples=100, deadline=None)
@given(nu=vec(3))
def test_coriolis_does_no_work(nu):
    nu = np.array(nu)
    cn = np.array(coriolis_force(nu, MODEL.params, NUMPY))
    assert abs(nu @ cn) <= 1e-10 * (1 + np.linalg.norm(nu) ** 3)


def test_damping_dissipates_in_pure_surge_and_is_not_pd_at_low_speed():
    for u in (0.05, 0.5, 1.5):
        nu = np.array([u, 0.0, 0.0])
        assert nu @ np.array(damping_force(nu, MODEL.params, NUMPY)) > 0.0
    # with the published parameters the symmetric part of D is not PD at low sway/yaw speed (Yr dominates).
    nu = np.array([0.0, 0.01, -0.002])
    assert nu @ np.array(damping_force(nu, MODEL.params, NUMPY)) < 0.0


@pytest.mark.parametrize("surge_force, speed", [(8.0, 1.00), (2.0, 0.58)])
def test_pure_surge_thrust_settles_at_literature_speed(surge_force, speed):
    F = MODEL.B_T_inv @ np.array([surge_force, 0.0, 0.0])  # pure surge force, no yaw moment
    x = np.zeros(6)
    for _ in range(600):
        x = MODEL.step(x, F, [0.0, 0.0], 0.2, 2)
    assert x[3] == pytest.approx(speed, abs=0.01)
    np.testing.assert_allclose(x[4:], 0.0, atol=1e-12)


def test_thrust_equivalent_maps_back_to_tau_d():
    psi, w = 0.7, np.array([0.4, -1.1])
    wF = MODEL.thrust_equivalent(psi, w)
    c, s = np.cos(psi), np.sin(psi)
    np.testing.assert_allclose(MODEL.B_T @ wF, [c * w[0] + s * w[1], -s * w[0] + c * w[1], 0.0], atol=1e-14)
    sym = np.array(ca.Function("t", [], [MODEL.thrust_equivalent_sym(psi, ca.DM(w))])()["o0"]).ravel()
    np.testing.assert_allclose(sym, wF, atol=1e-14)


def test_thrust_matrix_options():
    paper = VesselParams().B_T
    np.testing.assert_allclose(paper, [[0, 0, 1], [1, 0, 0], [0.5, -0.1, 0.1]])
    twin = VesselParams(thrust_matrix="twin-stern").B_T
    np.testing.assert_allclose(twin[0], [0, 1, 1])
    custom = VesselParams(thrust_matrix=[[1, 0, 0], [0, 1, 0], [0, 0, 1]])
    np.testing.assert_allclose(custom.B_T, np.eye(3))
    with pytest.raises(ConfigError, match="invertible"):
        VesselParams(thrust_matrix=[[1, 0, 0], [1, 0, 0], [0, 0, 1]])
    with pytest.raises(ConfigError, match="thrust_matrix"):
        VesselParams(thrust_matrix="bow")


def test_bad_parameters_and_shapes():
    with pytest.raises(ConfigError, match="vessel.m"):
        VesselParams(m=-1.0)
    with pytest.raises(ConfigError, match="finite"):
        VesselParams(Xu=float("nan"))
    with pytest.raises(DimensionError, match=r"x must have shape \(6,\)"):
        MODEL.derivatives(np.zeros(5), np.zeros(3), np.zeros(2))


def test_plant_instance_is_separate_and_mismatch_is_explicit():
    heavy = CyberShipII(MODEL.params.replace(m=30.0))
    x, F, w = np.array([0, 0, 0, 0.5, 0, 0.0]), np.array([1.0, 2.0, 3.0]), np.zeros(2)
    assert MODEL.params.m == 23.8
    assert not np.allclose(heavy.derivatives(x, F, w), MODEL.derivatives(x, F, w))
