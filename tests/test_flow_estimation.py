"""Flow models of the estimator: the linear field's EKF, the multi-rate bank, flow predictions."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from asv_safety import ConfigError, CyberShipII, load_scenario, scenario_from_dict, simulate
from asv_safety.estimation import EkfEstimator, EstimatorConfig, PerfectEstimator, Sensors, make_estimator
from asv_safety.flow_estimation import (
    LinearFieldFlow,
    MultiRateEstimator,
    PathFieldFlow,
    RandomWalkFlow,
    expm2,
    flow_bank,
)
from asv_safety.model import NX

from .conftest import CONFIGS


def _uniform(paper, value=(0.6, -0.4), **est):
    return paper.replace(flow=dataclasses.replace(paper.flow, field="uniform", value=value),
                         estimator=dataclasses.replace(paper.estimator, enabled=True, **est))


def _rmse(r, t0=10.0):
    e = np.linalg.norm(r.w_hat - r.w, axis=1)[r.t >= t0]
    return float(np.sqrt(np.mean(e**2)))


def test_linear_field_jacobian_matches_finite_differences(paper):
    cfg = dataclasses.replace(paper.estimator, flow_model="linear-field")
    est = EkfEstimator(CyberShipII(paper.vessel), cfg, 0.2, 4)
    assert est.ekf.dim_x == 12 and est.covariance.shape == (8, 8)
    xa = np.array([1.0, 2.0, 0.3, 0.5, 0.1, 0.05, 0.4, -0.2, 0.3, -0.1, 0.2, 0.5])
    F = np.array([1.0, 2.0, 3.0])
    f = lambda v: est.ekf._step(v, F)[0].full().ravel()
    J = est.ekf._step(xa, F)[1].full()
    eps = 1e-6
    fd = np.array([(f(xa + eps * e) - f(xa - eps * e)) / (2 * eps) for e in np.eye(12)]).T
    np.testing.assert_allclose(J, fd, atol=1e-6)


def test_linear_field_carries_the_flow_with_the_vessel(paper):
    lf = EkfEstimator(CyberShipII(paper.vessel), dataclasses.replace(paper.estimator, flow_model="linear-field"),
                      0.2, 4)
    rw = EkfEstimator(CyberShipII(paper.vessel), paper.estimator, 0.2, 4)
    x = np.array([1.0, 2.0, 0.3, 0.5, 0.1, 0.05])
    w, G = np.array([0.4, -0.2]), np.array([[0.3, -0.1], [0.2, 0.5]])
    F = np.array([1.0, 2.0, 3.0])
    nxt = lf.ekf._step(np.concatenate([x, w, G.ravel()]), F)[0].full().ravel()
    # w moves with the vessel along the field: w + G (p_next - p)
    np.testing.assert_allclose(nxt[6:8], w + G @ (nxt[:2] - x[:2]), atol=1e-12)
    np.testing.assert_allclose(nxt[8:], G.ravel())
    # without a gradient it is the random walk's prediction
    flat = lf.ekf._step(np.concatenate([x, w, np.zeros(4)]), F)[0].full().ravel()
    np.testing.assert_allclose(flat[:8], rw.ekf._step(np.concatenate([x, w]), F)[0].full().ravel(), atol=1e-12)
    lf.ekf.x = np.concatenate([x, w, G.ravel()]).reshape(-1, 1)
    q = np.array([[1.0, 2.0], [3.0, 1.0], [0.0, 0.0]])
    np.testing.assert_allclose(lf.flow_prediction(q), w + (q - x[:2]) @ G.T)


def test_every_estimator_predicts_the_flow_anywhere(paper):
    q = np.array([[1.0, 2.0], [5.0, 3.0]])
    for model in ("random-walk", "multi-rate", "linear-field", "path-field"):
        sc = paper.replace(estimator=dataclasses.replace(paper.estimator, flow_model=model))
        est = make_estimator(sc, np.random.default_rng(0))
        assert isinstance(est, MultiRateEstimator) == (model in ("multi-rate", "path-field"))
        est.reset(0.0, sc.x0)
        _, w = est.step(0.0, None, {"position": sc.x0[:2]})
        pred = est.flow_prediction(q)
        assert pred.shape == (2, 2)
        if model in ("random-walk", "multi-rate"):
            np.testing.assert_allclose(pred, np.tile(w, (2, 1)))
        assert est.covariance.shape == (8, 8)
    perfect = PerfectEstimator()
    perfect.step(0.0, None, {"state": paper.x0, "flow": np.array([0.3, 0.1])})
    np.testing.assert_allclose(perfect.flow_prediction(q), [[0.3, 0.1], [0.3, 0.1]])


@pytest.mark.parametrize("model, carriers, share", [
    ("multi-rate", slice(0, 1), 0.5),  # the slowest member carries the steady flow
    ("path-field", slice(0, 3), 0.9),  # the random walks do, not the field members
])
def test_the_banks_identify_a_uniform_flow_to_a_tenth_of_a_newton(paper, model, carriers, share):
    # the default random walk (0.5 N/sqrt(s)) stays at 0.3 N here; the banks need no tuning
    sc = _uniform(paper, flow_model=model)
    for seed in range(2):
        est = make_estimator(sc, np.random.default_rng(seed).spawn(3)[2])
        r = simulate(sc, mode="mpc", t_max=25.0, seed=seed, estimator=est)
        assert _rmse(r) < 0.1, _rmse(r)
        assert est.probabilities[carriers].sum() > share
        np.testing.assert_allclose(est.probabilities.sum(), 1.0)
        assert np.all(np.linalg.eigvalsh(r.P[-1]) > 0.0)
        err = r.x_hat[:, :2] - r.x[:, :2]
        sig = np.sqrt(np.stack([r.P[:, 0, 0], r.P[:, 1, 1]], axis=1))
        assert np.mean(np.abs(err) <= 3 * sig) > 0.97


def test_multi_rate_follows_the_river(paper):
    bend = load_scenario(CONFIGS / "bend.toml")
    sc = bend.replace(estimator=dataclasses.replace(bend.estimator, flow_model="multi-rate"),
                      controller=dataclasses.replace(bend.controller, realtime=False))
    r = simulate(sc, mode="mpc", t_max=40.0, seed=0)
    assert _rmse(r) < 0.2, _rmse(r)


@pytest.mark.parametrize("key, value, match", [
    ("flow_model", "kalman", "estimator.flow_model must be one of"),
    ("flow_rates", [], "estimator.flow_rates must be a list of 1 to 8 numbers"),
    ("flow_rates", [0.1, -0.2], r"estimator.flow_rates\[1\] must be positive"),
    ("flow_switch", 1.0, r"estimator.flow_switch must lie in \[0, 1\)"),
    ("sigma_flow_gradient", 0.0, "estimator.sigma_flow_gradient must be positive"),
    ("flow_wavenumbers", [], "estimator.flow_wavenumbers must be a list of 1 to 8 numbers"),
    ("flow_wavenumbers", [1.0, 0.0], r"estimator.flow_wavenumbers\[1\] must be positive"),
    ("flow_field_sigma", -0.1, "estimator.flow_field_sigma must be positive"),
    ("flow_quality", 0.0, "estimator.flow_quality must be positive"),
])
def test_flow_model_settings_are_checked(key, value, match):
    with pytest.raises(ConfigError, match=match):
        scenario_from_dict({"start": {"pose": [0.0, 2.0, 0.0]}, "goal": {"pose": [10.0, 2.0, 0.0]},
                            "estimator": {key: value}})


def test_flow_models_noise_and_priors():
    rw = RandomWalkFlow(0.5)
    np.testing.assert_allclose(rw.noise(np.zeros(8), 0.2), 0.05 * np.eye(2))
    lf = LinearFieldFlow(0.1, 0.3, 0.2)
    xa = np.zeros(12)
    xa[3:5] = [0.3, 0.4]  # 0.5 m/s: 0.1 m per period
    np.testing.assert_allclose(np.diag(lf.noise(xa, 0.2)), [0.002, 0.002] + [0.3**2 * 0.1] * 4)
    np.testing.assert_allclose(lf.prior(1.0), np.diag([1.0, 1.0] + [0.04] * 4))
    np.testing.assert_allclose(rw.prior(0.5), 0.25 * np.eye(2))
    assert EstimatorConfig().flow_model == "multi-rate"
    assert EstimatorConfig().switch_probability == 0.01
    assert dataclasses.replace(EstimatorConfig(), flow_model="path-field").switch_probability == 0.0005
    assert EstimatorConfig(flow_model="path-field", flow_switch=0.05).switch_probability == 0.05


def test_path_field_oscillator_is_the_stated_gaussian_process():
    from scipy.linalg import solve_continuous_lyapunov

    pf = PathFieldFlow(0.03, 0.7, 1.2, 3.0)
    k, q, s2 = 1.2, 3.0, 0.49
    # the stated P_inf is the stationary law of f'' + (k/Q) f' + k^2 f = xi with intensity 2 s2 k^3 / Q
    L = np.array([[0.0], [1.0]])
    P = solve_continuous_lyapunov(pf.A, -(2 * s2 * k**3 / q) * (L @ L.T))
    np.testing.assert_allclose(P, pf.P_inf, atol=1e-12)
    xa = np.zeros(NX + 6)
    xa[3:5] = [0.3, 0.4]  # 0.1 m per period of 0.2 s
    Q = pf.noise(xa, 0.2)
    Phi = pf.propagator(0.1)
    field = pf.P_inf - Phi @ pf.P_inf @ Phi.T
    np.testing.assert_allclose(Q[np.ix_([0, 2], [0, 2])], field + np.diag([0.03**2 * 0.2, 0]))
    np.testing.assert_allclose(Q[4, 4], 0.03**2 * 0.2)
    # the mean's increment is added to w as well: w = m + f moves with m
    np.testing.assert_allclose([Q[0, 4], Q[4, 0], Q[1, 5]], 0.03**2 * 0.2)
    np.testing.assert_allclose([Q[0, 1], Q[0, 5], Q[2, 4]], 0.0)
    assert np.all(np.linalg.eigvalsh(Q) > -1e-15) and np.all(np.linalg.eigvalsh(pf.prior(1.0)) > 0.0)


def test_path_field_moves_the_field_over_the_distance_travelled(paper):
    cfg = EstimatorConfig(flow_model="path-field")
    est = EkfEstimator(CyberShipII(paper.vessel), cfg, 0.2, 4, flow=PathFieldFlow(0.03, 0.7, 1.0, 3.0))
    x = np.array([1.0, 2.0, 0.3, 0.6, 0.8, 0.05])  # 1 m/s: 0.2 m per period
    w, g, m = np.array([0.5, -0.3]), np.array([0.4, 0.2]), np.array([0.1, 0.1])
    xa = np.concatenate([x, w, g, m])
    nxt = est.ekf._step(xa, np.array([1.0, 2.0, 3.0]))[0].full().ravel()
    Phi = est.ekf.flow.propagator(0.2)  # the CasADi series against the closed form (itself tested against scipy)
    for i in range(2):
        f_next = Phi @ np.array([w[i] - m[i], g[i]])
        np.testing.assert_allclose([nxt[NX + i] - m[i], nxt[NX + 2 + i]], f_next, atol=1e-10)
    np.testing.assert_allclose(nxt[NX + 4:], m)
    J = est.ekf._step(xa, np.array([1.0, 2.0, 3.0]))[1].full()
    f = lambda v: est.ekf._step(v, np.array([1.0, 2.0, 3.0]))[0].full().ravel()
    fd = np.array([(f(xa + 1e-6 * e) - f(xa - 1e-6 * e)) / 2e-6 for e in np.eye(len(xa))]).T
    np.testing.assert_allclose(J, fd, atol=1e-6)
    # the prediction ahead is the field's conditional mean: the flow at the vessel at distance 0
    est.ekf.x = xa.reshape(-1, 1)
    pred = est.flow_prediction(np.array([x[:2], x[:2] + [0.0, 2.0]]))
    np.testing.assert_allclose(pred[0], w)
    np.testing.assert_allclose(pred[1], m + est.ekf.flow.propagator(2.0)[0] @ np.stack([w - m, g]))


def test_closed_form_exponential_matches_scipy():
    from scipy.linalg import expm

    rng = np.random.default_rng(0)
    for k, q in [(1.0, 3.0), (1.6, 0.5), (0.6, 0.3), (8.0, 10.0)]:  # under-, critically and over-damped
        A = PathFieldFlow(0.03, 0.7, k, q).A
        for d in [0.0, 1e-9, 0.1, 2.0, 7.0]:
            np.testing.assert_allclose(expm2(A * d), expm(A * d), rtol=1e-9, atol=1e-12)
    M = rng.normal(size=(50, 2, 2))
    np.testing.assert_allclose(expm2(M), [expm(m) for m in M], rtol=1e-9, atol=1e-12)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow in either branch, no 0 * inf when overdamped
        far = PathFieldFlow(0.03, 0.7, 1.0, 0.3).propagator(np.array([600.0, 5000.0]))
        long = PathFieldFlow(0.03, 0.7, 1.6, 3.0).propagator(np.array([500.0, 5000.0]))
    assert np.all(np.isfinite(far)) and np.all(np.abs(far) < 1e-6) and np.all(np.isfinite(long))


@pytest.mark.parametrize("k, quality, speed", [(1.0, 3.0, 0.5), (4.0, 0.8, 3.0), (8.0, 0.5, 5.0)])
def test_path_field_propagator_is_the_exponential_at_any_scale(paper, k, quality, speed):
    # scaling and squaring keeps the CasADi propagator exact for short fields and fast hulls
    cfg = EstimatorConfig(flow_model="path-field")
    est = EkfEstimator(CyberShipII(paper.vessel), cfg, 0.2, 4, flow=PathFieldFlow(0.03, 0.7, k, quality))
    xa = np.concatenate([[0.0, 0.0, 0.0, speed, 0.0, 0.0], [0.5, -0.3], [0.4, 0.2], [0.1, 0.1]])
    nxt = est.ekf._step(xa, np.zeros(3))[0].full().ravel()
    from scipy.linalg import expm

    Phi = expm(est.ekf.flow.A * 0.2 * speed)
    for i in range(2):
        np.testing.assert_allclose([nxt[NX + i] - 0.1, nxt[NX + 2 + i]], Phi @ [xa[NX + i] - 0.1, xa[NX + 2 + i]],
                                   rtol=1e-10, atol=1e-12)


def test_path_field_without_field_members_is_the_multi_rate_bank(paper):
    # every field sigma 0 would be a random walk; the bank of random-walk members must match multi-rate
    members = flow_bank(EstimatorConfig(flow_model="path-field"))
    assert [m.field_sigma for m in members] == [0.0, 0.0, 0.0, 0.7, 0.7, 0.7]
    assert [m.wavenumber for m in members[3:]] == [0.6, 1.0, 1.6]
    sc = _uniform(paper, flow_model="path-field", flow_wavenumbers=[1.0])
    ref = _uniform(paper, flow_model="multi-rate", flow_switch=0.0005)
    r = simulate(ref, mode="mpc", t_max=8.0, seed=0)
    sensors = Sensors(ref.estimator, np.random.default_rng(3))
    zs = [sensors.measure(t, x, w) for t, x, w in zip(r.t, r.x, r.w, strict=True)]
    estimates = []
    for s in (sc, ref):
        est = make_estimator(s, None)  # no prior draw: the two layouts would draw differently
        est.members = est.members[:3]  # drop the field member: random walks only
        est.transition = np.full((3, 3), 0.00025) + 0.99925 * np.eye(3)
        est.probabilities = np.full(3, 1 / 3)
        est.reset(0.0, s.x0)
        steps = enumerate(zip(r.t, zs, strict=True))
        estimates.append([est.step(t, None if k == 0 else r.F[k - 1], z)[1] for k, (t, z) in steps])
    np.testing.assert_allclose(estimates[0], estimates[1], atol=1e-6)


def test_path_field_follows_the_paper_field_better_than_the_random_walks(paper):
    # the paper's field seen from a moving hull: the random walks lag it; the field members do not
    sc = paper.replace(estimator=dataclasses.replace(paper.estimator, enabled=True))
    errs = {}
    for model in ("multi-rate", "path-field"):
        s = sc.replace(estimator=dataclasses.replace(sc.estimator, flow_model=model))
        r = simulate(s, mode="filter", t_max=30.0, seed=0)
        keep = (r.t >= 10.0) & (np.hypot(r.x[:, 3], r.x[:, 4]) > 0.1)
        errs[model] = float(np.sqrt(np.mean(np.linalg.norm(r.w_hat - r.w, axis=1)[keep] ** 2)))
    assert errs["path-field"] < 0.85 * errs["multi-rate"], errs

