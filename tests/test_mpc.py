"""The tracking MPC and MPC-DCBF controllers."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from asv_safety import ConfigError, DimensionError, FallbackCause, FallbackWarning, SolveStatus, make_controller
from asv_safety.control import braking_action

from .conftest import no_budget


@pytest.fixture(scope="module")
def mpc_cbf(paper):
    return make_controller(no_budget(paper), "mpc-cbf")


def test_plan_respects_bounds_dynamics_and_dcbf(mpc_cbf, paper):
    mpc_cbf.reset()
    x = np.array([3.0, 2.9, 0.3, 0.5, 0.0, 0.0])  # heading for obstacle 0's hull circle
    w = paper.flow_field()(x[:2])
    F, info = mpc_cbf.step(x, w)
    assert info.status is SolveStatus.OPTIMAL and info.fallback is None
    U, X = info.plan_u, info.plan_x
    lo, hi = np.array(paper.controller.u_min), np.array(paper.controller.u_max)
    tol = 2e-8 * np.maximum(1.0, np.abs(lo))  # IPOPT relaxes bounds by bound_relax_factor = 1e-8 (relative)
    assert np.all(U >= lo - tol) and np.all(U <= hi + tol)
    np.testing.assert_allclose(F, U[0])
    model, bs = mpc_cbf.model, paper.barrier_set()
    for k in range(len(U)):
        np.testing.assert_allclose(X[k + 1], model.step(X[k], U[k], w, 0.2), atol=1e-6)
        h0, h1 = bs.values(X[k, :2]), bs.values(X[k + 1, :2])
        assert np.all(h1 - (1 - bs.gammas) * h0 >= -1e-6)
    assert info.binding in bs.names and info.binding_value >= -1e-6


def test_step_rejects_bad_input(mpc_cbf):
    with pytest.raises(DimensionError, match=r"x_hat must have shape \(6,\)"):
        mpc_cbf.step(np.zeros(5), np.zeros(2))
    with pytest.raises(ValueError, match="finite"):
        mpc_cbf.step(np.full(6, np.nan), np.zeros(2))
    with pytest.raises(DimensionError, match="w_hat"):
        mpc_cbf.step(np.zeros(6), np.zeros(3))


def test_unknown_mode(paper):
    with pytest.raises(ConfigError, match="unknown mode 'lqr'"):
        make_controller(paper, "lqr")


def _failing(ctrl, monkeypatch):
    """Make every solve of ``ctrl`` report a solver error (its iterate is a solution otherwise)."""
    real = ctrl.problem.solve

    def broken(*args, **kwargs):
        res = real(*args, **kwargs)
        return type(res)(**{**res.__dict__, "status": SolveStatus.SOLVER_ERROR, "native_status": "injected"})

    monkeypatch.setattr(ctrl.problem, "solve", broken)


def test_solver_failure_falls_back_and_the_loop_goes_on(paper, monkeypatch):
    ctrl = make_controller(_with(paper, fallback="ladder"), "mpc")
    x, w = paper.x0.copy(), np.zeros(2)
    F0, info0 = ctrl.step(x, w)
    assert info0.fallback is None and ctrl.fallback_shield is None
    _failing(ctrl, monkeypatch)
    rungs = []
    for _ in range(12):
        with pytest.warns(FallbackWarning, match="mpc: fell back"):
            F, info = ctrl.step(x, w)
        assert np.all(np.isfinite(F))
        rungs.append(info.fallback.rung)
        assert info.fallback.cause is FallbackCause.SOLVER_ERROR and "injected" in info.fallback.detail
    # the shifted previous plan is used while it lasts, then braking
    assert rungs[: paper.controller.horizon - 1] == ["shifted-plan"] * (paper.controller.horizon - 1)
    assert set(rungs[paper.controller.horizon - 1:]) == {"brake"}
    np.testing.assert_allclose(F, braking_action(ctrl.model, x, w, ctrl.u_min, ctrl.u_max))


def _with(scenario, **controller):
    import dataclasses

    return scenario.replace(controller=dataclasses.replace(scenario.controller, **controller))


@pytest.mark.parametrize("mode", ["mpc-cbf", "rmpc-cbf"])
def test_a_failed_solve_falls_back_through_the_shield(paper, monkeypatch, mode):
    """By default the ladder's input goes through the filter's certificate: braking is applied as it
    is where it is safe, and changed where it is not."""
    from asv_safety import shield as make_shield

    scenario = no_budget(paper)
    assert scenario.controller.fallback == "shield"
    ctrl = make_controller(scenario, mode)
    _failing(ctrl, monkeypatch)
    reference = make_shield(scenario)
    lo, hi = ctrl.u_min, ctrl.u_max
    quiet = np.array([2.0, 2.0, 0.0, 0.0, 0.0, 0.0])  # at rest mid-channel: braking keeps every barrier
    rushing = np.array([14.0, 1.0, -0.3, 0.4, -0.1, 0.0])  # towards the lower bank: braking is not certified
    changed = []
    for x in (quiet, rushing):
        w = scenario.flow_field()(x[:2])
        ctrl.reset()
        reference.reset()
        with pytest.warns(FallbackWarning, match=f"{mode}: fell back to shield"):
            F, info = ctrl.step(x, w)
        assert info.fallback.rung == "shield" and "brake through the certificate" in info.fallback.detail
        expected, _ = reference.filter(x, w, braking_action(ctrl.model, x, w, lo, hi))
        np.testing.assert_allclose(F, expected, atol=1e-9)
        changed.append(float(np.abs(F - braking_action(ctrl.model, x, w, lo, hi)).max()))
    assert changed[0] < 1e-6 and changed[1] > 1e-2, changed


class _RecordingShield:
    """A shield that halves the desired input and records what it is asked."""

    def __init__(self):
        self.asked, self.resets = [], 0

    def filter(self, x_hat, w_hat, u_desired, position_cov=None, state_cov=None, traffic=None):
        from asv_safety.control import StepInfo

        self.asked.append(np.array(u_desired, dtype=float))
        return 0.5 * np.asarray(u_desired), StepInfo(status=SolveStatus.OPTIMAL, step_time=0.0,
                                                     extras={"rung": "hard"})

    def reset(self):
        self.resets += 1


def test_the_ladder_goes_through_the_shield_and_the_shield_forgets_once_a_plan_is_back(paper, monkeypatch):
    ctrl = make_controller(_with(no_budget(paper), fallback="ladder"), "mpc")
    shield = ctrl.fallback_shield = _RecordingShield()
    x, w = paper.x0.copy(), np.zeros(2)
    ctrl.step(x, w)  # a plan: the shield is not asked
    assert not shield.asked
    real = ctrl.problem.solve
    _failing(ctrl, monkeypatch)
    for _ in range(2):
        with pytest.warns(FallbackWarning, match="fell back to shield") as caught:
            F, info = ctrl.step(x, w)
        assert caught[0].filename == __file__  # the warning points at the caller of step()
        np.testing.assert_allclose(F, 0.5 * shield.asked[-1])  # what the shield returned is applied
        assert info.fallback.rung == "shield" and "shifted-plan through the certificate (hard)" in info.fallback.detail
    assert len(shield.asked) == 2 and shield.resets == 0
    monkeypatch.setattr(ctrl.problem, "solve", real)
    ctrl.step(x, w)
    ctrl.step(x, w)
    assert shield.resets == 1  # forgotten once, when a plan is applied again


def test_the_shielded_ladder_applies_only_certified_inputs_and_keeps_clear(paper, monkeypatch):
    """A solver that fails at every step, from states at speed: once the shield certifies the ladder's input,
    every later step applies a certified input (a new plan or the last one continued), the true trajectory
    keeps every barrier (exact state and flow), and with more room than braking alone."""
    from asv_safety import CyberShipII

    plant, flow, bs = CyberShipII(paper.vessel), paper.flow_field(), paper.barrier_set()
    starts = [np.array([3.2, 2.2, 0.0, 0.7, 0.0, 0.0]),  # towards obstacle 0
              np.array([14.0, 1.0, -0.3, 0.4, -0.1, 0.0])]  # towards the lower bank
    least = {}
    for fallback in ("ladder", "shield"):
        ctrl = make_controller(_with(no_budget(paper), fallback=fallback), "mpc-cbf")
        _failing(ctrl, monkeypatch)
        for i, x0 in enumerate(starts):
            ctrl.reset()
            x, low, rungs = x0.copy(), np.inf, []
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", FallbackWarning)
                for _ in range(40):
                    F, info = ctrl.step(x, flow(x[:2]))
                    rungs.append(info.fallback.rung)
                    x = plant.step(x, F, flow(x[:2]), paper.controller.dt)
                    low = min(low, float(bs.clearances(x[:2], x[2]).min()))
            least[fallback, i] = low
            if fallback == "shield":  # once certified, certified at every step: the certificate is recursive
                assert "shield" in rungs[:3] and set(rungs[rungs.index("shield"):]) == {"shield"}, rungs
    assert all(0.0 <= least["ladder", i] < least["shield", i] for i in range(len(starts))), least


def test_a_shield_the_thrusters_cannot_hold_is_refused_with_the_way_out(root):
    from asv_safety import load_scenario

    weak = ["controller.u_min=[-0.001, -0.001, -0.001]", "controller.u_max=[0.001, 0.001, 0.001]",
            "flow.field='none'", "flow.bound=0"]
    with pytest.raises(ConfigError, match='set controller.fallback = "ladder"') as err:
        make_controller(load_scenario(root / "configs/paper.toml", weak), "mpc")
    assert err.value.field == "flow.bound"  # what is wrong; the message names the way out
    ctrl = make_controller(load_scenario(root / "configs/paper.toml", [*weak, "controller.fallback='ladder'"]), "mpc")
    assert ctrl.fallback_shield is None
    with pytest.raises(ConfigError, match="controller.fallback"):
        load_scenario(root / "configs/paper.toml", ["controller.fallback='stop'"])


def test_braking_action_slows_the_vessel(paper):
    from asv_safety import CyberShipII

    model = CyberShipII(paper.vessel)
    x = np.array([0.0, 2.0, 0.2, 0.8, 0.1, 0.1])
    lo, hi = np.full(3, -8.0), np.full(3, 8.0)
    for _ in range(50):
        x = model.step(x, braking_action(model, x, np.zeros(2), lo, hi), np.zeros(2), 0.2)
    assert np.linalg.norm(x[3:]) < 0.05


def test_the_ladder_holds_where_its_braking_came_to_rest_despite_a_wrong_flow_estimate(paper):
    """Braking alone drifts with the flow estimate's error for ever; the ladder's braking holds its anchor."""
    from asv_safety import CyberShipII
    from asv_safety.control import FallbackLadder

    model = CyberShipII(paper.vessel)
    lo, hi = np.full(3, -8.0), np.full(3, 8.0)
    w_true, w_hat = np.array([0.0, -1.4]), np.array([0.0, -1.1])  # 0.3 N toward the lower bank unseen
    ladder = FallbackLadder(model, lo, hi)
    x_held = x_free = np.array([5.0, 2.0, 0.0, 0.4, 0.0, 0.0])
    rests = []
    for _ in range(300):  # 60 s
        x_held = model.step(x_held, ladder.fallback(x_held, w_hat)[0], w_true, 0.2)
        x_free = model.step(x_free, braking_action(model, x_free, w_hat, lo, hi), w_true, 0.2)
        if ladder.anchor is not None and not rests:
            rests.append(x_held[:2].copy())
    assert rests, "the braking never slowed below the hold speed"
    drift_held = float(np.hypot(*(x_held[:2] - rests[0])))
    assert drift_held < 0.3 / 4.0 + 0.01  # |dw| / k_p
    assert x_free[1] < x_held[1] - 0.3  # braking alone drifted far toward the bank meanwhile


def test_flow_model_none_predicts_without_the_flow(paper):
    x = np.array([3.0, 2.9, 0.3, 0.5, 0.0, 0.0])
    w = np.array([1.2, -0.9])
    blind = make_controller(_with(paper, flow_model="none"), "mpc-cbf")
    seeing = make_controller(paper, "mpc-cbf")
    _, with_w = blind.step(x, w)
    blind.reset()
    _, without = blind.step(x, np.zeros(2))
    np.testing.assert_array_equal(with_w.plan_u, without.plan_u)  # the estimate is ignored
    # the prediction is the model's under zero flow
    for k in range(3):
        np.testing.assert_allclose(with_w.plan_x[k + 1],
                                   blind.model.step(with_w.plan_x[k], with_w.plan_u[k], np.zeros(2), 0.2), atol=1e-6)
    _, informed = seeing.step(x, w)
    assert np.max(np.abs(informed.plan_u - with_w.plan_u)) > 0.1  # "estimate" does use it
    assert make_controller(_with(paper, flow_model="none"), "filter").nominal.flow_model == "none"
    assert make_controller(_with(paper, flow_model="none"), "rmpc-cbf").flow_model == "none"


def test_flow_model_prediction_predicts_with_the_flow_along_the_horizon(paper):
    x = np.array([3.0, 2.9, 0.3, 0.5, 0.0, 0.0])
    w = np.array([0.2, -0.1])
    ahead = make_controller(_with(no_budget(paper), flow_model="prediction"), "mpc-cbf")
    held = make_controller(no_budget(paper), "mpc-cbf")
    asked = []

    def flow(q):  # a field that grows with x: the horizon's flow differs from w at every stage
        asked.append(np.array(q))
        return np.stack([0.2 + 0.3 * (q[:, 0] - 3.0), np.full(len(q), -0.1)], axis=1)

    _, info = ahead.step(x, w, flow=flow)
    assert asked and asked[0].shape == (ahead.N, 2)
    np.testing.assert_allclose(asked[0][0], x[:2])  # stage 0 starts at the estimate
    W = flow(asked[0])
    for k in range(ahead.N):  # the plan's dynamics are the model's under the predicted flow of each stage
        np.testing.assert_allclose(info.plan_x[k + 1], ahead.model.step(info.plan_x[k], info.plan_u[k], W[k], 0.2),
                                   atol=1e-6)
    # a flow prediction equal to w everywhere is the held estimate, exactly; without one, w is held
    _, same = held.step(x, w)
    ahead.reset()
    _, flat = ahead.step(x, w, flow=lambda q: np.tile(w, (len(q), 1)))
    np.testing.assert_allclose(flat.plan_u, same.plan_u, atol=1e-9)
    ahead.reset()
    _, none_given = ahead.step(x, w)
    np.testing.assert_allclose(none_given.plan_u, same.plan_u, atol=1e-9)
    assert np.max(np.abs(info.plan_u - same.plan_u)) > 1e-3
    with pytest.raises(DimensionError, match="flow prediction"):
        ahead.step(x, w, flow=lambda q: np.zeros((3, 2)))
    with pytest.raises(ConfigError, match="flow must be None or a callable"):
        ahead.step(x, w, flow=np.zeros((10, 2)))


def test_flow_model_is_checked(paper):
    match = r"controller.flow_model must be one of 'estimate', 'prediction', 'none'.*'none'\?"
    with pytest.raises(ConfigError, match=match):
        _with(paper, flow_model="nine")


def test_sqpmethod_at_its_iteration_limit_is_an_iteration_limit_not_a_solver_error():
    """The status map covers the spelling of the installed CasADi: a real sqpmethod solve stopped by
    ``max_iter`` (a Rosenbrock valley, far from its optimum) maps onto ``MAX_ITER``.
    """
    import casadi as ca

    from asv_safety.control.nlp import nlp_options, nlp_status

    z = ca.SX.sym("z", 2)
    solver = ca.nlpsol("limited", "sqpmethod", {"x": z, "f": (1 - z[0]) ** 2 + 100 * (z[1] - z[0] ** 2) ** 2},
                       nlp_options("sqpmethod", max_iter=1))
    solver(x0=[-1.2, 1.0])
    assert nlp_status("sqpmethod", solver.stats()) is SolveStatus.MAX_ITER
