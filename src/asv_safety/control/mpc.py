r"""Nominal tracking MPC (``mpc``) and the non-robust MPC-DCBF (``mpc-cbf``).

Both solve, at every step, with the flow estimate :math:`\hat w` held constant
over the horizon,

.. math::

    \min_{X, F}\; (x_N - r_N)^\top Q_T (x_N - r_N)
        + \sum_{k=0}^{N-1} (x_k - r_k)^\top Q (x_k - r_k) + \Delta\tilde u_k^\top R\,\Delta\tilde u_k

    \text{s.t.}\quad x_0 = \hat x,\quad x_{k+1} = f_d(x_k, F_k, \hat w),\quad
    u_{min} \le F_k \le u_{max},

    \text{(mpc-cbf only)}\quad h_i(x_{k+1}) - (1-\gamma_i)\,h_i(x_k) \ge 0,\;
    k = 0..N-1,\ \forall i,

with :math:`\tilde u_k = F_k - w_F(\psi_k, \hat w)`, :math:`w_F = B_T^{-1}\tau_d`
and :math:`\Delta\tilde u_0 = \tilde u_0 - \tilde u_{-1}` taken against the
input applied at the previous step. :math:`r_k` comes from the route
(``reference = "path"``) or is the goal (``"goal"``). The NLP is built once
(multiple shooting, CasADi SX, IPOPT or sqpmethod/qrqp) with every
step-dependent quantity as a parameter and is warm-started from the shifted
previous solution and multipliers.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from ..barriers import BarrierSet
from ..errors import ConfigError
from ..model import NU, NW, NX, CyberShipII
from .base import (
    SOLUTION_PRESENT,
    FallbackLadder,
    SolveStatus,
    StepInfo,
    check_step_inputs,
    over_budget,
    tightening,
)

__all__ = ["MpcResult", "TrackingMpc", "IPOPT_STATUS_MAP", "nlp_status"]

IPOPT_STATUS_MAP: dict[str, SolveStatus] = {
    "Solve_Succeeded": SolveStatus.OPTIMAL,
    "Solved_To_Acceptable_Level": SolveStatus.OPTIMAL_INACCURATE,
    "Infeasible_Problem_Detected": SolveStatus.INFEASIBLE,
    "Restoration_Failed": SolveStatus.INFEASIBLE,
    "Maximum_Iterations_Exceeded": SolveStatus.MAX_ITER,
    "Maximum_CpuTime_Exceeded": SolveStatus.TIME_LIMIT,
    "Maximum_WallTime_Exceeded": SolveStatus.TIME_LIMIT,
    # sqpmethod
    "SUCCESS": SolveStatus.OPTIMAL,
    "MAX_ITER": SolveStatus.MAX_ITER,
    "Maximum_Iterations_Reached": SolveStatus.MAX_ITER,
    "Search_Direction_Becomes_Too_Small": SolveStatus.OPTIMAL_INACCURATE,
}
"""Native NLP return codes -> :class:`SolveStatus`; unknown codes are solver errors."""


def nlp_status(stats: dict[str, Any]) -> SolveStatus:
    """Map CasADi ``solver.stats()`` onto a :class:`SolveStatus`."""
    native = str(stats.get("return_status", ""))
    status = IPOPT_STATUS_MAP.get(native, SolveStatus.SOLVER_ERROR)
    if status is SolveStatus.SOLVER_ERROR and stats.get("success", False):
        status = SolveStatus.OPTIMAL
    return status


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
        (empty when no barrier is enforced).
    primal_infeasibility : float
        Largest violation of the NLP's constraints at the returned point.
    """

    u: np.ndarray
    x: np.ndarray
    cost: float
    status: SolveStatus
    native_status: str
    iterations: int
    solve_time: float
    constraint_values: np.ndarray
    primal_infeasibility: float
    extras: dict[str, Any] = field(default_factory=dict)

    @property
    def found(self) -> bool:
        """True when the solution may be applied."""
        return self.status in SOLUTION_PRESENT


def nlp_options(solver: str, max_iter: int | None = None, max_wall_time: float | None = None) -> dict[str, Any]:
    """Quiet, warm-start-friendly options for ``ipopt`` (200 iterations) or ``sqpmethod`` (30).

    A warm-started SQP converges in a few iterations or not at all (it cycles where ``|u|`` is
    not differentiable, at rest), so its limit is low: the caller falls back quickly.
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
    raise ConfigError(f"controller.solver must be 'ipopt' or 'sqpmethod', got {solver!r}")


class TrackingMpc:
    """The predictive controllers ``mpc``, ``mpc-cbf``, ``rmpc-hard`` and ``rmpc-cbf``.

    One NLP builder serves all four: the options below select the paper's
    variants (see :mod:`asv_safety.control.rmpc` for the min-max modes).

    Parameters
    ----------
    model : CyberShipII
        The controller's own model instance.
    barriers : BarrierSet
    reference : callable
        ``reference(x_hat) -> ndarray (N+1, 6)``, with a ``reset()`` method.
    horizon : int
    dt : float
    Q, QT, R : array_like
        Diagonal weights, lengths 6, 6, 3.
    u_min, u_max : array_like, shape (3,)
    use_cbf : bool
        Enforce barrier constraints along the prediction(s).
    solver : {"ipopt", "sqpmethod"}
    mode : str, optional
        Name reported by :attr:`mode`.
    hard : bool
        Barrier constraints as hard state constraints ``h(x_{k+1}) >= 0``
        instead of DCBF conditions (``rmpc-hard``).
    minmax_points : ndarray, shape (n_w, 2), optional
        Epigraph ``t_k >= L(x_k, u_k, w)`` for every listed disturbance
        (``rmpc`` modes); ``None`` for the nominal cost.
    robust_points : ndarray, shape (n_v, 2), optional
        Extra predictions, one per listed constant disturbance, sharing the
        inputs; the barrier constraints hold on each of them as well.
    """

    def __init__(self, model: CyberShipII, barriers: BarrierSet, reference: Callable[[np.ndarray], np.ndarray],
                 horizon: int, dt: float, Q: Any, QT: Any, R: Any, u_min: Any, u_max: Any,
                 use_cbf: bool, solver: str = "ipopt", mode: str | None = None, *, hard: bool = False,
                 minmax_points: np.ndarray | None = None, robust_points: np.ndarray | None = None,
                 time_budget: float | None = None) -> None:
        self.model = model
        self.barriers = barriers
        self.reference = reference
        self.N = int(horizon)
        self.dt = float(dt)
        self.Q, self.QT, self.R = (np.asarray(v, dtype=float) for v in (Q, QT, R))
        self.u_min = np.asarray(u_min, dtype=float)
        self.u_max = np.asarray(u_max, dtype=float)
        self.use_cbf = use_cbf
        self.hard = hard
        self.minmax_points = None if minmax_points is None else np.asarray(minmax_points, dtype=float).reshape(-1, NW)
        self.robust_points = None if robust_points is None else np.asarray(robust_points, dtype=float).reshape(-1, NW)
        self.mode = mode or ("mpc-cbf" if use_cbf else "mpc")
        self.time_budget = time_budget
        """Wall-time budget of a step (s); a later answer is discarded for the fallback. ``None``: no budget."""
        self.kappa = 0.0
        """Barrier tightening in position standard deviations (set > 0 to use ``position_cov``)."""
        self.solver_name = solver
        self.ladder = FallbackLadder(model, self.u_min, self.u_max)
        t0 = time.perf_counter()
        self._build()
        self.build_time = time.perf_counter() - t0
        self.reset()

    # -- construction ---------------------------------------------------------------
    @property
    def n_predictions(self) -> int:
        """Nominal prediction plus one per robust point."""
        return 1 + (0 if self.robust_points is None else len(self.robust_points))

    def _build(self) -> None:
        N, nb = self.N, len(self.barriers)
        fd = self.model.discrete(self.dt)
        X = ca.SX.sym("X", NX, N + 1)
        U = ca.SX.sym("U", NU, N)
        x0 = ca.SX.sym("x0", NX)
        w = ca.SX.sym("w", NW)
        ref = ca.SX.sym("ref", NX, N + 1)
        F_prev = ca.SX.sym("F_prev", NU)  # input applied over the previous period
        psi_prev = ca.SX.sym("psi_prev")  # heading when it was applied
        margin = ca.SX.sym("margin", nb)  # barrier tightening, 0 by default
        Q, QT, R = (ca.DM(np.diag(v)) for v in (self.Q, self.QT, self.R))
        wF = self.model.thrust_equivalent_sym

        def tracking(k: int) -> Any:
            e = X[:, k] - ref[:, k]
            return ca.mtimes([e.T, Q, e])

        def increment(k: int, wk: Any) -> Any:
            # du~' R du~ with u~ = F - w_F(psi, w), the same w in u~_k and u~_{k-1}
            ut_last = F_prev - wF(psi_prev, wk) if k == 0 else U[:, k - 1] - wF(X[2, k - 1], wk)
            du = (U[:, k] - wF(X[2, k], wk)) - ut_last
            return ca.mtimes([du.T, R, du])

        eN = X[:, N] - ref[:, N]
        terminal = ca.mtimes([eN.T, QT, eN])
        blocks = [ca.vec(X), ca.vec(U)]
        g_eq = [X[:, 0] - x0] + [fd(X[:, k], U[:, k], w) - X[:, k + 1] for k in range(N)]
        g_ineq: list[Any] = []
        if self.minmax_points is None:
            cost = sum(tracking(k) + increment(k, w) for k in range(N)) + terminal
        else:
            # max_w L = tracking + max_w increment (tracking does not depend on w): the epigraph
            # variable bounds the w-dependent part only; same optimum, a much smaller Hessian.
            T = ca.SX.sym("t", N)
            blocks.append(T)
            for k in range(N):
                for wp in self.minmax_points:
                    g_ineq.append(T[k] - increment(k, ca.DM(wp)))
            cost = sum(tracking(k) for k in range(N)) + ca.sum1(T) + terminal
        self._n_epi = len(g_ineq)
        predictions = [X]
        for wv in [] if self.robust_points is None else self.robust_points:
            Xv = ca.SX.sym("Xv", NX, N + 1)
            blocks.append(ca.vec(Xv))
            g_eq += [Xv[:, 0] - x0] + [fd(Xv[:, k], U[:, k], ca.DM(wv)) - Xv[:, k + 1] for k in range(N)]
            predictions.append(Xv)
        self._n_eq = sum(int(g.shape[0]) for g in g_eq)
        hfun = self.barriers.casadi
        gamma = ca.DM(self.barriers.gammas)
        cbf = []
        if self.use_cbf and nb:
            for Xp in predictions:
                for k in range(N):
                    h0 = hfun(Xp[0:2, k]) - margin
                    h1 = hfun(Xp[0:2, k + 1]) - margin
                    cbf.append(h1 if self.hard else h1 - (1.0 - gamma) * h0)
        self._n_cbf = sum(int(c.shape[0]) for c in cbf)
        g_all = ca.vertcat(*g_eq, *g_ineq, *cbf)
        z = ca.vertcat(*blocks)
        p = ca.vertcat(x0, w, ca.vec(ref), F_prev, psi_prev, margin)
        self._nz, self._np = z.shape[0], p.shape[0]
        self._solver = ca.nlpsol(f"{self.mode.replace('-', '_')}_nlp", self.solver_name,
                                 {"x": z, "p": p, "f": cost, "g": g_all},
                                 nlp_options(self.solver_name, max_wall_time=self.time_budget))
        n_in = self._n_epi + self._n_cbf
        self._lbg = np.zeros(self._n_eq + n_in)
        self._ubg = np.concatenate([np.zeros(self._n_eq), np.full(n_in, np.inf)])
        nX, nU = NX * (N + 1), NU * N
        n_extra = self._nz - nX - nU
        self._lbz = np.concatenate([np.full(nX, -np.inf), np.tile(self.u_min, N), np.full(n_extra, -np.inf)])
        self._ubz = np.concatenate([np.full(nX, np.inf), np.tile(self.u_max, N), np.full(n_extra, np.inf)])
        self._n_t = 0 if self.minmax_points is None else N

    def reset(self) -> None:
        """Forget warm starts, the previous input and the reference progress."""
        self._z0: np.ndarray | None = None
        self._lam_g: np.ndarray | None = None
        self._lam_x: np.ndarray | None = None
        self._prev: tuple[np.ndarray, float] | None = None
        self.ladder.reset()
        if hasattr(self.reference, "reset"):
            self.reference.reset()

    # -- one solve ------------------------------------------------------------------
    def _split(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``z`` -> X (N+1, 6), U (N, 3), t (n_t,), robust predictions (n_v, N+1, 6)."""
        N = self.N
        nX, nU = NX * (N + 1), NU * N
        X = z[:nX].reshape(N + 1, NX)
        U = z[nX:nX + nU].reshape(N, NU)
        t = z[nX + nU:nX + nU + self._n_t]
        Xv = z[nX + nU + self._n_t:].reshape(-1, N + 1, NX)
        return X, U, t, Xv

    def _initial_guess(self, x0: np.ndarray, w: np.ndarray, warm: bool = True) -> np.ndarray:
        """The shifted previous solution (``warm``), else a zero-input rollout per prediction."""
        N = self.N
        shift = lambda a: np.concatenate([a[1:], a[-1:]], axis=0)  # noqa: E731
        if warm and self._z0 is not None:
            X, U, t, Xv = self._split(self._z0)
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
        Xv = [rollout(wv) for wv in ([] if self.robust_points is None else self.robust_points)]
        t = np.zeros(self._n_t)
        return np.concatenate([X.ravel(), U.ravel(), t] + [xv.ravel() for xv in Xv])

    def solve(self, x0: np.ndarray, w: np.ndarray, ref: np.ndarray, F_prev: np.ndarray, psi_prev: float,
              margin: np.ndarray | None = None, warm: bool = True) -> MpcResult:
        """Solve the OCP once.

        Parameters
        ----------
        x0 : ndarray, shape (6,)
        w : ndarray, shape (2,)
            Flow estimate, held constant over the horizon.
        ref : ndarray, shape (N+1, 6)
        F_prev : ndarray, shape (3,)
            Input applied over the previous period (``F_{-1}``).
        psi_prev : float
            Heading at which it was applied (``u~_{-1} = F_{-1} - w_F(psi_prev, w)``).
        margin : ndarray, shape (n_barriers,), optional
            Tightening subtracted from every barrier.
        warm : bool
            Start from the shifted previous solution and multipliers.

        Returns
        -------
        MpcResult
        """
        N, nb = self.N, len(self.barriers)
        margin = np.zeros(nb) if margin is None else np.asarray(margin, dtype=float)
        p = np.concatenate([x0, w, ref.ravel(), F_prev, [psi_prev], margin])
        z0 = self._initial_guess(x0, w, warm)
        args: dict[str, Any] = dict(x0=z0, p=p, lbx=self._lbz, ubx=self._ubz, lbg=self._lbg, ubg=self._ubg)
        if warm and self._lam_g is not None:
            args["lam_g0"] = self._lam_g
            args["lam_x0"] = self._lam_x
        t0 = time.perf_counter()
        sol = self._solver(**args)
        elapsed = time.perf_counter() - t0
        stats = self._solver.stats()
        status = nlp_status(stats)
        z = np.array(sol["x"]).ravel()
        gval = np.array(sol["g"]).ravel()
        if not np.all(np.isfinite(z)):
            status = SolveStatus.SOLVER_ERROR
        viol = float(max(np.max(np.abs(gval[: self._n_eq]), initial=0.0),
                         np.max(np.maximum(self._lbg[self._n_eq:] - gval[self._n_eq:], 0.0), initial=0.0)))
        X, U, _, _ = self._split(z)
        if status in SOLUTION_PRESENT:
            self._z0, self._lam_g, self._lam_x = z, np.array(sol["lam_g"]).ravel(), np.array(sol["lam_x"]).ravel()
        start = self._n_eq + self._n_epi
        cbf = (gval[start:].reshape(self.n_predictions * N, nb) if self._n_cbf else np.zeros((N, 0)))
        return MpcResult(u=U, x=X, cost=float(sol["f"]), status=status,
                         native_status=str(stats.get("return_status", "")),
                         iterations=int(stats.get("iter_count", -1)), solve_time=elapsed,
                         constraint_values=cbf, primal_infeasibility=viol)

    # -- the control step -----------------------------------------------------------
    def plan(self, x: np.ndarray, w: np.ndarray, margin: np.ndarray | None = None) -> MpcResult:
        """Reference, warm start and solve for the current estimate (no fallback)."""
        ref = self.reference(x)
        # at start-up the thrusters are taken to hold the previous "net" input u~ = 0 against the flow
        F_prev, psi_prev = self._prev if self._prev is not None else (self.model.thrust_equivalent(x[2], w), x[2])
        res = self.solve(x, w, ref, F_prev, psi_prev, margin)
        if not res.found and self._z0 is not None:
            # One cold retry: a stale warm start is the usual cause of a failed re-solve.
            cold = self.solve(x, w, ref, F_prev, psi_prev, margin, warm=False)
            if cold.found:
                res = cold
        return res

    def commit(self, x: np.ndarray, w: np.ndarray, F: np.ndarray) -> None:
        """Remember the input actually applied (the next step's ``du`` is taken against it)."""
        self._prev = (np.array(F, dtype=float), float(x[2]))

    def step(self, x_hat: Any, w_hat: Any, position_cov: Any = None) -> tuple[np.ndarray, StepInfo]:
        """Thrust for the next period and a :class:`StepInfo`.

        Parameters
        ----------
        x_hat : array_like, shape (6,)
        w_hat : array_like, shape (2,)
        position_cov : array_like, shape (2, 2), optional
            Covariance of the position estimate; with ``kappa > 0`` every barrier
            is tightened by ``kappa`` standard deviations along its gradient.

        Raises
        ------
        DimensionError
            On wrong shapes or non-finite inputs.
        """
        t0 = time.perf_counter()
        x, w = check_step_inputs(x_hat, w_hat)
        margin = tightening(self.barriers, x, position_cov, self.kappa)
        res = self.plan(x, w, margin)
        binding, bval = _binding(self.barriers.names, res.constraint_values)
        late = over_budget(t0, self.time_budget)
        if res.found and late is None:
            F = np.clip(res.u[0], self.u_min, self.u_max)
            self.ladder.accept(res.u)
            fallback = reason = None
        else:
            F, fallback = self.ladder.fallback(x, w)
            if res.status is SolveStatus.TIME_LIMIT:
                late = f"time budget exceeded ({self.solver_name} stopped at {1e3 * (self.time_budget or 0):.1f} ms)"
            reason = late if late else f"{self.solver_name}: {res.native_status or res.status.value}"
        self.commit(x, w, F)
        info = StepInfo(status=res.status, solve_time=time.perf_counter() - t0, binding=binding,
                        binding_value=bval, fallback=fallback, reason=reason,
                        plan_u=res.u, plan_x=res.x,
                        extras={"iterations": res.iterations, "nlp_time": res.solve_time, "cost": res.cost,
                                "margin_max": float(np.max(margin, initial=0.0))})
        return F, info


def _binding(names: list[str], values: np.ndarray) -> tuple[str | None, float]:
    """The barrier with the smallest residual over the plan."""
    if values.size == 0:
        return None, float("nan")
    k, i = np.unravel_index(int(np.argmin(values)), values.shape)
    return names[i], float(values[k, i])
