"""The certified plan's own feedback policy as the backup, where its shifted copy no longer keeps clear."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np

from asv_safety import FallbackWarning, make_controller, simulate
from asv_safety.campaign import generate_episode
from asv_safety.control.ancillary import fed, policy_poses
from asv_safety.control.filter_mode import _Policy
from asv_safety.control.nonlinear_check import check_flows, corner_rollouts


def _plan(paper):
    """A filter and a plan that is not a stop (the feedback then has work to do) at a state in motion:
    ``flt, x, w, V, tail, Xbar``."""
    flt = make_controller(paper, "filter").filter
    x, w = np.array([6.0, 2.6, 0.2, 0.35, -0.05, 0.02]), np.array([0.5, -0.4])
    V, tail = flt.stop_here(x, w)
    V = V + np.array([0.3, -0.2, 0.1])
    tail = tail.with_feedforward(w)
    Xbar = flt.open_loop.states(x, V, w) if flt.ancillary else None
    return flt, x, w, V, tail, Xbar


def _exact(paper, episode, family, t_max):
    """A campaign episode with perfect information, run to ``t_max``: its scenario, result and fallbacks,
    each of which applied the certified policy (rung ``backup``). The nonlinear check stops at the plan's
    end (``settle_time = 0``, the default), as when these episodes were found: with the hold after the
    plan checked, their plans no longer need the backup."""
    sc = generate_episode(paper, episode, seed=0, family=family)
    sc = sc.replace(estimator=dataclasses.replace(sc.estimator, enabled=False),
                    filter=dataclasses.replace(sc.filter, settle_time=0.0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FallbackWarning)
        res = simulate(sc, mode="filter", t_max=t_max)
    fallbacks = [i.fallback for i in res.infos if i.fallback is not None]
    assert fallbacks and {f.rung for f in fallbacks} == {"backup"}, [f.rung for f in fallbacks]
    return sc, res, fallbacks



def test_the_policy_at_age_zero_is_the_plan_the_certificate_rolled_out(paper):
    """The NumPy policy (free steps in feedback around the nominal, then the stopping policy) and the
    compiled rollouts of the nonlinear check are the same policy: same poses under every corner."""
    flt, x, w, V, tail, Xbar = _plan(paper)
    flows = check_flows(flt.disturbance)
    poses, u0 = policy_poses(flt.law, flt.open_loop.step, x, V, Xbar, tail, 0, flows, w, flt.rollouts.settle)
    np.testing.assert_allclose(poses, corner_rollouts(flt.rollouts, flt.disturbance, x, V, tail, w), atol=1e-9)
    np.testing.assert_allclose(u0, V[0], atol=1e-12)  # at the nominal's own start the feedback is zero
    # one step later, from where the centre flow put the vessel: the same policy, one step on
    x1 = flt.open_loop.step(x, u0, flows[-1])
    later, _ = policy_poses(flt.law, flt.open_loop.step, x1, V, Xbar, tail, 1, flows, w, flt.rollouts.settle)
    assert later.shape == poses.shape
    np.testing.assert_allclose(later[-1, :-1], poses[-1, 1:], atol=1e-9)  # the centre's rollout, shifted


def test_the_policy_is_re_checked_on_the_steps_its_certificate_checked(paper):
    """A backup's re-check at age a rolls out the certified policy's N + M steps and its settling hold, less
    the a gone by: under a flow held constant, from where that flow put the vessel, exactly the rest of the
    certified rollout (the later steps would hold the hold point longer than the certificate's check did)."""
    flt, x, w, V, tail, Xbar = _plan(paper)
    flows = check_flows(flt.disturbance)
    certified = corner_rollouts(flt.rollouts, flt.disturbance, x, V, tail, w)
    N, M = flt.N, flt.M
    for i, flow in enumerate(flows):
        xk = x.copy()
        for age in range(1, N):  # the policy's own free step under this flow, then the re-check from there
            u = V[age - 1] if Xbar is None else fed(flt.law, xk, V[age - 1], Xbar[age - 1])
            xk = flt.open_loop.step(xk, u, flow)
            poses, _ = _Policy(V, Xbar, tail, w, age - 1).poses(flt, xk, flow[None, :])
            assert poses.shape[1] == N + M + flt.rollouts.settle - age
            np.testing.assert_allclose(poses[0], certified[i, age:], atol=1e-9)


def test_a_shifted_plan_certified_as_it_is_continues_the_policy_it_came_from(paper):
    """``start-state`` episode 125 with perfect information: at 21.8 s the shifted plan is certified for its
    linear rows alone, and one step later neither it nor the policy it would have started keeps clear.
    The policy stays the last one checked on the nonlinear model, whose re-check holds: every fallback
    step applies it (rung ``backup``)."""
    _, res, _ = _exact(paper, 125, "start-state", 23.0)
    assert res.h.min() >= 0.0


def test_with_perfect_information_the_backup_continues_the_certified_policy(paper):
    """``clutter`` episode 9 with perfect information: at 29.8 s the shifted plan fails its re-check by 6 cm
    (its first stopping step, held as a feedforward input, loses what the saturating policy keeps) and
    nothing new certifies. The certified policy itself, continued, keeps clear: every fallback step
    applies it (rung ``backup``), none is relaxed or a stop, and the true trajectory keeps every barrier."""
    sc, res, fallbacks = _exact(paper, 9, "clutter", 34.0)
    assert any("its policy keeps" in f.detail for f in fallbacks)
    assert res.h.min() >= 0.0
    bs = sc.barrier_set()
    assert min(float(bs.clearances(x[:2], x[2]).min()) for x in res.x) >= 0.0
