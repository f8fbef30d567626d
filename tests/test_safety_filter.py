"""The robust certificate of the ``filter`` mode: rows, robustness on the nonlinear model, rungs, fallbacks."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from asv_safety import CyberShipII, FallbackWarning, SolverError, make_controller, simulate
from asv_safety.control import FilterConfig, RobustCbfFilter
from asv_safety.control.ancillary import feedback
from asv_safety.control.nonlinear_check import nonlinear_clearance
from asv_safety.control.rollout import Prediction
from asv_safety.control.rows import BARRIER, TERMINAL

from .conftest import CONFIGS, no_budget


def _filter(paper, robust="tube", backend="daqp", **settings):
    return RobustCbfFilter(CyberShipII(paper.vessel), paper.barrier_set(), paper.disturbance_set(), paper.controller,
                           FilterConfig(robust=robust, backend=backend, **settings))


@pytest.fixture(scope="module")
def ctrl(paper):
    return make_controller(paper, "filter")


@pytest.fixture(scope="module")
def flt(ctrl):
    return ctrl.filter


# heading for obstacle 0 at speed; slow and metres from everything; turned and drifting towards the upper bank
RISKY = np.array([3.2, 2.3, 0.0, 0.35, 0.0, 0.0])
CALM = np.array([8.0, 2.5, 0.0, 0.1, 0.0, 0.0])
DRIFTING = np.array([9.0, 2.6, 0.4, 0.3, 0.1, 0.05])
W_HAT = np.array([0.4, -0.3])


def _cruise(n, surge=2.0):
    return np.tile([0.0, surge, surge], (n, 1))  # thrusters 2 and 3 push ahead: a pure surge force


def _rollout(flt, x0, V, tail, flows):
    """The certified plan on the nonlinear model (RK4 of the controller's model), its stopping policy in feedback
    (and its free steps in feedback around their nominal under the estimate, with ``ancillary``)."""
    x, X = np.asarray(x0, dtype=float), [np.asarray(x0, dtype=float)]
    Xbar = flt.open_loop.states(x, V, tail.w_ff) if flt.ancillary else None
    for k, v in enumerate(V):
        u = v if Xbar is None else np.clip(v + feedback(flt.law, x, Xbar[k]), flt.u_min, flt.u_max)
        x = flt.model.step(x, u, flows[k], flt.dt)
        X.append(x)
    w_ff = tail.w_ff
    for j in range(flt.M):
        u = flt.law.track(x, tail.ref[j], w_ff=w_ff)
        x = flt.model.step(x, u, flows[flt.N + j], flt.dt)
        X.append(x)
    return np.array(X)


def test_safe_nominal_is_returned_unchanged(flt, ctrl):
    U = _cruise(flt.N, 1.0)
    res = flt.certify(CALM, U, W_HAT, stop=ctrl.stops.tail)
    assert res.rung == "hard" and res.slack_max == 0.0 and res.detail == "the nominal, untouched"
    np.testing.assert_array_equal(res.u, U)


def test_unsafe_nominal_is_modified_within_bounds(flt, ctrl):
    U = _cruise(flt.N, 8.0)
    res = flt.certify(RISKY, U, W_HAT, stop=ctrl.stops.tail)
    assert res.rung == "hard" and res.modified > 0.1
    assert np.all(res.u >= -8.0 - 1e-9) and np.all(res.u <= 8.0 + 1e-9)
    assert res.binding is not None


@pytest.mark.parametrize("x0, surge", [(DRIFTING, 3.0), (CALM, 0.5)], ids=["drifting", "calm"])
def test_sensitivities_match_finite_differences(flt, ctrl, x0, surge):
    """dx_k / d(V, p*, W, x0) of the compiled prediction against central differences of the same prediction.

    The free steps are exact; the stopping steps propagate deviations through the unsaturated
    policy, so they match wherever the policy does not saturate (the calm case, throughout). The
    free steps open loop (their ancillary feedback has its own test, ``tests/test_ancillary.py``).
    """
    prediction = Prediction(flt.model, flt.dt, flt.N, flt.M, flt.law)
    V = _cruise(flt.N, surge) + np.array([0.3, 0.0, 0.0])
    x_N = x0
    for v in V:
        x_N = flt.model.step(x_N, v, W_HAT, flt.dt)
    tail = ctrl.stops.tail(x_N)  # the stopping reference from where the free steps end, as the filter draws it
    K = flt.N + flt.M
    W = np.tile(W_HAT, (K, 1))
    lin = prediction(x0, V, tail.p_star, W, tail, w_ff=W_HAT)
    z0 = np.concatenate([V.ravel(), tail.p_star, W.ravel(), x0])
    n, eps = 3 * flt.N, 1e-6

    def states(z):
        return prediction(z[-6:], z[:n].reshape(flt.N, 3), z[n:n + 2], z[n + 2:-6].reshape(K, 2), tail,
                          w_ff=W_HAT).X

    saturated = np.any(np.abs(lin.U[flt.N:]) >= 8.0 - 1e-9, axis=1)
    upto = K + 1 if not saturated.any() else flt.N + 1 + int(np.argmax(saturated))
    if x0 is CALM:
        assert upto == K + 1  # nothing saturates: the whole prediction is compared
    rng = np.random.default_rng(0)
    for j in np.concatenate([np.arange(n + 2), rng.choice(np.arange(n + 2, len(z0)), 12, replace=False)]):
        dz = np.zeros(len(z0))
        dz[j] = eps
        fd = (states(z0 + dz) - states(z0 - dz)) / (2 * eps)
        np.testing.assert_allclose(lin.S[:upto, :, j], fd[:upto], atol=2e-5, err_msg=f"column {j}")


@pytest.mark.parametrize("x0", [RISKY, DRIFTING], ids=["risky", "drifting"])
def test_certified_plan_keeps_every_barrier_for_every_vertex_on_the_nonlinear_model(flt, ctrl, paper, x0):
    """The rows are linear; the plan they certify is checked on the nonlinear model under every corner of the
    box held constant and under random flow sequences of the box (the tube's claim)."""
    res = flt.certify(x0, _cruise(flt.N, 6.0), W_HAT, stop=ctrl.stops.tail)
    assert res.rung == "hard"
    box, bs = paper.disturbance_set(), paper.barrier_set()
    K = flt.N + flt.M
    rng = np.random.default_rng(1)
    sequences = [np.tile(v, (K, 1)) for v in box.vertices()]
    sequences += [box.lower + (np.array(box.upper) - box.lower) * rng.random((K, 2)) for _ in range(6)]
    for flows in sequences:
        X = _rollout(flt, x0, res.u, res.tail, flows)
        d, _ = bs.distances(X[1:, :2])
        # the margin, less what the linearization may be off by (the margin growth is room for it)
        assert d.min() >= flt.settings.min_margin - 0.02, (flows[0], d.min())


def test_grid_and_vertices_give_the_same_rows(paper, ctrl):
    vert, grid = _filter(paper, "vertices"), _filter(paper, "grid")
    assert len(grid.points) > len(vert.points) == 4
    tail = ctrl.stops.tail(RISKY)
    U = _cruise(vert.N, 8.0)
    lv = vert.linearize(RISKY, U, tail.p_star, W_HAT, tail)
    margin = np.full(len(paper.barrier_set()), 0.03)
    rv, rg = vert.rows(lv, W_HAT, margin, None), grid.rows(lv, W_HAT, margin, None)
    np.testing.assert_allclose(rv.A, rg.A)
    np.testing.assert_allclose(rv.b, rg.b, atol=1e-12)  # a linear row's worst constant flow is a corner


def _occurrences(barrier, step):
    """``(barrier, step, n)`` per row, ``n`` counting the earlier rows of its barrier and step (one per circle)."""
    seen: dict = {}
    keys = []
    for key in zip(barrier.tolist(), step.tolist(), strict=True):
        keys.append((*key, seen.get(key, 0)))
        seen[key] = seen.get(key, 0) + 1
    return keys


def test_tube_is_at_least_as_conservative_as_constant_flows(paper, ctrl):
    tube, vert = _filter(paper, "tube"), _filter(paper, "vertices")
    rng = np.random.default_rng(0)
    margin = np.full(len(paper.barrier_set()), 0.03)
    total = 0
    for _ in range(10):
        x = RISKY + np.concatenate([rng.normal(0, 0.3, 2), rng.normal(0, 0.1, 4)])
        tail = ctrl.stops.tail(x)
        lin = tube.linearize(x, rng.uniform(-8, 8, (tube.N, 3)), tail.p_star, W_HAT, tail)
        rt, rv = tube.rows(lin, W_HAT, margin, None), vert.rows(lin, W_HAT, margin, None)
        barrier_t, barrier_v = rt.kind == BARRIER, rv.kind == BARRIER
        keys_v = {key: i for i, key in enumerate(_occurrences(rv.barrier[barrier_v], rv.step[barrier_v]))}
        matched = 0
        for i, key in zip(np.flatnonzero(barrier_t), _occurrences(rt.barrier[barrier_t], rt.step[barrier_t]),
                          strict=True):
            j = keys_v.get(key)
            if j is not None:  # same row, a larger right-hand side: a smaller feasible set
                np.testing.assert_allclose(rt.A[i], rv.A[np.flatnonzero(barrier_v)[j]])
                assert rt.b[i] >= rv.b[np.flatnonzero(barrier_v)[j]] - 1e-12
                matched += 1
        assert matched == barrier_t.sum()  # every tube row has its constant-flow twin
        total += matched
    assert total > 0


@pytest.mark.parametrize("backend", ["cvxpy", "qpsolvers:osqp", "osqp", "qpsolvers:daqp"])
def test_backends_agree_on_the_certificate(paper, ctrl, flt, backend):
    other = _filter(paper, backend=backend)
    U = _cruise(flt.N, 8.0)
    a = flt.certify(RISKY, U, W_HAT, stop=ctrl.stops.tail)
    b = other.certify(RISKY, U, W_HAT, stop=ctrl.stops.tail)
    assert a.rung == b.rung == "hard"
    np.testing.assert_allclose(b.u, a.u, atol=2e-3)


def test_provoked_solver_failure_continues_the_certified_plan(paper, monkeypatch):
    ctrl = make_controller(paper, "filter")
    x, w = paper.x0.copy(), np.zeros(2)
    ctrl.step(x, w)  # one certified plan

    def crash(problem, initvals=None):
        raise SolverError("injected crash")

    monkeypatch.setattr(ctrl.filter.backend, "solve", crash)
    rungs = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(5):
            F, info = ctrl.step(x, w)
            assert np.all(np.isfinite(F)) and np.all(np.abs(F) <= 8.0)
            rungs.append("none" if info.fallback is None else info.fallback.rung)
    # a certified nominal needs no solver; every step that needs one continues the certified plan
    assert set(rungs) <= {"none", "backup"}
    assert "backup" not in rungs or any(issubclass(c.category, FallbackWarning) for c in caught)


def test_infeasible_first_step_uses_the_relaxed_rung(flt):
    # inside obstacle 0's hull circle, moving in: no input keeps its first-step row
    x = np.array([4.3, 2.0, 0.0, 0.9, 0.0, 0.0])
    res = flt.certify(x, _cruise(flt.N, 8.0), W_HAT)
    assert res.rung == "relaxed" and res.slack > 0.0


def test_hold_rows_keep_the_hold_disk_clear(flt, ctrl):
    res = flt.certify(CALM, _cruise(flt.N, 1.0), W_HAT, stop=ctrl.stops.tail)
    hold = res.rows.kind == TERMINAL
    assert hold.any() or res.rows.dropped > 0  # every barrier has one (dropped only when it cannot bind)
    d, _ = flt.barriers.distances(res.p_star[None, :])
    assert d.min() >= flt.settings.min_margin + float(flt.terminal.radius(0.0).min())


@pytest.mark.slow
@pytest.mark.parametrize("name, robust, estimator", [
    ("paper", "vertices", True), ("paper", "tube", True), ("paper", "tube", False), ("narrows", "tube", True),
    ("narrows", "tube", False), ("slalom", "tube", True), ("slalom", "vertices", False)],
    ids=["paper-vertices-ekf", "paper-tube-ekf", "paper-tube-perfect", "narrows-tube-ekf", "narrows-tube-perfect",
         "slalom-tube-ekf", "slalom-vertices-perfect"])
def test_closed_loop_filter_is_safe_and_reaches_goal(name, robust, estimator):
    from asv_safety import load_scenario

    sc = no_budget(load_scenario(CONFIGS / f"{name}.toml"))
    sc = sc.replace(filter=dataclasses.replace(sc.filter, robust=robust),
                    estimator=dataclasses.replace(sc.estimator, enabled=estimator))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FallbackWarning)
        res = simulate(sc, mode="filter")
    assert res.h.min() >= 0.0, res.summary()
    assert res.reached_goal, res.summary()


def test_shield_leaves_a_safe_desired_input_and_modifies_an_unsafe_one(paper):
    from asv_safety import shield

    sh = shield(paper)
    F, info = sh.filter(CALM, W_HAT, [0.0, 1.0, 1.0])
    np.testing.assert_allclose(F, [0.0, 1.0, 1.0], atol=1e-6)
    assert info.extras["nominal_source"] == "desired" and info.fallback is None
    sh.reset()
    F, info = sh.filter(RISKY, W_HAT, [0.0, 8.0, 8.0])  # full ahead into obstacle 0
    assert info.extras["modified"] > 1.0 and np.all(np.abs(F) <= 8.0 + 1e-9)
    with pytest.raises(ValueError, match="u_desired"):
        sh.filter(CALM, W_HAT, [0.0, 1.0])


def test_vertex_rollouts_match_the_numpy_model_and_catch_a_crossing(paper):
    ctrl = make_controller(paper, "filter")
    flt = ctrl.filter
    x, w = np.array([3.2, 2.0, 0.1, 0.4, 0.05, 0.0]), np.array([0.2, -0.3])
    V, tail = flt.stop_here(x, w)
    tail = tail.with_feedforward(w)
    flows = np.vstack([flt.disturbance.vertices(), flt.disturbance.center[None, :]])
    P = flt.rollouts(x, V, tail, flows, w)
    Xbar = flt.open_loop.states(x, V, w) if flt.ancillary else None  # the nominal the feedback tracks
    for i, fl in enumerate(flows):  # the compiled rollouts against the NumPy model, step by step
        xk = x.copy()
        for k, v in enumerate(V):
            u = v if Xbar is None else np.clip(v + feedback(flt.law, xk, Xbar[k]), -8.0, 8.0)
            xk = flt.model.step(xk, u, fl, flt.dt)
            np.testing.assert_allclose(P[i, k], xk[:3], atol=1e-9)
        for j, r in enumerate(tail.ref):
            xk = flt.model.step(xk, flt.law.track(xk, r, w_ff=w), fl, flt.dt)
            np.testing.assert_allclose(P[i, len(V) + j], xk[:3], atol=1e-9)
    # full ahead at obstacle 0 crosses it on the nonlinear model: never certified as it is
    fast = np.tile([0.0, 8.0, 8.0], (flt.N, 1))
    c = nonlinear_clearance(flt.rollouts, flt.barriers, flt.disturbance, x, fast, tail)
    assert c < 0.0
    res = flt.certify(x, fast, w)
    assert res.rung != "hard" or nonlinear_clearance(flt.rollouts, flt.barriers, flt.disturbance, x, res.u,
                                                     res.tail) >= 0.0


def test_a_jump_of_the_state_drops_the_stored_plan_and_modified_follows_the_applied_input():
    """After a certified step at one state, a call for a state far from where the plan led brakes: the
    stored plan (made for the other state) is not applied, and ``modified`` is measured on what was."""
    from asv_safety import load_scenario, shield
    from asv_safety.control.filter_mode import JUMP

    sc = load_scenario(CONFIGS / "paper.toml")
    guard = shield(sc)
    x0 = sc.x0.copy()
    F0, info0 = guard.filter(x0, np.zeros(2), [0.0, 0.0, 0.0])
    assert info0.fallback is None
    far = np.array([3.6, 2.0, 0.0, 0.6, 0.0, 0.0])
    assert np.hypot(*(far[:2] - x0[:2])) > JUMP[0]
    F, info = guard.filter(far, np.zeros(2), [8.0, 0.0, 0.0])
    assert info.fallback is None or info.fallback.rung != "backup", "a plan made for another state is not the backup"
    if info.fallback is not None:  # what was applied, not the uncertified answer
        assert info.extras["modified"] == pytest.approx(float(np.max(np.abs(F - info.extras["nominal_u"]))))
