r"""The robust multi-step CBF safety filter (mode ``filter``).

The nominal tracking MPC proposes an input sequence :math:`\bar U` (N x 3)
computed with the flow estimate :math:`\hat w`. The filter returns the nearest
sequence that keeps every barrier's DCBF condition at every step of the horizon
for every disturbance the robust set admits, on the linearized prediction.

**Linearization.** Let :math:`c(U, W) \in \mathbb R^{N n_b}` stack the DCBF
conditions along the RK4 prediction from the current estimate, with one
disturbance :math:`w_k` per step (:math:`W = (w_0..w_{N-1})`):

.. math::

    c_{k,i}(U, W) = \big(h_i(p_{k+1}) - \mu_i\big) - (1-\gamma_i)\big(h_i(p_k) - \mu_i\big),
    \qquad k = 0..N-1,

(:math:`\mu_i` an optional margin, 0 by default). One CasADi Function, built
once, returns :math:`\bar c = c(\bar U, \bar W)`, :math:`J_U` and :math:`J_W` at
:math:`\bar W = (\hat w, .., \hat w)`. Its first-order expansion is the
linearization of the dynamics along the nominal plan composed with the
linearization of each barrier at the nominal positions. Obstacle barriers are
convex in the position, so this linearization bounds them from below. Since
:math:`\ell_0 = h(p_0)` is exact, the linearized chain implies
:math:`h(p_k) \ge \ell_k \ge (1-\gamma)^k h(p_0) \ge 0` on the linearized
prediction. Border barriers are affine, so for them the linearization is exact.

**Robustness.** A disturbance only moves the right-hand side, because
:math:`J_U` does not depend on it:

- ``vertices`` (and ``grid``): a constant disturbance :math:`w` over the horizon,
  for each corner (each of the ``levels^2`` quantized points) of the box
  :math:`\mathcal W`. The row for :math:`(k, i)` must hold for all of them:
  :math:`J_U U \ge J_U\bar U - \bar c - \min_w S (w - \hat w)` with
  :math:`S = \sum_j J_{W,j}`. The minimum of an affine function over the grid is
  attained at a corner, so ``grid`` and ``vertices`` define the same set.
  Duplicate parallel rows are merged into the tightest one, which is exact, and
  the binding vertex is recorded.
- ``tube``: every time-varying sequence :math:`w_j \in \mathcal W`. The worst case
  of an affine function over a box, step by step, is
  :math:`\min_W J_W (W - \bar W) = \sum_j J_{W,j}(c_{\mathcal W} - \hat w) - |J_{W,j}|\,r_{\mathcal W}`.
  This contains every constant-vertex scenario, so the tube is at least as
  conservative.

**QP.** The decision variables are :math:`z = (U, s)` with one slack
:math:`s_k \ge 0` per step, shared by that step's rows, and one for the terminal
look-ahead rows (see ``docs/filter.md``):

.. math::

    \min_{U,s} \sum_k \omega_k \lVert U_k - \bar U_k\rVert^2 + \rho \sum_k (s_k + s_k^2)
    \quad\text{s.t.}\quad J_U U + s_{k(r)} \ge b_r,\quad u_{min} \le U_k \le u_{max},

with :math:`\omega_0` = ``first_step_weight`` and :math:`\omega_{k>0} = 1`.
Rung 1 (``"hard"``) fixes :math:`s_0 = 0`: the first step's conditions are
hard. Rung 2 (``"relaxed"``) frees :math:`s_0` as a last resort. Rungs 3 and 4,
the shifted previous safe plan and then braking, apply when the solver itself
fails.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from ..barriers import BarrierSet, distance_margins
from ..disturbance import DisturbanceSet
from ..errors import ConfigError, FallbackWarning, SolverError
from ..model import NU, NW, NX, CyberShipII
from ..scenario import lookahead_times
from .base import (
    SOLUTION_PRESENT,
    FallbackLadder,
    SolveStatus,
    StepInfo,
    braking_action,
    check_step_inputs,
    over_budget,
    tightening,
)
from .mpc import TrackingMpc
from .qp import QpBackend, QpProblem, QpSolution, make_backend

__all__ = ["FilterResult", "RobustCbfFilter", "FilterController", "make_filter_controller"]


@dataclass(frozen=True)
class FilterResult:
    """Result of :meth:`RobustCbfFilter.certify`.

    Attributes
    ----------
    u : ndarray, shape (N, 3)
        Certified input sequence (the nominal one when the QP could not be solved
        and ``rung`` is a fallback rung).
    u_nominal : ndarray, shape (N, 3)
    status : SolveStatus
        Status of the last QP solved.
    rung : str
        ``"hard"``, ``"relaxed"`` (a QP answer) or ``"failed"`` (no QP answer).
    slack : ndarray, shape (N,) or (N+1,)
        Slack per step (0 when unused), then the terminal look-ahead block's own.
    binding : str or None
        Barrier of the tightest row.
    binding_step : int
        Its step ``k`` (the condition between ``k`` and ``k+1``).
    binding_vertex : int or None
        Index of the worst disturbance point (``vertices``/``grid``), ``None`` for ``tube``.
    binding_residual : float
        ``J_U U + s - b`` of that row (0 when active).
    rows : tuple of ndarray
        ``(J_U, b)``: the linearized constraints ``J_U U + s_k >= b``.
    qp : QpProblem
    solution : QpSolution or None
    data_time, solve_time : float
        Seconds spent building the QP data and in the solver(s).
    """

    u: np.ndarray
    u_nominal: np.ndarray
    status: SolveStatus
    rung: str
    slack: np.ndarray
    binding: str | None
    binding_step: int
    binding_vertex: int | None
    binding_residual: float
    rows: tuple[np.ndarray, np.ndarray]
    qp: QpProblem
    solution: QpSolution | None
    data_time: float
    solve_time: float
    extras: dict[str, Any] = field(default_factory=dict)

    @property
    def found(self) -> bool:
        return self.rung in ("hard", "relaxed")

    @property
    def slack_max(self) -> float:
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
    horizon : int
    dt : float
    u_min, u_max : array_like, shape (3,)
    robust : {"vertices", "grid", "tube"}
    backend : str or QpBackend
    first_step_weight, slack_penalty : float
    iterations : int
        Linearize-and-solve rounds (1 = a single QP; 2 re-linearizes once at its answer).
    relinearize_tol : float
        Skip the next round when the answer moved less than this (N) from the linearization point.
    lookahead : float or (float, float)
        ``(tau_u, tau_v)`` (s): terminal rows ``h(p_N + R(psi_N) [tau_u u_N, tau_v v_N]) >= 0``,
        the surge and sway velocities at the end of the horizon extrapolated over their own
        stopping times. A single number is used for both axes; ``(0, 0)`` drops the rows.
    """

    def __init__(self, model: CyberShipII, barriers: BarrierSet, disturbance: DisturbanceSet, horizon: int,
                 dt: float, u_min: Any, u_max: Any, robust: str = "vertices",
                 backend: str | QpBackend = "qpsolvers:daqp", first_step_weight: float = 10.0,
                 slack_penalty: float = 1.0e5, iterations: int = 2, relinearize_tol: float = 0.05,
                 lookahead: float | tuple[float, float] = (1.0, 4.0)) -> None:
        if robust not in ("vertices", "grid", "tube"):
            raise ConfigError(f"filter.robust must be 'vertices', 'grid' or 'tube', got {robust!r}")
        self.model, self.barriers, self.disturbance = model, barriers, disturbance
        self.N, self.dt, self.robust = int(horizon), float(dt), robust
        self.u_min, self.u_max = np.asarray(u_min, dtype=float), np.asarray(u_max, dtype=float)
        self.backend = make_backend(backend) if isinstance(backend, str) else backend
        self.first_step_weight, self.slack_penalty = float(first_step_weight), float(slack_penalty)
        if iterations < 1:
            raise ConfigError(f"filter.iterations must be >= 1, got {iterations!r}")
        self.iterations, self.relinearize_tol = int(iterations), float(relinearize_tol)
        self.lookahead = lookahead_times(lookahead)
        """``(tau_u, tau_v)``: surge and sway look-ahead times (s)."""
        self.n_row_steps = self.N + (1 if max(self.lookahead) > 0.0 else 0)
        """Blocks of n_b rows: one per step, plus the terminal look-ahead block."""
        self.points = disturbance.points("grid" if robust == "grid" else "vertices")
        t0 = time.perf_counter()
        self._data = self._build_data_function()
        self._build_qp_constants()
        self.build_time = time.perf_counter() - t0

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
            rows.append(h_next - (1.0 - gamma) * h_prev)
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
        w[0] = self.first_step_weight
        self._omega = w
        rho = self.slack_penalty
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
        lo, hi = np.array(self.disturbance.lower), np.array(self.disturbance.upper)
        self._box_center, self._box_radius = 0.5 * (lo + hi), 0.5 * (hi - lo)

    # -- per step ---------------------------------------------------------------------------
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
        c, JU, JW = self._data(x, Ubar, np.tile(w_hat, N), mu)
        c, JU, JW = np.asarray(c).ravel(), np.asarray(JU), np.asarray(JW)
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
            Its ``rows`` and ``u_linearization`` are those of the last linearization:
            ``u`` satisfies them (up to the reported slack).

        Raises
        ------
        SolverError
            When the backend crashes (the controller turns it into a fallback).
        """
        U_nom = np.clip(np.asarray(U_nom, dtype=float).reshape(self.N, NU), self.u_min, self.u_max)
        U_at = U_nom if U_lin is None else np.clip(np.asarray(U_lin, dtype=float).reshape(self.N, NU),
                                                    self.u_min, self.u_max)
        data_time = solve_time = 0.0
        init = np.concatenate([U_nom.ravel(), np.zeros(self.n_row_steps)])
        for it in range(self.iterations):
            t0 = time.perf_counter()
            JU, b, worst = self.rows(x, U_at, w_hat, margin)
            data_time += time.perf_counter() - t0
            rung = "failed"
            for relaxed in (False, True):
                qp = self.problem(JU, b, U_nom, relaxed)
                sol = self.backend.solve(qp, initvals=init)
                solve_time += sol.solve_time
                if sol.found:
                    rung = "relaxed" if relaxed else "hard"
                    break
            if rung == "failed":
                z = init
                break
            z = np.clip(sol.x, qp.lb, qp.ub)  # solver tolerance only; the box is always hard
            U_new = z[: NU * self.N].reshape(self.N, NU)
            # Re-linearize at the answer while it is far from the last linearization point.
            if it + 1 == self.iterations or np.max(np.abs(U_new - U_at)) <= self.relinearize_tol:
                break
            U_at = U_new
        U = z[: NU * self.N].reshape(self.N, NU)
        s = np.maximum(z[NU * self.N:], 0.0)  # per step, then the terminal block's
        binding, k, v, resid = self._binding(JU, b, U, s, worst)
        return FilterResult(u=U, u_nominal=U_nom, status=sol.status, rung=rung,
                            slack=s, binding=binding, binding_step=k, binding_vertex=v, binding_residual=resid,
                            rows=(JU, b), qp=qp, solution=sol, data_time=data_time, solve_time=solve_time,
                            extras={"u_linearization": U_at, "iterations": it + 1})

    def _binding(self, JU: np.ndarray, b: np.ndarray, U: np.ndarray, s: np.ndarray, worst: np.ndarray | None
                 ) -> tuple[str | None, int, int | None, float]:
        if b.size == 0:
            return None, -1, None, float("nan")
        r = JU @ U.ravel() + s[self._step_of_row] - b
        j = int(np.argmin(r))
        nb = len(self.barriers)
        # binding_step N is the terminal look-ahead row
        return self.barriers.names[j % nb], j // nb, (None if worst is None else int(worst[j])), float(r[j])


class FilterController:
    """Mode ``filter``: nominal tracking MPC, then :class:`RobustCbfFilter`.

    The step: solve the nominal MPC (or take the shifted previous safe plan when
    it fails), certify the sequence, apply its first input. When the QP itself
    cannot be solved, the fallback ladder applies the shifted previous
    *certified* plan, then brakes; a :class:`FallbackWarning` is issued.
    """

    mode = "filter"

    def __init__(self, nominal: TrackingMpc, safety_filter: RobustCbfFilter, kappa: float = 0.0,
                 time_budget: float | None = None, min_margin: float = 0.0) -> None:
        self.nominal = nominal
        self.filter = safety_filter
        self.dt = nominal.dt
        self.model = nominal.model
        self.reference = nominal.reference
        self.kappa = kappa
        """Barrier tightening in position standard deviations (used with ``position_cov``)."""
        if not (np.isfinite(min_margin) and min_margin >= 0.0):
            raise ConfigError(f"filter.min_margin must be finite and >= 0, got {min_margin!r}")
        self.min_margin = float(min_margin)
        """Least margin, as a clearance (m), also with an exact state (see :func:`distance_margins`)."""
        self.time_budget = time_budget
        """Wall-time budget of a step (s); a later answer is discarded for the fallback. ``None``: no budget."""
        self.ladder = FallbackLadder(nominal.model, nominal.u_min, nominal.u_max)
        self.build_time = nominal.build_time + safety_filter.build_time
        self.last_result: FilterResult | None = None
        """The filter's full result of the latest step (QP, rows, slack), for diagnostics."""

    def reset(self) -> None:
        self.nominal.reset()
        self.ladder.reset()
        self.last_result = None

    def _nominal_sequence(self, res_u: np.ndarray) -> np.ndarray:
        Nf, N = self.filter.N, len(res_u)
        if Nf <= N:
            return res_u[:Nf]
        return np.vstack([res_u, np.repeat(res_u[-1:], Nf - N, axis=0)])

    def step(self, x_hat: Any, w_hat: Any, position_cov: Any = None) -> tuple[np.ndarray, StepInfo]:
        """Thrust for the next period and a :class:`StepInfo` (``extras`` holds the filter details).

        ``position_cov`` (2, 2), optional: with ``kappa > 0`` every barrier is tightened by
        ``kappa`` standard deviations of the estimated position along its gradient.
        """
        t0 = time.perf_counter()
        x, w = check_step_inputs(x_hat, w_hat)
        # the larger of the estimate's tightening and the least clearance, barrier by barrier
        margin = np.maximum(tightening(self.filter.barriers, x, position_cov, self.kappa),
                            distance_margins(self.filter.barriers, x[:2], self.min_margin))
        nom = self.nominal.plan(x, w)
        if nom.status in SOLUTION_PRESENT:
            U_nom = self._nominal_sequence(nom.u)
            nominal_source = "mpc"
        else:
            U_nom = self._shifted_plan(x, w)
            nominal_source = "shifted-plan"
        fallback = reason = None
        prev = self.ladder.remaining()
        U_lin = None
        if len(prev):
            # the rest of the last certified plan, padded with its last input: a safe linearization point
            U_lin = np.vstack([prev, np.repeat(prev[-1:], self.filter.N - len(prev), axis=0)])[: self.filter.N]
        try:
            fr: FilterResult | None = self.filter.certify(x, U_nom, w, margin, U_lin=U_lin)
        except SolverError as exc:
            fr, reason = None, str(exc)
        self.last_result = fr
        late = over_budget(t0, self.time_budget)
        if fr is not None and fr.found and late is None:
            F = fr.u[0].copy()
            self.ladder.accept(fr.u)
        else:
            if fr is not None:
                reason = late if fr.found else f"{self.filter.backend.name}: {fr.status.value}"
            F, fallback = self.ladder.fallback(x, w)
            warnings.warn(f"safety filter fell back to {fallback} ({reason})", FallbackWarning, stacklevel=2)
        self.nominal.commit(x, w, F)
        info = StepInfo(
            status=fr.status if fr is not None else SolveStatus.SOLVER_ERROR,
            solve_time=time.perf_counter() - t0,
            binding=fr.binding if fr is not None else None,
            binding_value=fr.binding_residual if fr is not None else float("nan"),
            slack_max=fr.slack_max if fr is not None and fr.found else 0.0,
            fallback=fallback, reason=reason,
            plan_u=fr.u if fr is not None else None, plan_x=nom.x,
            extras={
                "nominal_u": U_nom[0].copy(), "nominal_status": nom.status.value, "nominal_source": nominal_source,
                "rung": fr.rung if fr is not None else "failed",
                "binding_vertex": fr.binding_vertex if fr is not None else None,
                "binding_step": fr.binding_step if fr is not None else -1,
                "modified": fr.modified if fr is not None else float("nan"),
                "nlp_time": nom.solve_time,
                "qp_data_time": fr.data_time if fr is not None else 0.0,
                "qp_solve_time": fr.solve_time if fr is not None else 0.0,
                "margin_max": float(np.max(margin, initial=0.0)),
            },
        )
        return F, info

    def _shifted_plan(self, x: np.ndarray, w: np.ndarray) -> np.ndarray:
        """The nominal when the MPC fails: the rest of the last certified plan, padded with braking."""
        rest = self.ladder.remaining()
        brake = braking_action(self.model, x, w, self.nominal.u_min, self.nominal.u_max)
        pad = np.repeat(brake[None, :], self.filter.N - min(len(rest), self.filter.N), axis=0)
        return np.vstack([rest[: self.filter.N], pad])


def make_filter_controller(scenario: Any, model: CyberShipII | None = None) -> FilterController:
    """The ``filter`` controller of a scenario."""
    from . import make_nominal_mpc

    model = model if model is not None else CyberShipII(scenario.vessel)
    c, f = scenario.controller, scenario.filter
    nominal = make_nominal_mpc(scenario, use_cbf=False, model=model, mode="mpc", budget=False)
    flt = RobustCbfFilter(model, scenario.barrier_set(), scenario.disturbance_set(),
                          horizon=f.horizon or c.horizon, dt=c.dt, u_min=c.u_min, u_max=c.u_max,
                          robust=f.robust, backend=f.backend, first_step_weight=f.first_step_weight,
                          slack_penalty=f.slack_penalty, iterations=f.iterations, lookahead=f.lookahead)
    e = scenario.estimator
    return FilterController(nominal, flt, kappa=e.kappa if (e.enabled and e.tighten) else 0.0, time_budget=c.budget,
                            min_margin=f.min_margin)
