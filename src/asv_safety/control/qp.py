r"""Quadratic programs: the problem, its solution and the backend protocol.

Every backend solves the same problem

.. math::

    \min_z \tfrac12 z^\top P z + q^\top z \quad\text{s.t.}\quad G z \le h,\quad lb \le z \le ub

and returns a :class:`QpSolution` whose status is mapped from the backend's
native code (unknown codes become ``SOLVER_ERROR``). A crashed solver raises
:class:`~asv_safety.errors.SolverError`; an infeasible problem is a status.

The backends themselves and their registry are in
:mod:`asv_safety.control.qp_backends`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from ..errors import DimensionError
from .base import SolveStatus

__all__ = ["QpProblem", "QpSolution", "QpBackend", "SOLVER_SETTINGS", "nan_solution"]

SOLVER_SETTINGS: dict[str, dict[str, Any]] = {
    "osqp": {"eps_abs": 1e-8, "eps_rel": 1e-8, "eps_prim_inf": 1e-9, "eps_dual_inf": 1e-9, "polishing": True,
             "max_iter": 200000},
    "proxqp": {"eps_abs": 1e-9, "eps_rel": 0.0},
    "piqp": {"eps_abs": 1e-9, "eps_rel": 1e-10, "eps_duality_gap_abs": 1e-10, "eps_duality_gap_rel": 1e-10},
    "clarabel": {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10, "tol_ktratio": 1e-8},
    "scs": {"eps_abs": 1e-9, "eps_rel": 1e-9},
}
"""Tolerances used whenever an answer is compared (first-order solvers made tight)."""


@dataclass(frozen=True)
class QpProblem:
    """A convex QP in the form above.

    Parameters
    ----------
    P : ndarray, shape (n, n)
        Symmetric positive semi-definite.
    q : ndarray, shape (n,)
    G : ndarray, shape (m, n)
    h : ndarray, shape (m,)
    lb, ub : ndarray, shape (n,)
        Box bounds (may be infinite).
    """

    P: np.ndarray
    q: np.ndarray
    G: np.ndarray
    h: np.ndarray
    lb: np.ndarray
    ub: np.ndarray

    def __post_init__(self) -> None:
        n = self.q.shape[0]
        if self.P.shape != (n, n):
            raise DimensionError(f"P must have shape ({n}, {n}), got {self.P.shape}")
        if self.G.ndim != 2 or self.G.shape[1] != n or self.h.shape != (self.G.shape[0],):
            raise DimensionError(f"G must be (m, {n}) and h (m,), got {self.G.shape} and {self.h.shape}")
        if self.lb.shape != (n,) or self.ub.shape != (n,):
            raise DimensionError("lb and ub must have shape (n,)")
        for name in ("P", "q", "G", "h"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise DimensionError(f"QP data {name} must be finite")

    @property
    def n(self) -> int:
        """Number of variables."""
        return self.q.shape[0]

    @property
    def m(self) -> int:
        """Number of inequality rows."""
        return self.G.shape[0]

    def objective(self, x: np.ndarray) -> float:
        """``x' P x / 2 + q' x``."""
        return float(0.5 * x @ self.P @ x + self.q @ x)

    def primal_residual(self, x: np.ndarray) -> float:
        """Largest violation of ``G x <= h`` and of the box."""
        r = [np.max(self.G @ x - self.h, initial=0.0), np.max(self.lb - x, initial=0.0),
             np.max(x - self.ub, initial=0.0)]
        return float(max(0.0, *r))

    def dual_residual(self, x: np.ndarray, z: np.ndarray, z_box: np.ndarray) -> float:
        """Stationarity ``|P x + q + G' z + z_box|_inf``."""
        return float(np.max(np.abs(self.P @ x + self.q + self.G.T @ z + z_box), initial=0.0))

    def complementarity(self, x: np.ndarray, z: np.ndarray, z_box: np.ndarray) -> float:
        """``max |z_i (G x - h)_i|`` and the same for the active box sides; also dual sign errors."""
        c = [np.max(np.abs(z * (self.G @ x - self.h)), initial=0.0), np.max(-z, initial=0.0)]
        up, lo = np.maximum(z_box, 0.0), np.maximum(-z_box, 0.0)
        fin_u, fin_l = np.isfinite(self.ub), np.isfinite(self.lb)
        c.append(np.max(np.abs(up[fin_u] * (x - self.ub)[fin_u]), initial=0.0))
        c.append(np.max(np.abs(lo[fin_l] * (self.lb - x)[fin_l]), initial=0.0))
        c.append(np.max(up[~fin_u], initial=0.0))
        c.append(np.max(lo[~fin_l], initial=0.0))
        return float(max(c))


@dataclass(frozen=True)
class QpSolution:
    """What a backend returns.

    Attributes
    ----------
    x : ndarray, shape (n,)
        Primal solution (NaN when none was found).
    z : ndarray, shape (m,)
        Multipliers of ``G x <= h`` (>= 0).
    z_box : ndarray, shape (n,)
        Multipliers of the box: > 0 on an active upper bound, < 0 on a lower one.
    status : SolveStatus
    native_status : str
    solve_time : float
        Wall time of the call (s).
    backend : str
    """

    x: np.ndarray
    z: np.ndarray
    z_box: np.ndarray
    status: SolveStatus
    native_status: str
    solve_time: float
    backend: str
    iterations: int = -1

    @property
    def found(self) -> bool:
        """A finite solution with a solution status."""
        return self.status in (SolveStatus.OPTIMAL, SolveStatus.OPTIMAL_INACCURATE) and bool(
            np.all(np.isfinite(self.x)))


class QpBackend(Protocol):
    """``solve(problem, initvals=None) -> QpSolution``."""

    name: str

    def solve(self, problem: QpProblem, initvals: np.ndarray | None = None) -> QpSolution:
        """Solve ``problem`` (optionally warm-started at ``initvals``)."""


def nan_solution(problem: QpProblem, status: SolveStatus, native: str, elapsed: float, name: str) -> QpSolution:
    """The solution object of a failed solve: NaN primal values, zero multipliers."""
    return QpSolution(np.full(problem.n, np.nan), np.zeros(problem.m), np.zeros(problem.n), status, native,
                      elapsed, name)


