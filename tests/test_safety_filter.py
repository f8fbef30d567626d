"""The robust multi-step CBF safety filter."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from asv_safety import FallbackWarning, SolverError, make_controller, simulate
from asv_safety.control import FilterConfig, RobustCbfFilter

from .conftest import CONFIGS, no_budget


def _filter(paper, robust="vertices", backend="qpsolvers:daqp", **settings):
    from asv_safety import CyberShipII

    return RobustCbfFilter(CyberShipII(paper.vessel), paper.barrier_set(), paper.disturbance_set(), paper.controller,
                           FilterConfig(robust=robust, backend=backend, **settings))


@pytest.fixture(scope="module")
def flt(paper):
    return _filter(paper)


LOOKAHEAD = (1.0, 4.0)  # the filter's default terminal look-ahead times (surge, sway), s


def _numpy_conditions(model, bs, x0, U, W, dt, lookahead=LOOKAHEAD):
    """DCBF conditions along a NumPy RK4 rollout, then the terminal look-ahead rows -- independent of CasADi."""
    x, out = x0, []
    h_prev = bs.values(x0[:2])
    for k in range(len(U)):
        x = model.step(x, U[k], W[k], dt)
        h = bs.values(x[:2])
        out.append(h - (1 - bs.gammas) * h_prev)
        h_prev = h
    c, s = np.cos(x[2]), np.sin(x[2])
    du, dv = lookahead[0] * x[3], lookahead[1] * x[4]
    ahead = x[:2] + np.array([c * du - s * dv, s * du + c * dv])
    out.append(bs.values(ahead))
    return np.concatenate(out)


def _fd_linearization(model, bs, x0, U, W, dt, eps=1e-6):
    c0 = _numpy_conditions(model, bs, x0, U, W, dt)
    JU = np.zeros((c0.size, U.size))
    JW = np.zeros((c0.size, W.size))
    for j in range(U.size):
        d = np.zeros(U.size)
        d[j] = eps
        JU[:, j] = (_numpy_conditions(model, bs, x0, U + d.reshape(U.shape), W, dt)
                    - _numpy_conditions(model, bs, x0, U - d.reshape(U.shape), W, dt)) / (2 * eps)
    for j in range(W.size):
        d = np.zeros(W.size)
        d[j] = eps
        JW[:, j] = (_numpy_conditions(model, bs, x0, U, W + d.reshape(W.shape), dt)
                    - _numpy_conditions(model, bs, x0, U, W - d.reshape(W.shape), dt)) / (2 * eps)
    return c0, JU, JW


# a state heading straight for obstacle 0, and one far from everything
RISKY = np.array([3.2, 2.3, 0.0, 0.7, 0.0, 0.0])
CALM = np.array([8.0, 2.5, 0.0, 0.1, 0.0, 0.0])  # slow, metres from everything, even 4 s ahead
W_HAT = np.array([0.4, -0.3])


def _cruise(n, surge=2.0):
    return np.tile([0.0, surge, surge], (n, 1))  # a pure surge force


def test_safe_nominal_plan_is_returned_unchanged(flt):
    U = _cruise(flt.N, 1.0)
    res = flt.certify(CALM, U, W_HAT)
    assert res.rung == "hard" and res.slack_max == 0.0
    np.testing.assert_allclose(res.u, U, atol=1e-6)
    assert res.binding_residual > 0.0


def test_unsafe_nominal_is_modified_and_every_vertex_row_holds(flt, paper):
    U = _cruise(flt.N, 8.0)
    res = flt.certify(RISKY, U, W_HAT)
    assert res.found and res.modified > 1e-3
    # independent check: finite-difference linearization of a NumPy rollout at the filter's last
    # linearization point, every vertex, every step
    N = flt.N
    U_lin = res.u_linearization
    c0, JU, JW = _fd_linearization(flt.model, paper.barrier_set(), RISKY, U_lin, np.tile(W_HAT, (N, 1)), flt.dt)
    slack_rows = res.slack[flt._step_of_row]
    dU = (res.u - U_lin).ravel()
    for w in paper.disturbance_set().vertices():
        lin = c0 + JU @ dU + JW @ np.tile(w - W_HAT, N)
        assert np.all(lin + slack_rows >= -1e-5), (w, lin.min())
    assert np.all(res.u >= -8 - 1e-9) and np.all(res.u <= 8 + 1e-9)
    assert res.binding is not None and res.binding_vertex in range(4)


# turned and drifting sideways, so the surge and sway look-ahead times both matter
DRIFTING = np.array([10.0, 3.6, 0.6, 0.4, 0.2, 0.1])


@pytest.mark.parametrize("x0", [RISKY, DRIFTING], ids=["risky", "drifting"])
def test_casadi_rows_match_the_independent_linearization(flt, paper, x0):
    U = _cruise(flt.N, 5.0) + np.array([2.0, 0.0, 0.0])  # some sway force too
    N = flt.N
    c_ref, JU_ref, JW_ref = _fd_linearization(flt.model, paper.barrier_set(), x0, U, np.tile(W_HAT, (N, 1)), flt.dt)
    c, JU, JW = flt.data(x0, U.ravel(), np.tile(W_HAT, N), np.zeros(6))
    np.testing.assert_allclose(c.ravel(), c_ref, atol=1e-9)
    np.testing.assert_allclose(JU, JU_ref, atol=1e-6)
    np.testing.assert_allclose(JW, JW_ref, atol=1e-6)


def test_grid_and_vertices_give_the_same_solution(paper, flt):
    grid = _filter(paper, "grid")
    assert len(grid.points) == 400
    for x, U in ((RISKY, _cruise(flt.N, 8.0)), (CALM, _cruise(flt.N, 1.0)),
                 (np.array([10.0, 2.2, 0.3, 0.6, 0.05, 0.1]), _cruise(flt.N, 6.0))):
        a, b = flt.certify(x, U, W_HAT), grid.certify(x, U, W_HAT)
        np.testing.assert_allclose(a.rows[1], b.rows[1], atol=1e-12)
        np.testing.assert_allclose(a.u, b.u, atol=1e-8)
        # the worst grid point is a corner
        assert np.allclose(grid.points[b.binding_vertex], flt.points[a.binding_vertex])


def test_tube_is_at_least_as_conservative(paper, flt):
    tube = _filter(paper, "tube")
    rng = np.random.default_rng(0)
    for _ in range(20):
        x = RISKY + np.concatenate([rng.normal(0, 0.3, 2), rng.normal(0, 0.2, 4)])
        U = rng.uniform(-8, 8, (flt.N, 3))
        w = rng.uniform(-1, 1, 2)
        JU_v, b_v, _ = flt.rows(x, U, w)
        JU_t, b_t, _ = tube.rows(x, U, w)
        np.testing.assert_allclose(JU_t, JU_v)
        assert np.all(b_t >= b_v - 1e-12)  # same rows, larger right-hand side: a smaller feasible set
        res = tube.certify(x, U, w)
        if res.found:
            JU_v, b_v, _ = flt.rows(x, res.u_linearization, w)  # the rows the answer was solved on
            r = JU_v @ res.u.ravel() + res.slack[tube._step_of_row] - b_v
            assert np.all(r >= -1e-6)  # tube-feasible is vertex-feasible


@pytest.mark.parametrize("backend", ["cvxpy", "qpsolvers:osqp", "osqp"])
def test_backends_agree_on_the_filter(paper, flt, backend):
    other = _filter(paper, backend=backend)
    a, b = flt.certify(RISKY, _cruise(flt.N, 8.0), W_HAT), other.certify(RISKY, _cruise(flt.N, 8.0), W_HAT)
    np.testing.assert_allclose(b.u, a.u, atol=1e-4)
    assert a.rung == b.rung


def test_provoked_solver_failure_falls_back_and_the_loop_goes_on(paper, monkeypatch):
    ctrl = make_controller(paper, "filter")
    x, w = paper.x0.copy(), np.zeros(2)
    ctrl.step(x, w)

    def crash(problem, initvals=None):
        raise SolverError("injected crash")

    monkeypatch.setattr(ctrl.filter.backend, "solve", crash)
    rungs = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(12):
            F, info = ctrl.step(x, w)
            assert np.all(np.isfinite(F)) and np.all(np.abs(F) <= 8.0)
            rungs.append(info.fallback.rung)
            assert info.fallback.cause.value == "solver_error" and "injected crash" in info.fallback.detail
    assert any(issubclass(c.category, FallbackWarning) for c in caught)
    assert rungs[0] == "shifted-plan" and rungs[-1] == "brake"


def test_relinearization_tightens_a_plan_through_an_obstacle(paper):
    one, two = _filter(paper, iterations=1), _filter(paper)
    U = _cruise(one.N, 8.0)
    a, b = one.certify(RISKY, U, W_HAT), two.certify(RISKY, U, W_HAT)
    assert b.iterations == 2
    # the second round is linearized at the first answer, which stays out of the obstacle
    assert b.slack_max <= a.slack_max + 1e-9
    np.testing.assert_allclose(b.u_linearization, a.u, atol=1e-9)


def test_infeasible_hard_step_uses_the_relaxed_rung(paper, flt):
    # already inside obstacle 0's safety circle, moving in: the first-step condition cannot hold
    x = np.array([4.2, 2.0, 0.0, 0.9, 0.0, 0.0])
    res = flt.certify(x, _cruise(flt.N, 8.0), W_HAT)
    assert res.rung == "relaxed" and res.slack[0] > 0.0


@pytest.mark.slow
@pytest.mark.parametrize("estimator", [True, False], ids=["ekf", "perfect"])
@pytest.mark.parametrize("name, robust", [("paper", "vertices"), ("paper", "tube"), ("narrows", "vertices"),
                                          ("slalom", "tube")])
def test_closed_loop_filter_is_safe_and_reaches_goal(name, robust, estimator):
    from asv_safety import load_scenario

    sc = no_budget(load_scenario(CONFIGS / f"{name}.toml"))
    sc = sc.replace(filter=dataclasses.replace(sc.filter, robust=robust),
                    estimator=dataclasses.replace(sc.estimator, enabled=estimator))
    res = simulate(sc, mode="filter")
    assert res.h.min() >= 0.0, res.summary()
    assert res.reached_goal, res.summary()
    assert res.summary()["fallbacks"] == 0


def test_lookahead_times_per_axis(paper):
    from asv_safety import ConfigError

    c = paper.controller
    nb = len(paper.barrier_set())

    def make(la):
        return _filter(paper, lookahead=la)

    assert make(2.0).lookahead == (2.0, 2.0)
    assert make(0.0).rows(CALM, _cruise(c.horizon), W_HAT)[1].size == c.horizon * nb
    # the terminal rows use each axis' own time: a surge-only look-ahead ignores the sway velocity
    U = _cruise(c.horizon)
    surge_only = make((1.0, 0.0)).rows(DRIFTING, U, W_HAT)[1][-nb:]
    both = make((1.0, 4.0)).rows(DRIFTING, U, W_HAT)[1][-nb:]
    assert not np.allclose(surge_only, both)
    for bad in ([1.0, 2.0, 3.0], [-1.0, 1.0], "far", float("nan")):
        with pytest.raises(ConfigError, match="filter.lookahead"):
            make(bad)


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
