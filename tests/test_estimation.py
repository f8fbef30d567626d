"""Sensors and the EKF: consistency, flow identification, dropout, margins, closed loop."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.stats import chi2

from asv_safety import CyberShipII, load_scenario, make_controller, simulate
from asv_safety.estimation import EkfEstimator, Sensors
from asv_safety.margins import distance_margins, position_margins

from .conftest import CONFIGS, no_budget
from .test_ancillary import _free


def _uniform(paper, value=(0.6, -0.4), **est):
    return paper.replace(flow=dataclasses.replace(paper.flow, field="uniform", value=value),
                         estimator=dataclasses.replace(paper.estimator, enabled=True, **est))


def _nees(r, k):
    e = r.x_hat[k] - r.x[k]
    e[2] = (e[2] + np.pi) % (2 * np.pi) - np.pi
    return e @ np.linalg.solve(r.P[k][:6, :6], e)


@pytest.mark.slow
def test_state_nees_is_consistent_over_20_seeds(paper):
    # the plant's unmodelled force matches the EKF's process noise
    sc = _uniform(paper)
    sc = sc.replace(flow=dataclasses.replace(sc.flow, gust_sigma=sc.estimator.sigma_force))
    M, K = 20, 100
    nees = np.array([[_nees(r, k) for k in range(K)]
                     for r in (simulate(sc, mode="mpc", t_max=K * 0.2, seed=s) for s in range(M))])
    lo, hi = chi2.ppf([0.025, 0.975], M * 6) / M
    assert lo < nees.mean(axis=0).mean() < hi


def test_uniform_flow_is_identified_within_10_s(paper):
    sc = _uniform(paper, flow_model="random-walk", sigma_flow_rate=0.05)
    for seed in range(3):
        r = simulate(sc, mode="mpc", t_max=15.0, seed=seed)
        err = np.linalg.norm(r.w_hat - r.w, axis=1)
        assert err[0] > 0.5  # the prior knows nothing of the flow
        assert np.all(err[int(10.0 / 0.2):] < 0.2)


def test_gnss_dropout_grows_the_covariance_and_recovers(paper):
    sc = paper.replace(estimator=dataclasses.replace(paper.estimator, enabled=True, gnss_dropout=(6.0, 9.0)))
    r = simulate(sc, mode="mpc", t_max=14.0, seed=1)
    sig = np.sqrt(r.P[:, 0, 0] + r.P[:, 1, 1])
    k = lambda t: int(round(t / 0.2))  # noqa: E731
    during = sig[k(6.0):k(9.0)]
    assert np.all(np.diff(during) > 0.0)  # grows at every step without GNSS (the DVL keeps it slow)
    assert during[-1] > sig[k(4.0):k(6.0)].max()  # beyond the steady sawtooth with 1 Hz GNSS
    assert sig[k(9.0)] < during[-1]  # the first fix after the dropout shrinks it again
    err = np.linalg.norm(r.x_hat[:, :2] - r.x[:, :2], axis=1)
    assert np.all(err <= 3.0 * sig + 1e-3)
    assert err[k(13.0)] < 0.1


def test_sensors_rates_noise_and_seed(paper):
    est = dataclasses.replace(paper.estimator, rate_position=1.0, rate_velocity=5.0)
    x = np.array([1.0, 2.0, 0.3, 0.5, 0.1, 0.05])
    sensors = Sensors(est, np.random.default_rng(0))
    zs = [sensors.measure(0.2 * k, x, np.zeros(2)) for k in range(500)]
    assert sum("position" in z for z in zs) == 100  # 1 Hz at 5 Hz control
    assert all("velocity" in z for z in zs)
    pos = np.array([z["position"] for z in zs if "position" in z])
    assert np.std(pos[:, 0] - x[0]) == pytest.approx(est.sigma_position, rel=0.2)
    vel = np.array([z["velocity"] for z in zs])
    assert np.std(vel[:, 1] - x[4]) == pytest.approx(est.sigma_velocity, rel=0.15)
    again = Sensors(est, np.random.default_rng(0)).measure(0.0, x, np.zeros(2))
    np.testing.assert_array_equal(again["position"], zs[0]["position"])


def test_ekf_jacobian_matches_finite_differences(paper):
    est = EkfEstimator(CyberShipII(paper.vessel), paper.estimator, 0.2, 4)
    xa = np.array([1.0, 2.0, 0.3, 0.5, 0.1, 0.05, 0.4, -0.2])
    F = np.array([1.0, 2.0, 3.0])
    f = lambda v: est.ekf._step(v, F)[0].full().ravel()  # noqa: E731
    J = est.ekf._step(xa, F)[1].full()
    eps = 1e-6
    fd = np.array([(f(xa + eps * e) - f(xa - eps * e)) / (2 * eps) for e in np.eye(8)]).T
    np.testing.assert_allclose(J, fd, atol=1e-6)


def test_heading_residual_is_wrapped(paper):
    est = EkfEstimator(CyberShipII(paper.vessel), paper.estimator, 0.2, 4)
    est.reset(0.0, np.array([0.0, 2.0, np.pi - 0.01, 0, 0, 0]))
    x_hat, _ = est.step(0.0, None, {"heading": -np.pi + 0.01})  # 0.02 rad away across the cut
    assert abs(x_hat[2] - (np.pi - 0.01)) < 0.03


def test_margins_are_kappa_sigmas_along_the_gradient(paper):
    bs = paper.barrier_set()
    p = np.array([3.5, 2.5])
    cov = np.array([[0.01, 0.002], [0.002, 0.02]])
    mu = position_margins(bs, p, cov, 2.0)
    for i, b in enumerate(bs):
        g = b.gradient(p)
        assert mu[i] == pytest.approx(2.0 * np.sqrt(g @ cov @ g))
    np.testing.assert_array_equal(position_margins(bs, p, None, 2.0), 0.0)


def test_distance_margins_are_a_clearance_in_metres(paper):
    bs = paper.barrier_set()
    p = np.array([3.5, 2.5])
    mu = distance_margins(bs, p, 0.03)
    for i, b in enumerate(bs):
        assert mu[i] == pytest.approx(0.03 * np.linalg.norm(b.gradient(p)))
        # to first order, h(p) = mu means 3 cm clear: a step of 3 cm down the gradient lowers h by mu
        g = b.gradient(p) / np.linalg.norm(b.gradient(p))
        drop = bs.values(p)[i] - bs.values(p - 0.03 * g)[i]
        assert drop == pytest.approx(mu[i], rel=0.05)
    np.testing.assert_array_equal(mu[~bs.is_obstacle], 0.03)  # borders: exactly the distance
    np.testing.assert_array_equal(distance_margins(bs, p, 0.0), 0.0)


@pytest.mark.parametrize("ancillary", [False, True], ids=["open-loop", "feedback"])
def test_filter_tightens_with_position_uncertainty(paper, ancillary):
    """The rows tighten by kappa sigma |d d_k / d p_0|: the initial position's error carried to step k open
    loop, or in the free steps' feedback around the plan's fixed nominal (``filter.ancillary``)."""
    ctrl = make_controller(paper.replace(filter=dataclasses.replace(paper.filter, ancillary=ancillary)), "filter")
    assert ctrl.kappa == paper.estimator.kappa > 0
    flt, kappa, sigma = ctrl.filter, ctrl.kappa, 0.05
    x = np.array([3.85, 2.0, 0.0, 0.1, 0.0, 0.0])  # 0.1 m of clearance from obstacle 0, moving towards it
    w = np.zeros(2)
    V, tail = flt.stop_here(x, w)
    lin = flt.linearize(x, V, tail.p_star, w, tail)
    Xbar = flt.open_loop.states(x, V, w)

    def position_at(k, x0):
        if not ancillary:  # the whole prediction moves with its initial state
            return flt.linearize(x0, V, tail.p_star, w, tail).X[k, :2]
        # the free steps answer the deviation in feedback around the fixed nominal, then the stopping policy
        xk = _free(flt, x0, V, Xbar, np.tile(w, (flt.N, 1)))[min(k, flt.N)]
        for j in range(k - flt.N):
            xk = flt.model.step(xk, flt.law.track(xk, tail.ref[j], w_ff=w), w, flt.dt)
        return xk[:2]
    margin = np.full(len(flt.barriers), flt.settings.min_margin)
    cov = np.diag([sigma**2, sigma**2, 0.0, 0.0, 0.0, 0.0])
    loose, tight = flt.rows(lin, w, margin, None), flt.rows(lin, w, margin, cov)

    def keyed(r):
        return {(int(k), int(b), int(s)): i for i, (k, b, s) in enumerate(zip(r.kind, r.barrier, r.step, strict=True))}

    kl, kt = keyed(loose), keyed(tight)
    assert set(kl) <= set(kt)  # the tightened set keeps every row (and may add some)
    obstacle0 = flt.barriers.names.index("obstacle[0]")
    checked = 0
    for key, i in kl.items():
        j = kt[key]
        np.testing.assert_allclose(tight.A[j], loose.A[i])
        assert tight.b[j] >= loose.b[i] - 1e-12
        if key[:2] == (0, obstacle0) and checked < 3:
            # against finite differences of the prediction in the initial position: kappa sigma |d d_k / d p_0|
            k, grad = key[2], np.zeros(2)
            for axis in range(2):
                dx = np.zeros(6)
                dx[axis] = 1e-5
                ends = [position_at(k, x + sgn * dx) for sgn in (1.0, -1.0)]
                d = [flt.barriers.distances(e[None, :])[0][0, obstacle0] for e in ends]
                grad[axis] = (d[0] - d[1]) / 2e-5
            assert tight.b[j] - loose.b[i] == pytest.approx(kappa * sigma * np.linalg.norm(grad), rel=1e-3)
            checked += 1
    assert checked == 3
    F, _ = ctrl.step(x, w, state_cov=cov)
    assert np.all(np.isfinite(F))
    with pytest.raises(ValueError, match="position_cov"):
        ctrl.step(x, np.zeros(2), position_cov=np.eye(3))


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(3))  # more seeds and layouts: the campaigns of docs/reliability.md
def test_filter_with_estimator_is_safe_and_reaches_goal(seed):
    sc = no_budget(load_scenario(CONFIGS / "paper.toml"))
    assert sc.estimator.enabled
    r = simulate(sc, mode="filter", seed=seed)
    assert r.h.min() >= 0.0, r.summary()
    assert r.reached_goal, r.summary()
