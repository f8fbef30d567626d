"""Ancillary feedback in the certified plan's free steps (``filter.ancillary``): its sensitivities, its
nonlinear check, its continuation, and a narrow passage it makes passable from rest (its recursive
feasibility is checked with the open loop's, in ``tests/test_certificate.py``)."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from asv_safety import ConfigError, FallbackWarning, make_controller, scenario_from_dict, simulate
from asv_safety.control import FilterConfig
from asv_safety.control.ancillary import continued, feedback
from asv_safety.control.rollout import Prediction

from .conftest import no_budget
from .test_hull import POCKET

X0 = np.array([2.0, 2.5, 0.1, 0.3, 0.02, 0.01])
W_HAT = np.array([-0.5, 0.3])


@pytest.fixture(scope="module")
def ctrl(paper):
    return make_controller(paper.replace(filter=dataclasses.replace(paper.filter, ancillary=True)), "filter")


def _plan(flt, stops):
    V = np.tile([1.0, 2.0, 2.5], (flt.N, 1))
    tail = stops.tail(flt.open_loop.final(X0, V, W_HAT))
    return V, tail


def _free(flt, x0, V, Xbar, W, clip=False):
    """NumPy rollout of the free steps in feedback around the fixed nominal ``Xbar`` (N+1, 6)."""
    x, X = np.asarray(x0, dtype=float), [np.asarray(x0, dtype=float)]
    for k, v in enumerate(V):
        u = v + feedback(flt.law, x, Xbar[k])
        x = flt.model.step(x, np.clip(u, flt.u_min, flt.u_max) if clip else u, W[k], flt.dt)
        X.append(x)
    return np.array(X)


def test_the_feedback_vanishes_on_the_nominal_and_answers_a_deviation(ctrl):
    law = ctrl.filter.law
    np.testing.assert_allclose(feedback(law, X0, X0), 0.0, atol=1e-12)
    pushed = X0 + np.array([0.0, 0.2, 0.0, 0.0, 0.0, 0.0])  # 0.2 m to port (the heading is 0.1 rad)
    tau = law.model.params.B_T @ feedback(law, pushed, X0)
    assert tau[1] < -1.0  # a sway force back to starboard


def test_free_step_sensitivities_are_closed_loop_and_match_finite_differences(ctrl):
    """The inputs' columns move the nominal with the plan (open loop); the flows' and the initial state's are
    answered by the feedback around the fixed nominal. Central differences of a NumPy rollout."""
    flt, N = ctrl.filter, ctrl.filter.N
    V, tail = _plan(flt, ctrl.stops)
    W = np.tile(W_HAT, (N + flt.M, 1))
    lin = flt.linearize(X0, V, tail.p_star, W_HAT, tail)
    Xbar = flt.open_loop.states(X0, V, W_HAT)
    np.testing.assert_allclose(lin.X[:N + 1], Xbar, atol=1e-12)
    np.testing.assert_array_equal(lin.U[:N], V)  # on the nominal the feedback adds nothing
    eps = 1e-6
    for j in (0, N // 2, N - 1):
        dW = np.zeros_like(W)
        dW[j, 1] = eps
        fd = (_free(flt, X0, V, Xbar, W + dW) - _free(flt, X0, V, Xbar, W - dW)) / (2 * eps)
        np.testing.assert_allclose(lin.S[:N + 1, :, lin.cols_w.start + 2 * j + 1], fd, atol=2e-6)
    for i in range(6):
        dx = np.zeros(6)
        dx[i] = eps
        fd = (_free(flt, X0 + dx, V, Xbar, W) - _free(flt, X0 - dx, V, Xbar, W)) / (2 * eps)
        np.testing.assert_allclose(lin.S[:N + 1, :, lin.cols_x0.start + i], fd, atol=2e-6)
    open_loop = Prediction(flt.model, flt.dt, N, flt.M, flt.law)(X0, V, tail.p_star, W, tail, w_ff=W_HAT)
    np.testing.assert_allclose(lin.S[:N + 1, :, lin.cols_v], open_loop.S[:N + 1, :, open_loop.cols_v], atol=1e-12)
    for j in (0, 3 * (N - 1)):
        dV = np.zeros(V.size)
        dV[j] = eps
        dV = dV.reshape(V.shape)
        fd = (flt.open_loop.states(X0, V + dV, W_HAT) - flt.open_loop.states(X0, V - dV, W_HAT)) / (2 * eps)
        np.testing.assert_allclose(lin.S[:N + 1, :, j], fd, atol=2e-6)
    # the feedback contracts the initial error: after the free steps the position's sensitivity is below
    # the open loop's
    assert np.abs(lin.S[N, :2, lin.cols_x0]).max() < np.abs(open_loop.S[N, :2, open_loop.cols_x0]).max()


def test_the_nonlinear_check_rolls_the_feedback_out_with_saturation(ctrl):
    """The compiled rollouts under every corner equal a NumPy rollout: the free steps in saturated feedback
    around the nominal under the estimate, the stopping policy, then its hold of the last point."""
    from asv_safety.control.nonlinear_rollouts import VertexRollouts

    flt = ctrl.filter
    V, tail = _plan(flt, ctrl.stops)
    tail = tail.with_feedforward(W_HAT)
    flows = np.vstack([flt.disturbance.vertices(), flt.disturbance.center[None, :]])
    rollouts = VertexRollouts(flt.model, flt.law, flt.dt, flt.N, flt.M, len(flows), flt.ancillary, settle=25)
    P = rollouts(X0, V, tail, flows, W_HAT, W_HAT)
    np.testing.assert_allclose(P[:, : flt.N + flt.M], flt.rollouts(X0, V, tail, flows, W_HAT, W_HAT), atol=1e-12)
    Xbar = flt.open_loop.states(X0, V, W_HAT)
    for w, poses in zip(flows, P, strict=True):
        X = _free(flt, X0, V, Xbar, np.tile(w, (flt.N, 1)), clip=True)
        x = X[-1]
        for j in range(flt.M):
            x = flt.model.step(x, flt.law.track(x, tail.ref[j], w_ff=W_HAT), w, flt.dt)
        np.testing.assert_allclose(poses[: flt.N], X[1:, :3], atol=1e-9)
        np.testing.assert_allclose(poses[flt.N + flt.M - 1], x[:3], atol=1e-9)
        assert len(poses) == flt.N + flt.M + 25
        for _ in range(25):
            x = flt.model.step(x, flt.law.track(x, tail.ref[-1], w_ff=W_HAT), w, flt.dt)
        np.testing.assert_allclose(poses[-1], x[:3], atol=1e-9)


def test_a_stored_plan_continues_in_feedback_around_its_own_nominal(ctrl):
    flt = ctrl.filter
    V, _ = _plan(flt, ctrl.stops)
    Xbar = flt.open_loop.states(X0, V, W_HAT)
    same, end = continued(flt.law, flt.open_loop.step, X0, V, Xbar, W_HAT)
    np.testing.assert_allclose(same, V, atol=1e-12)  # on its nominal a plan is its own inputs
    np.testing.assert_allclose(end, Xbar[-1], atol=1e-12)
    off = X0 + np.array([0.05, -0.1, 0.02, 0.0, 0.0, 0.0])
    moved, _ = continued(flt.law, flt.open_loop.step, off, V, Xbar, W_HAT)
    X = _free(flt, off, V, Xbar, np.tile(W_HAT, (flt.N, 1)), clip=True)
    np.testing.assert_allclose(moved[0], np.clip(V[0] + feedback(flt.law, off, Xbar[0]), -8.0, 8.0))
    np.testing.assert_allclose(flt.open_loop.states(off, moved, W_HAT), X, atol=1e-9)


def test_the_rti_nominal_passes_the_pocket_from_rest_with_it():
    """Without the feedback the RTI nominal comes to rest in front of the 1.5 m pocket and stays there (the
    open-loop free steps fail the nonlinear check of every plan through it by up to a metre)."""
    sc = no_budget(scenario_from_dict({**POCKET, "vessel": {"hull": "circles"},
                                       "filter": {"nominal": "rti", "ancillary": True}}))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FallbackWarning)
        res = simulate(sc, mode="filter")
    assert res.reached_goal and res.safe, res.summary()


def test_ancillary_must_be_a_boolean():
    with pytest.raises(ConfigError, match="filter.ancillary"):
        FilterConfig(ancillary="yes")
