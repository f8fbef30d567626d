r"""The rows of the certificate's QP, from a :class:`~asv_safety.control.rollout.Linearization`.

Decision variables :math:`z = (V, p^\star)`: the free inputs and where the stopping
reference ends.
Every row is linear, :math:`a^\top z \ge b`, and holds for every admissible flow
sequence and, to :math:`\kappa` standard deviations, for the estimation error of
the initial state:

- **barrier rows**, every step :math:`k = 1..K` and barrier :math:`i`:
  :math:`d_i(p_k) \ge \mu_i + \delta k`, with :math:`d_i` the hull's clearance (m),
  linearized along the prediction (:math:`d_i` is convex in the position, so its
  tangent bounds it from below; a border's is exact; the waterway's is replaced by the
  separating half-planes of its two nearest boundary segments, affine and exact). With a
  hull of several circles (:mod:`~asv_safety.hull`) there is one row per circle, at its
  centre :math:`q_{c,k} = p_k + o_c e(\psi_k)`, which is not linear in the heading: the
  tangent misses at most :math:`|o_c| \Delta\psi^2 / 2`, which the nonlinear check of the plan
  covers;
- **hold rows** (kind ``TERMINAL``), one per barrier (and circle): the disk the held vessel
  stays in after the plan clears it, :math:`d_i(p^\star) \ge \mu_i + \delta K + R_i`, with
  :math:`R_i` the hold radius of :meth:`TerminalSet.radius` against the barrier's
  gradient (:func:`hold_radius`).

**Robustness.** A row's linear model in the flows is :math:`a_W^\top (W - \hat W)`
with :math:`\hat W = (\hat w, .., \hat w)`; its worst case over the flow set is
subtracted from the right-hand side:

- ``tube``: every sequence of the box over the free steps, step by step,
  :math:`\sum_{j<N} a_{W,j}^\top (c - \hat w) - |a_{W,j}|^\top r`, and one constant
  flow of the box over the stopping steps (the vessel slows down in a field that does
  not change in time: the flow it meets changes little), its worst corner;
- ``vertices`` / ``grid``: every constant flow of the listed points,
  :math:`\min_v (\sum_j a_{W,j})^\top (w_v - \hat w)` (the two give the same rows).

**Estimation error.** With the covariance :math:`P` of the state estimate the row is
tightened by :math:`\kappa \sqrt{a_{x_0}^\top P a_{x_0}}`, the initial-state error
propagated along the prediction (closed loop in the hold steps).

Rows that the variable bounds make redundant are dropped: a row is kept only when
:math:`\min_{lb \le z \le ub} a^\top z < b`, which is exact.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..barriers import BarrierSet
from ..disturbance import DisturbanceSet
from ..model import NU
from ..traffic_forecast import TrafficForecast
from .rollout import Linearization
from .terminal import TerminalSet

__all__ = ["BARRIER", "KINDS", "TERMINAL", "RowSet", "certificate_rows"]

_TrafficAt = Callable[[np.ndarray, "float | None"], tuple[np.ndarray, np.ndarray]]
"""``traffic(points, radius) -> (d, g)``: the traffic's clearances of a circle of ours at the points."""

BARRIER, TERMINAL = 0, 1
KINDS = ("barrier", "terminal")
"""Row kinds (``RowSet.kind`` holds their codes): a barrier at a prediction step, or a hold row (the
hold disk around the stopping point clear of a barrier)."""



@dataclass(frozen=True)
class RowSet:
    """Rows ``A z >= b`` with what each one is.

    Attributes
    ----------
    A : ndarray, shape (m, 3N + 2)
    b : ndarray, shape (m,)
    kind : ndarray of int, shape (m,)
        :data:`BARRIER` or :data:`TERMINAL` (names in :data:`KINDS`).
    barrier : ndarray of int, shape (m,)
        Barrier index (-1 for terminal rows).
    step : ndarray of int, shape (m,)
        Prediction step ``k`` (``K`` for terminal and hold rows).
    vertex : ndarray of int, shape (m,) or None
        Worst flow point of each row (``vertices``/``grid``), ``None`` for ``tube``.
    dropped : int
        Redundant rows left out after they were assembled (rows far from every reachable
        position are not even assembled).
    """

    A: np.ndarray
    b: np.ndarray
    kind: np.ndarray
    barrier: np.ndarray
    step: np.ndarray
    vertex: np.ndarray | None
    dropped: int


def _worst_flow(aw: np.ndarray, w_hat: np.ndarray, box: DisturbanceSet, robust: str, points: np.ndarray,
                N: int) -> tuple[np.ndarray, np.ndarray | None]:
    """Worst ``a_W (W - W_hat)`` of each row over the flow set; ``aw`` has shape (m, 2K), step by step.

    ``tube``: any sequence over the ``N`` free steps, then one constant flow over the stopping
    steps (the vessel slows down in a stationary field); ``vertices``/``grid``: one constant flow.
    """
    K = aw.shape[1] // 2
    if robust == "tube":
        worst = aw @ np.tile(box.center - w_hat, K) - np.abs(aw) @ np.tile(box.half_width, K)
        return worst, None
    shift = aw.reshape(len(aw), K, 2).sum(axis=1) @ (points - w_hat).T  # (m, points)
    idx = np.argmin(shift, axis=1)
    return shift[np.arange(len(aw)), idx], idx


def _estimate(a0: np.ndarray, cov: np.ndarray | None, kappa: float) -> np.ndarray:
    if cov is None or kappa == 0.0:
        return np.zeros(len(a0))
    return kappa * np.sqrt(np.maximum(np.einsum("mi,ij,mj->m", a0, cov, a0), 0.0))


def certificate_rows(lin: Linearization, barriers: BarrierSet, box: DisturbanceSet, w_hat: np.ndarray,
                     margin: np.ndarray, terminal: TerminalSet, *, robust: str, points: np.ndarray,
                     growth: float, cov: np.ndarray | None, kappa: float,
                     bounds: tuple[np.ndarray, np.ndarray], forecast: TrafficForecast | None = None,
                     dt: float = 0.0) -> RowSet:
    """Every row of the module docstring, for the linearization ``lin``.

    Parameters
    ----------
    lin, barriers, box, terminal : Linearization, BarrierSet, DisturbanceSet, TerminalSet
    w_hat : ndarray, shape (2,)
        The flow the prediction used.
    margin : ndarray, shape (n_b,)
        Base margin of every barrier (m).
    robust, points : {"tube", "vertices", "grid"}, ndarray (n_p, 2)
        The flow set's form, and its points for ``vertices``/``grid``.
    growth : float
        Margin added per prediction step (m).
    cov, kappa : ndarray (6, 6) or None, float
        Covariance of the state estimate; the standard deviations covered.
    bounds : (ndarray, ndarray)
        Bounds of ``z`` (for dropping redundant rows).
    forecast, dt : TrafficForecast or None, float
        The traffic, one more barrier per vessel (its clearance at step ``k`` the one ``k dt`` ahead,
        its hold row against its course), and the prediction step (s).
    """
    K, N, moving = lin.K, lin.N, _Moving(forecast, dt)
    nb, margin = len(barriers) + len(moving), np.concatenate([margin, np.zeros(len(moving))])
    z_bar = np.concatenate([lin.V.ravel(), lin.p_star])
    cv, cp, cw, c0 = lin.cols_v, lin.cols_p, lin.cols_w, lin.cols_x0
    lo, hi = bounds
    Js, bs0, kind, bar, stp = [], [], [], [], []
    if nb:  # barrier rows at every step, but only those some decision, flow or estimate could violate
        J, b0, owner, step = _barrier_rows(lin, barriers, moving, margin, growth, terminal.spread(w_hat), cov, kappa,
                                           lo, hi)
        Js.append(J)
        bs0.append(b0)
        kind.append(np.full(len(b0), BARRIER))
        bar.append(owner)
        stp.append(step)
    J = np.concatenate(Js) if Js else np.zeros((0, lin.S.shape[2]))
    worst, vert = _worst_flow(J[:, cw], w_hat, box, robust, points, N)
    A = np.concatenate([J[:, cv], J[:, cp]], axis=1)
    b = (np.concatenate(bs0) if bs0 else np.zeros(0)) - worst + _estimate(J[:, c0], cov, kappa) + A @ z_bar
    verts = [vert if vert is not None else np.full(len(J), -1)]
    if nb:  # the hold disk: where the plan comes to rest must stay clear for ever after it
        At, bt, owner_t = _hold_rows(lin, barriers, moving, margin + growth * K, terminal, w_hat, cov, kappa)
        A, b = np.vstack([A, At]), np.concatenate([b, bt])
        kind.append(np.full(len(bt), TERMINAL))
        bar.append(owner_t)
        stp.append(np.full(len(bt), K))
        verts.append(np.full(len(bt), -1))
    keep = np.where(A > 0.0, A * lo, A * hi).sum(axis=1) < b  # exact: the row can bind somewhere in the box
    vertex = None if robust == "tube" else np.concatenate(verts)[keep]

    def cat(parts: list[np.ndarray], dtype: type) -> np.ndarray:
        return np.concatenate(parts).astype(dtype) if parts else np.zeros(0, dtype)

    return RowSet(A=A[keep], b=b[keep], kind=cat(kind, int)[keep], barrier=cat(bar, int)[keep],
                  step=cat(stp, int)[keep], vertex=vertex, dropped=int(np.sum(~keep)))


def _barrier_rows(lin: Linearization, barriers: BarrierSet, moving: _Moving, margin: np.ndarray, growth: float,
                  flow_spread: np.ndarray, cov: np.ndarray | None, kappa: float, lo: np.ndarray, hi: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Barrier rows ``J dz >= b0`` (before the flow's worst case) that could bind, their barriers and steps.

    A row is left out when its clearance exceeds what every decision in the box, every flow and
    the estimate's spread could take away (first order). One row per hull circle (and step), at
    the circle's centre, for the fixed barriers and the traffic alike.
    """
    K, cv, cp, cw, c0 = lin.K, lin.cols_v, lin.cols_p, lin.cols_w, lin.cols_x0
    Js, b0s, owners, steps = [], [], [], []
    for d, g, owner, Sq in _column_groups(lin, barriers, moving):
        mu = margin[owner][None, :] + growth * np.arange(1, K + 1)[:, None]
        Sp = np.abs(Sq)  # (K, 2, n_s): |d q_k / d .|, so |g . dq| <= the sum over both rows
        reach = Sp[:, :, cv.start:cp.stop].sum(axis=1) @ (hi - lo)
        flow = Sp[:, :, cw].sum(axis=1) @ np.tile(flow_spread, K)  # |W - W_hat| over the box
        spread = 0.0 if cov is None else kappa * np.sqrt(np.einsum("kij,jl,kil->k", Sq[:, :, c0], cov, Sq[:, :, c0]))
        k_i, b_i = np.nonzero(d - mu <= (reach + flow + spread)[:, None])
        Js.append(g[k_i, b_i, 0, None] * Sq[k_i, 0, :] + g[k_i, b_i, 1, None] * Sq[k_i, 1, :])
        b0s.append(mu[k_i, b_i] - d[k_i, b_i])
        owners.append(owner[b_i])
        steps.append(k_i + 1)
    return np.concatenate(Js), np.concatenate(b0s), np.concatenate(owners), np.concatenate(steps)


def _column_groups(lin: Linearization, barriers: BarrierSet, moving: _Moving
                   ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Clearances (K, n), gradients (K, n, 2), barriers (n,) and the sensitivities (K, 2, n_s) of the points
    they are measured at, along the plan: at the reference point for a one-circle hull, else one group per
    circle of the hull (:meth:`~asv_safety.hull.Hull.centre_sensitivities`), the traffic's included.
    """
    X = lin.X[1:]
    groups = _circle_groups(barriers, X[:, :2], X[:, 2], moving.at(np.arange(1, lin.K + 1)))
    Sq = None if barriers.hull.rotation_invariant else barriers.hull.centre_sensitivities(lin.S[1:], X[:, 2])
    return [(d, g, owner, lin.S[1:, 0:2, :] if c is None else Sq[:, c]) for d, g, owner, c in groups]


def _circle_groups(barriers: BarrierSet, points: np.ndarray, headings: np.ndarray, traffic: _TrafficAt | None
                   ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, int | None]]:
    """Clearances (K, n), gradients (K, n, 2) and barriers (n,) at poses ``points`` (K, 2), ``headings`` (K,),
    with the hull circle they are measured for: ``None`` for the reference point (the one circle), else the
    circle's index, at its centre. ``traffic(centres, radius)``: the traffic's clearances of a circle of ours
    of ``radius`` (``None``: the hull's ``r_a``) at the centres, appended to every group.
    """
    hull = barriers.hull
    if hull.rotation_invariant:
        return [(*_clearances(barriers, points, None if traffic is None else traffic(points, None)), None)]
    q = hull.centres(points, headings)
    return [(*_clearances(barriers, q[:, c], None if traffic is None else traffic(q[:, c], hull.radius),
                          circles=True), c) for c in range(hull.n)]


def hold_radius(lin: Linearization, terminal: TerminalSet, w_hat: np.ndarray, cov: np.ndarray | None,
                kappa: float, directions: np.ndarray | None = None, offset: float = 0.0) -> np.ndarray:
    """The hold's reach against each direction after the plan ``lin`` (:meth:`TerminalSet.radius`): from
    where its last state is, for every flow of the box and initial error, to rest at its hold point for ever;
    ``offset``: of the hull circle that far ahead on the centre line.
    """
    K, psi = lin.K, _rest_heading(lin)
    e = lin.X[K] - terminal.rest(lin.p_star, psi)
    e[2] = np.angle(np.exp(1j * e[2]))
    w_ff = w_hat if lin.tail is None or lin.tail.w_ff is None else lin.tail.w_ff  # what the hold cancels
    return terminal.radius(psi, e, lin.S[K][:, lin.cols_w], w_ff, lin.S[K][:, lin.cols_x0], cov, kappa,
                           directions, w_plan=w_hat, offset=offset)


def _rest_heading(lin: Linearization) -> float:
    """The heading the plan comes to rest at (rad): its stopping reference's last."""
    return float(lin.tail.ref[-1, 4]) if lin.tail is not None else float(lin.X[lin.K, 2])


def _clearances(barriers: BarrierSet, points: np.ndarray, traffic: tuple[np.ndarray, np.ndarray] | None = None,
                circles: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Clearances (K, n_c) and gradients (K, n_c, 2) of every barrier, and each column's barrier (n_c,).

    The waterway gives two columns: the separating half-planes of its two nearest boundary segments.
    ``traffic``: the traffic's clearances and gradients at the points, appended (barriers
    ``len(barriers) + j``). ``circles``: of one of the hull's circles at the points, not the enclosing one.
    """
    d, g = barriers.distances(points, circles)
    owner = np.arange(d.shape[1])
    if barriers.waterway is not None:  # its signed distance is replaced by affine bounds that hold at corners
        dw, gw = barriers.waterway_planes(points, circles=circles)
        iw = d.shape[1] - 1
        d, g = np.concatenate([d[:, :iw], dw], axis=1), np.concatenate([g[:, :iw], gw], axis=1)
        owner = np.concatenate([owner[:iw], np.full(dw.shape[1], iw)])
    if traffic is not None:
        d, g = np.concatenate([d, traffic[0]], axis=1), np.concatenate([g, traffic[1]], axis=1)
        owner = np.concatenate([owner, len(barriers) + np.arange(traffic[0].shape[1])])
    return d, g, owner


def _hold_rows(lin: Linearization, barriers: BarrierSet, moving: _Moving, margin: np.ndarray, terminal: TerminalSet,
               w_hat: np.ndarray, cov: np.ndarray | None, kappa: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    r"""``d_i(q*) >= margin_i + R_i`` for every barrier, linear in the hold point (rows over ``z``), and
    the barrier of each row.

    ``R_i`` is the hold's reach along the barrier's gradient at the hold point: by the convexity of
    the clearance (a disk's, a half-plane's), the whole hold then keeps the barrier's margin. With a
    hull of several circles there is one row per circle, at its place at rest
    :math:`q^\star_c = p^\star + o_c e(\psi^\star)` (which moves with the hold point, the heading at
    rest fixed), with that circle's reach, for the fixed barriers and the traffic alike.
    """
    groups = _circle_groups(barriers, lin.p_star[None, :], np.array([_rest_heading(lin)]), moving.held(lin.K))
    n = NU * lin.N
    As, bs, owners = [], [], []
    for d, g, owner, c in groups:
        offset = 0.0 if c is None else barriers.hull.offsets[c]
        R = hold_radius(lin, terminal, w_hat, cov, kappa, directions=g[0], offset=offset)
        A = np.zeros((len(owner), n + 2))
        A[:, n:] = g[0]
        As.append(A)
        bs.append(margin[owner] + R - d[0] + g[0] @ lin.p_star)
        owners.append(owner)
    return np.vstack(As), np.concatenate(bs), np.concatenate(owners)


@dataclass(frozen=True)
class _Moving:
    """The traffic's clearances along a plan (none without a forecast)."""

    forecast: TrafficForecast | None
    dt: float

    def __len__(self) -> int:
        return 0 if self.forecast is None else len(self.forecast)

    def at(self, steps: np.ndarray) -> _TrafficAt | None:
        """Clearances (K, n) and gradients (K, n, 2) at points (K, 2) of prediction steps ``steps`` (K,),
        of a circle of ours of a radius there (``None``: the hull's ``r_a``).
        """
        forecast, tau = self.forecast, self.dt * np.asarray(steps, dtype=float)
        if forecast is None:
            return None
        return lambda points, radius: forecast.distances(points, tau, radius)

    def held(self, K: int) -> _TrafficAt | None:
        """:meth:`at` for hold points: reached ``K dt`` ahead, held for the hold time."""
        forecast = self.forecast
        if forecast is None:
            return None
        return lambda points, radius: forecast.hold_distances(points, K * self.dt, radius)
