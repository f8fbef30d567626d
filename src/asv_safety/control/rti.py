r"""The tracking MPC by real-time iterations: a few Gauss-Newton steps per control step.

The nominal tracking MPC (no barrier rows) has only box constraints on its inputs. Condensed on
the inputs :math:`U = (u_0 .. u_{N-1})` (single shooting from the estimate :math:`\hat x_0`), its
cost is a sum of squares :math:`J(U) = \|r(U)\|^2` with the residuals

.. math::

    r = \big(Q^{1/2}(x_k - r_k)\big)_{k<N},\; Q_T^{1/2}(x_N - r_N),\;
        \big(R^{1/2}(\tilde u_k - \tilde u_{k-1})\big)_{k<N}, \qquad
    \tilde u_k = u_k - w_F(\psi_k, \hat w),\; \tilde u_{-1} = F_{-1} - w_F(\psi_{-1}, \hat w),

the same terms as :class:`~asv_safety.control.ocp.OcpBuilder`'s nominal cost. A real-time
iteration (Diehl, Bock and Schloeder 2005) linearizes the residuals at the previous answer shifted
by one step, :math:`r + J\delta`, and solves the box QP

.. math::

    \min_\delta\; \tfrac12 \delta^\top (2 J^\top J) \delta + (2 J^\top r)^\top \delta
    \quad\text{s.t.}\quad u_{\min} - U \le \delta \le u_{\max} - U

with daqp (its simple bounds), then moves :math:`U \leftarrow U + \delta`; ``iterations`` such steps
per control step (2 by default, ``filter.rti_iterations``). The states and their
input sensitivities :math:`\partial x_k / \partial U` come from one call of the compiled
prediction (:class:`~asv_safety.control.rollout.Prediction`); the QP data are a few NumPy
products. With ``R > 0`` the increments' Jacobian is unit lower triangular, so :math:`J^\top J`
is positive definite.

The converged SQP (:class:`~asv_safety.control.nlp.NlpProblem`) stays the cold start (the first
step, a reset) and the fallback (a QP daqp does not solve, a non-finite answer); on a fallback it is
seeded with the last answer first, so it starts where the iterations were.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

from ..errors import SolverError
from ..model import NU, NX, CyberShipII
from ..traffic_forecast import TrafficForecast
from .base import SolveStatus
from .nlp import MpcResult, NlpProblem
from .ocp import ControllerConfig
from .qp_backends import DAQP_STATUS_MAP
from .rollout import Linearization, Prediction

__all__ = ["IterationsAround", "RtiProblem", "increment_residuals", "input_picks", "shifted", "tracking_residuals"]


class IterationsAround:
    """What real-time iterations around a converged NLP share: the last answer they start from, and the
    converged solve as the cold start (no answer yet) and the fallback (``_fall_back``).

    A subclass sets ``converged`` (the :class:`~asv_safety.control.nlp.NlpProblem`), ``N`` and
    ``fallback_label`` (how its fallback's status names the iterations), then calls :meth:`reset`.
    """

    converged: NlpProblem
    N: int
    fallback_label = "the iterations"

    @property
    def layout(self) -> Any:
        """The converged problem's layout."""
        return self.converged.layout

    def reset(self) -> None:
        """Forget the last answer (the next solve is the converged one)."""
        self.converged.reset()
        self._last: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def has_warm_start(self) -> bool:
        """Whether a previous answer is stored (the iterations', or the converged problem's own)."""
        return self._last is not None or self.converged.has_warm_start

    def predicted_positions(self, x0: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Positions ``(N, 2)`` at the start of each stage of the next solve's starting point: the last answer's
        states shifted by one step, the first one ``x0`` (as the NLP's warm start; its guess without one).
        """
        if self._last is None:
            return self.converged.predicted_positions(x0, w)
        X = shifted(self._last[0])
        X[0] = x0
        return X[:-1, :2]

    def _fall_back(self, args: tuple, options: dict[str, Any], why: str, t0: float) -> MpcResult:
        """The converged solve from the last answer (``why`` the iterations stopped); its status says so and
        its time counts the iterations too.
        """
        if self._last is not None:
            self.converged.seed(*self._last)
        res = self._converged(*args, warm=True, **options)
        return dataclasses.replace(res, native_status=f"{res.native_status} (after {self.fallback_label}: {why})",
                                   solve_time=time.perf_counter() - t0)

    def _converged(self, *args: Any, warm: bool, **options: Any) -> MpcResult:
        """The converged solve; its answer becomes the next iteration's starting point."""
        res = self.converged.solve(*args, warm=warm, **options)
        self._last = (res.x.copy(), res.u.copy()) if res.found else None
        return res


class RtiProblem(IterationsAround):
    """The nominal tracking MPC by real-time iterations, with the converged NLP as cold start and fallback.

    It answers like :class:`~asv_safety.control.nlp.NlpProblem` (the same :meth:`solve`), so the
    controller around it does not change.

    Parameters
    ----------
    model : CyberShipII
        The controller's model.
    config : ControllerConfig
        Horizon, period, weights ``Q, QT, R`` (diagonal) and thrust bounds.
    converged : NlpProblem
        The same tracking problem, built with its solver (the cold start and fallback); it must have
        no barrier, epigraph or extra prediction rows.
    iterations : int
        Gauss-Newton steps per control step (1: the classic real-time iteration).

    Raises
    ------
    ValueError
        When ``converged`` has rows the iterations do not know (a constrained problem).
    """

    solver_name = "rti"
    fallback_label = "the RTI"

    def __init__(self, model: CyberShipII, config: ControllerConfig, converged: NlpProblem,
                 iterations: int = 2) -> None:
        L = converged.layout
        if L.n_cbf or L.n_epigraph or L.n_predictions != 1:
            raise ValueError("real-time iterations solve the unconstrained nominal tracking problem only")
        self.model, self.converged, self.iterations = model, converged, int(iterations)
        self.N = N = config.horizon
        self.prediction = Prediction(model, config.dt, N)
        self.sq_Q, self.sq_QT, self.sq_R = (np.sqrt(np.asarray(v, dtype=float))
                                            for v in (config.Q, config.QT, config.R))
        self.lb, self.ub = (np.tile(np.asarray(b, dtype=float), N) for b in (config.u_min, config.u_max))
        self._sense = np.zeros(NU * N, dtype=np.int32)
        self._no_rows = np.zeros((0, NU * N))
        self._picks = input_picks(N)  # constant, built once
        self.reset()

    def seed(self, X: np.ndarray, U: np.ndarray) -> None:
        """Take states ``X`` (N+1, 6) and inputs ``U`` (N, 3) as the last answer (the next iteration shifts them)."""
        X = np.asarray(X, dtype=float).reshape(self.N + 1, NX)
        self._last = (X.copy(), np.asarray(U, dtype=float).reshape(self.N, NU).copy())
        self.converged.seed(X, U)

    def solve(self, x0: np.ndarray, w: np.ndarray, ref: np.ndarray, F_prev: np.ndarray, psi_prev: float,
              margin: np.ndarray | None = None, warm: bool = True, forecast: TrafficForecast | None = None,
              traffic_margin: float = 0.0, flow_ahead: np.ndarray | None = None) -> MpcResult:
        """One real-time iteration from the shifted last answer (the converged solve without one).

        Same parameters and result as :meth:`NlpProblem.solve <asv_safety.control.nlp.NlpProblem.solve>`
        (``margin``, ``forecast`` and ``traffic_margin`` only reach the converged solve: the nominal
        problem has no barrier rows).
        """
        args = (x0, w, ref, F_prev, psi_prev, margin)
        options = dict(forecast=forecast, traffic_margin=traffic_margin, flow_ahead=flow_ahead)
        if not warm or self._last is None:
            return self._converged(*args, warm=warm, **options)
        t0 = time.perf_counter()
        w = np.asarray(w, dtype=float)
        W = np.tile(w, (self.N, 1)) if flow_ahead is None else np.asarray(flow_ahead, dtype=float)
        lo, hi = self.lb.reshape(self.N, NU), self.ub.reshape(self.N, NU)
        U = shifted(self._last[1])
        for _ in range(self.iterations):
            lin = self.prediction(x0, U, None, W)
            r, J = self.residuals(lin, ref, F_prev, psi_prev, w)
            delta, flag = self._box_qp(2.0 * J.T @ J, 2.0 * J.T @ r, U.ravel())
            if delta is None:
                return self._fall_back(args, options, f"daqp exitflag {flag}", t0)
            # daqp meets the bounds to its tolerance (1e-8): clip, so the plan never asks for more thrust
            U = np.clip(U + delta.reshape(self.N, NU), lo, hi)
        lin = self.prediction(x0, U, None, W)
        r, _ = self.residuals(lin, ref, F_prev, psi_prev, w, jacobian=False)
        if not (np.all(np.isfinite(lin.X)) and np.all(np.isfinite(r))):
            return self._fall_back(args, options, "a non-finite prediction", t0)
        self._last = (lin.X.copy(), U.copy())
        return MpcResult(u=U, x=lin.X, cost=float(r @ r), status=SolveStatus.OPTIMAL,
                         native_status=f"{self.iterations} Gauss-Newton step(s)", iterations=self.iterations,
                         solve_time=time.perf_counter() - t0, constraint_values=np.zeros((self.N, 0)))

    def _box_qp(self, H: np.ndarray, f: np.ndarray, u: np.ndarray) -> tuple[np.ndarray | None, int]:
        """The step ``delta`` of the box QP (None when daqp does not solve it) and daqp's exit flag."""
        import daqp

        try:
            delta, _, flag, _ = daqp.solve(H, f, self._no_rows, self.ub - u, self.lb - u, self._sense,
                                           primal_tol=1e-8)
        except Exception as exc:  # adapter boundary: a crash of the third-party solver becomes ours
            raise SolverError(f"daqp crashed: {exc}") from exc
        ok = DAQP_STATUS_MAP.get(int(flag)) in (SolveStatus.OPTIMAL, SolveStatus.OPTIMAL_INACCURATE)
        delta = np.asarray(delta, dtype=float)
        return (delta if ok and np.all(np.isfinite(delta)) else None), int(flag)

    def residuals(self, lin: Linearization, ref: np.ndarray, F_prev: np.ndarray, psi_prev: float, w: np.ndarray,
                  jacobian: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        r"""The cost's residuals :math:`r` and (``jacobian``) their Jacobian :math:`\partial r / \partial U`.

        Parameters
        ----------
        lin : Linearization
            The prediction at ``U`` (states (N+1, 6), sensitivities (N+1, 6, n_s)).
        ref : ndarray, shape (N+1, 6)
            The reference states :math:`r_k`.
        F_prev, psi_prev : ndarray, shape (3,), and float
            The input applied over the previous period and the heading then: :math:`\tilde u_{-1}`.
        w : ndarray, shape (2,)
            The flow estimate of the increments' thrust equivalent.

        Returns
        -------
        r : ndarray, shape (6(N+1) + 3N,)
            ``J(U) = r @ r``.
        J : ndarray, shape (6(N+1) + 3N, 3N), or None
        """
        r_x, J_x = tracking_residuals(lin, ref, self.sq_Q, self.sq_QT, jacobian)
        r_u, J_u = increment_residuals(self.model, lin, F_prev, psi_prev, w, self.sq_R, self._picks, jacobian)
        r = np.concatenate([r_x, r_u])
        return (r, None) if not jacobian else (r, np.vstack([J_x, J_u]))


def input_picks(N: int) -> np.ndarray:
    """``d u_{k-1} / dU`` for ``k = 0 .. N`` (N+1, 3, 3N): the first, ``F_prev``, does not move."""
    return np.concatenate([np.zeros((1, NU, NU * N)), np.eye(NU * N).reshape(N, NU, NU * N)])


def tracking_residuals(lin: Linearization, ref: np.ndarray, sq_Q: np.ndarray, sq_QT: np.ndarray,
                       jacobian: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    r"""The state residuals :math:`Q^{1/2}(x_k - r_k)`, :math:`Q_T^{1/2}(x_N - r_N)` (6(N+1),) and their
    Jacobian in ``U`` (6(N+1), 3N) from the prediction ``lin`` (``None`` without ``jacobian``).
    """
    N, X = lin.N, lin.X[:lin.N + 1]
    weights = np.vstack([np.tile(sq_Q, (N, 1)), sq_QT[None, :]])
    r_x = (weights * (X - np.asarray(ref, dtype=float))).ravel()
    if not jacobian:
        return r_x, None
    S = lin.S[:N + 1, :, lin.cols_v]  # (N+1, 6, 3N): dx_k / dU
    return r_x, (weights[:, :, None] * S).reshape(NX * (N + 1), NU * N)


def increment_residuals(model: CyberShipII, lin: Linearization, F_prev: np.ndarray, psi_prev: float, w: np.ndarray,
                        sq_R: np.ndarray, picks: np.ndarray, jacobian: bool = True
                        ) -> tuple[np.ndarray, np.ndarray | None]:
    r"""The increments' residuals :math:`R^{1/2}(\tilde u_k - \tilde u_{k-1})` under the flow ``w``
    (``u~_k = u_k - w_F(psi_k, w)``, ``psi_k`` of the prediction ``lin``) and their Jacobian in ``U``.

    Parameters
    ----------
    w : ndarray, shape (2,) or (n_w, 2)
        One flow, or several (the min-max's points), evaluated together.
    picks : ndarray
        :func:`input_picks`.

    Returns
    -------
    r_u : ndarray, shape (3N,) or (n_w, 3N)
    J_u : ndarray, shape (3N, 3N) or (n_w, 3N, 3N), or None without ``jacobian``
    """
    N, X = lin.N, lin.X
    w = np.asarray(w, dtype=float)
    Wp = w.reshape(-1, 2)
    psi = np.concatenate([[psi_prev], X[:N, 2]])
    wF = model.thrust_equivalent(psi[None, :], Wp[:, None, :])  # (n_w, N+1, 3): u~_{k-1} = u_{k-1} - w_F(psi_{k-1})
    u_tilde = np.vstack([np.asarray(F_prev, dtype=float), lin.V])[None] - wF
    r_u = (sq_R * np.diff(u_tilde, axis=1)).reshape(len(Wp), NU * N)
    J_u = None
    if jacobian:
        S = lin.S[:, :, lin.cols_v]
        # d u~_k / dU = e_k (x) I_3 - dw_F/dpsi(psi_k) dpsi_k/dU; psi_prev and psi_0 do not move
        c, s = np.cos(psi), np.sin(psi)
        wx, wy = Wp[:, 0:1], Wp[:, 1:2]
        dtau = np.stack(np.broadcast_arrays(-s * wx + c * wy, -c * wx - s * wy, 0.0 * wx), axis=-1)
        dwF = dtau @ model.B_T_inv.T  # (n_w, N+1, 3)
        dpsi = np.vstack([np.zeros((1, NU * N)), S[:N, 2, :]])  # (N+1, 3N), row k+1 for psi_k
        D = picks[None] - dwF[..., None] * dpsi[None, :, None, :]
        J_u = (sq_R[None, None, :, None] * np.diff(D, axis=1)).reshape(len(Wp), NU * N, NU * N)
    if w.ndim == 1:
        return r_u[0], None if J_u is None else J_u[0]
    return r_u, J_u


def shifted(U: np.ndarray) -> np.ndarray:
    """``U`` one step on, its last input repeated."""
    return np.concatenate([U[1:], U[-1:]], axis=0)


