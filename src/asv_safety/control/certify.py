r"""The robust certificate of the ``filter`` mode: a plan that stays safe now and can stop safely later.

The nominal tracking MPC proposes inputs :math:`\bar U` (N x 3). :class:`RobustCbfFilter`
returns the nearest inputs :math:`V` such that the prediction of ``N`` free steps with
:math:`V`, followed by ``M`` steps of the stopping policy of :mod:`~asv_safety.control.hold`
towards a hold point :math:`p^\star` (the stopping reference, a :class:`Tail`),

- keeps every barrier's clearance above its margin (growing by ``margin_growth`` per step)
  at every step, for every flow sequence of the robust set (``tube``) or every constant flow
  of its points (``vertices``, ``grid``), and for the estimation error of the initial state;
- ends at :math:`p^\star` with every barrier farther than the hold radius of the
  :class:`~asv_safety.control.terminal.TerminalSet` (how far the vessel holding
  :math:`p^\star` at a holdable heading can be pushed by any flow of the box, for ever).

A plan is certified only when the rows linearized *at it* hold there (its first step exactly,
the rest within ``_SOFT_TOL``); the shifted certified plan is the next step's candidate, and
when no new plan is certified the filter applies the certified plan's next input
(:mod:`~asv_safety.control.filter_mode`). The rows are those of
:mod:`~asv_safety.control.rows`, the QP that of :mod:`~asv_safety.control.certificate_qp`;
``docs/filter.md`` gives the argument and its assumptions.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np

from ..barriers import BarrierSet
from ..disturbance import DisturbanceSet
from ..errors import SolverError
from ..model import NU, CyberShipII
from ..traffic_forecast import TrafficForecast
from .backup import hold_tail, stop_here
from .base import SolveStatus
from .certificate_qp import CertificateQp
from .certificate_result import FilterResult, Step, Try, binding_row
from .filter_config import FilterConfig
from .hold import STOP_GAINS, HoldLaw
from .nonlinear_check import nonlinear_clearance
from .nonlinear_rollouts import OpenLoop, VertexRollouts
from .ocp import ControllerConfig
from .qp import QpBackend, QpProblem, QpSolution
from .qp_backends import make_backend
from .rollout import Linearization, Prediction, Tail
from .rows import TERMINAL, RowSet, certificate_rows
from .terminal import TerminalSet

__all__ = ["FilterConfig", "FilterResult", "RobustCbfFilter"]

_VERIFY_TOL = 1e-6
"""A certified answer's first-step rows, linearized at it, may be violated by at most this (m): float noise."""
_SOFT_TOL = 1e-2
"""A certified answer's later rows (the rest of the plan, its stop, its hold disk), linearized at it, may be
violated by at most this (m): the linearization error the margin growth absorbs."""
_Candidate = tuple[np.ndarray, Tail]
"""A plan to fall back on: free inputs (N, 3) and its stopping reference."""


class RobustCbfFilter:
    """The robust certificate (see the module docstring).

    Parameters
    ----------
    model : CyberShipII
    barriers : BarrierSet
    disturbance : DisturbanceSet
        The flow's box; one in the channel frame is replaced by its earth-frame cover
        (:meth:`~asv_safety.disturbance.DisturbanceSet.earth_cover`).
    controller : ControllerConfig
        Horizon (unless ``settings.horizon``), control period and thrust bounds.
    settings : FilterConfig
    kappa : float
        Standard deviations of the estimation error the rows cover.
    backend : QpBackend, optional
        An already built backend (by default the one ``settings.backend`` names).
    terminal : TerminalSet, optional
        A terminal set of the same stopping policy, flow box and period, to share (its calibration is costly).
    """

    def __init__(self, model: CyberShipII, barriers: BarrierSet, disturbance: DisturbanceSet,
                 controller: ControllerConfig, settings: FilterConfig | None = None, kappa: float = 0.0,
                 backend: QpBackend | None = None, terminal: TerminalSet | None = None) -> None:
        t0 = time.perf_counter()
        self.settings = settings = FilterConfig() if settings is None else settings
        disturbance = disturbance.earth_cover()  # the rows take earth-frame flows and one box for the plan
        self.model, self.barriers, self.disturbance, self.kappa = model, barriers, disturbance, float(kappa)
        self.N, self.M = settings.horizon or controller.horizon, settings.backup_steps
        self.dt, self.robust = controller.dt, settings.robust
        self.u_min, self.u_max = np.asarray(controller.u_min, dtype=float), np.asarray(controller.u_max, dtype=float)
        self.backend = make_backend(settings.backend) if backend is None else backend
        self.law = HoldLaw(model, self.u_min, self.u_max, STOP_GAINS)
        """The stopping policy of the plan's last steps (it holds the hold point for ever after them)."""
        self.terminal = TerminalSet(self.law, disturbance, self.dt, offsets=barriers.hull.offsets) \
            if terminal is None else terminal
        self.points = disturbance.points("grid" if self.robust == "grid" else "vertices")
        self.ancillary = settings.ancillary
        self.prediction = Prediction(model, self.dt, self.N, self.M, self.law, self.ancillary)
        self.open_loop = OpenLoop(model, self.dt)
        self.rollouts = VertexRollouts(model, self.law, self.dt, self.N, self.M, len(disturbance.vertices()) + 1,
                                       self.ancillary, settle=int(round(settings.settle_time / self.dt)))
        self.builder = CertificateQp(self.N, self.u_min, self.u_max, settings.first_step_weight,
                                     settings.slack_penalty, settings.trust_region, settings.input_trust)
        self.build_time = time.perf_counter() - t0

    def __repr__(self) -> str:
        return (f"RobustCbfFilter(N={self.N}, M={self.M}, robust={self.robust!r}, backend={self.backend.name!r}, "
                f"barriers={len(self.barriers)}, terminal={self.terminal!r})")

    def linearize(self, x: np.ndarray, V: np.ndarray, p_star: np.ndarray, w_hat: np.ndarray, tail: Tail
                  ) -> Linearization:
        """The free-then-stopping prediction from ``x`` and its sensitivities, under the flow estimate."""
        w_ff = w_hat if tail.w_ff is None else tail.w_ff
        return self.prediction(x, V, p_star, np.tile(w_hat, (self.N + self.M, 1)), tail, w_ff=w_ff)

    def settle(self, x: np.ndarray, V: np.ndarray, tail: Tail, w_hat: np.ndarray, rounds: int = 2) -> Tail:
        """``tail`` with its hold point moved to where the predicted vessel comes to rest.

        A reference drawn along the route may ask for a sideways move the weak sway gives slowly, so
        the vessel has not settled when the plan ends; moving the hold point to the plan's last
        position (the reference follows) makes the plan end at rest where it can.
        """
        for _ in range(rounds):  # the last state alone: the same as the linearization's, a fifteenth of its cost
            x_end = self.prediction.final(x, V, tail.p_star, np.tile(w_hat, (self.N + self.M, 1)), tail,
                                          w_ff=w_hat if tail.w_ff is None else tail.w_ff)
            gap = x_end[:2] - tail.p_star
            if float(np.hypot(*gap)) < 0.01:
                break
            tail = tail.moved(tail.p_star + gap)
        return tail

    def rows(self, lin: Linearization, w_hat: np.ndarray, margin: np.ndarray, cov: np.ndarray | None,
             forecast: TrafficForecast | None = None) -> RowSet:
        """The certificate's rows at ``lin`` (see :mod:`asv_safety.control.rows`)."""
        return certificate_rows(lin, self.barriers, self.disturbance, w_hat, margin, self.terminal,
                                robust=self.robust, points=self.points, growth=self.settings.margin_growth,
                                cov=cov, kappa=self.kappa, bounds=self.builder.bounds(lin.V, lin.p_star),
                                forecast=forecast, dt=self.dt)

    def problem(self, rows: RowSet, U_nom: np.ndarray, z_lin: np.ndarray, relaxed: bool) -> QpProblem:
        """The QP for given rows (see :mod:`~asv_safety.control.certificate_qp`)."""
        return self.builder.problem(rows, U_nom, z_lin, relaxed)

    def certify(self, x: np.ndarray, U_nom: np.ndarray, w_hat: np.ndarray, margin: np.ndarray | None = None,
                cov: np.ndarray | None = None, candidate: _Candidate | Callable[[], _Candidate] | None = None,
                stop: Callable[[np.ndarray], Tail | None] | None = None, forecast: TrafficForecast | None = None,
                checked: bool = True) -> FilterResult:
        """Certify a nominal sequence.

        Tried in turn, each certified only where the rows linearized at it hold at it: the nominal
        as it is; up to ``iterations`` SQP rounds from it (each with the stopping reference from
        where its answer ends); the QP linearized at ``candidate``, points towards its answer, the
        candidate itself; the same from stopping here (:meth:`_backups`); else the relaxed rung.

        Parameters
        ----------
        x, U_nom : ndarray, shape (6,) and (N, 3)
            Current state estimate; the sequence to stay close to.
        w_hat : ndarray, shape (2,)
            Flow estimate (the prediction's flow, the flows' linearization point).
        margin, cov : ndarray, shape (n_b,) and (6, 6), optional
            Base clearance of every barrier (m; ``min_margin`` by default); the estimate's covariance.
        candidate : (ndarray (N, 3), Tail), or a callable returning one, optional
            The shifted previous plan (a callable: called only if the nominal's rounds certify nothing).
        stop : callable, optional
            ``stop(x_N)``: the stopping reference after free steps ending at ``x_N`` (or ``None``: rest there).
        forecast : TrafficForecast, optional
            The traffic (a barrier per vessel along the plan, its course kept clear of the hold).
        checked : bool
            ``candidate`` held on the nonlinear model when certified (else applied as is only if it holds now).

        Returns
        -------
        FilterResult
            Always; a crashed backend gives the rung ``"failed"``.
        """
        U_nom = np.clip(np.asarray(U_nom, dtype=float).reshape(self.N, NU), self.u_min, self.u_max)
        ctx = Step(x, U_nom, w_hat, np.full(len(self.barriers), self.settings.min_margin) if margin is None
                   else margin, cov, [0.0, 0.0], forecast)
        tries: list[Try] = []
        try:
            V = U_nom
            for it in range(self.settings.iterations):  # sequential QPs, each within the trust region of the last
                tail = self._stopping(ctx, V, stop)
                at = self._evaluate(ctx, np.concatenate([V.ravel(), tail.p_star]), tail)
                if it == 0 and at.everything <= _VERIFY_TOL and self._holds(ctx, at):  # every row, soft ones too
                    return self._result(ctx, at, "hard", "the nominal, untouched", None, None)
                if it > 0 and self._certified(ctx, at):
                    return self._result(ctx, at, "hard", f"after {it} rounds", None, None)
                found = self._solve_and_verify(ctx, at, None, tries)
                if found is not None:
                    return found
                if tries[-1].rung != "unverified":
                    break
                V = tries[-1].z[: NU * self.N].reshape(self.N, NU)
            found = self._backups(ctx, candidate, tries, checked)
            if found is not None:
                return found
        except SolverError as exc:
            if not tries:
                raise
            return self._result(ctx, tries[-1], "failed", str(exc), None, None, status=SolveStatus.SOLVER_ERROR)
        return self._relaxed(ctx, tries)

    def _backups(self, ctx: Step, candidate: _Candidate | Callable[[], _Candidate] | None, tries: list[Try],
                 checked: bool) -> FilterResult | None:
        """From the shifted plan (:meth:`_from_candidate`), then from stopping here: a shifted plan that no
        longer certifies does not make stopping impossible.
        """
        found = self._from_candidate(ctx, candidate, tries, checked and candidate is not None)
        if found is None and candidate is not None:
            found = self._from_candidate(ctx, None, tries, False)
        return found

    def _from_candidate(self, ctx: Step, candidate: _Candidate | Callable[[], _Candidate] | None, tries: list[Try],
                        checked: bool) -> FilterResult | None:
        """The QP linearized at the candidate (by default stopping here), points towards its answer, else the
        candidate itself (one not ``checked`` on the nonlinear model when certified, a stop for instance, only
        when it holds there).
        """
        plan = candidate() if callable(candidate) else candidate
        V_c, tail_c = self.stop_here(ctx.x, ctx.w_hat) if plan is None else plan
        what = "stopping here" if plan is None else "the shifted certified plan" if checked else "the shifted plan"
        first = self._evaluate(ctx, np.concatenate([np.clip(V_c, self.u_min, self.u_max).ravel(), tail_c.p_star]),
                               tail_c)
        base = first if self._certified(ctx, first, nonlinear=not checked) else None
        found = self._solve_and_verify(ctx, first, base, tries)
        if found is None and base is not None:
            found = self._result(ctx, base, "hard", f"the candidate ({what})", None, None)
            return dataclasses.replace(found, linear_only=checked)  # checked: not rolled out again here
        return found

    def stop_here(self, x: np.ndarray, w_hat: np.ndarray) -> tuple[np.ndarray, Tail]:
        """Free inputs and reference that stop the vessel where it is (:func:`~.backup.stop_here`)."""
        return stop_here(self.law, self.terminal.nearest_heading, x, w_hat, self.N, self.M, self.dt)

    def _stopping(self, ctx: Step, V: np.ndarray, stop: Callable[[np.ndarray], Tail | None] | None) -> Tail:
        """The settled stopping reference after the free inputs ``V`` (see :meth:`settle`)."""
        xk = self.open_loop.final(ctx.x, V, ctx.w_hat)
        tail = None if stop is None else stop(xk)
        if tail is None:
            tail = hold_tail(xk, self.M, self.terminal.nearest_heading(float(xk[2]), ctx.w_hat))
        return self.settle(ctx.x, V, tail, ctx.w_hat)

    def _evaluate(self, ctx: Step, z: np.ndarray, tail: Tail) -> Try:
        """Rows linearized at ``z`` and how much ``z`` violates them (m; 0 when it holds exactly)."""
        n = NU * self.N
        t0 = time.perf_counter()
        lin = self.linearize(ctx.x, z[:n].reshape(self.N, NU), z[n:], ctx.w_hat, tail)
        rows = self.rows(lin, ctx.w_hat, ctx.margin, ctx.cov, ctx.forecast)
        ctx.times[0] += time.perf_counter() - t0
        r = rows.A @ z - rows.b
        hard = (rows.kind != TERMINAL) & (rows.step == 1)
        violation = max(0.0, -float(np.min(r[hard]))) if hard.any() else 0.0
        return Try(z.copy(), tail, lin, rows, violation, everything=max(0.0, -float(np.min(r, initial=0.0))))

    def _certified(self, ctx: Step, t: Try, nonlinear: bool = True) -> bool:
        """``t`` keeps its first step exactly, the rest of its plan to within the linearization error, and
        (``nonlinear``) every barrier on the nonlinear model under each corner of the box (:meth:`_holds`).
        """
        return t.violation <= _VERIFY_TOL and t.everything <= _SOFT_TOL and (not nonlinear or self._holds(ctx, t))

    def _holds(self, ctx: Step, t: Try) -> bool:
        """Every barrier holds on the nonlinear, saturating model under each corner flow and the centre (not
        asked of a shifted candidate that was ``checked`` when certified: from where the flow pushed it, it
        asks more).
        """
        n = NU * self.N
        tail = t.tail.moved(t.z[n:]).with_feedforward(t.tail.w_ff if t.tail.w_ff is not None else ctx.w_hat)
        return self.clearance(ctx.x, t.z[:n].reshape(self.N, NU), tail, ctx.forecast, ctx.w_hat) >= 0.0

    def clearance(self, x: np.ndarray, V: np.ndarray, tail: Tail, forecast: TrafficForecast | None = None,
                  w_hat: np.ndarray | None = None) -> float:
        """The plan's least hull clearance (m) on the nonlinear model (:func:`~.nonlinear_check.nonlinear_clearance`;
        the free steps' nominal, with ancillary feedback, under ``w_hat``, by default the tail's feedforward).
        """
        return nonlinear_clearance(self.rollouts, self.barriers, self.disturbance, x, V, tail, forecast, w_hat)

    def _solve_and_verify(self, ctx: Step, at: Try, base: Try | None, tries: list[Try]) -> FilterResult | None:
        """The QP linearized at ``at``; its answer, or a point between ``base`` and it, once verified."""
        rung, qp, sol = self._solve_rungs(at.rows, ctx.U_nom, at.z, ctx.times)
        at.qp, at.sol, at.rung = qp, sol, rung
        tries.append(at)
        if rung != "hard":
            return None
        z_qp = np.clip(sol.x, qp.lb, qp.ub)[: NU * self.N + 2]
        if max(self.builder.slacks(at.rows, sol.x, False)[1].values()) > _SOFT_TOL:
            # the QP keeps the first step by giving up later clearance at this linearization: the answer
            # is a plan only if the rows linearized at it hold there
            trial = self._evaluate(ctx, z_qp, at.tail)
            if self._certified(ctx, trial):
                return self._result(ctx, trial, "hard", "", qp, sol)
            trial.qp, trial.sol, trial.rung = qp, sol, "unverified"
            tries.append(trial)
            return None
        moved = Try(z_qp, at.tail, at.lin, at.rows, 0.0, qp, sol, "hard")
        if np.max(np.abs(z_qp - at.z)) <= self.settings.relinearize_tol and self._holds(ctx, moved):
            return self._result(ctx, moved, "hard", "", qp, sol, qp_rows=at.rows)  # the rows barely move
        steps = (1.0, 0.5, 0.25)[: max(1, self.settings.iterations + 1)] if base is not None else (1.0,)
        for alpha in steps:
            z_a = z_qp if base is None else base.z + alpha * (z_qp - base.z)
            trial = self._evaluate(ctx, z_a, at.tail)
            if self._certified(ctx, trial):
                return self._result(ctx, trial, "hard", "" if alpha == 1.0 else f"{alpha:g} of the way to the QP "
                                    "answer", qp, sol, qp_rows=at.rows if alpha == 1.0 else None)
            if alpha == 1.0:
                trial.qp, trial.sol, trial.rung = qp, sol, "unverified"
                tries.append(trial)
        return None

    def _relaxed(self, ctx: Step, tries: list[Try]) -> FilterResult:
        """No certified point: the relaxed rung.

        Preferred in turn: a point that keeps the first step's rows (the least later violation,
        reported as slack), the relaxed QP's answer, the least violating point tried.
        """
        scored = [t for t in tries if t.rung in ("hard", "unverified")]
        keeps = [t for t in scored if t.violation <= _VERIFY_TOL]
        if keeps:
            t = min(keeps, key=lambda tr: tr.everything)
            return self._result(ctx, t, "relaxed", "the first step certified, the plan's later clearance given up",
                                t.qp, t.sol, slack=t.everything)
        relaxed = [t for t in tries if t.rung == "relaxed" and t.sol is not None]
        if relaxed:
            t = relaxed[0]
            z = np.clip(t.sol.x, t.qp.lb, t.qp.ub)
            first = self.builder.slacks(t.rows, z, True)[0]
            moved = Try(z[: NU * self.N + 2], t.tail, t.lin, t.rows, first, t.qp, t.sol)
            return self._result(ctx, moved, "relaxed", "", t.qp, t.sol, slack=moved.violation, qp_rows=t.rows)
        if scored:  # the first step's clearance first, then the rest of the plan's
            t = min(scored, key=lambda tr: (tr.violation, tr.everything))
            return self._result(ctx, t, "relaxed", "the least violating point (no certified one)", t.qp, t.sol,
                                slack=t.violation)
        last = tries[-1]
        status = SolveStatus.SOLVER_ERROR if last.sol is None else last.sol.status
        return self._result(ctx, last, "failed", f"{self.backend.name}: {status.value}", last.qp, last.sol,
                            status=status)

    def _solve_rungs(self, rows: RowSet, U_nom: np.ndarray, z_lin: np.ndarray, times: list[float]
                     ) -> tuple[str, QpProblem, QpSolution]:
        """The hard rung, then the relaxed one; ``"failed"`` when neither has a solution."""
        for relaxed in (False, True):
            qp = self.problem(rows, U_nom, z_lin, relaxed)
            sol = self.backend.solve(qp)
            times[1] += sol.solve_time
            if sol.found:
                return ("relaxed" if relaxed else "hard"), qp, sol
        return "failed", qp, sol

    def _result(self, ctx: Step, t: Try, rung: str, detail: str, qp: QpProblem | None, sol: QpSolution | None,
                slack: float = 0.0, status: SolveStatus = SolveStatus.OPTIMAL, qp_rows: RowSet | None = None
                ) -> FilterResult:
        n = NU * self.N
        z = t.z
        V, p = z[:n].reshape(self.N, NU), z[n:n + 2]
        rows = t.rows
        soft: dict[str, float] = {}
        if qp_rows is not None and sol is not None and np.all(np.isfinite(sol.x)):
            relaxed = len(sol.x) - n - 2 == int(np.sum(self.builder.prices(qp_rows, True) > 0.0))
            first, soft = self.builder.slacks(qp_rows, sol.x, relaxed)
            slack = max(slack, first)
        names = self.barriers.names + ([] if ctx.forecast is None else ctx.forecast.names)
        binding, kind, step, vertex, resid = binding_row(rows, z, slack, names)
        if sol is not None and status is SolveStatus.OPTIMAL:
            status = sol.status
        tail = t.tail.moved(p).with_feedforward(t.tail.w_ff if t.tail.w_ff is not None else ctx.w_hat)
        return FilterResult(u=V, u_tail=t.lin.U[self.N:].copy(), p_star=p.copy(), tail=tail, x=t.lin.X,
                            u_nominal=ctx.U_nom, status=status, rung=rung, detail=detail, slack=slack,
                            binding=binding, binding_kind=kind, binding_step=step, binding_vertex=vertex,
                            binding_residual=resid, soft_slack=soft, rows=rows, u_linearization=t.lin.V,
                            iterations=len(ctx.times), qp=qp, solution=sol, data_time=ctx.times[0],
                            solve_time=ctx.times[1])

