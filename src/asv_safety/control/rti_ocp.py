r"""The constrained OCPs (``mpc-cbf``, ``rmpc-hard``, ``rmpc-cbf``) by real-time iterations.

``controller.method = "rti"`` solves the mode's own NLP (:mod:`~asv_safety.control.rmpc`,
:func:`~asv_safety.control.mpc.build_tracking_problem`) by a few sequential-quadratic-programming
steps per control step, from the previous answer shifted by one step, instead of IPOPT to
convergence. Condensed on the inputs :math:`U` (single shooting from :math:`\hat x_0`; the
predictions and their input sensitivities from the compiled
:class:`~asv_safety.control.rollout.Prediction`), one step solves, for :math:`\delta` and the
epigraph variables :math:`t`,

.. math::

    \min_{\delta, t}\; \tfrac12 \delta^\top H \delta + (2 J_x^\top r_x)^\top \delta + \sum_k t_k

    \text{s.t.}\quad t_k \ge q_{k,w} + g_{k,w}^\top \delta \;\; \forall w \in \mathcal W_q, \qquad
        c_j + G_j \delta \ge 0, \qquad u_{\min} - U \le \delta \le u_{\max} - U,

where :math:`r_x` are the tracking residuals (:func:`~asv_safety.control.rti.tracking_residuals`),
:math:`q_{k,w} = \lVert r_{u,k}(w)\rVert^2` the increment cost under the disturbance point
:math:`w` and :math:`g_{k,w}` its gradient (:func:`~asv_safety.control.rti.increment_residuals`),
and :math:`c_j + G_j\delta` the NLP's barrier rows, linearized: the DCBF condition
:math:`h(x_{k+1}) - (1-\gamma) h(x_k) \ge 0` (``rmpc-cbf``, ``mpc-cbf``) or :math:`h(x_{k+1}) \ge 0`
(``rmpc-hard``) of every prediction, barrier and hull circle, each :math:`h` less its margin, the
waterway's half-planes (chosen at the step's starting point and held through its iterations, as the
NLP holds them through its solve) and the traffic's rows. They are the NLP's own expressions
(:class:`~asv_safety.control.nlp.RowGraph`), evaluated with their sparse state Jacobian times the
predictions' sensitivities in one CasADi call. ``mpc-cbf`` has no
epigraph: its increments under the flow estimate are residuals of the cost, as in the nominal RTI.
:math:`H = 2 J_x^\top J_x + \frac{2}{n_w}\sum_{k,w} J_{u,k}(w)^\top J_{u,k}(w)` is the Gauss-Newton
Hessian of the Lagrangian with the epigraph multipliers spread evenly over the points (they sum
to one at every stage at a solution). A fixed point of these steps is a KKT point of the NLP
whatever :math:`H`, which only shapes the way there. The QP is dense, :math:`3N + N` variables,
and solved by daqp; its Hessian is singular in :math:`t` (the epigraph enters linearly), which
daqp's automatic proximal regularization handles (its default). A small curvature on :math:`t`
instead (:math:`10^{-6}`) made daqp cycle on most steps of the paper scenario: it shifts nothing
and conditions the dual badly.

``controller.method = "sqp"`` takes the same steps until they converge (no input moves by more than
:data:`SQP_TOLERANCE`, at most :data:`SQP_ITERATIONS` steps, and every row then holds to
:data:`ROW_TOLERANCE`): a converged SQP on the compiled prediction. Its convergence is linear (the
Gauss-Newton Hessian), so the last step bounds the distance to the optimum only up to the rate; the
benchmark measures the cost gap to IPOPT's optimum of the same problem.

The converged NLP stays the cold start (the first step, a reset) and the fallback (a QP daqp does
not solve, a non-finite answer, and with ``"sqp"`` steps that do not converge), seeded with the last
answer. The answer reports the nonlinear
rows at the final inputs; a violation above :data:`ROW_TOLERANCE` makes its status
``OPTIMAL_INACCURATE``, with the violation in ``native_status``.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from typing import Any

import casadi as ca
import numpy as np

from ..errors import SolverError
from ..model import NU, CyberShipII
from ..traffic_forecast import TrafficForecast
from .base import SolveStatus
from .fastcall import FastFunction
from .nlp import MpcResult, NlpProblem, RowGraph
from .ocp import ControllerConfig
from .qp_backends import DAQP_STATUS_MAP
from .rollout import Linearization, Prediction
from .rti import IterationsAround, increment_residuals, input_picks, shifted, tracking_residuals

__all__ = ["ROW_TOLERANCE", "SQP_ITERATIONS", "SQP_TOLERANCE", "ConstrainedRti"]

ROW_TOLERANCE = 1e-6
"""Largest violation of a nonlinear barrier row an answer may have and stay ``OPTIMAL``."""

SQP_ITERATIONS = 30
"""``method = "sqp"``: the most SQP steps of one control step before the converged NLP takes over."""

SQP_TOLERANCE = 1e-6
"""``method = "sqp"``: converged when no input moves by more than this (N) in a step."""

_BIG = 1e30  # daqp's infinity


class ConstrainedRti(IterationsAround):
    """A constrained OCP by real-time iterations, with its converged NLP as the cold start and fallback.

    It answers like :class:`~asv_safety.control.nlp.NlpProblem` (the same :meth:`solve`).

    Parameters
    ----------
    model : CyberShipII
        The controller's model.
    config : ControllerConfig
        Horizon, period, weights, thrust bounds and DCBF rates.
    converged : NlpProblem
        The same problem with its converged solver; its ``epigraph_points`` (the min-max's disturbance
        points, ``None`` for the nominal cost) and ``row_graph`` are what the iterations linearize.
    iterations : int
        SQP steps per control step (with ``tolerance``: at most).
    tolerance : float, optional
        Iterate to convergence instead: stop when no input moves by more than this (N) in a step, and
        fall back to the converged NLP when ``iterations`` steps do not get there (``method = "sqp"``).

    Raises
    ------
    ValueError
        When ``converged`` carries no row expressions or its epigraph does not match ``points``.
    """

    def __init__(self, model: CyberShipII, config: ControllerConfig, converged: NlpProblem, iterations: int = 2,
                 tolerance: float | None = None) -> None:
        L = converged.layout
        if converged.row_graph is None:
            raise ValueError("the converged problem carries no row expressions (build it with OcpBuilder)")
        points = converged.epigraph_points
        self.points = None if points is None else np.asarray(points, dtype=float).reshape(-1, 2)
        if L.n_epigraph != (0 if self.points is None else L.N * len(self.points)):
            raise ValueError("the epigraph rows of the converged problem do not match its disturbance points")
        self.model, self.converged, self.iterations = model, converged, int(iterations)
        self.tolerance = None if tolerance is None else float(tolerance)
        self.solver_name = "rti" if tolerance is None else "sqp"
        self.N = N = config.horizon
        self.flows = [np.asarray(f, dtype=float) for f in converged.prediction_flows]  # the extra predictions'
        self.prediction = Prediction(model, config.dt, N)
        self.sq_Q, self.sq_QT, self.sq_R = (np.sqrt(np.asarray(v, dtype=float))
                                            for v in (config.Q, config.QT, config.R))
        self.lb, self.ub = (np.tile(np.asarray(b, dtype=float), N) for b in (config.u_min, config.u_max))
        self._picks = input_picks(N)
        self.n_t = 0 if self.points is None else N
        self._rows = _row_functions(converged.row_graph, NU * N) if L.n_cbf else None
        self.reset()

    def solve(self, x0: np.ndarray, w: np.ndarray, ref: np.ndarray, F_prev: np.ndarray, psi_prev: float,
              margin: np.ndarray | None = None, warm: bool = True, forecast: TrafficForecast | None = None,
              traffic_margin: float = 0.0, flow_ahead: np.ndarray | None = None) -> MpcResult:
        """Real-time iterations from the shifted last answer (the converged solve without one).

        Same parameters and result as :meth:`NlpProblem.solve <asv_safety.control.nlp.NlpProblem.solve>`.
        """
        if not warm or self._last is None:
            return self._converged(x0, w, ref, F_prev, psi_prev, margin, warm=warm, forecast=forecast,
                                   traffic_margin=traffic_margin, flow_ahead=flow_ahead)
        return self.iterate(shifted(self._last[1]), x0, w, ref, F_prev, psi_prev, margin, forecast=forecast,
                            traffic_margin=traffic_margin, flow_ahead=flow_ahead)

    def iterate(self, U: np.ndarray, x0: np.ndarray, w: np.ndarray, ref: np.ndarray, F_prev: np.ndarray,
                psi_prev: float, margin: np.ndarray | None = None, *, forecast: TrafficForecast | None = None,
                traffic_margin: float = 0.0, flow_ahead: np.ndarray | None = None,
                iterations: int | None = None, planes: np.ndarray | None = None) -> MpcResult:
        """SQP steps from the inputs ``U``; the answer becomes the next solve's starting point.

        Parameters
        ----------
        U : ndarray, shape (N, 3)
            The starting inputs.
        x0, w, ref, F_prev, psi_prev, margin, forecast, traffic_margin, flow_ahead
            As :meth:`solve`.
        iterations : int, optional
            Steps to take (with a tolerance: at most); the problem's by default. 0 evaluates ``U``.
        planes : ndarray, shape (n_predictions, N, n_planes, 3), optional
            The waterway's half-planes to hold; by default chosen at the predictions of ``U``, as the NLP
            chooses its own at its initial guess.

        Returns
        -------
        MpcResult
            The last step's inputs, the nominal prediction, the NLP's cost and rows there; the converged
            solve's answer (its status saying why) when a QP fails, a value is not finite, or with a
            tolerance the steps do not converge or stop off the rows.
        """
        args = (x0, w, ref, F_prev, psi_prev, margin)
        options = dict(forecast=forecast, traffic_margin=traffic_margin, flow_ahead=flow_ahead)
        iterations = self.iterations if iterations is None else int(iterations)
        t0 = time.perf_counter()
        U = np.asarray(U, dtype=float).reshape(self.N, NU)
        step, preds = self._step_data(U, args, forecast, traffic_margin, flow_ahead, planes)
        lo, hi = self.lb.reshape(self.N, NU), self.ub.reshape(self.N, NU)
        done, converged = 0, self.tolerance is None  # real-time iterations take their steps and stop
        active = None  # each QP starts from the last one's active set; the first of a control step cold
        while done < iterations and not (converged and self.tolerance is not None):
            delta, flag, active = self._qp(step, U, preds, active)
            if delta is None:
                return self._fall_back(args, options, f"daqp exitflag {flag}", t0)
            # daqp meets the bounds to its tolerance (1e-8): clip, so the plan never asks for more thrust
            U = np.clip(U + delta.reshape(self.N, NU), lo, hi)
            preds = self._predictions(step, U)  # the next step's linearization, or the answer's evaluation
            done += 1
            converged = converged or float(np.max(np.abs(delta))) <= self.tolerance
        if not converged:
            return self._fall_back(args, options, f"no convergence in {iterations} SQP steps", t0)
        cost = self._cost(step, preds, jacobian=False)[0]
        rows = self._barrier_rows(step, preds, jacobian=False)[0]
        if not (np.all(np.isfinite(preds[0].X)) and np.isfinite(cost) and np.all(np.isfinite(rows))):
            return self._fall_back(args, options, "a non-finite prediction", t0)
        worst = max(0.0, -float(np.min(rows))) if rows.size else 0.0
        if self.tolerance is not None and worst > ROW_TOLERANCE:  # converged, but not onto the rows
            return self._fall_back(args, options, f"a row violated by {worst:.1e} where the steps stopped", t0)
        self._last = (preds[0].X.copy(), U.copy())
        status = SolveStatus.OPTIMAL if worst <= ROW_TOLERANCE else SolveStatus.OPTIMAL_INACCURATE
        cbf, plane_rows = self.layout.barrier_values(rows)
        return MpcResult(u=U, x=preds[0].X, cost=cost, status=status,
                         native_status=f"{done} SQP step(s){'' if self.tolerance is None else ', converged'}, "
                                       f"largest row violation {worst:.1e}",
                         iterations=done, solve_time=time.perf_counter() - t0, constraint_values=cbf,
                         half_planes=step.planes if step.planes.size else None, plane_values=plane_rows)

    def _step_data(self, U: np.ndarray, args: tuple, forecast: TrafficForecast | None, traffic_margin: float,
                   flow_ahead: np.ndarray | None, planes: np.ndarray | None
                   ) -> tuple[_Step, list[Linearization]]:
        """The control step's data for :meth:`iterate` and the predictions at ``U``; the waterway's half-planes
        chosen at those predictions unless given, and held through the steps, as the NLP holds them.
        """
        x0, w, ref, F_prev, psi_prev, margin = args
        w = np.asarray(w, dtype=float)
        W = np.tile(w, (self.N, 1)) if flow_ahead is None else np.asarray(flow_ahead, dtype=float)
        margin = np.zeros(self.layout.n_barriers) if margin is None else np.asarray(margin, dtype=float)
        traffic = np.zeros(0) if self.converged.traffic is None else self.converged.traffic.values(forecast,
                                                                                                  traffic_margin)
        step = _Step(x0, w, W, ref, np.asarray(F_prev, dtype=float), float(psi_prev), margin, np.zeros(0), traffic)
        preds = self._predictions(step, U)  # the flows only: the planes do not enter them
        if self.converged.banks is None:
            return step, preds
        if planes is None:
            planes = self.converged.banks.from_predictions([lin.X for lin in preds])
        return dataclasses.replace(step, planes=np.asarray(planes, dtype=float)), preds

    # -- one step's QP --------------------------------------------------------------------------
    def _predictions(self, step: _Step, U: np.ndarray) -> list[Linearization]:
        """The nominal prediction (flows ``W``), then one per extra prediction flow (constant)."""
        nominal = self.prediction(step.x0, U, None, step.W)
        return [nominal] + [self.prediction(step.x0, U, None, np.tile(f, (self.N, 1))) for f in self.flows]

    def _qp(self, step: _Step, U: np.ndarray, preds: Sequence[Linearization], active: np.ndarray | None = None
            ) -> tuple[np.ndarray | None, int, np.ndarray | None]:
        """The step ``delta`` (3N,) of one QP at ``U``, linearized at its predictions ``preds`` (None when daqp
        does not solve it), daqp's exit flag and the active set it ended on (daqp's ``sense`` flags).

        ``active`` (the previous QP's, of the same rows) starts daqp's active-set iterations there: between
        SQP steps the active set barely moves, and the solve takes a few iterations instead of some twenty.
        The QP's solution is unique (``H`` is positive definite in ``delta`` and ``t`` is fixed by it), so
        the start changes the path, not the answer beyond daqp's tolerance. A warm solve that fails is
        repeated cold.
        """
        n_u = NU * self.N
        _, _, H_u, f_u, (E_A, E_b) = self._cost(step, preds, jacobian=True)
        rows, G = self._barrier_rows(step, preds, jacobian=True)
        n_t = self.n_t
        H = np.zeros((n_u + n_t, n_u + n_t))  # no curvature in t: daqp regularizes (see the module docstring)
        H[:n_u, :n_u] = H_u
        f = np.concatenate([f_u, np.ones(n_t)])
        A = np.vstack([E_A, np.hstack([G, np.zeros((len(G), n_t))])])
        lower = np.concatenate([self.lb - U.ravel(), np.full(n_t, -_BIG), E_b, -rows.ravel()])
        upper = np.concatenate([self.ub - U.ravel(), np.full(n_t, _BIG), np.full(len(A), _BIG)])
        A = np.ascontiguousarray(A)
        warm = active is not None and len(active) == len(upper)
        z, flag, lam = _daqp(H, f, A, upper, lower, active if warm else None)
        if warm and z is None:
            z, flag, lam = _daqp(H, f, A, upper, lower, None)
        return (None if z is None else z[:n_u]), flag, _active_set(lam)

    def _cost(self, step: _Step, preds: Sequence[Linearization], jacobian: bool) -> tuple[Any, ...]:
        r"""The NLP's cost at the predictions; with ``jacobian`` also the QP's ``H``, its linear term and the
        epigraph rows ``[-g_{k,w}^\top, e_k^\top] z \ge q_{k,w}`` (an ``(N n_w, 3N + N)`` matrix and ``q``).

        Returns ``(cost, q (N, n_w) or None, H, f, (A, b))`` (the last three ``None`` without ``jacobian``).
        """
        nominal = preds[0]
        r_x, J_x = tracking_residuals(nominal, step.ref, self.sq_Q, self.sq_QT, jacobian)
        points = step.w[None, :] if self.points is None else self.points
        r_u, J_u = increment_residuals(self.model, nominal, step.F_prev, step.psi_prev, points, self.sq_R,
                                       self._picks, jacobian)  # (n_w, 3N), (n_w, 3N, 3N)
        n_w, n_u, N = len(points), NU * self.N, self.N
        q = (r_u.reshape(n_w, N, NU) ** 2).sum(axis=2).T  # (N, n_w)
        cost = float(r_x @ r_x + (q.sum() if self.points is None else q.max(axis=1).sum()))
        if not jacobian:
            return cost, q, None, None, None
        J_all = J_u.reshape(n_w * n_u, n_u)  # the points' Jacobians stacked: one BLAS product, not an einsum
        H = 2.0 * J_x.T @ J_x + (2.0 / n_w) * (J_all.T @ J_all)
        f = 2.0 * J_x.T @ r_x
        if self.points is None:  # the increments are residuals of the cost itself
            return cost, None, H, f + 2.0 * J_u[0].T @ r_u[0], (np.zeros((0, n_u)), np.zeros(0))
        g = 2.0 * np.einsum("vkij,vki->kvj", J_u.reshape(n_w, N, NU, n_u), r_u.reshape(n_w, N, NU))  # (N, n_w, 3N)
        A = np.zeros((N, n_w, n_u + N))
        A[:, :, :n_u] = -g
        A[np.arange(N), :, n_u + np.arange(N)] = 1.0
        return cost, q, H, f, (A.reshape(N * n_w, n_u + N), q.ravel())

    def _barrier_rows(self, step: _Step, preds: Sequence[Linearization], jacobian: bool
                      ) -> tuple[np.ndarray, np.ndarray]:
        """The NLP's barrier rows ``c`` at the predictions (n_cbf,; >= 0 is safe) and, with ``jacobian``, their
        Jacobian ``G`` in ``U`` (n_cbf, 3N): the rows' own state Jacobian times the predictions' sensitivities.
        """
        if self._rows is None:
            return np.zeros(0), np.zeros((0, NU * self.N))
        states = np.concatenate([lin.X.ravel() for lin in preds])
        params = (step.margin, step.planes.ravel(), step.traffic)
        if not jacobian:
            return self._rows[0](states, *params)[0], np.zeros((0, NU * self.N))
        S = np.concatenate([lin.S[:, :, lin.cols_v].reshape(-1, NU * self.N) for lin in preds])
        rows, G = self._rows[1](states, S, *params)
        return rows, np.asarray(G).reshape(len(rows), NU * self.N)


def _daqp(H: np.ndarray, f: np.ndarray, A: np.ndarray, upper: np.ndarray, lower: np.ndarray,
          sense: np.ndarray | None) -> tuple[np.ndarray | None, int, np.ndarray | None]:
    """Solve ``lower <= [I; A] z <= upper`` (the first ``len(f)`` bounds simple) by daqp from the active set
    ``sense`` (daqp's flags; empty by default): the solution (None when daqp does not solve it), the exit flag and the
    multipliers.
    """
    import daqp

    start = np.zeros(len(upper), dtype=np.int32) if sense is None else sense.copy()
    try:
        z, _, flag, info = daqp.solve(H, f, A, upper, lower, start, primal_tol=1e-8)
    except Exception as exc:  # adapter boundary: a crash of the third-party solver becomes ours
        raise SolverError(f"daqp crashed: {exc}") from exc
    ok = DAQP_STATUS_MAP.get(int(flag)) in (SolveStatus.OPTIMAL, SolveStatus.OPTIMAL_INACCURATE)
    z = np.asarray(z, dtype=float)
    if not (ok and np.all(np.isfinite(z))):
        return None, int(flag), None
    return z, int(flag), np.asarray(info["lam"], dtype=float)


def _active_set(lam: np.ndarray | None) -> np.ndarray | None:
    """The ``sense`` flags (daqp's) of the constraints active at the multipliers ``lam``: ``ACTIVE`` (1), with
    ``LOWER`` (2) where the lower bound holds (a negative multiplier).
    """
    if lam is None:
        return None
    sense = np.zeros(len(lam), dtype=np.int32)
    on = lam != 0.0
    sense[on] = 1
    sense[on & (lam < 0.0)] |= 2
    return sense


@dataclasses.dataclass(frozen=True)
class _Step:
    """One control step's data: estimate, flow estimate and the nominal prediction's flows, reference,
    previous input and heading, barrier margins, the waterway's half-planes and the traffic's parameters.
    """

    x0: np.ndarray
    w: np.ndarray
    W: np.ndarray
    ref: np.ndarray
    F_prev: np.ndarray
    psi_prev: float
    margin: np.ndarray
    planes: np.ndarray
    traffic: np.ndarray


def _row_functions(graph: RowGraph, n_u: int) -> tuple[FastFunction, FastFunction]:
    """``(states, margin, planes, traffic) -> rows`` and ``(states, S, margin, planes, traffic) -> (rows, J S)``,
    ``J`` the rows' (sparse) Jacobian in the states and ``S`` (n_states, n_u) the states' input sensitivities.
    """
    args = [graph.states, graph.margin, graph.planes, graph.traffic]
    rows = ca.Function("rows", args, [graph.rows])
    z, S = ca.MX.sym("z", graph.states.shape[0]), ca.MX.sym("S", graph.states.shape[0], n_u)
    p = [ca.MX.sym(f"p{i}", a.shape[0]) for i, a in enumerate(args[1:])]
    r = rows(z, *p)
    lin = ca.Function("rows_lin", [z, S, *p], [r, ca.mtimes(ca.jacobian(r, z), S)])
    return FastFunction(rows, copy=True), FastFunction(lin, copy=True)
