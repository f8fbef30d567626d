r"""The robust certificate of the ``filter`` mode: a plan that stays safe now and stops safely later.

The nominal tracking MPC proposes inputs :math:`\bar U` (N x 3).
:class:`RobustCbfFilter` returns the nearest inputs :math:`V` such that the
prediction of ``N`` free steps with :math:`V`, followed by ``M`` steps of the hold
policy of :mod:`~asv_safety.control.hold` towards a hold point :math:`p^\star`,

- keeps every barrier's clearance above its margin at every step, for every flow
  sequence of the robust set (``tube``) or every constant flow of its points
  (``vertices``, ``grid``), and for the estimation error of the initial state;
- ends in the terminal set around :math:`p^\star` (nearly at rest, near
  :math:`p^\star`), from which the hold policy keeps the vessel within
  :math:`\rho_{hold}` of :math:`p^\star` for ever, under every constant flow of the box;
- keeps that disk clear of every barrier.

So a certified plan always has a safe continuation, and the shifted plan (its free
inputs moved by one step, the first hold input appended, the same hold point) is a
candidate for the next step: the certificate is built to stay feasible
(``docs/filter.md`` gives the argument and its assumptions). The rows are those of
:mod:`~asv_safety.control.rows`; the QP is

.. math::

    \min_{V, p^\star, s}\; \sum_k \omega_k \lVert V_k - \bar U_k\rVert^2
        + \epsilon \lVert p^\star - \bar p^\star\rVert^2 + \rho (s + s^2)
    \quad\text{s.t.}\quad A (V, p^\star) + s \ge b,\quad u_{min} \le V_k \le u_{max},\quad
    |p^\star - \bar p^\star|_\infty \le \rho_{tr},

with :math:`s = 0` on the ``"hard"`` rung and :math:`s \ge 0` (metres of clearance
given up, reported) on the ``"relaxed"`` rung. It is linearized at the shifted
previous plan and re-linearized once at its answer when that moved far.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .. import _checks as check
from ..barriers import BarrierSet
from ..disturbance import DisturbanceSet
from ..errors import ConfigError, SolverError
from ..model import NU, CyberShipII
from .base import SolveStatus
from .hold import HoldLaw, TerminalSet, cached_hold_radius
from .ocp import ControllerConfig
from .qp import QpBackend, QpProblem, QpSolution
from .qp_backends import make_backend
from .rollout import Linearization, Prediction
from .rows import RowSet, certificate_rows

__all__ = ["FilterConfig", "FilterResult", "RobustCbfFilter"]

_VERIFY_TOL = 1e-6
"""A certified answer's rows, linearized at it, may be violated by at most this (m): float noise."""


@dataclass(frozen=True)
class FilterConfig:
    """``[filter]``: the robust certificate of the ``filter`` mode."""

    robust: str = "tube"
    """``"tube"`` (every flow sequence in the box), ``"vertices"`` or ``"grid"`` (every constant flow of
    the box's corners or of its quantized points: the same rows)."""
    backend: str = "daqp"
    """QP solver: ``"daqp"`` (called directly), ``"qpsolvers:<name>"``, ``"osqp"``, ``"cvxpy"``, ``"cvxpy:<S>"``."""
    horizon: int | None = None
    """Free steps of the certified plan; ``None`` uses the MPC horizon."""
    backup_steps: int = 30
    """Steps of the hold policy after the free steps (the certified stop)."""
    first_step_weight: float = 10.0
    """Weight of the first input in the least-squares objective (later steps weigh 1)."""
    slack_penalty: float = 1.0e5
    """Linear and quadratic penalty on the relaxed rung's slack (m)."""
    iterations: int = 2
    """Linearize-and-solve rounds per step (the second re-linearizes at the first answer)."""
    relinearize_tol: float = 0.05
    """Skip the next round when the answer moved less than this (N) from the linearization point."""
    min_margin: float = 0.03
    """Least clearance (m) kept from every barrier, also with an exact state."""
    margin_growth: float = 0.0005
    """Clearance (m) added per prediction step: room for the linearization error, which makes the
    shifted plan feasible at the next step."""
    hold_radius: float | None = None
    """Radius (m) the hold policy may stray from its hold point; ``None`` measures it on the model."""
    trust_region: float = 1.0
    """How far (m) the hold point may move per linearization."""

    def __post_init__(self) -> None:
        check.set_field(self, "robust", check.choice("filter.robust", self.robust, ("tube", "vertices", "grid")))
        b = self.backend
        if not isinstance(b, str) or not (b in ("daqp", "cvxpy", "osqp") or b.startswith(("qpsolvers:", "cvxpy:"))):
            raise ConfigError(f"filter.backend must be 'daqp', 'cvxpy', 'cvxpy:<SOLVER>', 'osqp' or "
                              f"'qpsolvers:<name>', got {b!r}", field="filter.backend")
        if self.horizon is not None:
            check.set_field(self, "horizon", check.integer("filter.horizon", self.horizon, 1, 100))
        check.set_field(self, "backup_steps", check.integer("filter.backup_steps", self.backup_steps, 1, 200))
        check.set_field(self, "first_step_weight", check.positive("filter.first_step_weight", self.first_step_weight))
        check.set_field(self, "slack_penalty", check.positive("filter.slack_penalty", self.slack_penalty))
        check.set_field(self, "iterations", check.integer("filter.iterations", self.iterations, 1, 10))
        check.set_field(self, "relinearize_tol", check.nonnegative("filter.relinearize_tol", self.relinearize_tol))
        check.set_field(self, "min_margin", check.nonnegative("filter.min_margin", self.min_margin))
        check.set_field(self, "margin_growth", check.nonnegative("filter.margin_growth", self.margin_growth))
        if self.hold_radius is not None:
            check.set_field(self, "hold_radius", check.nonnegative("filter.hold_radius", self.hold_radius))
        check.set_field(self, "trust_region", check.positive("filter.trust_region", self.trust_region))


@dataclass(frozen=True)
class FilterResult:
    """Result of :meth:`RobustCbfFilter.certify` (always returned).

    Attributes
    ----------
    u : ndarray, shape (N, 3)
        Certified free inputs (the nominal ones when ``rung`` is ``"failed"``).
    u_tail : ndarray, shape (M, 3)
        The hold policy's inputs along the certified prediction.
    p_star : ndarray, shape (2,)
        The certified hold point.
    x : ndarray, shape (K+1, 6)
        The certified prediction (nominal flow).
    u_nominal : ndarray, shape (N, 3)
    status : SolveStatus
    rung : str
        ``"hard"``, ``"relaxed"`` (a QP answer) or ``"failed"`` (none).
    detail : str
        The backend's words when it failed.
    slack : float
        Clearance given up on the relaxed rung (m), 0 on the hard one.
    binding, binding_kind : str or None
        Barrier and kind (``"barrier"``, ``"terminal"``, ``"hold"``) of the tightest row.
    binding_step : int
    binding_vertex : int or None
        Worst flow point of that row (``vertices``/``grid``).
    binding_residual : float
        ``a z + s - b`` of that row (0 when active).
    rows : RowSet
        The rows of the last linearization.
    u_linearization : ndarray, shape (N, 3)
    iterations : int
    qp : QpProblem or None
    solution : QpSolution or None
    data_time, solve_time : float
        Seconds in the prediction and rows, and in the solver(s).
    """

    u: np.ndarray
    u_tail: np.ndarray
    p_star: np.ndarray
    x: np.ndarray
    u_nominal: np.ndarray
    status: SolveStatus
    rung: str
    detail: str
    slack: float
    binding: str | None
    binding_kind: str | None
    binding_step: int
    binding_vertex: int | None
    binding_residual: float
    rows: RowSet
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
        """Clearance given up (m)."""
        return self.slack

    @property
    def modified(self) -> float:
        """``max |U - U_nominal|``."""
        return float(np.max(np.abs(self.u - self.u_nominal), initial=0.0))


class RobustCbfFilter:
    """The robust certificate (see the module docstring).

    Parameters
    ----------
    model : CyberShipII
    barriers : BarrierSet
    disturbance : DisturbanceSet
    controller : ControllerConfig
        Horizon (unless ``settings.horizon``), control period and thrust bounds.
    settings : FilterConfig
    kappa : float
        Standard deviations of the estimation error the rows cover.
    backend : QpBackend, optional
        An already built backend (by default the one ``settings.backend`` names).
    """

    def __init__(self, model: CyberShipII, barriers: BarrierSet, disturbance: DisturbanceSet,
                 controller: ControllerConfig, settings: FilterConfig | None = None, kappa: float = 0.0,
                 backend: QpBackend | None = None) -> None:
        t0 = time.perf_counter()
        self.settings = settings = FilterConfig() if settings is None else settings
        self.model, self.barriers, self.disturbance, self.kappa = model, barriers, disturbance, float(kappa)
        self.N, self.M = settings.horizon or controller.horizon, settings.backup_steps
        self.dt, self.robust = controller.dt, settings.robust
        self.u_min, self.u_max = np.asarray(controller.u_min, dtype=float), np.asarray(controller.u_max, dtype=float)
        self.backend = make_backend(settings.backend) if backend is None else backend
        self.law = HoldLaw(model, self.u_min, self.u_max)
        rho = settings.hold_radius
        base = TerminalSet()
        rho = cached_hold_radius(self.law, disturbance, base, self.dt) if rho is None else rho
        self.terminal = TerminalSet(base.rho_in, base.nu_in, base.r_in, rho)
        self.points = disturbance.points("grid" if self.robust == "grid" else "vertices")
        self.prediction = Prediction(model, self.dt, self.N, self.M, self.law)
        self.build_time = time.perf_counter() - t0

    def __repr__(self) -> str:
        return (f"RobustCbfFilter(N={self.N}, M={self.M}, robust={self.robust!r}, backend={self.backend.name!r}, "
                f"barriers={len(self.barriers)}, rho_hold={self.terminal.rho_hold:.3f})")

    @property
    def iterations(self) -> int:
        """Linearize-and-solve rounds per step."""
        return self.settings.iterations

    def linearize(self, x: np.ndarray, V: np.ndarray, p_star: np.ndarray, w_hat: np.ndarray) -> Linearization:
        """The free-then-hold prediction from ``x`` and its sensitivities, under the flow estimate."""
        return self.prediction(x, V, p_star, np.tile(w_hat, (self.N + self.M, 1)))

    def rows(self, lin: Linearization, w_hat: np.ndarray, margin: np.ndarray, cov: np.ndarray | None) -> RowSet:
        """The certificate's rows at ``lin`` (see :mod:`asv_safety.control.rows`)."""
        return certificate_rows(lin, self.barriers, self.disturbance, w_hat, margin, self.terminal,
                                robust=self.robust, points=self.points, growth=self.settings.margin_growth,
                                cov=cov, kappa=self.kappa, bounds=self._bounds(lin.p_star))

    def _bounds(self, p_lin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tr = self.settings.trust_region
        return (np.concatenate([np.tile(self.u_min, self.N), p_lin - tr]),
                np.concatenate([np.tile(self.u_max, self.N), p_lin + tr]))

    def problem(self, rows: RowSet, U_nom: np.ndarray, p_lin: np.ndarray, relaxed: bool) -> QpProblem:
        """The QP for given rows (``relaxed`` adds the slack variable)."""
        s = self.settings
        omega = np.ones(self.N)
        omega[0] = s.first_step_weight
        eps = 1e-3
        diag = np.concatenate([2.0 * np.repeat(omega, NU), [2.0 * eps] * 2])
        q = np.concatenate([-2.0 * np.repeat(omega, NU) * U_nom.ravel(), -2.0 * eps * p_lin])
        lb, ub = self._bounds(p_lin)
        G = -rows.A
        h = -rows.b
        if relaxed:
            diag, q = np.append(diag, 2.0 * s.slack_penalty), np.append(q, s.slack_penalty)
            G = np.hstack([G, -np.ones((len(G), 1))])
            lb, ub = np.append(lb, 0.0), np.append(ub, np.inf)
        return QpProblem(np.diag(diag), q, G, h, lb, ub)

    def certify(self, x: np.ndarray, U_nom: np.ndarray, w_hat: np.ndarray, margin: np.ndarray | None = None,
                U_lin: np.ndarray | None = None, p_lin: np.ndarray | None = None,
                cov: np.ndarray | None = None) -> FilterResult:
        """Certify a nominal sequence.

        Parameters
        ----------
        x : ndarray, shape (6,)
            Current state estimate.
        U_nom : ndarray, shape (N, 3)
            The sequence to stay close to.
        w_hat : ndarray, shape (2,)
            Flow estimate: the prediction's flow and the linearization point of the flows.
        margin : ndarray, shape (n_b,), optional
            Base clearance of every barrier (m); ``min_margin`` by default.
        U_lin, p_lin : ndarray, optional
            Where to linearize first (the shifted previous plan and its hold point); by default
            ``U_nom`` and the current position.
        cov : ndarray, shape (6, 6), optional
            Covariance of the state estimate.

        Returns
        -------
        FilterResult
            A crashed backend gives the rung ``"failed"``.
        """
        U_nom = np.clip(np.asarray(U_nom, dtype=float).reshape(self.N, NU), self.u_min, self.u_max)
        V = U_nom if U_lin is None else np.clip(np.asarray(U_lin, dtype=float).reshape(self.N, NU), self.u_min,
                                                 self.u_max)
        p = np.asarray(x[:2] if p_lin is None else p_lin, dtype=float)
        margin = np.full(len(self.barriers), self.settings.min_margin) if margin is None else margin
        times = [0.0, 0.0]
        z = np.concatenate([V.ravel(), p])
        try:
            return self._iterate(x, U_nom, w_hat, margin, cov, z, times)
        except SolverError as exc:
            lin = self.linearize(x, V, p, w_hat)
            return self._result(z, lin, self.rows(lin, w_hat, margin, cov), U_nom, V, SolveStatus.SOLVER_ERROR,
                                "failed", str(exc), None, None, 0, times)

    def _iterate(self, x: np.ndarray, U_nom: np.ndarray, w_hat: np.ndarray, margin: np.ndarray,
                 cov: np.ndarray | None, z: np.ndarray, times: list[float]) -> FilterResult:
        """Linearize, solve, verify.

        A QP answer counts as certified only once the rows linearized at it hold at it (no
        linearization error); else the candidate (the first point) when its rows hold.
        """
        n = NU * self.N
        candidate = None  # (z, lin, rows) of the first point, when its own rows hold there
        relaxed = None
        sol: QpSolution | None = None
        qp: QpProblem | None = None
        for it in range(self.iterations + 1):
            t0 = time.perf_counter()
            lin = self.linearize(x, z[:n].reshape(self.N, NU), z[n:], w_hat)
            rows = self.rows(lin, w_hat, margin, cov)
            times[0] += time.perf_counter() - t0
            holds = not len(rows.b) or float(np.min(rows.A @ z - rows.b)) >= -_VERIFY_TOL
            if it and holds and sol is not None:  # the last answer is certified at its own linearization
                return self._result(z, lin, rows, U_nom, z[:n].reshape(self.N, NU), sol.status, "hard", "", sol,
                                    qp, it, times)
            if not it and holds:
                candidate = (z.copy(), lin, rows)
            if it == self.iterations:
                break
            rung, qp, sol = self._solve_rungs(rows, U_nom, z[n:], times)
            if rung == "failed":
                return self._fallback_result(candidate, relaxed, x, U_nom, lin, rows, z, sol, qp, it, times)
            z_new = np.clip(sol.x, qp.lb, qp.ub)[: n + 2]
            if rung == "relaxed":
                relaxed = (z_new, lin, rows, sol, qp)
                break
            if np.max(np.abs(z_new - z)) <= self.settings.relinearize_tol:  # too close to move the rows
                return self._result(z_new, lin, rows, U_nom, z[:n].reshape(self.N, NU), sol.status, "hard", "",
                                    sol, qp, it + 1, times)
            z = z_new
        return self._fallback_result(candidate, relaxed, x, U_nom, lin, rows, z, sol, qp, it, times)

    def _fallback_result(self, candidate: tuple | None, relaxed: tuple | None, x: np.ndarray, U_nom: np.ndarray,
                         lin: Linearization, rows: RowSet, z: np.ndarray, sol: QpSolution | None,
                         qp: QpProblem | None, it: int, times: list[float]) -> FilterResult:
        """No verified QP answer: the candidate when it holds, else the relaxed answer, else failed."""
        n = NU * self.N
        if candidate is not None:
            zc, lin_c, rows_c = candidate
            return self._result(zc, lin_c, rows_c, U_nom, zc[:n].reshape(self.N, NU), SolveStatus.OPTIMAL, "hard",
                                "the shifted certified plan (no verified QP answer)", sol, qp, it + 1, times)
        if relaxed is not None:
            zr, lin_r, rows_r, sol_r, qp_r = relaxed
            return self._result(zr, lin_r, rows_r, U_nom, lin_r.V, sol_r.status, "relaxed", "", sol_r, qp_r,
                                it + 1, times)
        status = SolveStatus.SOLVER_ERROR if sol is None else sol.status
        return self._result(z, lin, rows, U_nom, lin.V, status, "failed", f"{self.backend.name}: {status.value}",
                            sol, qp, it + 1, times)

    def _solve_rungs(self, rows: RowSet, U_nom: np.ndarray, p_lin: np.ndarray, times: list[float]
                     ) -> tuple[str, QpProblem, QpSolution]:
        """The hard rung, then the relaxed one; ``"failed"`` when neither has a solution."""
        for relaxed in (False, True):
            qp = self.problem(rows, U_nom, p_lin, relaxed)
            sol = self.backend.solve(qp)
            times[1] += sol.solve_time
            if sol.found:
                return ("relaxed" if relaxed else "hard"), qp, sol
        return "failed", qp, sol

    def _result(self, z: np.ndarray, lin: Linearization, rows: RowSet, U_nom: np.ndarray, V_lin: np.ndarray,
                status: SolveStatus, rung: str, detail: str, sol: QpSolution | None, qp: QpProblem | None, it: int,
                times: list[float]) -> FilterResult:
        n = NU * self.N
        V, p = z[:n].reshape(self.N, NU), z[n:n + 2]
        slack = float(max(sol.x[-1], 0.0)) if rung == "relaxed" and sol is not None else 0.0
        binding = kind = None
        step, vertex, resid = -1, None, float("nan")
        if len(rows.b):
            r = rows.A @ z + slack - rows.b
            j = int(np.argmin(r))
            bi = int(rows.barrier[j])
            binding, kind = (self.barriers.names[bi] if bi >= 0 else "terminal"), str(rows.kind[j])
            step, resid = int(rows.step[j]), float(r[j])
            vertex = None if rows.vertex is None else int(rows.vertex[j])
        return FilterResult(u=V, u_tail=lin.U[self.N:].copy(), p_star=p.copy(), x=lin.X, u_nominal=U_nom,
                            status=status, rung=rung, detail=detail, slack=slack, binding=binding,
                            binding_kind=kind, binding_step=step, binding_vertex=vertex, binding_residual=resid,
                            rows=rows, u_linearization=V_lin, iterations=it, qp=qp, solution=sol,
                            data_time=times[0], solve_time=times[1])
