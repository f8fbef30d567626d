r"""The robust multi-step CBF certificate of the ``filter`` mode: the QP and its rungs.

The nominal tracking MPC proposes an input sequence :math:`\bar U` (N x 3)
computed with the flow estimate :math:`\hat w`. :class:`RobustCbfFilter` returns
the nearest sequence that keeps every barrier's DCBF condition at every step of
the horizon for every disturbance the robust set admits, on the linearized
prediction.

**Linearization.** Let :math:`c(U, W) \in \mathbb R^{N n_b}` stack the DCBF
conditions :math:`(h_i(p_{k+1}) - \mu_i) - (1-\gamma_i)(h_i(p_k) - \mu_i)` along the RK4
prediction from the current estimate, with one disturbance :math:`w_k` per step
(:math:`\mu_i` a margin). One CasADi Function, built
once, returns :math:`\bar c = c(\bar U, \bar W)`, :math:`J_U` and :math:`J_W` at
:math:`\bar W = (\hat w, .., \hat w)`. Obstacle barriers are convex in the
position, so this linearization bounds them from below; border barriers are
affine, so for them it is exact.

**Robustness.** A disturbance only moves the right-hand side, because
:math:`J_U` does not depend on it:

- ``vertices`` (and ``grid``): a constant disturbance :math:`w` over the horizon,
  for each corner (each of the ``levels^2`` quantized points) of the box
  :math:`\mathcal W`: :math:`J_U U \ge J_U\bar U - \bar c - \min_w S (w - \hat w)` with
  :math:`S = \sum_j J_{W,j}`. Duplicate parallel rows are merged into the tightest one.
- ``tube``: every time-varying sequence :math:`w_j \in \mathcal W`, the worst case of an
  affine function over a box taken step by step:
  :math:`\sum_j J_{W,j}(c_{\mathcal W} - \hat w) - |J_{W,j}|\,r_{\mathcal W}`.

**QP.** The decision variables are :math:`z = (U, s)` with one slack
:math:`s_k \ge 0` per step, shared by that step's rows, and one for the terminal
look-ahead rows (see ``docs/filter.md``):

.. math::

    \min_{U,s} \sum_k \omega_k \lVert U_k - \bar U_k\rVert^2 + \rho \sum_k (s_k + s_k^2)
    \quad\text{s.t.}\quad J_U U + s_{k(r)} \ge b_r,\quad u_{min} \le U_k \le u_{max},

with :math:`\omega_0` = ``first_step_weight`` and :math:`\omega_{k>0} = 1`.
Rung ``"hard"`` fixes :math:`s_0 = 0`: the first step's conditions are hard.
Rung ``"relaxed"`` frees :math:`s_0` as a last resort. When the solver itself
fails the rung is ``"failed"`` and the controller falls back.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from .. import _checks as check
from ..barriers import BarrierSet, dcbf_residual
from ..disturbance import DisturbanceSet
from ..errors import ConfigError, SolverError
from ..model import NU, NW, NX, CyberShipII
from .base import SolveStatus
from .ocp import ControllerConfig
from .qp import QpBackend, QpProblem, QpSolution
from .qp_backends import make_backend

__all__ = ["FilterConfig", "FilterResult", "RobustCbfFilter"]


def _lookahead(value: Any) -> tuple[float, float]:
    """``filter.lookahead``: one number (both axes) or two, each finite and >= 0."""
    if isinstance(value, (list, tuple, np.ndarray)):
        tu, tv = check.vector("filter.lookahead", value, 2)
    else:
        tu = tv = check.number("filter.lookahead", value)
    return check.nonnegative("filter.lookahead", tu), check.nonnegative("filter.lookahead", tv)


@dataclass(frozen=True)
class FilterConfig:
    """``[filter]``: the robust multi-step CBF safety filter."""

    robust: str = "vertices"
    """``"vertices"``, ``"grid"`` (same constraints, literal form) or ``"tube"``."""
    backend: str = "qpsolvers:daqp"
    """``"cvxpy"`` (DPP + OSQP), ``"cvxpy:<SOLVER>"``, ``"osqp"`` or ``"qpsolvers:<solver>"``."""
    horizon: int | None = None
    """Steps checked by the filter; ``None`` uses the MPC horizon."""
    first_step_weight: float = 10.0
    """Weight of the first input in the least-squares objective (later steps weigh 1)."""
    slack_penalty: float = 1.0e5
    """Linear and quadratic penalty on constraint slacks (large enough to be exact)."""
    iterations: int = 2
    """Linearize-and-solve rounds per step (the second re-linearizes at the first answer)."""
    relinearize_tol: float = 0.05
    """Skip the next round when the answer moved less than this (N) from the linearization point."""
    lookahead: tuple[float, float] = (1.0, 4.0)
    """``[tau_u, tau_v]`` (s): terminal rows ``h(p_N + R(psi_N) [tau_u u_N, tau_v v_N]) >= 0``, the
    final surge and sway velocities extrapolated over their own stopping times. One number sets
    both; ``0`` drops the rows (the plain DCBF chain)."""
    min_margin: float = 0.03
    """Least barrier margin, as a clearance (m): the filter aims at least this far from every
    barrier even when the state is known exactly, for the linearization error it does not bound.
    The estimator's tightening applies where it is larger."""

    def __post_init__(self) -> None:
        check.set_field(self, "robust", check.choice("filter.robust", self.robust, ("vertices", "grid", "tube")))
        b = self.backend
        if not isinstance(b, str) or not (b in ("cvxpy", "osqp") or b.startswith(("qpsolvers:", "cvxpy:"))):
            raise ConfigError(f"filter.backend must be 'cvxpy', 'cvxpy:<SOLVER>', 'osqp' or 'qpsolvers:<name>', "
                              f"got {b!r}", field="filter.backend")
        if self.horizon is not None:
            check.set_field(self, "horizon", check.integer("filter.horizon", self.horizon, 1))
        check.set_field(self, "first_step_weight", check.positive("filter.first_step_weight", self.first_step_weight))
        check.set_field(self, "slack_penalty", check.positive("filter.slack_penalty", self.slack_penalty))
        check.set_field(self, "iterations", check.integer("filter.iterations", self.iterations, 1))
        check.set_field(self, "relinearize_tol", check.nonnegative("filter.relinearize_tol", self.relinearize_tol))
        check.set_field(self, "lookahead", _lookahead(self.lookahead))
        check.set_field(self, "min_margin", check.nonnegative("filter.min_margin", self.min_margin))


@dataclass(frozen=True)
class FilterResult:
    """Result of :meth:`RobustCbfFilter.certify` (always returned).

    Attributes
    ----------
    u : ndarray, shape (N, 3)
        Certified input sequence (the nominal one when ``rung`` is ``"failed"``).
    u_nominal : ndarray, shape (N, 3)
    status : SolveStatus
        Status of the last QP solved (``SOLVER_ERROR`` when the backend crashed).
    rung : str
        ``"hard"``, ``"relaxed"`` (a QP answer) or ``"failed"`` (no QP answer).
    detail : str
        The backend's words when it failed (its status, or the crash message).
    slack : ndarray, shape (N,) or (N+1,)
        Slack per step (0 when unused), then the terminal look-ahead block's own.
    binding : str or None
        Barrier of the tightest row.
    binding_step : int
        Its step ``k`` (the condition between ``k`` and ``k+1``; ``N`` is the look-ahead row).
    binding_vertex : int or None
        Index of the worst disturbance point (``vertices``/``grid``), ``None`` for ``tube``.
    binding_residual : float
        ``J_U U + s - b`` of that row (0 when active).
    rows : tuple of ndarray
        ``(J_U, b)``: the linearized constraints ``J_U U + s_k >= b``.
    u_linearization : ndarray, shape (N, 3)
        The sequence the last ``rows`` were linearized at.
    iterations : int
        Linearize-and-solve rounds used.
    qp : QpProblem or None
    solution : QpSolution or None
    data_time, solve_time : float
        Seconds spent building the QP data and in the solver(s).
    """

    u: np.ndarray
    u_nominal: np.ndarray
    status: SolveStatus
    rung: str
    detail: str
    slack: np.ndarray
    binding: str | None
    binding_step: int
    binding_vertex: int | None
    binding_residual: float
    rows: tuple[np.ndarray, np.ndarray]
    u_linearization: np.ndarray
    iterations: int
    qp: QpProblem | None
    solution: QpSolution | None
    data_time: float
    solve_time: float

    @property
    def found(self) -> bool:
        """A QP answer (hard or relaxed) is present."""
        return self.rung in ("hard", "relaxed")

    @property
    def slack_max(self) -> float:
        """Largest slack used."""
        return float(np.max(self.slack, initial=0.0))

    @property
    def modified(self) -> float:
        """``max |U - U_nominal|``."""
        return float(np.max(np.abs(self.u - self.u_nominal), initial=0.0))


class RobustCbfFilter:
    """The robust multi-step CBF-QP (see the module docstring).

    Parameters
    ----------
    model : CyberShipII
    barriers : BarrierSet
    disturbance : DisturbanceSet
    controller : ControllerConfig
        Horizon (unless ``settings.horizon``), control period and thrust bounds.
    settings : FilterConfig
    backend : QpBackend, optional
        An already built backend (by default the one ``settings.backend`` names).
    """

    def __init__(self, model: CyberShipII, barriers: BarrierSet, disturbance: DisturbanceSet,
                 controller: ControllerConfig, settings: FilterConfig | None = None,
                 backend: QpBackend | None = None) -> None:
        settings = FilterConfig() if settings is None else settings
        self.settings = settings
        self.model, self.barriers, self.disturbance = model, barriers, disturbance
        self.N = settings.horizon or controller.horizon
        self.dt, self.robust = controller.dt, settings.robust
        self.u_min, self.u_max = np.asarray(controller.u_min, dtype=float), np.asarray(controller.u_max, dtype=float)
        self.backend = make_backend(settings.backend) if backend is None else backend
        self.lookahead = settings.lookahead
        """``(tau_u, tau_v)``: surge and sway look-ahead times (s)."""
        self.n_row_steps = self.N + (1 if max(self.lookahead) > 0.0 else 0)
        """Blocks of n_b rows: one per step, plus the terminal look-ahead block."""
        self.points = disturbance.points("grid" if self.robust == "grid" else "vertices")
        t0 = time.perf_counter()
        self._data = self._build_data_function()
        self._build_qp_constants()
        self.build_time = time.perf_counter() - t0

    def __repr__(self) -> str:
        return (f"RobustCbfFilter(N={self.N}, robust={self.robust!r}, backend={self.backend.name!r}, "
                f"barriers={len(self.barriers)})")

    # -- built once ---------------------------------------------------------------------
    def _build_data_function(self) -> ca.Function:
        N, nb = self.N, len(self.barriers)
        fd = self.model.discrete(self.dt)
        x0 = ca.SX.sym("x0", NX)
        U = ca.SX.sym("U", NU * N)
        W = ca.SX.sym("W", NW * N)
        mu = ca.SX.sym("mu", nb)
        hfun = self.barriers.casadi
        gamma = ca.DM(self.barriers.gammas)
        x, rows = x0, []
        h_prev = hfun(x0[0:2]) - mu
        for k in range(N):
            x = fd(x, U[NU * k:NU * (k + 1)], W[NW * k:NW * (k + 1)])
            h_next = hfun(x[0:2]) - mu
            rows.append(dcbf_residual(h_next, h_prev, gamma))
            h_prev = h_next
        if max(self.lookahead) > 0.0:
            # terminal rows: still safe where the final body velocities lead within their own
            # stopping times (surge brakes in about a second, a sideways drift takes seconds)
            tu, tv = self.lookahead
            c_, s_ = ca.cos(x[2]), ca.sin(x[2])
            du, dv = tu * x[3], tv * x[4]
            p_ahead = x[0:2] + ca.vertcat(c_ * du - s_ * dv, s_ * du + c_ * dv)
            rows.append(hfun(p_ahead) - mu)
        c = ca.vertcat(*rows) if nb else ca.SX(0, 1)
        return ca.Function("cbf_rows", [x0, U, W, mu], [c, ca.jacobian(c, U), ca.jacobian(c, W)],
                           ["x0", "U", "W", "mu"], ["c", "J_U", "J_W"])

    def _build_qp_constants(self) -> None:
        N = self.N
        w = np.ones(N)
        w[0] = self.settings.first_step_weight
        self._omega = w
        rho = self.settings.slack_penalty
        nb = len(self.barriers)
        ns = self.n_row_steps  # one slack per step, and its own for the terminal block
        self._P = np.diag(np.concatenate([2.0 * np.repeat(w, NU), 2.0 * rho * np.ones(ns)]))
        self._q_slack = rho * np.ones(ns)
        m = ns * nb
        self._step_of_row = np.repeat(np.arange(ns), nb)
        self._S = np.zeros((m, ns))
        self._S[np.arange(m), self._step_of_row] = 1.0
        self._lb = np.concatenate([np.tile(self.u_min, N), np.zeros(ns)])
        self._ub_hard = np.concatenate([np.tile(self.u_max, N), [0.0], np.full(ns - 1, np.inf)])
        self._ub_relaxed = np.concatenate([np.tile(self.u_max, N), np.full(ns, np.inf)])
        self._box_center, self._box_radius = self.disturbance.center, self.disturbance.half_width

    # -- per step ---------------------------------------------------------------------------
    def data(self, x: np.ndarray, U: np.ndarray, W: np.ndarray, margin: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The stacked conditions and their Jacobians ``(c, J_U, J_W)`` at ``(U, W)`` (flattened)."""
        c, JU, JW = self._data(x, U, W, margin)
        return np.asarray(c).ravel(), np.asarray(JU), np.asarray(JW)

    def rows(self, x: np.ndarray, U_lin: np.ndarray, w_hat: np.ndarray, margin: np.ndarray | None = None
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Linearized robust constraints ``J_U U + s_k >= b``, linearized at the sequence ``U_lin``.

        Returns
        -------
        J_U : ndarray, shape (m, 3N)
            ``m = N n_b``, plus ``n_b`` terminal look-ahead rows when a look-ahead time is positive.
        b : ndarray, shape (m,)
        worst_point : ndarray of int, shape (m,) or None
            Index into :attr:`points` of the disturbance defining each row (``None`` for tube).
        """
        N, nb = self.N, len(self.barriers)
        mu = np.zeros(nb) if margin is None else np.asarray(margin, dtype=float)
        Ubar = np.asarray(U_lin, dtype=float).ravel()
        c, JU, JW = self.data(x, Ubar, np.tile(w_hat, N), mu)
        base = JU @ Ubar - c
        m = len(c)
        JWs = JW.reshape(m, N, NW)
        if self.robust == "tube":
            worst = np.sum(JWs @ (self._box_center - w_hat), axis=1) - np.abs(JWs).sum(axis=1) @ self._box_radius
            return JU, base - worst, None
        shift = JWs.sum(axis=1) @ (self.points - w_hat).T  # (rows, points)
        idx = np.argmin(shift, axis=1)
        return JU, base - shift[np.arange(m), idx], idx

    def problem(self, JU: np.ndarray, b: np.ndarray, U_nom: np.ndarray, relaxed: bool) -> QpProblem:
        """The QP for given rows (``relaxed`` frees the first step's slack)."""
        q = np.concatenate([-2.0 * np.repeat(self._omega, NU) * U_nom.ravel(), self._q_slack])
        G = -np.hstack([JU, self._S])
        return QpProblem(self._P, q, G, -b, self._lb, self._ub_relaxed if relaxed else self._ub_hard)

    def certify(self, x: np.ndarray, U_nom: np.ndarray, w_hat: np.ndarray, margin: np.ndarray | None = None,
                U_lin: np.ndarray | None = None) -> FilterResult:
        """Filter a nominal sequence.

        Parameters
        ----------
        x : ndarray, shape (6,)
            Current state estimate.
        U_nom : ndarray, shape (N, 3)
            The sequence to stay close to.
        w_hat : ndarray, shape (2,)
            Flow estimate: the linearization point of the disturbance.
        margin : ndarray, shape (n_b,), optional
            Tightening subtracted from every barrier.
        U_lin : ndarray, shape (N, 3), optional
            Where to linearize first (default ``U_nom``). A sequence that keeps the
            vessel out of the obstacles (the shifted previous certified plan) gives
            tight linearizations; a nominal plan through an obstacle gives loose ones.

        Returns
        -------
        FilterResult
            Its ``rows`` are those of the last linearization: ``u`` satisfies them (up to
            the reported slack). A crashed backend gives the rung ``"failed"``.
        """
        U_nom = np.clip(np.asarray(U_nom, dtype=float).reshape(self.N, NU), self.u_min, self.u_max)
        U_at = U_nom if U_lin is None else np.clip(np.asarray(U_lin, dtype=float).reshape(self.N, NU),
                                                    self.u_min, self.u_max)
        init = np.concatenate([U_nom.ravel(), np.zeros(self.n_row_steps)])
        times = [0.0, 0.0]  # QP data, solver
        qp: QpProblem | None = None
        sol: QpSolution | None = None
        rung, detail, status, it, z = "failed", "", SolveStatus.SOLVER_ERROR, 0, init
        JU, b, worst = np.zeros((0, NU * self.N)), np.zeros(0), None
        try:
            for it in range(self.iterations):
                t0 = time.perf_counter()
                JU, b, worst = self.rows(x, U_at, w_hat, margin)
                times[0] += time.perf_counter() - t0
                rung, qp, sol = self._solve_rungs(JU, b, U_nom, init, times)
                status = sol.status
                if rung == "failed":
                    z, detail = init, f"{self.backend.name}: {status.value}"
                    break
                z = np.clip(sol.x, qp.lb, qp.ub)  # solver tolerance only; the box is always hard
                U_new = z[: NU * self.N].reshape(self.N, NU)
                # Re-linearize at the answer while it is far from the last linearization point.
                if it + 1 == self.iterations or np.max(np.abs(U_new - U_at)) <= self.settings.relinearize_tol:
                    break
                U_at = U_new
        except SolverError as exc:
            rung, detail, status, z = "failed", str(exc), SolveStatus.SOLVER_ERROR, init
        U = z[: NU * self.N].reshape(self.N, NU)
        s = np.maximum(z[NU * self.N:], 0.0)  # per step, then the terminal block's
        binding, k, v, resid = self._binding(JU, b, U, s, worst)
        return FilterResult(u=U, u_nominal=U_nom, status=status, rung=rung, detail=detail, slack=s, binding=binding,
                            binding_step=k, binding_vertex=v, binding_residual=resid, rows=(JU, b),
                            u_linearization=U_at, iterations=it + 1, qp=qp, solution=sol, data_time=times[0],
                            solve_time=times[1])

    def _solve_rungs(self, JU: np.ndarray, b: np.ndarray, U_nom: np.ndarray, init: np.ndarray,
                     times: list[float]) -> tuple[str, QpProblem, QpSolution]:
        """The hard rung, then the relaxed one; ``"failed"`` when neither has a solution."""
        for relaxed in (False, True):
            qp = self.problem(JU, b, U_nom, relaxed)
            sol = self.backend.solve(qp, initvals=init)
            times[1] += sol.solve_time
            if sol.found:
                return ("relaxed" if relaxed else "hard"), qp, sol
        return "failed", qp, sol

    @property
    def iterations(self) -> int:
        """Linearize-and-solve rounds per step."""
        return self.settings.iterations

    def _binding(self, JU: np.ndarray, b: np.ndarray, U: np.ndarray, s: np.ndarray, worst: np.ndarray | None
                 ) -> tuple[str | None, int, int | None, float]:
        if b.size == 0:
            return None, -1, None, float("nan")
        r = JU @ U.ravel() + s[self._step_of_row] - b
        j = int(np.argmin(r))
        nb = len(self.barriers)
        # binding_step N is the terminal look-ahead row
        return self.barriers.names[j % nb], j // nb, (None if worst is None else int(worst[j])), float(r[j])
