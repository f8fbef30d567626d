"""The constrained OCPs by real-time iterations (``controller.method = "rti"``) against the converged NLP."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from asv_safety import ConfigError, SolveStatus, load_scenario, make_controller, simulate
from asv_safety.control.rti import RtiProblem
from asv_safety.control.rti_ocp import ConstrainedRti, _Step
from asv_safety.traffic import observe_traffic

from .conftest import CONFIGS, no_budget

F_PREV = np.array([1.0, -0.5, 0.3])
# (scenario, mode, robust_prediction, state, time of the traffic's observation): near the paper's first
# obstacle, moving; beside a bridge pier of the bend's waterway polygon; in front of the crossing ferry
CASES = [("paper", "mpc-cbf", "vertices", (3.0, 2.9, 0.3, 0.5, 0.0, 0.05), None),
         ("paper", "rmpc-hard", "vertices", (3.0, 2.9, 0.3, 0.5, 0.0, 0.05), None),
         ("paper", "rmpc-cbf", "nominal", (3.0, 2.9, 0.3, 0.5, 0.0, 0.05), None),
         ("paper", "rmpc-cbf", "vertices", (3.0, 2.9, 0.3, 0.5, 0.0, 0.05), None),
         ("bend", "rmpc-cbf", "vertices", (17.5, 6.2, 0.1, 0.5, 0.0, 0.0), None),
         ("crossing", "rmpc-cbf", "vertices", (9.0, 2.5, 0.0, 0.5, 0.0, 0.0), 25.0)]


def _controller(scenario, mode, robust_prediction="vertices"):
    c = dataclasses.replace(scenario.controller, method="rti", robust_prediction=robust_prediction)
    return make_controller(no_budget(scenario).replace(controller=c), mode)


@pytest.fixture(scope="module", params=CASES, ids=["-".join(c[:3]) for c in CASES])
def solved(request):
    """A controller with the iterations, the converged answer at the case's state, that solve's arguments and
    its traffic forecast."""
    name, mode, robust, state, t_obs = request.param
    sc = load_scenario(CONFIGS / f"{name}.toml")
    ctrl = _controller(sc, mode, robust)
    x0 = np.array(state)
    w = sc.flow_field()(x0[:2])
    forecast = None if t_obs is None else ctrl.traffic.forecast(observe_traffic(sc.traffic, t_obs))
    args = (x0, w, ctrl.reference(x0), F_PREV, float(x0[2]))
    res = ctrl.problem.converged.solve(*args, warm=False, forecast=forecast)
    assert res.status is SolveStatus.OPTIMAL
    return ctrl, res, args, forecast


def test_the_method_is_chosen_by_one_word(paper):
    assert paper.controller.method == "converged"
    sqp = make_controller(no_budget(paper).replace(controller=dataclasses.replace(paper.controller, method="sqp")),
                          "mpc")
    assert sqp.problem.solver_name == "sqpmethod"  # the tracking MPC's own converged solver is an SQP
    assert not isinstance(make_controller(no_budget(paper), "rmpc-cbf").problem, ConstrainedRti)
    assert isinstance(_controller(paper, "rmpc-cbf").problem, ConstrainedRti)
    assert isinstance(_controller(paper, "mpc-cbf").problem, ConstrainedRti)
    assert isinstance(_controller(paper, "rmpc-hard").problem, ConstrainedRti)
    assert isinstance(_controller(paper, "mpc").problem, RtiProblem)  # the nominal iterations, no rows


def test_cost_and_rows_at_the_nlp_optimum_are_the_nlps(solved):
    """The iterations' cost and barrier rows, evaluated at the NLP's inputs (no step), are the NLP's own."""
    ctrl, res, args, forecast = solved
    at = ctrl.problem.iterate(res.u, *args, iterations=0, forecast=forecast, planes=res.half_planes)
    assert at.cost == pytest.approx(res.cost, rel=1e-6)
    np.testing.assert_allclose(at.x, res.x, atol=1e-6)
    assert at.constraint_values.shape == res.constraint_values.shape
    np.testing.assert_allclose(at.constraint_values, res.constraint_values, atol=1e-6)
    np.testing.assert_allclose(at.plane_values, res.plane_values, atol=1e-6)


def test_the_nlp_optimum_is_a_fixed_point(solved):
    """A step from the converged answer stays there: the QP's KKT point is the NLP's (the same half-planes)."""
    ctrl, res, args, forecast = solved
    step = ctrl.problem.iterate(res.u, *args, iterations=1, forecast=forecast, planes=res.half_planes)
    assert step.status is SolveStatus.OPTIMAL
    np.testing.assert_allclose(step.u, res.u, atol=1e-4)
    assert step.cost == pytest.approx(res.cost, rel=1e-6, abs=1e-9)  # IPOPT stops at its tolerance


def test_iterations_from_the_shifted_answer_reach_the_optimum(solved):
    """From another start (the answer shifted by one step, as in closed loop) the steps converge to it."""
    ctrl, res, args, forecast = solved
    start = np.concatenate([res.u[1:], res.u[-1:]])
    out = ctrl.problem.iterate(start, *args, iterations=8, forecast=forecast, planes=res.half_planes)
    assert out.status is SolveStatus.OPTIMAL
    assert out.cost == pytest.approx(res.cost, rel=1e-6, abs=1e-9)
    assert out.constraint_values.min() >= -1e-6


def test_a_qp_started_from_an_active_set_has_the_cold_answer(solved):
    """daqp started from the last QP's active set, from a wrong one (every row active), or cold: one answer."""
    ctrl, res, args, forecast = solved
    P = ctrl.problem
    U = np.concatenate([res.u[1:], res.u[-1:]])
    step, preds = P._step_data(U, (*args, None), forecast, 0.0, None, res.half_planes)
    cold, _, active = P._qp(step, U, preds)
    assert cold is not None and active is not None
    U2 = np.clip(U + cold.reshape(U.shape), P.lb.reshape(U.shape), P.ub.reshape(U.shape))
    preds2 = P._predictions(step, U2)
    again_cold, _, _ = P._qp(step, U2, preds2)
    warm, _, _ = P._qp(step, U2, preds2, active)
    wrong, _, _ = P._qp(step, U2, preds2, np.ones_like(active))
    np.testing.assert_allclose(warm, again_cold, atol=1e-6)
    np.testing.assert_allclose(wrong, again_cold, atol=1e-6)


def test_the_iterations_start_each_qp_from_the_last_active_set_and_retry_cold(paper, monkeypatch):
    """Within a control step every QP after the first gets the previous one's active set, and daqp needs fewer
    iterations from it; a warm solve that fails is repeated cold, with the cold answer."""
    import daqp

    from asv_safety.control import rti_ocp

    sc = paper.replace(controller=dataclasses.replace(paper.controller, robust_prediction="nominal"))
    ctrl = _controller(sc, "rmpc-cbf")
    P, x0 = ctrl.problem, np.array([3.0, 2.9, 0.3, 0.5, 0.0, 0.05])
    args = (x0, sc.flow_field()(x0[:2]), ctrl.reference(x0), F_PREV, float(x0[2]))
    res = P.converged.solve(*args, warm=False)
    calls, solve = [], daqp.solve

    def spy(H, f, A, upper, lower, sense, **kw):
        out = solve(H, f, A, upper, lower, sense, **kw)
        calls.append((sense.copy(), out[3]["iterations"]))
        return out

    monkeypatch.setattr(daqp, "solve", spy)
    P.iterate(np.concatenate([res.u[1:], res.u[-1:]]), *args, iterations=3, planes=res.half_planes)
    assert len(calls) == 3 and not calls[0][0].any()  # the first QP of the control step starts cold
    assert calls[1][0].any() and calls[2][0].any()  # the others from an active set
    assert calls[2][1] < calls[0][1]
    cold = rti_ocp._daqp
    fails = iter([True])
    monkeypatch.setattr(rti_ocp, "_daqp", lambda H, f, A, up, lo, sense: (None, -1, None) if sense is not None
                        and next(fails, False) else cold(H, f, A, up, lo, sense))
    U = np.concatenate([res.u[1:], res.u[-1:]])
    step, preds = P._step_data(U, (*args, None), None, 0.0, None, res.half_planes)
    reference, _, active = P._qp(step, U, preds)
    retried, flag, _ = P._qp(step, U, preds, active)
    assert next(fails, "spent") == "spent"  # the warm solve was made, and failed
    assert retried is not None and flag == 1
    np.testing.assert_allclose(retried, reference, atol=1e-6)


@pytest.mark.parametrize("name", ["paper", "bend"])
def test_sqp_to_convergence_is_the_nlp_optimum_or_falls_back(name):
    """``method = "sqp"``: from the shifted answer the steps converge to the NLP's optimum; steps that do not
    converge within their limit give the converged NLP's answer, and say so."""
    case = next(c for c in CASES if c[0] == name and c[1] == "rmpc-cbf" and c[2] == "vertices")
    sc = load_scenario(CONFIGS / f"{name}.toml")
    ctrl = make_controller(no_budget(sc).replace(controller=dataclasses.replace(sc.controller, method="sqp")),
                           "rmpc-cbf")
    problem = ctrl.problem
    assert isinstance(problem, ConstrainedRti) and problem.solver_name == "sqp"
    x0 = np.array(case[3])
    args = (x0, sc.flow_field()(x0[:2]), ctrl.reference(x0), F_PREV, float(x0[2]))
    res = problem.converged.solve(*args, warm=False)
    out = problem.iterate(np.concatenate([res.u[1:], res.u[-1:]]), *args, planes=res.half_planes)
    assert "converged" in out.native_status and out.status is SolveStatus.OPTIMAL
    assert out.iterations < problem.iterations
    assert out.cost == pytest.approx(res.cost, rel=1e-6)
    np.testing.assert_allclose(out.u, res.u, atol=1e-3)
    short = problem.iterate(np.zeros_like(res.u), *args, iterations=1)
    assert "no convergence in 1 SQP steps" in short.native_status and short.found
    if res.half_planes is None:  # the same problem (a waterway's planes are chosen again at the seed)
        assert short.cost == pytest.approx(res.cost, rel=1e-6)


def test_solve_starts_converged_then_iterates_and_falls_back_when_its_qp_fails(paper):
    """The closed-loop entry: the first solve is IPOPT's, the next the iterations' from its shifted answer, a
    reset starts over; a QP daqp cannot solve (every barrier tightened by 50 m) gives IPOPT's answer, which
    says why."""
    ctrl = _controller(paper, "rmpc-cbf")
    problem = ctrl.problem
    x0 = np.array(CASES[3][3])
    args = (x0, paper.flow_field()(x0[:2]), ctrl.reference(x0), F_PREV, float(x0[2]))
    assert not problem.has_warm_start
    first = problem.solve(*args)
    assert "SQP step" not in first.native_status and first.found and problem.has_warm_start
    second = problem.solve(*args)
    assert second.native_status.startswith(f"{problem.iterations} SQP step(s)") and second.found
    problem.reset()
    assert not problem.has_warm_start and "SQP step" not in problem.solve(*args).native_status
    problem.solve(*args)
    tight = problem.solve(*args[:5], np.full(problem.layout.n_barriers, 50.0))
    assert "(after the iterations: daqp exitflag" in tight.native_status and not tight.found


def test_the_qp_data_match_finite_differences(solved):
    """The linearized barrier rows and epigraph rows against central differences of the nonlinear ones."""
    ctrl, res, args, forecast = solved
    problem = ctrl.problem
    x0, w, ref, F_prev, psi_prev = args
    traffic = np.zeros(0) if problem.converged.traffic is None else problem.converged.traffic.values(forecast)
    planes = np.zeros(0) if res.half_planes is None else res.half_planes
    step = _Step(x0, w, np.tile(w, (problem.N, 1)), ref, F_prev, psi_prev, np.zeros(problem.layout.n_barriers),
                 planes, traffic)
    U = res.u + np.random.default_rng(3).uniform(-0.3, 0.3, res.u.shape)

    def values(V):
        preds = problem._predictions(step, V)
        rows = problem._barrier_rows(step, preds, jacobian=False)[0].ravel()
        cost, q = problem._cost(step, preds, jacobian=False)[:2]
        smooth = cost - (q.max(axis=1).sum() if problem.points is not None else 0.0)  # the QP's linear term's
        return np.concatenate([rows, q.ravel(), [smooth]])

    preds = problem._predictions(step, U)
    G = problem._barrier_rows(step, preds, jacobian=True)[1]
    _, _, _, f, (E_A, _) = problem._cost(step, preds, jacobian=True)
    n_u = U.size
    # the epigraph rows are -g^T delta + t (mpc-cbf has none: its q carries no row)
    J = np.vstack([G, -E_A[:, :n_u]]) if len(E_A) else G
    eps = 1e-6
    J_fd = np.empty((len(values(U)), n_u))
    for j in range(n_u):
        d = np.zeros(n_u)
        d[j] = eps
        J_fd[:, j] = (values(U + d.reshape(U.shape)) - values(U - d.reshape(U.shape))) / (2 * eps)
    np.testing.assert_allclose(J, J_fd[:len(J)], atol=1e-6 * max(1.0, np.abs(J).max()))
    np.testing.assert_allclose(f, J_fd[-1], atol=1e-5 * max(1.0, np.abs(f).max()))  # the cost's gradient


@pytest.mark.parametrize("field, value", [("method", "fast"), ("method", "RTI"), ("rti_iterations", 0),
                                          ("rti_iterations", 1.5)])
def test_bad_settings_are_config_errors(paper, field, value):
    with pytest.raises(ConfigError, match=f"controller.{field}"):
        dataclasses.replace(paper.controller, **{field: value})


@pytest.mark.slow
def test_closed_loop_rmpc_cbf_by_iterations_is_safe(paper):
    """Past the first two obstacles, estimator on: the true trajectory keeps every barrier."""
    sc = no_budget(paper)
    sc = sc.replace(controller=dataclasses.replace(sc.controller, method="rti"))
    res = simulate(sc, mode="rmpc-cbf", t_max=30.0)
    assert res.x[-1, 0] > 12.0
    assert res.h.min() >= 0.0, res.summary()
