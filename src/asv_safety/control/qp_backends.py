"""QP backends and their registry (``backend=`` strings).

- ``"qpsolvers:<name>"``: through qpsolvers (``daqp``, ``osqp``, ``proxqp``,
  ``piqp``, ``quadprog``, ``clarabel``, ...), with tight tolerances;
- ``"osqp"``: OSQP's own API, set up once and then ``update``-d and warm-started;
- ``"cvxpy"`` / ``"cvxpy:<SOLVER>"``: one cvxpy problem built with Parameters
  (DPP, checked) and re-solved, by OSQP unless another solver is named.

Every adapter maps its native status through a ``STATUS_MAP`` (unknown codes
become ``SOLVER_ERROR``), returns NaN primal values when no solution is found,
and raises :class:`~asv_safety.errors.SolverError` only on a crash.
"""

from __future__ import annotations

import importlib.util
import time
from typing import Any

import numpy as np

from ..errors import BackendNotFound, SolverError
from .base import SolveStatus
from .qp import SOLVER_SETTINGS, QpBackend, QpProblem, QpSolution, nan_solution

__all__ = ["DaqpBackend", "QpsolversBackend", "OsqpBackend", "CvxpyBackend", "available_backends", "make_backend",
           "exact_reference_backend"]


DAQP_STATUS_MAP = {1: SolveStatus.OPTIMAL, 2: SolveStatus.OPTIMAL_INACCURATE, -1: SolveStatus.INFEASIBLE,
                   -2: SolveStatus.MAX_ITER, -3: SolveStatus.INFEASIBLE, -4: SolveStatus.MAX_ITER,
                   -5: SolveStatus.SOLVER_ERROR, -6: SolveStatus.SOLVER_ERROR}
"""daqp's ``exitflag`` -> :class:`SolveStatus` (1 optimal, 2 soft optimal, -1 infeasible, -2 cycling,
-3 unbounded, -4 iteration limit, -5 non-convex, -6 initial working set overdetermined)."""


class DaqpBackend:
    """daqp (a dual active-set solver) called directly: the hot path of the filter.

    The box bounds are daqp's simple bounds; the rows ``G z <= h`` its general constraints.
    """

    name = "daqp"

    def __init__(self, **settings: Any) -> None:
        import daqp  # noqa: F401  (import check)

        self.settings = {"primal_tol": 1e-8, **settings}

    def solve(self, problem: QpProblem, initvals: np.ndarray | None = None) -> QpSolution:
        """One daqp call; infinite bounds are passed as daqp's 1e30."""
        import daqp

        n, m = problem.n, problem.m
        big = 1e30
        upper = np.concatenate([np.minimum(problem.ub, big), problem.h])
        lower = np.concatenate([np.maximum(problem.lb, -big), np.full(m, -big)])
        t0 = time.perf_counter()
        try:
            x, _, flag, info = daqp.solve(np.ascontiguousarray(problem.P), np.ascontiguousarray(problem.q),
                                          np.ascontiguousarray(problem.G), upper, lower,
                                          np.zeros(n + m, dtype=np.int32), **self.settings)
        except Exception as exc:  # adapter boundary: a crash of the third-party solver becomes ours
            raise SolverError(f"daqp crashed: {exc}") from exc
        elapsed = time.perf_counter() - t0
        status = DAQP_STATUS_MAP.get(int(flag), SolveStatus.SOLVER_ERROR)
        if status not in (SolveStatus.OPTIMAL, SolveStatus.OPTIMAL_INACCURATE):
            return nan_solution(problem, status, f"exitflag {flag}", elapsed, self.name)
        lam = np.asarray(info.get("lam", np.zeros(n + m)), dtype=float)
        return QpSolution(np.asarray(x, dtype=float), np.maximum(lam[n:], 0.0) if m else np.zeros(0), lam[:n],
                          status, f"exitflag {flag}", elapsed, self.name, int(info.get("iterations", -1)))


# -- qpsolvers ----------------------------------------------------------------------------
class QpsolversBackend:
    """Any solver qpsolvers knows, with the tight settings of :data:`SOLVER_SETTINGS`."""

    def __init__(self, solver: str, **settings: Any) -> None:
        import qpsolvers

        if solver not in qpsolvers.available_solvers:
            raise BackendNotFound(_not_found_message(f"qpsolvers:{solver}"))
        self.solver = solver
        self.name = f"qpsolvers:{solver}"
        self.settings = {**SOLVER_SETTINGS.get(solver, {}), **settings}

    def solve(self, problem: QpProblem, initvals: np.ndarray | None = None) -> QpSolution:
        """Solve through ``qpsolvers.solve_problem``."""
        import qpsolvers

        qp = qpsolvers.Problem(problem.P, problem.q, problem.G if problem.m else None,
                               problem.h if problem.m else None, None, None, problem.lb, problem.ub)
        t0 = time.perf_counter()
        try:
            sol = qpsolvers.solve_problem(qp, solver=self.solver, initvals=initvals, **self.settings)
        except Exception as exc:  # adapter boundary: any crash of the third-party solver becomes ours
            raise SolverError(f"{self.name} crashed: {exc}") from exc
        elapsed = time.perf_counter() - t0
        if not sol.found or sol.x is None:
            return nan_solution(problem, SolveStatus.INFEASIBLE, "not found", elapsed, self.name)
        z = np.zeros(problem.m) if sol.z is None else np.asarray(sol.z, dtype=float)
        z_box = np.zeros(problem.n) if sol.z_box is None else np.asarray(sol.z_box, dtype=float)
        return QpSolution(np.asarray(sol.x, dtype=float), z, z_box, SolveStatus.OPTIMAL, "found", elapsed, self.name)


# -- OSQP, set up once --------------------------------------------------------------------
OSQP_STATUS_MAP = {
    1: SolveStatus.OPTIMAL,
    2: SolveStatus.OPTIMAL_INACCURATE,
    3: SolveStatus.INFEASIBLE,
    4: SolveStatus.INFEASIBLE,
    5: SolveStatus.INFEASIBLE,
    6: SolveStatus.INFEASIBLE,
    7: SolveStatus.MAX_ITER,
    8: SolveStatus.TIME_LIMIT,
}
"""OSQP ``status_val`` -> :class:`SolveStatus` (unknown values: ``SOLVER_ERROR``)."""


class OsqpBackend:
    """OSQP through its own API: ``setup`` once, then ``update(q, l, u, Ax)`` and warm start.

    The constraint matrix ``[G; I]`` keeps a dense sparsity pattern, so any new
    ``G`` of the same shape is an ``update(Ax=...)``. ``P`` must not change.
    """

    name = "osqp"

    def __init__(self, **settings: Any) -> None:
        import osqp  # noqa: F401  (import check)

        self.settings = {**SOLVER_SETTINGS["osqp"], "verbose": False, "warm_starting": True, **settings}
        self._solver: Any = None
        self._shape: tuple[int, int] | None = None
        self._P: np.ndarray | None = None

    @staticmethod
    def _ax(G: np.ndarray) -> np.ndarray:
        # column-major data of the dense block G stacked over the identity
        n = G.shape[1]
        return np.vstack([G, np.ones((1, n))]).ravel(order="F")

    def _setup(self, problem: QpProblem) -> None:
        import osqp
        import scipy.sparse as sp

        m, n = problem.m, problem.n
        rows = np.concatenate([np.tile(np.arange(m), n).reshape(n, m), (m + np.arange(n))[:, None]], axis=1).ravel()
        indptr = np.arange(0, (m + 1) * n + 1, m + 1)
        A = sp.csc_matrix((self._ax(problem.G), rows, indptr), shape=(m + n, n))
        solver = osqp.OSQP()
        solver.setup(sp.triu(sp.csc_matrix(problem.P), format="csc"), problem.q, A,
                     np.concatenate([np.full(m, -np.inf), problem.lb]), np.concatenate([problem.h, problem.ub]),
                     **self.settings)
        self._solver, self._shape, self._P = solver, (m, n), problem.P.copy()

    def solve(self, problem: QpProblem, initvals: np.ndarray | None = None) -> QpSolution:
        """Set up on first use (or a new shape or ``P``), else update and warm-start."""
        t0 = time.perf_counter()
        try:
            if self._solver is None or self._shape != (problem.m, problem.n) or not np.array_equal(self._P, problem.P):
                self._setup(problem)
            else:
                self._solver.update(q=problem.q, l=np.concatenate([np.full(problem.m, -np.inf), problem.lb]),
                                    u=np.concatenate([problem.h, problem.ub]), Ax=self._ax(problem.G))
            if initvals is not None:
                self._solver.warm_start(x=initvals)
            res = self._solver.solve(raise_error=False)
        except Exception as exc:  # adapter boundary
            raise SolverError(f"osqp crashed: {exc}") from exc
        elapsed = time.perf_counter() - t0
        code = int(res.info.status_val)
        status = OSQP_STATUS_MAP.get(code, SolveStatus.SOLVER_ERROR)
        if status not in (SolveStatus.OPTIMAL, SolveStatus.OPTIMAL_INACCURATE):
            return nan_solution(problem, status, str(res.info.status), elapsed, self.name)
        y = np.asarray(res.y, dtype=float)
        return QpSolution(np.asarray(res.x, dtype=float), y[: problem.m], y[problem.m:], status, str(res.info.status),
                          elapsed, self.name, int(res.info.iter))


# -- cvxpy, built once with Parameters ------------------------------------------------------
CVXPY_STATUS_MAP = {
    "optimal": SolveStatus.OPTIMAL,
    "optimal_inaccurate": SolveStatus.OPTIMAL_INACCURATE,
    "infeasible": SolveStatus.INFEASIBLE,
    "infeasible_inaccurate": SolveStatus.INFEASIBLE,
    "unbounded": SolveStatus.INFEASIBLE,
    "unbounded_inaccurate": SolveStatus.INFEASIBLE,
    "user_limit": SolveStatus.MAX_ITER,
}
"""cvxpy ``problem.status`` -> :class:`SolveStatus` (unknown: ``SOLVER_ERROR``)."""


class CvxpyBackend:
    """cvxpy problems with Parameters ``q, G, h, lb, ub`` (DPP), built once and re-solved.

    ``P`` enters as the constant factor ``L`` of ``P = L L'``. Only finite
    bounds become constraints, so one problem is built per pattern of finite
    bounds (the filter has two: hard and relaxed first step) and per ``P``;
    each is built on first use and then only re-solved.
    """

    def __init__(self, solver: str = "OSQP", **settings: Any) -> None:
        import cvxpy as cp

        if solver not in cp.installed_solvers():
            raise BackendNotFound(_not_found_message(f"cvxpy:{solver}"))
        self.solver = solver
        self.name = "cvxpy" if solver == "OSQP" else f"cvxpy:{solver}"
        self.settings = {**SOLVER_SETTINGS.get(solver.lower(), {}), **settings}
        self._built: dict[tuple[Any, ...], dict[str, Any]] = {}
        self.problem: Any = None

    @staticmethod
    def _key(problem: QpProblem) -> tuple[Any, ...]:
        return (problem.n, problem.m, problem.P.tobytes(), np.isfinite(problem.lb).tobytes(),
                np.isfinite(problem.ub).tobytes())

    def build(self, problem: QpProblem) -> dict[str, Any]:
        """Build the parametric problem for this ``P``, these shapes and this bound pattern."""
        import cvxpy as cp

        n, m = problem.n, problem.m
        evals, evecs = np.linalg.eigh(0.5 * (problem.P + problem.P.T))
        L = evecs * np.sqrt(np.maximum(evals, 0.0))
        x = cp.Variable(n, name="z")
        ilb, iub = np.flatnonzero(np.isfinite(problem.lb)), np.flatnonzero(np.isfinite(problem.ub))
        par = {"q": cp.Parameter(n, name="q"), "G": cp.Parameter((m, n), name="G"), "h": cp.Parameter(m, name="h"),
               "lb": cp.Parameter(len(ilb), name="lb"), "ub": cp.Parameter(len(iub), name="ub")}
        cons = {"G": par["G"] @ x <= par["h"]} if m else {}
        if len(ilb):
            cons["lb"] = x[ilb] >= par["lb"]
        if len(iub):
            cons["ub"] = x[iub] <= par["ub"]
        prob = cp.Problem(cp.Minimize(0.5 * cp.sum_squares(L.T @ x) + par["q"] @ x), list(cons.values()))
        if not prob.is_dpp():
            raise SolverError("internal: the cvxpy QP is not DPP")
        built = {"problem": prob, "x": x, "par": par, "cons": cons, "ilb": ilb, "iub": iub}
        self._built[self._key(problem)] = built
        return built

    def solve(self, problem: QpProblem, initvals: np.ndarray | None = None) -> QpSolution:
        """Set the Parameters of the matching built problem and re-solve it."""
        import cvxpy as cp

        b = self._built.get(self._key(problem)) or self.build(problem)
        par, self.problem = b["par"], b["problem"]
        par["q"].value = problem.q
        if problem.m:
            par["G"].value = problem.G
            par["h"].value = problem.h
        if len(b["ilb"]):
            par["lb"].value = problem.lb[b["ilb"]]
        if len(b["iub"]):
            par["ub"].value = problem.ub[b["iub"]]
        t0 = time.perf_counter()
        try:
            self.problem.solve(solver=self.solver, warm_start=True, **self.settings)
        except cp.error.SolverError as exc:
            raise SolverError(f"{self.name} crashed: {exc}") from exc
        elapsed = time.perf_counter() - t0
        status = CVXPY_STATUS_MAP.get(str(self.problem.status), SolveStatus.SOLVER_ERROR)
        if status not in (SolveStatus.OPTIMAL, SolveStatus.OPTIMAL_INACCURATE) or b["x"].value is None:
            return nan_solution(problem, status, str(self.problem.status), elapsed, self.name)
        cons = b["cons"]
        z = np.asarray(cons["G"].dual_value, dtype=float) if problem.m else np.zeros(0)
        z_box = np.zeros(problem.n)
        if "ub" in cons:
            z_box[b["iub"]] += np.asarray(cons["ub"].dual_value, dtype=float)
        if "lb" in cons:
            z_box[b["ilb"]] -= np.asarray(cons["lb"].dual_value, dtype=float)
        return QpSolution(np.asarray(b["x"].value, dtype=float), z, z_box, status, str(self.problem.status), elapsed,
                          self.name)


# -- registry -------------------------------------------------------------------------------
def available_backends() -> list[str]:
    """Backend strings usable on this installation."""
    out: list[str] = []
    if importlib.util.find_spec("daqp") is not None:
        out.append("daqp")
    if importlib.util.find_spec("qpsolvers") is not None:
        import qpsolvers

        out += [f"qpsolvers:{s}" for s in qpsolvers.available_solvers]
    if importlib.util.find_spec("osqp") is not None:
        out.append("osqp")
    if importlib.util.find_spec("cvxpy") is not None:
        import cvxpy as cp

        out += ["cvxpy"] + [f"cvxpy:{s}" for s in cp.installed_solvers() if s != "OSQP"]
    return out


def _not_found_message(name: str) -> str:
    return (f"QP backend {name!r} is not available; installed: {', '.join(available_backends())}. "
            "More solvers: pip install 'asv_safety[solvers]'")


def make_backend(name: str, **settings: Any) -> QpBackend:
    """Backend from its string (see the module docstring).

    Raises
    ------
    BackendNotFound
        For an unknown or uninstalled backend (the message lists the installed ones).
    """
    if name == "daqp":
        return DaqpBackend(**settings)
    if name == "osqp":
        return OsqpBackend(**settings)
    if name == "cvxpy":
        return CvxpyBackend("OSQP", **settings)
    if name.startswith("cvxpy:"):
        return CvxpyBackend(name.split(":", 1)[1], **settings)
    if name.startswith("qpsolvers:"):
        return QpsolversBackend(name.split(":", 1)[1], **settings)
    raise BackendNotFound(_not_found_message(name))


def exact_reference_backend() -> QpBackend:
    """An exact active-set solver (daqp, else quadprog) for comparisons."""
    for name in ("qpsolvers:daqp", "qpsolvers:quadprog"):
        try:
            return make_backend(name)
        except BackendNotFound:
            continue
    raise BackendNotFound(_not_found_message("qpsolvers:daqp"))
