"""The nominal tracking MPC by real-time iterations against the converged NLP it replaces."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from asv_safety import SolveStatus, make_controller
from asv_safety.control.arrival import ArrivalProblem
from asv_safety.control.rti import RtiProblem

from .conftest import no_budget

X0 = np.array([2.0, 2.6, 0.2, 0.3, 0.02, 0.01])
W = np.array([0.6, -0.9])
GAUSS_NEWTON = "2 Gauss-Newton step(s)"  # the status of an answer of the iterations, not of the fallback


def _nominal(paper, nominal="rti", iterations=2):
    """The filter's nominal, with one weighting to the end (its arrival weights have their own tests)."""
    sc = no_budget(paper)
    sc = sc.replace(filter=dataclasses.replace(sc.filter, nominal=nominal, rti_iterations=iterations, arrival_Q=None))
    return make_controller(sc, "filter").nominal


@pytest.fixture(scope="module")
def rti(paper):
    return _nominal(paper)


def _point(ctrl, x=X0):
    ref = ctrl.reference(x)
    return ref, np.array([1.0, -0.5, 0.3]), float(x[2])


def test_the_filter_nominal_is_the_converged_sqp_by_default_and_the_rti_on_request(paper, rti):
    assert isinstance(rti.problem, RtiProblem)
    assert paper.filter.nominal == "converged"
    default = make_controller(no_budget(paper), "filter").nominal.problem
    assert isinstance(default, ArrivalProblem)  # the route's weights, then the arrival's
    assert not isinstance(default.cruise, RtiProblem) and not isinstance(default.arrival, RtiProblem)
    on_request = make_controller(no_budget(paper.replace(filter=dataclasses.replace(paper.filter, nominal="rti"))),
                                 "filter").nominal.problem
    assert isinstance(on_request.cruise, RtiProblem) and isinstance(on_request.arrival, RtiProblem)


def test_the_residuals_sum_to_the_nlp_cost_at_its_optimum(rti):
    """Same cost as the converged NLP: ``r @ r`` at the NLP's inputs equals its objective."""
    problem = rti.problem
    ref, F_prev, psi_prev = _point(rti)
    res = problem.converged.solve(X0, W, ref, F_prev, psi_prev, warm=False)
    assert res.status is SolveStatus.OPTIMAL
    lin = problem.prediction(X0, res.u, None, np.tile(W, (problem.N, 1)))
    r, _ = problem.residuals(lin, ref, F_prev, psi_prev, W, jacobian=False)
    np.testing.assert_allclose(lin.X, res.x, atol=1e-6)
    assert r @ r == pytest.approx(res.cost, rel=1e-6)


def test_the_residual_jacobian_matches_finite_differences(rti):
    problem = rti.problem
    ref, F_prev, psi_prev = _point(rti)
    rng = np.random.default_rng(4)
    U = rng.uniform(-3.0, 3.0, (problem.N, 3))
    Ws = np.tile(W, (problem.N, 1))
    r0, J = problem.residuals(problem.prediction(X0, U, None, Ws), ref, F_prev, psi_prev, W)
    eps = 1e-6
    J_fd = np.empty_like(J)
    for j in range(U.size):
        dU = np.zeros(U.size)
        dU[j] = eps
        up = problem.residuals(problem.prediction(X0, U + dU.reshape(U.shape), None, Ws), ref, F_prev, psi_prev, W,
                               jacobian=False)[0]
        dn = problem.residuals(problem.prediction(X0, U - dU.reshape(U.shape), None, Ws), ref, F_prev, psi_prev, W,
                               jacobian=False)[0]
        J_fd[:, j] = (up - dn) / (2 * eps)
    np.testing.assert_allclose(J, J_fd, atol=1e-6 * max(1.0, np.abs(J).max()))


@pytest.mark.parametrize("per_stage_flows", [False, True])
def test_iterations_from_a_perturbed_optimum_reach_it_and_keep_the_bounds(paper, rti, per_stage_flows):
    """Gauss-Newton converges to the NLP's optimum, with inputs at their bounds where it has them, under
    the flow held or one flow per stage."""
    problem = rti.problem
    ref, F_prev, psi_prev = _point(rti)
    ref = ref.copy()
    ref[:, 3] = 1.5  # a surge no thrust reaches: the optimum holds the surge thrusters at their bound
    ahead = W + np.linspace(0.0, 0.6, problem.N)[:, None] * np.array([1.0, 0.5]) if per_stage_flows else None
    best = problem.converged.solve(X0, W, ref, F_prev, psi_prev, warm=False, flow_ahead=ahead)
    assert best.found
    lo, hi = np.asarray(paper.controller.u_min), np.asarray(paper.controller.u_max)
    assert np.any(np.isclose(best.u, hi, atol=1e-6) | np.isclose(best.u, lo, atol=1e-6))
    rng = np.random.default_rng(5)
    start = np.clip(best.u + rng.normal(0.0, 0.5, best.u.shape), lo, hi)
    # the last answer is one step back: the solve shifts it; shift the start forward by one to land on it
    problem._last = (best.x, np.vstack([start[:1], start[:-1]]))
    problem.iterations = 6
    try:
        res = problem.solve(X0, W, ref, F_prev, psi_prev, flow_ahead=ahead)
    finally:
        problem.iterations = 2
        problem.reset()
    assert res.status is SolveStatus.OPTIMAL and res.native_status == "6 Gauss-Newton step(s)"
    assert np.all(res.u >= lo - 1e-9) and np.all(res.u <= hi + 1e-9)
    assert res.cost == pytest.approx(best.cost, rel=1e-6)
    np.testing.assert_allclose(res.u, best.u, atol=1e-3)


def test_closed_loop_costs_stay_near_the_converged_optimum(paper):
    """Side by side on the same states: the RTI's answer costs at most 0.1 % more than the optimum."""
    rti, conv = _nominal(paper), _nominal(paper, "converged")
    x, w = X0.copy(), W.copy()
    excess = []
    for _ in range(25):
        a, b = rti.optimize(x, w), conv.optimize(x, w)
        assert a.found and b.found
        assert a.native_status == GAUSS_NEWTON or not excess  # the first step is the converged solve
        excess.append((a.cost - b.cost) / b.cost)
        F = b.u[0]
        rti.commit(x, F)
        conv.commit(x, F)
        x = rti.model.step(x, F, w, paper.controller.dt)
    assert max(excess) < 2e-4 and np.median(excess) < 3e-5
    assert min(excess) > -1e-6  # never below the optimum (beyond its tolerance)


def test_the_first_step_and_a_failed_qp_fall_back_to_the_converged_solve(rti, monkeypatch):
    problem = rti.problem
    problem.reset()
    ref, F_prev, psi_prev = _point(rti)
    first = problem.solve(X0, W, ref, F_prev, psi_prev)
    assert first.found and first.native_status != GAUSS_NEWTON  # the SQP's own status
    second = problem.solve(X0, W, ref, F_prev, psi_prev)
    assert second.native_status == GAUSS_NEWTON
    seeded = []
    real_seed = problem.converged.seed
    monkeypatch.setattr(problem.converged, "seed", lambda X, U: (seeded.append(U.copy()), real_seed(X, U)))
    monkeypatch.setattr(problem, "_box_qp", lambda H, f, u: (None, -3))
    third = problem.solve(X0, W, ref, F_prev, psi_prev)
    assert third.found and third.native_status.endswith("(after the RTI: daqp exitflag -3)")
    assert len(seeded) == 1 and np.array_equal(seeded[0], second.u)  # it starts where the iterations were
    assert problem.has_warm_start  # the converged answer is the next start
    problem.reset()


def test_a_constrained_problem_is_refused(paper):
    mpc_cbf = make_controller(no_budget(paper), "mpc-cbf")
    with pytest.raises(ValueError, match="unconstrained"):
        RtiProblem(mpc_cbf.model, paper.controller, mpc_cbf.problem)
