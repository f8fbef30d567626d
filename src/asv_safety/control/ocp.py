r"""The optimal control problem of the predictive modes, built once as a CasADi NLP.

The tracking problem of every MPC mode, with the flow estimate :math:`\hat w`
held over the horizon (or, with ``flow_model = "prediction"``, :math:`\hat w + \delta w_k`
over stage :math:`k` in the dynamics; ``dw`` is a parameter, zero by default),

.. math::

    \min_{X, F}\; (x_N - r_N)^\top Q_T (x_N - r_N)
        + \sum_{k=0}^{N-1} (x_k - r_k)^\top Q (x_k - r_k) + \Delta\tilde u_k^\top R\,\Delta\tilde u_k

    \text{s.t.}\quad x_0 = \hat x,\quad x_{k+1} = f_d(x_k, F_k, \hat w),\quad
    u_{min} \le F_k \le u_{max},

with :math:`\tilde u_k = F_k - w_F(\psi_k, \hat w)`, :math:`w_F = B_T^{-1}\tau_d`
and :math:`\Delta\tilde u_0 = \tilde u_0 - \tilde u_{-1}` taken against the input
applied at the previous step. The barrier kind adds, along every prediction,

- ``dcbf``: :math:`h_i(x_{k+1}) - (1-\gamma_i)\,h_i(x_k) \ge 0` (the paper's DCBF),
- ``hard``: :math:`h_i(x_{k+1}) \ge 0`,

for :math:`k = 0..N-1` and every barrier :math:`i`, each barrier tightened by a
margin parameter. The waterway, which has no CasADi form, enters as the same rows on
per-step half-planes re-chosen at every solve (parameters,
:mod:`asv_safety.control.banks`). :class:`OcpBuilder` holds the symbols and the constraint
groups; extensions (the min-max epigraph and the robust predictions of
:mod:`asv_safety.control.rmpc`) add variables and constraints before
:meth:`OcpBuilder.build` makes the solver, once, with every step-dependent
quantity (state, flow, reference, previous input, margins, bank half-planes) a parameter.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from .. import _checks as check
from ..barriers import BarrierSet, dcbf_residual
from ..errors import ConfigError
from ..model import NU, NW, NX, CyberShipII
from .banks import BankPlanes
from .nlp import NlpLayout, NlpProblem, RowGraph, nlp_options
from .nlp_codegen import compiled_nlpsol
from .traffic_ocp import TrafficParameters

__all__ = ["MODES", "BarrierKind", "ControllerConfig", "OcpBuilder"]

MODES = ("mpc", "mpc-cbf", "rmpc-hard", "rmpc-cbf", "filter")
"""Controller modes."""


class BarrierKind(enum.Enum):
    """How the barriers enter the optimal control problem."""

    NONE = "none"
    DCBF = "dcbf"
    HARD = "hard"


def _diag(where: str, value: Any, n: int) -> tuple[float, ...]:
    d = check.vector(where, value, n)
    if any(v < 0.0 for v in d):
        raise ConfigError(f"{where} must be non-negative (diagonal weights), got {value!r}", field=where)
    return d


@dataclass(frozen=True)
class ControllerConfig:
    """``[controller]``: mode, horizon, DCBF rates, costs and bounds."""

    mode: str = "filter"
    """One of :data:`MODES`."""
    dt: float = 0.2
    """Control period and prediction step (s)."""
    horizon: int = 10
    """Prediction horizon ``N`` (steps)."""
    gamma_obstacle: float = 0.15
    """DCBF rate of obstacle barriers, in (0, 1]."""
    gamma_border: float = 0.9
    """DCBF rate of border barriers, in (0, 1]."""
    Q: tuple[float, ...] = (2.0, 2.0, 2.0, 1.0, 1.0, 1.0)
    """Stage state weight (diagonal, 6)."""
    QT: tuple[float, ...] = (3.0, 3.0, 3.0, 1.0, 1.0, 1.0)
    """Terminal state weight (diagonal, 6)."""
    R: tuple[float, ...] = (0.1, 0.1, 0.01)
    """Weight on input increments (diagonal, 3)."""
    u_min: tuple[float, float, float] = (-8.0, -8.0, -8.0)
    """Lower thrust bounds (N)."""
    u_max: tuple[float, float, float] = (8.0, 8.0, 8.0)
    """Upper thrust bounds (N)."""
    reference: str = "path"
    """``"path"`` (track the planned route) or ``"goal"`` (the paper's pure regulation)."""
    cruise_speed: float = 0.5
    """Speed along the route (m/s) for ``reference = "path"``."""
    minmax: str = "vertices"
    """rmpc modes: epigraph over the 4 ``"vertices"`` or the whole ``"grid"``."""
    robust_prediction: str = "vertices"
    """rmpc modes: barrier constraints on the ``"nominal"`` prediction only (the paper) or also on one
    prediction per disturbance ``"vertices"`` (robust constraints)."""
    solver: str = "auto"
    """NLP solver: ``"ipopt"``, ``"sqpmethod"`` (CasADi SQP with qrqp) or ``"auto"``
    (sqpmethod for the bound-constrained nominal MPC, IPOPT where DCBF constraints make the NLP non-convex)."""
    method: str = "converged"
    """How the optimization modes solve their NLP each step: ``"converged"`` (``solver`` to its tolerance,
    the reference), ``"rti"`` (``rti_iterations`` SQP steps from the shifted last answer, one dense QP
    for daqp each, the converged solve their cold start and fallback) or ``"sqp"`` (those steps to
    convergence); :mod:`~asv_safety.control.rti_ocp`. Not the ``filter``'s nominal (``filter.nominal``)."""
    rti_iterations: int = 2
    """SQP steps per control step with ``method = "rti"``."""
    time_budget: float | None = None
    """Wall-time deadline of one control step (s); ``None`` means the control period. A step that takes
    longer is counted as a deadline miss; only with ``realtime`` is its answer discarded."""
    flow_model: str = "estimate"
    """The flow the predictions of the MPC modes (and the filter's nominal) use: ``"estimate"`` (the
    flow estimate, held over the horizon), ``"prediction"`` (the estimator's flow along the horizon,
    ``flow_prediction`` at the warm start's positions; held when none is given) or ``"none"`` (zero
    flow: the paper's conventional MPC that does not know the flow). The filter's certificate and
    the rmpc disturbance set are unaffected."""
    traffic_margin: float = 0.05
    """Clearance (m) kept from every traffic vessel's hull circle, beyond the observation noise."""
    traffic_rate: float = 0.05
    """Growth (m/s) of the traffic margin with the prediction time: what a constant course at a speed
    between a stop and the present one does not cover (a turn, an acceleration)."""
    traffic_hold: float = 30.0
    """``filter``: how long (s) a certified plan's hold point must stay clear of the traffic's course."""
    traffic_departure: float = 0.4
    """Speed (m/s) at which a traffic vessel observed at rest may leave along its heading at any moment
    (its forecast then covers that departure); set it to the fastest traffic of the waterway, 0 to assume
    that a vessel at rest stays."""
    traffic_hull: str = "circle"
    """How the controllers cover a traffic vessel's hull rectangle: ``"circle"`` (the circle of its
    half-diagonal) or ``"circles"`` (three circles along it, from its observed length, beam and heading:
    narrower across it)."""
    passing: str = "any"
    """With traffic, the side the route reference gives way on: ``"any"`` (the nearest clear offset) or
    ``"starboard"`` (an oncoming vessel is passed port to port, keeping to the right)."""
    share_plans: bool = False
    """A fleet in ``filter`` mode: each member tells the others the plan it is committed to, which their
    certificates' forecast follows (off: their states only, forecast as straight courses)."""
    fallback: str = "shield"
    """What the optimization modes (``mpc`` ... ``rmpc-cbf``) apply when their optimizer has no answer:
    ``"shield"`` passes the fallback ladder's input (the shifted plan, then braking) through the ``filter``
    mode's robust certificate and applies its answer when it is certified (a plan near that input that
    keeps every barrier for every flow of the set and ends at rest at a clear hold point), else the
    ladder's input; ``"ladder"``: the ladder's input as it is (the paper's methods alone, which have no
    terminal set and can lose feasibility for good)."""
    shield: str = "auto"
    """With ``fallback = "shield"``, which inputs of the optimization modes pass through the certificate:
    ``"fallback"`` the fallback ladder's only; ``"always"`` every step's, the optimizer's answer too (its
    plan is the sequence the certificate stays closest to, and the certificate's last plan continues
    when no plan near the answer certifies): the mode is then recursively feasible as ``filter`` is,
    for a certificate per step; ``"auto"``: ``"always"`` for ``rmpc-cbf``, the reference mode, whose
    contract is every barrier for every flow of the set, ``"fallback"`` for the paper's baselines
    (``mpc``, ``mpc-cbf``, ``rmpc-hard``), which run as the paper's comparisons show them
    (``docs/decisions.md``, *Fallback ladder*)."""
    realtime: bool = False
    """Enforce the deadline on the wall clock (hardware in the loop): IPOPT stops at it and a later answer
    is replaced by the fallback ladder. Off by default, so that a simulated run depends only on the
    scenario and the seed, never on the machine's load (solvers are limited in iterations)."""

    def __post_init__(self) -> None:
        check.set_field(self, "mode", check.choice("controller.mode", self.mode, MODES))
        check.set_field(self, "dt", check.positive("controller.dt", self.dt))
        check.set_field(self, "horizon", check.integer("controller.horizon", self.horizon, 1))
        for name in ("gamma_obstacle", "gamma_border"):
            check.set_field(self, name, check.unit_rate(f"controller.{name}", getattr(self, name)))
        check.set_field(self, "Q", _diag("controller.Q", self.Q, 6))
        check.set_field(self, "QT", _diag("controller.QT", self.QT, 6))
        check.set_field(self, "R", _diag("controller.R", self.R, 3))
        lo, hi = check.vector("controller.u_min", self.u_min, 3), check.vector("controller.u_max", self.u_max, 3)
        for i in range(3):
            if not lo[i] < hi[i]:
                raise ConfigError(f"controller.u_min[{i}] = {lo[i]} must be below controller.u_max[{i}] = {hi[i]}",
                                  field="controller.u_min")
            if not lo[i] <= 0.0 <= hi[i]:
                raise ConfigError(f"controller thrust bounds must contain 0 (component {i}: [{lo[i]}, {hi[i]}])",
                                  field="controller.u_min")
        check.set_field(self, "u_min", lo)
        check.set_field(self, "u_max", hi)
        check.set_field(self, "reference", check.choice("controller.reference", self.reference, ("path", "goal")))
        check.set_field(self, "cruise_speed", check.positive("controller.cruise_speed", self.cruise_speed))
        check.set_field(self, "minmax", check.choice("controller.minmax", self.minmax, ("vertices", "grid")))
        check.set_field(self, "robust_prediction",
                        check.choice("controller.robust_prediction", self.robust_prediction, ("nominal", "vertices")))
        check.set_field(self, "solver", check.choice("controller.solver", self.solver, ("auto", "ipopt", "sqpmethod")))
        check.set_field(self, "method", check.choice("controller.method", self.method, ("converged", "rti", "sqp")))
        check.set_field(self, "rti_iterations",
                        check.integer("controller.rti_iterations", self.rti_iterations, 1, 10))
        if self.time_budget is not None:
            check.set_field(self, "time_budget", check.positive("controller.time_budget", self.time_budget))
        check.set_field(self, "fallback", check.choice("controller.fallback", self.fallback, ("shield", "ladder")))
        check.set_field(self, "shield", check.choice("controller.shield", self.shield, ("auto", "fallback", "always")))
        if self.shield == "always" and self.fallback != "shield":
            raise ConfigError('controller.shield = "always" needs controller.fallback = "shield" (the certificate '
                              f"the answers pass through), got fallback = {self.fallback!r}", field="controller.shield")
        check.set_field(self, "realtime", check.boolean("controller.realtime", self.realtime))
        check.set_field(self, "share_plans", check.boolean("controller.share_plans", self.share_plans))
        check.set_field(self, "passing", check.choice("controller.passing", self.passing, ("any", "starboard")))
        check.set_field(self, "traffic_hull",
                        check.choice("controller.traffic_hull", self.traffic_hull, ("circle", "circles")))
        for name, top in (("traffic_margin", 10.0), ("traffic_rate", 10.0), ("traffic_hold", 3600.0),
                          ("traffic_departure", 10.0)):
            check.set_field(self, name, check.nonnegative(f"controller.{name}", getattr(self, name), maximum=top))
        check.set_field(self, "flow_model",
                        check.choice("controller.flow_model", self.flow_model, ("estimate", "prediction", "none")))

    @property
    def deadline(self) -> float:
        """The step deadline (s): ``time_budget``, or the control period."""
        return self.time_budget if self.time_budget is not None else self.dt

    @property
    def wall_time_limit(self) -> float | None:
        """The solvers' wall-clock limit (s): the deadline with ``realtime``, else ``None``."""
        return self.deadline if self.realtime else None

    def shields_answers(self, mode: str) -> bool:
        """Whether the answers of ``mode``'s optimizer pass through the certificate (``shield``)."""
        return self.fallback == "shield" and (self.shield == "always" or (self.shield == "auto" and mode == "rmpc-cbf"))

    def nlp_solver(self, constrained: bool) -> str:
        """``"auto"`` -> sqpmethod for bound-only problems, IPOPT when barrier constraints are present."""
        if self.solver != "auto":
            return self.solver
        return "ipopt" if constrained else "sqpmethod"


class OcpBuilder:
    """Symbols and constraint groups of the tracking OCP (multiple shooting, CasADi SX).

    Parameters
    ----------
    model : CyberShipII
        The controller's model (its RK4 step over ``config.dt``).
    barriers : BarrierSet
    config : ControllerConfig
    barrier : BarrierKind
        How the barriers enter (none, the DCBF condition, or the hard state constraint).
    n_traffic : int
        Traffic vessels (their rows, :mod:`~asv_safety.control.traffic_ocp`, enter like the barriers).

    Attributes
    ----------
    X, U : casadi.SX
        States (6, N+1) and inputs (3, N) of the nominal prediction.
    x0, w, ref, F_prev, psi_prev, margin : casadi.SX
        The parameters: estimate, flow estimate, reference (6, N+1), previous input and
        the heading it was applied at, barrier margins (n_b,).
    """

    def __init__(self, model: CyberShipII, barriers: BarrierSet, config: ControllerConfig,
                 barrier: BarrierKind, n_traffic: int = 0) -> None:
        self.model, self.barriers, self.config, self.barrier = model, barriers, config, barrier
        self.traffic = TrafficParameters(n_traffic, config.dt) if n_traffic and barrier is not BarrierKind.NONE \
            else None
        N, nb = config.horizon, len(barriers)
        self.N = N
        self.fd = model.discrete(config.dt)
        self.X = ca.SX.sym("X", NX, N + 1)
        self.U = ca.SX.sym("U", NU, N)
        self.x0 = ca.SX.sym("x0", NX)
        self.w = ca.SX.sym("w", NW)
        self.dw = ca.SX.sym("dw", NW, N)  # the flow over stage k is w + dw_k in the nominal prediction
        self.ref = ca.SX.sym("ref", NX, N + 1)
        self.F_prev = ca.SX.sym("F_prev", NU)  # input applied over the previous period
        self.psi_prev = ca.SX.sym("psi_prev")  # heading when it was applied
        self.margin = ca.SX.sym("margin", nb)  # barrier tightening, 0 by default
        self.Q, self.QT, self.R = (ca.DM(np.diag(np.asarray(v, dtype=float))) for v in (config.Q, config.QT, config.R))
        self.blocks: list[Any] = [ca.vec(self.X), ca.vec(self.U)]
        self.equalities: list[Any] = self.shooting(self.X, self.w, self.dw)
        self.inequalities: list[Any] = []  # g >= 0, before the barrier rows (the epigraph)
        self.predictions: list[Any] = [self.X]
        self.prediction_flows: list[np.ndarray] = []  # the constant flow of each extra prediction
        self.n_epigraph = 0  # rows of self.inequalities
        self.n_t = 0  # epigraph variables, placed right after U

    # -- terms ---------------------------------------------------------------------------
    def shooting(self, X: Any, w: Any, dw: Any = None) -> list[Any]:
        """Initial-state and dynamics equalities of a prediction ``X`` under the flow ``w`` (plus ``dw_k``
        over stage ``k`` when given).
        """
        flow = (lambda k: w) if dw is None else (lambda k: w + dw[:, k])
        return [X[:, 0] - self.x0] + [self.fd(X[:, k], self.U[:, k], flow(k)) - X[:, k + 1] for k in range(self.N)]

    def tracking(self, k: int) -> Any:
        """``(x_k - r_k)' Q (x_k - r_k)``."""
        e = self.X[:, k] - self.ref[:, k]
        return ca.mtimes([e.T, self.Q, e])

    def terminal(self) -> Any:
        """``(x_N - r_N)' Q_T (x_N - r_N)``."""
        eN = self.X[:, self.N] - self.ref[:, self.N]
        return ca.mtimes([eN.T, self.QT, eN])

    def increment(self, k: int, wk: Any) -> Any:
        """``du~' R du~`` with ``u~ = F - w_F(psi, w)``, the same ``w`` in ``u~_k`` and ``u~_{k-1}``."""
        wF = self.model.thrust_equivalent_sym
        U, X = self.U, self.X
        ut_last = self.F_prev - wF(self.psi_prev, wk) if k == 0 else U[:, k - 1] - wF(X[2, k - 1], wk)
        du = (U[:, k] - wF(X[2, k], wk)) - ut_last
        return ca.mtimes([du.T, self.R, du])

    def nominal_cost(self) -> Any:
        """The tracking cost with the flow estimate."""
        return sum(self.tracking(k) + self.increment(k, self.w) for k in range(self.N)) + self.terminal()

    # -- extensions --------------------------------------------------------------------------
    def add_prediction(self, w: Sequence[float]) -> Any:
        """One more prediction under the constant flow ``w``, sharing the inputs; returns its states."""
        Xv = ca.SX.sym("Xv", NX, self.N + 1)
        self.blocks.append(ca.vec(Xv))
        self.equalities += self.shooting(Xv, ca.DM(np.asarray(w, dtype=float)))
        self.predictions.append(Xv)
        self.prediction_flows.append(np.asarray(w, dtype=float))
        return Xv

    def bank_planes(self) -> BankPlanes | None:
        """The waterway's half-plane parameters over every prediction, or ``None`` (no waterway or no barrier)."""
        water = self.barriers.waterway
        if water is None or self.barrier is BarrierKind.NONE:
            return None
        return BankPlanes(water, self.barriers.hull, self.N, len(self.predictions))

    @property
    def n_circles(self) -> int:
        """Circles of the hull the symbolic barriers are kept for (1 for the one circle)."""
        return 1 if self.barriers.hull.rotation_invariant else self.barriers.hull.n

    def barrier_rows(self, banks: BankPlanes | None = None) -> list[Any]:
        """The barrier constraints (``>= 0``) on every prediction, nominal first.

        One column per prediction and step: the symbolic barriers' rows (one per barrier and hull
        circle, circle-major, :attr:`~asv_safety.barriers.BarrierSet.casadi_hull`), then the
        rows of ``banks`` (the waterway's half-planes, ``K`` per hull circle, with the waterway's
        margin and rate), then one row per traffic vessel.
        """
        if self.barrier is BarrierKind.NONE or not (len(self.barriers) or self.traffic is not None):
            return []
        hard = self.barrier is BarrierKind.HARD
        sym = self.barriers.symbolic
        n_sym, n_c = int(np.sum(sym)), self.n_circles
        one = self.barriers.hull.rotation_invariant  # the one circle at the reference point: h of the position
        hfun = self.barriers.casadi if one else self.barriers.casadi_hull
        gamma = ca.repmat(ca.DM(self.barriers.gammas[sym]), n_c, 1)
        margin = ca.repmat(self.margin[0:n_sym], n_c, 1)  # a barrier's margin holds for each of its circles
        i_w = self.barriers.names.index("waterway") if banks is not None else -1
        rows = []
        for index, Xp in enumerate(self.predictions):
            for k in range(self.N):
                col = []
                if n_sym:
                    h0 = hfun(Xp[0:2 if one else 3, k]) - margin
                    h1 = hfun(Xp[0:2 if one else 3, k + 1]) - margin
                    col.append(h1 if hard else dcbf_residual(h1, h0, gamma))
                if banks is not None:
                    col.append(banks.rows(index, k, Xp, self.margin[i_w], float(self.barriers.gammas[i_w]), hard))
                if self.traffic is not None:
                    col.append(self.traffic.rows(k, Xp, self.config.gamma_obstacle, hard))
                rows.append(ca.vertcat(*col))
        return rows

    # -- the solver ----------------------------------------------------------------------------
    def build(self, cost: Any, name: str, solver: str, max_wall_time: float | None = None) -> NlpProblem:
        """Make the NLP solver (once; a bound-constrained sqpmethod on compiled functions, ``nlp_codegen``).

        Parameters
        ----------
        cost : casadi.SX
            The objective (:meth:`nominal_cost`, or the min-max one).
        name, solver : str
            The solver's name; ``"ipopt"`` or ``"sqpmethod"``.
        max_wall_time : float, optional
            IPOPT's wall-time limit (s).
        """
        N, nb, banks = self.N, len(self.barriers), self.bank_planes()
        cbf = self.barrier_rows(banks)
        n_eq, n_cbf = sum(int(g.shape[0]) for g in self.equalities), sum(int(c.shape[0]) for c in cbf)
        g_all, z = ca.vertcat(*self.equalities, *self.inequalities, *cbf), ca.vertcat(*self.blocks)
        planes = banks.symbol if banks is not None else ca.SX(0, 1)
        traffic = self.traffic.symbol if self.traffic is not None else ca.SX(0, 1)
        p = ca.vertcat(self.x0, self.w, ca.vec(self.ref), self.F_prev, self.psi_prev, self.margin, planes, traffic,
                       ca.vec(self.dw))
        problem, options = {"x": z, "p": p, "f": cost, "g": g_all}, nlp_options(solver, max_wall_time=max_wall_time)
        # the bound-constrained SQP spends half its time in function evaluations: compiled (the same answers
        # to the last bit); IPOPT's own work dominates its solves, and a constrained NLP's C is large (decisions)
        bounds_only = solver == "sqpmethod" and self.barrier is BarrierKind.NONE and not self.inequalities
        nlp = compiled_nlpsol(name, solver, problem, options, enabled=None if bounds_only else False)
        layout = NlpLayout(N=N, n_barriers=nb, n_z=int(z.shape[0]), n_eq=n_eq, n_epigraph=self.n_epigraph,
                           n_cbf=n_cbf, n_t=self.n_t, n_predictions=len(self.predictions),
                           n_planes=banks.n_rows if banks is not None else 0,
                           n_traffic=self.traffic.count if self.traffic is not None else 0, n_circles=self.n_circles)
        rows = RowGraph(ca.vertcat(*[ca.vec(Xp) for Xp in self.predictions]), self.margin, planes, traffic,
                        ca.vertcat(*cbf) if cbf else ca.SX(0, 1))
        return NlpProblem(nlp, layout, solver, self.model, self.config.dt, self.config.u_min, self.config.u_max,
                          self.prediction_flows, banks, self.traffic, rows)
