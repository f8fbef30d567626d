"""A built NLP and its solve: solver options, native status maps, warm starts.

:class:`NlpProblem` wraps one CasADi ``nlpsol`` built by
:class:`~asv_safety.control.ocp.OcpBuilder`. It keeps the last solution and
multipliers, shifts them by one step for the next warm start, chooses the waterway's
half-planes at the hull circles' centres on that warm start (:mod:`~asv_safety.control.banks`), and returns an
:class:`MpcResult` whose status is mapped from the solver's native code
(unknown codes become ``SOLVER_ERROR``).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from ..model import NU, NX, CyberShipII
from ..traffic_forecast import TrafficForecast
from .banks import BankPlanes
from .base import SOLUTION_PRESENT, SolveStatus
from .traffic_ocp import TrafficParameters

__all__ = ["IPOPT_STATUS_MAP", "SQPMETHOD_STATUS_MAP", "MpcResult", "NlpLayout", "NlpProblem", "RowGraph",
           "nlp_options", "nlp_status"]

IPOPT_STATUS_MAP: dict[str, SolveStatus] = {
    "Solve_Succeeded": SolveStatus.OPTIMAL,
    "Solved_To_Acceptable_Level": SolveStatus.OPTIMAL_INACCURATE,
    "Infeasible_Problem_Detected": SolveStatus.INFEASIBLE,
    "Restoration_Failed": SolveStatus.INFEASIBLE,
    "Maximum_Iterations_Exceeded": SolveStatus.MAX_ITER,
    "Maximum_CpuTime_Exceeded": SolveStatus.TIME_LIMIT,
    "Maximum_WallTime_Exceeded": SolveStatus.TIME_LIMIT,
}
"""IPOPT's ``return_status`` -> :class:`SolveStatus`."""

SQPMETHOD_STATUS_MAP: dict[str, SolveStatus] = {
    "SUCCESS": SolveStatus.OPTIMAL,
    "MAX_ITER": SolveStatus.MAX_ITER,
    "Maximum_Iterations_Reached": SolveStatus.MAX_ITER,
    "Maximum_Iterations_Exceeded": SolveStatus.MAX_ITER,  # CasADi 3.6 and later
    "Search_Direction_Becomes_Too_Small": SolveStatus.OPTIMAL_INACCURATE,
}
"""CasADi sqpmethod's ``return_status`` -> :class:`SolveStatus`."""

_STATUS_MAPS = {"ipopt": IPOPT_STATUS_MAP, "sqpmethod": SQPMETHOD_STATUS_MAP}


def nlp_status(solver: str, stats: dict[str, Any]) -> SolveStatus:
    """Map CasADi ``solver.stats()`` of ``solver`` onto a :class:`SolveStatus`."""
    native = str(stats.get("return_status", ""))
    status = _STATUS_MAPS.get(solver, {}).get(native, SolveStatus.SOLVER_ERROR)
    if status is SolveStatus.SOLVER_ERROR and stats.get("success", False):
        status = SolveStatus.OPTIMAL
    return status


def nlp_options(solver: str, max_iter: int | None = None, max_wall_time: float | None = None) -> dict[str, Any]:
    """Quiet, warm-start-friendly options for ``ipopt`` (200 iterations) or ``sqpmethod`` (30).

    A warm-started SQP converges in a few iterations or not at all (it cycles where ``|u|`` is
    not differentiable, at rest), so its limit is low: the caller falls back quickly.

    Raises
    ------
    ValueError
        For another solver name (the controller settings only admit these two).
    """
    if max_iter is None:
        max_iter = 200 if solver == "ipopt" else 30
    if solver == "ipopt":
        extra = {} if max_wall_time is None else {"ipopt.max_wall_time": max_wall_time}
        return {**extra,
                "print_time": False,
                "ipopt.print_level": 0,
                "ipopt.sb": "yes",
                "ipopt.max_iter": max_iter,
                "ipopt.tol": 1e-8,
                "ipopt.acceptable_tol": 1e-5,
                "ipopt.warm_start_init_point": "yes",
                "ipopt.warm_start_bound_push": 1e-8,
                "ipopt.warm_start_mult_bound_push": 1e-8,
                "ipopt.mu_init": 1e-5,
                "ipopt.mu_strategy": "adaptive",
                }
    if solver == "sqpmethod":
        return {
            "print_time": False,
            "print_header": False,
            "print_iteration": False,
            "print_status": False,
            "qpsol": "qrqp",
            "qpsol_options": {"print_iter": False, "print_header": False, "error_on_fail": False},
            "max_iter": max_iter,
            "error_on_fail": False,
            "tol_pr": 1e-8,
            "tol_du": 1e-8,
        }
    raise ValueError(f"no NLP options for solver {solver!r}")


@dataclass(frozen=True)
class MpcResult:
    """Result of one NLP solve.

    Attributes
    ----------
    u : ndarray, shape (N, 3)
        Optimal thrust sequence.
    x : ndarray, shape (N+1, 6)
        Predicted states (nominal, with the flow estimate).
    cost : float
    status : SolveStatus
    native_status : str
    iterations : int
    solve_time : float
        Wall time of the solver call (s).
    constraint_values : ndarray, shape (n_predictions * N, n_barriers)
        Barrier constraint residuals along the prediction(s), nominal first
        (empty when no barrier is enforced); the waterway's is the least over its half-planes.
    half_planes : ndarray, shape (n_predictions, N, n_planes, 3), or None
        The waterway's half-planes ``(n_x, n_y, c)`` the solve used, step ``k`` constraining
        position ``k+1`` (``None`` when the problem has none).
    plane_values : ndarray, shape (n_predictions * N, n_planes)
        The residuals of their rows (empty without half-planes).
    """

    u: np.ndarray
    x: np.ndarray
    cost: float
    status: SolveStatus
    native_status: str
    iterations: int
    solve_time: float
    constraint_values: np.ndarray
    half_planes: np.ndarray | None = None
    plane_values: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 0)))

    @property
    def found(self) -> bool:
        """True when the solution may be applied."""
        return self.status in SOLUTION_PRESENT


@dataclass(frozen=True)
class NlpLayout:
    """Where each block sits in the NLP's variables ``z`` and constraints ``g``.

    ``z = [vec(X), vec(U), t (n_t), vec(X_v) per extra prediction]``;
    ``g = [equalities (n_eq), epigraph rows (n_epigraph), barrier rows (n_cbf)]``; the barrier
    rows are, per prediction and step, the symbolic barriers' (``n_circles`` times, once per hull
    circle) then ``n_planes`` half-plane rows of the waterway (the last of the ``n_barriers``; ``K``
    per hull circle), then ``n_traffic`` rows, one per traffic vessel.
    """

    N: int
    n_barriers: int
    n_z: int
    n_eq: int
    n_epigraph: int
    n_cbf: int
    n_t: int
    n_predictions: int
    n_planes: int = 0
    n_traffic: int = 0
    n_circles: int = 1

    def split(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``z`` -> X (N+1, 6), U (N, 3), t (n_t,), extra predictions (n_v, N+1, 6)."""
        N = self.N
        nX, nU = NX * (N + 1), NU * N
        X = z[:nX].reshape(N + 1, NX)
        U = z[nX:nX + nU].reshape(N, NU)
        t = z[nX + nU:nX + nU + self.n_t]
        Xv = z[nX + nU + self.n_t:].reshape(-1, N + 1, NX)
        return X, U, t, Xv

    def barrier_values(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Barrier rows ``g[n_eq + n_epigraph:]`` -> per barrier then per traffic vessel
        (n_predictions * N, n_barriers + n_traffic), and the half-plane rows (n_predictions * N, n_planes);
        the waterway's column is the least of its planes.
        """
        if not self.n_cbf:
            return np.zeros((self.N, 0)), np.zeros((0, 0))
        n_sym = self.n_barriers - (1 if self.n_planes else 0)
        w = n_sym * self.n_circles  # each symbolic barrier once per hull circle, circle-major
        g = rows.reshape(self.n_predictions * self.N, w + self.n_planes + self.n_traffic)
        planes = g[:, w:w + self.n_planes]
        water = [planes.min(axis=1)] if self.n_planes else []
        sym = g[:, :w].reshape(len(g), self.n_circles, n_sym).min(axis=1)  # a barrier's least circle
        return np.column_stack([sym, *water, g[:, w + self.n_planes:]]), planes


@dataclass(frozen=True)
class RowGraph:
    """The barrier rows ``g[n_eq + n_epigraph:]`` of an NLP as CasADi expressions, with the symbols they depend on.

    What other solvers of the same problem need (:mod:`~asv_safety.control.rti_ocp` linearizes them), so
    that the rows are written once, by :class:`~asv_safety.control.ocp.OcpBuilder`.

    Attributes
    ----------
    states : casadi.SX, shape (6 (N+1) n_predictions, 1)
        Every prediction's states, ``vec(X)`` each (state index fastest), nominal first.
    margin, planes, traffic : casadi.SX
        The barrier margins (n_barriers,), the waterway's half-plane parameters and the traffic's.
    rows : casadi.SX, shape (n_cbf, 1)
        The rows (``>= 0``), in the layout's order.
    """

    states: Any
    margin: Any
    planes: Any
    traffic: Any
    rows: Any


class NlpProblem:
    """A built NLP with its bounds and warm-start memory.

    Parameters
    ----------
    solver : casadi.Function
        The ``nlpsol`` (parameters ``[x0, w, vec(ref), F_prev, psi_prev, margin, planes]``).
    layout : NlpLayout
    solver_name : str
    model : CyberShipII
        For the cold initial guess (a zero-input rollout).
    dt : float
    u_min, u_max : sequence of float
    prediction_flows : sequence of ndarray
        The constant flow of each extra prediction.
    banks : BankPlanes, optional
        The waterway's half-plane parameters (the last parameters), chosen at every solve at the
        positions of the initial guess of each prediction.
    traffic : TrafficParameters, optional
        The traffic's parameters (the very last), set from the forecast of each solve.
    row_graph : RowGraph, optional
        The barrier rows' expressions (for another solver of the same problem).

    Attributes
    ----------
    epigraph_points : ndarray, shape (n_w, 2), or None
        The min-max epigraph's disturbance points (earth frame), set by
        :func:`~asv_safety.control.rmpc.build_rmpc_problem`; ``None`` without an epigraph.
    """

    def __init__(self, solver: ca.Function, layout: NlpLayout, solver_name: str, model: CyberShipII, dt: float,
                 u_min: Sequence[float], u_max: Sequence[float], prediction_flows: Sequence[np.ndarray],
                 banks: BankPlanes | None = None, traffic: TrafficParameters | None = None,
                 row_graph: RowGraph | None = None) -> None:
        self.solver, self.layout, self.solver_name, self.banks = solver, layout, solver_name, banks
        self.traffic, self.row_graph = traffic, row_graph
        self.epigraph_points: np.ndarray | None = None  # the min-max's disturbance points (rmpc modes set them)
        self.model, self.dt = model, dt
        self.prediction_flows = list(prediction_flows)
        L, N = layout, layout.N
        n_in = L.n_epigraph + L.n_cbf
        self.lbg = np.zeros(L.n_eq + n_in)
        self.ubg = np.concatenate([np.zeros(L.n_eq), np.full(n_in, np.inf)])
        nX, nU = NX * (N + 1), NU * N
        n_extra = L.n_z - nX - nU
        self.lbz = np.concatenate([np.full(nX, -np.inf), np.tile(u_min, N), np.full(n_extra, -np.inf)])
        self.ubz = np.concatenate([np.full(nX, np.inf), np.tile(u_max, N), np.full(n_extra, np.inf)])
        self.reset()

    def reset(self) -> None:
        """Forget the warm start."""
        self._z0: np.ndarray | None = None
        self._lam_g: np.ndarray | None = None
        self._lam_x: np.ndarray | None = None

    def seed(self, X: np.ndarray, U: np.ndarray) -> None:
        """Take states ``X`` (N+1, 6) and inputs ``U`` (N, 3) as the last solution, without multipliers (the
        next warm start shifts them; every extra prediction starts from ``X``, the epigraph from 0).
        """
        L = self.layout
        n_v = (L.n_z - NX * (L.N + 1) - NU * L.N - L.n_t) // (NX * (L.N + 1))
        X = np.asarray(X, dtype=float).reshape(L.N + 1, NX)
        self._z0 = np.concatenate([X.ravel(), np.asarray(U, dtype=float).ravel(), np.zeros(L.n_t),
                                   np.tile(X.ravel(), n_v)])
        self._lam_g = self._lam_x = None

    @property
    def has_warm_start(self) -> bool:
        """Whether a previous solution is stored."""
        return self._z0 is not None

    def initial_guess(self, x0: np.ndarray, w: np.ndarray, warm: bool = True) -> np.ndarray:
        """The shifted previous solution (``warm``), else a zero-input rollout per prediction."""
        N = self.layout.N
        shift = lambda a: np.concatenate([a[1:], a[-1:]], axis=0)  # noqa: E731
        if warm and self._z0 is not None:
            X, U, t, Xv = self.layout.split(self._z0)
            X, U, t = shift(X), shift(U), shift(t) if t.size else t
            X[0] = x0
            Xv = np.array([shift(xv) for xv in Xv]).reshape(Xv.shape)
            if Xv.size:
                Xv[:, 0] = x0
            return np.concatenate([X.ravel(), U.ravel(), t, Xv.ravel()])
        U = np.zeros((N, NU))

        def rollout(wk: np.ndarray) -> np.ndarray:
            Xr = np.tile(x0, (N + 1, 1))
            for k in range(N):
                Xr[k + 1] = self.model.step(Xr[k], U[k], wk, self.dt)
            return Xr

        X = rollout(w)
        Xv = [rollout(wv) for wv in self.prediction_flows]
        t = np.zeros(self.layout.n_t)
        return np.concatenate([X.ravel(), U.ravel(), t] + [xv.ravel() for xv in Xv])

    def solve(self, x0: np.ndarray, w: np.ndarray, ref: np.ndarray, F_prev: np.ndarray, psi_prev: float,
              margin: np.ndarray | None = None, warm: bool = True, forecast: TrafficForecast | None = None,
              traffic_margin: float = 0.0, flow_ahead: np.ndarray | None = None) -> MpcResult:
        """Solve the OCP once.

        Parameters
        ----------
        x0 : ndarray, shape (6,)
        w : ndarray, shape (2,)
            Flow estimate (held over the horizon unless ``flow_ahead`` is given).
        ref : ndarray, shape (N+1, 6)
        F_prev, psi_prev : ndarray, shape (3,), and float
            Input applied over the previous period and the heading then (``u~_{-1} = F_{-1} - w_F(psi_prev, w)``).
        margin : ndarray, shape (n_barriers,), optional
            Tightening subtracted from every barrier.
        warm : bool
            Start from the shifted previous solution and multipliers.
        forecast : TrafficForecast, optional
            The traffic now (its rows are off without one).
        traffic_margin : float
            A further clearance from every traffic vessel (m): the estimate's uncertainty.
        flow_ahead : ndarray, shape (N, 2), optional
            The flow over each stage of the nominal prediction (``w`` held when omitted).

        Returns
        -------
        MpcResult
        """
        L = self.layout
        z0 = self.initial_guess(x0, w, warm)
        planes = self.planes_at(z0)
        p = self.parameters(x0, w, ref, F_prev, psi_prev, margin, planes, forecast, traffic_margin, flow_ahead)
        args: dict[str, Any] = dict(x0=z0, p=p, lbx=self.lbz, ubx=self.ubz, lbg=self.lbg, ubg=self.ubg)
        if warm and self._lam_g is not None:
            args["lam_g0"] = self._lam_g
            args["lam_x0"] = self._lam_x
        t0 = time.perf_counter()
        sol = self.solver(**args)
        elapsed = time.perf_counter() - t0
        stats = self.solver.stats()
        status = nlp_status(self.solver_name, stats)
        z = np.array(sol["x"]).ravel()
        gval = np.array(sol["g"]).ravel()
        if not np.all(np.isfinite(z)):
            status = SolveStatus.SOLVER_ERROR
        X, U, _, _ = L.split(z)
        # A solution is the next warm start. Without one yet, the last finite iterate is kept
        # instead: a first solve stopped by its limits then continues next step, never restarts.
        if status in SOLUTION_PRESENT or (self._z0 is None and np.all(np.isfinite(z))):
            self._z0, self._lam_g, self._lam_x = z, np.array(sol["lam_g"]).ravel(), np.array(sol["lam_x"]).ravel()
        cbf, plane_rows = L.barrier_values(gval[L.n_eq + L.n_epigraph:])
        return MpcResult(u=U, x=X, cost=float(sol["f"]), status=status,
                         native_status=str(stats.get("return_status", "")),
                         iterations=int(stats.get("iter_count", -1)), solve_time=elapsed, constraint_values=cbf,
                         half_planes=planes, plane_values=plane_rows)

    def parameters(self, x0: np.ndarray, w: np.ndarray, ref: np.ndarray, F_prev: np.ndarray, psi_prev: float,
                   margin: np.ndarray | None, planes: np.ndarray | None, forecast: TrafficForecast | None = None,
                   traffic_margin: float = 0.0, flow_ahead: np.ndarray | None = None) -> np.ndarray:
        """The NLP's parameter vector ``p`` for :meth:`solve`'s arguments and the waterway's half-planes."""
        L = self.layout
        margin = np.zeros(L.n_barriers) if margin is None else np.asarray(margin, dtype=float)
        return np.concatenate([x0, w, ref.ravel(), F_prev, [psi_prev], margin,
                               planes.ravel() if planes is not None else [],
                               self.traffic.values(forecast, traffic_margin) if self.traffic is not None else [],
                               np.zeros(2 * L.N) if flow_ahead is None else (flow_ahead - w).ravel()])

    def predicted_positions(self, x0: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Positions ``(N, 2)`` at the start of each stage of the next solve's initial guess."""
        X = self.layout.split(self.initial_guess(x0, w))[0]
        return X[:-1, :2]

    def planes_at(self, z: np.ndarray) -> np.ndarray | None:
        """The waterway's half-planes (n_predictions, N, n_planes, 3) at the circles of the variables ``z``."""
        if self.banks is None:
            return None
        X, _, _, Xv = self.layout.split(z)
        return self.banks.from_predictions([X, *Xv])
