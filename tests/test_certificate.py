"""The certificate's two promises, checked on the nonlinear model: the hold keeps its disk, and a certified
plan leaves a certified plan for the next step whatever admissible flow acts meanwhile."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from asv_safety import ConfigError, FallbackWarning, make_controller
from asv_safety.control.terminal import TerminalSet


@pytest.fixture(scope="module")
def ctrl(paper):
    return make_controller(paper, "filter")


def test_holdable_headings_hold_every_corner_at_rest(ctrl):
    T = ctrl.filter.terminal
    law = T.law
    assert 0 < T.holdable.sum() < len(T.headings)  # the printed thrust matrix does not hold a corner at 45 deg
    for psi, ok in zip(T.headings, T.holdable, strict=True):
        c, s = np.cos(psi), np.sin(psi)
        F = np.array([law.Binv @ np.array([-(c * w[0] + s * w[1]), s * w[0] - c * w[1], 0.0])
                      for w in T.box.vertices()])
        inside = np.all(F >= law.u_min + T.headroom) and np.all(F <= law.u_max - T.headroom)
        assert inside == ok, np.degrees(psi)
    psi = T.nearest_heading(0.0)
    assert T.holdable[int(round(np.degrees(psi))) % 360]


def test_hold_heading_for_the_estimate_spares_the_feedback_and_is_the_nearest_that_does(ctrl):
    T = ctrl.filter.terminal
    rng = np.random.default_rng(7)
    for _ in range(40):
        w_hat = rng.uniform(T.box.lower, T.box.upper)
        psi0 = float(rng.uniform(-np.pi, np.pi))
        F = -np.array([T.law.model.thrust_equivalent(p, w_hat) for p in T.headings])  # holding w_hat at rest
        spare = np.min(np.minimum(T.law.u_max - F, F - T.law.u_min), axis=1)
        np.testing.assert_allclose(T.spare(T.headings, w_hat), spare, atol=1e-12)
        psi = T.nearest_heading(psi0, w_hat)
        j = int(round(np.degrees(psi))) % 360
        need = min(T.feedback_force, spare[T.holdable].max())
        assert T.holdable[j] and spare[j] >= need - 1e-9
        nearer = np.abs(np.angle(np.exp(1j * (T.headings - psi0)))) < abs(psi - psi0) - 1e-9
        assert not np.any(nearer & T.holdable & (spare >= need - 1e-9))  # no nearer heading qualifies
        assert abs(psi - psi0) <= np.pi + 1e-9  # on the branch of psi0


def test_hold_at_the_heading_for_the_estimate_does_not_saturate_where_the_robust_one_does(ctrl):
    """A flow at the box's bound across the route: at the holdable heading nearest the route's the thrusters
    hold it with about 1 N to spare, and a vessel arriving at 0.1 m/s across saturates them and strays a third
    of a metre; at the heading chosen for the estimate it stays within a few centimetres."""
    T, law = ctrl.filter.terminal, ctrl.filter.law
    w = np.array([-0.955, 1.408])
    w_hat = w + np.array([0.0, -0.05])  # an estimate a little off, as an EKF's is
    strays = {}
    for label, psi in (("route", T.nearest_heading(0.0)), ("estimate", T.nearest_heading(0.0, w_hat))):
        x = np.array([0.0, 0.0, psi, 0.1 * np.sin(psi), 0.1 * np.cos(psi), 0.0])  # 0.1 m/s along +y
        ref = np.array([0.0, 0.0, 0.0, 0.0, psi, 0.0, 0.0])
        stray, saturated = 0.0, 0
        for _ in range(150):
            F = law.track(x, ref, w_ff=w_hat)
            saturated += int(np.any(np.abs(F) > 8.0 - 1e-6))
            x = law.model.step(x, F, w, 0.2, 4)
            stray = max(stray, float(np.hypot(x[0], x[1])))
        strays[label] = (stray, saturated)
    assert strays["estimate"][1] == 0 and strays["estimate"][0] < 0.1
    assert strays["route"][1] > 20 and strays["route"][0] > 3 * strays["estimate"][0]


def test_a_box_no_heading_holds_is_refused(paper, ctrl):
    from asv_safety import DisturbanceSet

    with pytest.raises(ConfigError, match="flow.bound"):
        TerminalSet(ctrl.filter.law, DisturbanceSet.symmetric(2.5, 5), ctrl.filter.dt)


def test_hold_stays_within_its_radius_for_every_vertex_on_the_nonlinear_model(ctrl):
    """Fresh draws (not the calibration's): heading, feedforward, start deviation; every corner held constant
    and random sequences of the box; 60 s of the saturating policy on the nonlinear model."""
    f = ctrl.filter
    T, box = f.terminal, f.disturbance
    rng = np.random.default_rng(12345)
    G = T.directions  # a full fan
    for _ in range(12):
        psi = float(rng.choice(T.headings[T.holdable]))
        w_ff = box.lower + (np.array(box.upper) - box.lower) * rng.random(2)
        e = rng.uniform(-1.0, 1.0, 6) * np.array([0.03, 0.03, 0.02, 0.03, 0.03, 0.01])
        R = T.radius(psi, e=e, w_hat=w_ff, directions=G)
        ref = np.array([0.0, 0.0, 0.0, 0.0, psi, 0.0, 0.0])
        flows = [np.tile(v, (300, 1)) for v in box.vertices()]
        flows.append(box.lower + (np.array(box.upper) - box.lower) * rng.random((300, 2)))
        for W in flows:
            x = np.array([0.0, 0.0, psi, 0.0, 0.0, 0.0]) + e
            reach = np.zeros(len(G))
            for w in W:
                x = f.model.step(x, f.law.track(x, ref, w_ff=w_ff), w, f.dt)
                reach = np.maximum(reach, -(G @ x[:2]))  # how far against each direction
            assert np.all(reach <= R + 1e-6), (np.degrees(psi), w_ff, W[0], (reach / R).max())


def _safe_state(rng, paper, bs):
    """A random state of the paper channel, clear of everything by 0.3-2 m, moving moderately along it."""
    while True:
        p = np.array([rng.uniform(0.5, 23.0), rng.uniform(0.5, 4.5)])
        d, _ = bs.distances(p[None, :])
        if 0.3 <= d.min() <= 2.0:
            return np.array([p[0], p[1], rng.uniform(-0.5, 0.5), rng.uniform(0.0, 0.35),
                             rng.uniform(-0.03, 0.03), rng.uniform(-0.05, 0.05)])


@pytest.mark.parametrize("seed, hull, ancillary", [(0, "circle", False), (1, "circle", False),
                                                    (0, "circles", False), (3, "circles", True)])
def test_recursive_feasibility_with_an_exact_state(paper, seed, hull, ancillary):
    """From random safe states: certify, apply the first input under a random flow of the box on the
    nonlinear model, certify again from the exact next state (with the same flow estimate: the state is
    known, the flow is not). Every certified step must leave a certified plan (the hard rung: the
    nominal, a QP answer, the shifted plan or, its second backup, a stop from there) for the next,
    with the free steps open loop or in feedback (``filter.ancillary``)."""
    paper = paper.replace(vessel=paper.vessel.replace(hull=hull),
                          filter=dataclasses.replace(paper.filter, ancillary=ancillary))
    ctrl = make_controller(paper, "filter")
    bs, box = paper.barrier_set(), paper.disturbance_set()
    rng = np.random.default_rng(seed)
    certified = followed = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FallbackWarning)
        for _ in range(60):
            x = _safe_state(rng, paper, bs)
            w = box.lower + (np.array(box.upper) - box.lower) * rng.random(2)
            ctrl.reset()
            F, info = ctrl.step(x, w)
            if info.fallback is not None or info.extras["rung"] != "hard":
                continue  # a state the certificate does not certify: nothing is promised from it
            certified += 1
            w_true = box.lower + (np.array(box.upper) - box.lower) * rng.random(2)
            x1 = ctrl.model.step(x, F, w_true, ctrl.dt)
            F1, info1 = ctrl.step(x1, w)
            assert info1.fallback is None and info1.extras["rung"] == "hard", (x, w, w_true, info1.extras)
            followed += 1
    assert certified >= 40 and followed == certified



def test_stopping_here_is_certified_when_the_shifted_plan_no_longer_is(ctrl, monkeypatch):
    """When neither the nominal's rounds nor the shifted plan certify anything, stopping here (the other
    backup) is tried before the relaxed rung, and certifies a plan that keeps every barrier on the
    nonlinear model. Here the nominal pushes the vessel into the lower bank at full sway thrust, and the
    shifted plan is made to certify nothing."""
    f = ctrl.filter
    x, w = np.array([6.0, 0.9, 0.0, 0.3, 0.0, 0.0]), np.zeros(2)
    bad = np.tile([0.0, -8.0, 0.0], (f.N, 1))
    _, tail = f.stop_here(x, w)
    tried, real = [], f._from_candidate

    def from_candidate(ctx, candidate, tries, checked):
        tried.append(candidate)
        return None if candidate is not None else real(ctx, candidate, tries, checked)

    monkeypatch.setattr(f, "_from_candidate", from_candidate)
    fr = f.certify(x, bad, w, candidate=(bad, tail))
    assert len(tried) == 2 and tried[1] is None
    assert fr.rung == "hard", (fr.rung, fr.detail)
    assert f.clearance(x, fr.u, fr.tail, None, w) >= 0.0


def _rushing(f, paper):
    """A state rushing toward the lower bank, its flow, and braking held over the horizon as the nominal."""
    from asv_safety.control.fallback import braking_action

    x = np.array([14.0, 1.0, -0.4, 0.5, -0.1, 0.0])
    w = paper.flow_field()(x[:2])
    return x, w, np.tile(braking_action(f.model, x, w, f.u_min, f.u_max), (f.N, 1))


def test_a_stop_into_the_bank_on_the_nonlinear_model_is_not_certified(ctrl, paper):
    """From a state rushing toward the lower bank, stopping there keeps the linearized rows but its
    nonlinear rollouts under a corner of the box go into the bank: with the braking input as the
    nominal and no shifted plan, the step is not certified (the stop is never applied as it is
    without the nonlinear check)."""
    f = ctrl.filter
    x, w, U = _rushing(f, paper)
    V, tail = f.stop_here(x, w)
    assert f.clearance(x, V, tail.with_feedforward(w), None, w) < 0.0
    fr = f.certify(x, U, w)
    assert fr.rung != "hard", fr.detail


def test_a_candidate_never_checked_on_the_nonlinear_model_is_not_applied_as_it_is(ctrl, paper):
    """The same stop into the bank, given as the candidate: trusted as a shifted certified plan
    (``checked``, it held when certified) it is applied as it is; as a plan the fallback chose without
    a certificate (``checked=False``) it is not."""
    f = ctrl.filter
    x, w, U = _rushing(f, paper)
    plan = f.stop_here(x, w)
    trusted = f.certify(x, U, w, candidate=plan, checked=True)
    assert trusted.rung == "hard" and trusted.detail == "the candidate (the shifted certified plan)"
    assert f.certify(x, U, w, candidate=plan, checked=False).rung != "hard"


def test_the_hold_after_a_plan_is_measured_exactly_or_bounded_from_below(ctrl):
    """``settled_clearance``: asked for more than its bound, the least clearance of the hold's poses, circle by
    circle; otherwise a lower bound of it (a clearance is a signed distance, 1-Lipschitz in each centre)."""
    from asv_safety.control.nonlinear_check import settled_clearance

    bs = ctrl.filter.barriers
    rng = np.random.default_rng(7)
    for _ in range(20):
        start = np.array([rng.uniform(2.0, 22.0), rng.uniform(1.0, 4.0), rng.uniform(-0.5, 0.5)])
        X = start + np.cumsum(rng.normal(0.0, [0.02, 0.02, 0.01], (5, 40, 3)), axis=1)
        X[:, 0] = start
        q = bs.hull.centres(X[:, 1:, :2], X[:, 1:, 2])
        exact = float(bs.distances(q.reshape(-1, 2), True)[0].min())
        assert settled_clearance(bs, X, np.inf) == pytest.approx(exact, abs=1e-12)
        assert settled_clearance(bs, X, -np.inf) <= exact + 1e-12


def _narrows_77(paper, settle_time=None):
    """``narrows`` episode 77 of campaign seed 101, with perfect information (and another settling hold)."""
    from asv_safety.campaign import generate_episode

    sc = generate_episode(paper, 77, seed=101, family="narrows")
    sc = sc.replace(estimator=dataclasses.replace(sc.estimator, enabled=False))
    return sc if settle_time is None else sc.replace(filter=dataclasses.replace(sc.filter, settle_time=settle_time))


def test_a_plan_whose_hold_strays_after_its_end_is_not_certified(paper):
    """At 32.2 s the plan checked over its own 50 steps only keeps 4 mm under a corner of the box; held on,
    its stopping policy (its sway thruster at the bound) strays from the hold point into obstacle 1, by
    0.22 m within 5 s. A settling hold of 5 s in the check sees it, and the same run then keeps the hard
    rung (with the default, none, it falls below the backup for 6 steps from 33.2 s)."""
    from asv_safety import simulate

    short = _narrows_77(paper, settle_time=0.0)
    ctl = make_controller(short, "filter")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FallbackWarning)
        simulate(short, controller=ctl, t_max=32.4)
    (x, w), (V, tail) = ctl._made, ctl._stored
    assert ctl.last_result.rung == "hard" and ctl.filter.clearance(x, V, tail, None, w) >= 0.0
    sc = _narrows_77(paper, settle_time=5.0)
    checked = make_controller(sc, "filter")
    assert checked.filter.clearance(x, V, tail, None, w) < -0.1
    res = simulate(sc, controller=checked, t_max=36.0)
    assert all(i.fallback is None and i.extras["rung"] == "hard" for i in res.infos)
    assert res.h.min() >= 0.0
