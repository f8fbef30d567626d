"""QP backends: agreement with an exact active-set reference, KKT residuals, registry."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from asv_safety import BackendNotFound, make_controller
from asv_safety.control.qp_backends import CvxpyBackend, available_backends, exact_reference_backend, make_backend

WANTED = ["daqp", "qpsolvers:daqp", "qpsolvers:osqp", "qpsolvers:proxqp", "qpsolvers:piqp", "qpsolvers:quadprog",
          "qpsolvers:clarabel", "osqp", "cvxpy", "cvxpy:CLARABEL"]
BACKENDS = [b for b in WANTED if b in available_backends()]


@pytest.fixture(scope="module")
def flt(paper):
    return make_controller(paper, "filter").filter


def _instance(flt, paper, seed, relaxed):
    """A certificate QP at a random state near the obstacles, with a random nominal sequence."""
    rng = np.random.default_rng(seed)
    o = paper.obstacles[rng.integers(len(paper.obstacles))]
    ang = rng.uniform(0, 2 * np.pi)
    dist = o.radius + paper.vessel.hull_radius + rng.uniform(0.1, 1.5)
    p = np.array(o.center) + dist * np.array([np.cos(ang), np.sin(ang)])
    p[1] = np.clip(p[1], 0.7, 4.3)
    x = np.concatenate([p, [rng.uniform(-0.5, 0.5)], rng.uniform([0.0, -0.1, -0.2], [0.4, 0.1, 0.2])])
    U = rng.uniform(-8, 8, (flt.N, 3))
    w = rng.uniform(-1, 1, 2)
    V, tail = flt.stop_here(x, w)
    lin = flt.linearize(x, V, tail.p_star, w, tail)
    rows = flt.rows(lin, w, np.full(len(flt.barriers), flt.settings.min_margin), None)
    return flt.problem(rows, U, np.concatenate([V.ravel(), tail.p_star]), relaxed)


def test_registry_lists_and_refuses(paper):
    assert {"daqp", "qpsolvers:daqp", "cvxpy", "osqp"} <= set(BACKENDS)
    with pytest.raises(BackendNotFound, match="installed: .*qpsolvers:daqp.*pip install"):
        make_backend("qpsolvers:nonexistent")
    with pytest.raises(BackendNotFound, match="not available"):
        make_backend("gurobi")


@pytest.mark.parametrize("backend", BACKENDS)
@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 10_000), relaxed=st.booleans())
def test_backend_matches_exact_reference_and_kkt(backend, seed, relaxed, flt, paper):
    # First-order (OSQP-based) and proximal (ProxQP's augmented Lagrangian) solvers cannot certify a nearly
    # infeasible hard-first-step problem the way an active-set method does; the filter then moves on to the
    # relaxed rung, which is always feasible.
    iterative = "osqp" in backend or "proxqp" in backend or backend == "cvxpy"
    if iterative:
        relaxed = True
    qp = _instance(flt, paper, seed, relaxed=relaxed)
    ref = exact_reference_backend().solve(qp)
    if not ref.found:  # a hard first step can be infeasible; the relaxed problem never is
        qp = _instance(flt, paper, seed, relaxed=True)
        ref = exact_reference_backend().solve(qp)
    sol = make_backend(backend).solve(qp)
    assert ref.found
    first_order = "osqp" in backend or backend == "cvxpy"
    if iterative and not sol.found:
        # the certificate QP is badly scaled for an iterative method (slack prices up to 1e7 beside a
        # hold-point weight of 1e-3): it may stop without an answer (ProxQP does on some relaxed draws, after
        # 10 s); that must be a status, with NaNs
        assert np.all(np.isnan(sol.x)) and sol.status.value != "optimal"
        return
    assert sol.found
    scale = 1.0 + np.max(np.abs(ref.x))
    n = 3 * flt.N
    np.testing.assert_allclose(sol.x[:n], ref.x[:n], atol=(1e-3 if first_order else 1e-4) * scale)
    # the hold point's move is weighted 1e-3 (it only makes the QP strictly convex in it): strong convexity
    # with modulus mu = 2e-3 bounds its error by sqrt(2 |f(x) - f(x*)| / mu), a few cm for a gap of 1e-6
    # (plus 1e-6 for the objective a first-order solver's primal residual is worth)
    gap = abs(qp.objective(sol.x) - qp.objective(ref.x)) + 1e-6
    np.testing.assert_allclose(sol.x[n:n + 2], ref.x[n:n + 2], atol=np.sqrt(2.0 * gap / 2e-3) + 1e-3)
    np.testing.assert_allclose(sol.x[n + 2:], ref.x[n + 2:], atol=(1e-3 if first_order else 1e-4) * scale)
    assert qp.primal_residual(sol.x) <= 1e-6 * scale
    assert qp.dual_residual(sol.x, sol.z, sol.z_box) <= 1e-4 * (1.0 + np.max(np.abs(qp.q)))
    assert qp.complementarity(sol.x, sol.z, sol.z_box) <= 1e-4 * (1.0 + np.max(np.abs(qp.q)))
    # the same optimal value (a convex QP has one), relative to its size
    assert qp.objective(sol.x) == pytest.approx(qp.objective(ref.x), rel=1e-5, abs=1e-5 * scale**2)


@pytest.mark.parametrize("backend", BACKENDS)
def test_infeasible_is_a_status_not_an_exception(backend, flt, paper):
    qp = _instance(flt, paper, 7, relaxed=False)
    # make the hard first step impossible: a row no input can satisfy
    row = np.zeros((1, qp.G.shape[1]))
    row[0, 0] = 1.0
    G = np.vstack([qp.G, row])
    h = np.concatenate([qp.h, [-100.0]])  # U_0[0] <= -100 contradicts U_0[0] >= -8
    bad = type(qp)(qp.P, qp.q, G, h, qp.lb, qp.ub)
    sol = make_backend(backend).solve(bad)
    assert not sol.found
    assert np.all(np.isnan(sol.x))


def _same_shape(qp, seed):
    """Another QP of the same structure: other nominal inputs and other row levels (the next step's)."""
    rng = np.random.default_rng(seed)
    return type(qp)(qp.P, qp.q + rng.normal(0.0, 1.0, qp.q.shape), qp.G, qp.h + rng.uniform(0.0, 0.05, qp.h.shape),
                    qp.lb, qp.ub)


def test_cvxpy_problem_is_dpp_and_built_once(flt, paper):
    # the number of certificate rows varies with what can bind; a problem is built per shape and re-solved
    # while the shape stays (the default daqp backend has no set-up at all)
    be = CvxpyBackend()
    qp1 = _instance(flt, paper, 1, True)
    be.solve(qp1)
    problem = be.problem
    assert problem.is_dpp()
    sol = be.solve(_same_shape(qp1, 0))
    assert be.problem is problem and sol.found  # re-solved, not rebuilt
    assert len(be._built) == 1


def test_native_osqp_is_set_up_once(flt, paper):
    be = make_backend("osqp")
    qp = _instance(flt, paper, 3, True)
    be.solve(qp)
    solver = be._solver
    sol = be.solve(_same_shape(qp, 1))
    assert be._solver is solver and sol.found
