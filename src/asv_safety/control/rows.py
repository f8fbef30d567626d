r"""The rows of the certificate's QP, from a :class:`~asv_safety.control.rollout.Linearization`.

Decision variables :math:`z = (V, p^\star)`: the free inputs and the hold point.
Every row is linear, :math:`a^\top z \ge b`, and holds for every admissible flow
sequence and, to :math:`\kappa` standard deviations, for the estimation error of
the initial state:

- **barrier rows**, every step :math:`k = 1..K` and barrier :math:`i`:
  :math:`d_i(p_k) \ge \mu_i + \delta k`, with :math:`d_i` the hull's clearance (m),
  linearized along the prediction (:math:`d_i` is convex in the position, so its
  tangent bounds it from below; a border's is exact);
- **terminal rows**: the plan ends in the terminal set,
  :math:`|u_K|, |v_K| \le \nu_{in}`, :math:`|r_K| \le r_{in}` and
  :math:`e_\theta^\top (p_K - p^\star) \le \rho_{in}\cos(\pi/8)` for eight directions
  :math:`e_\theta` (an octagon inside the disk of radius :math:`\rho_{in}`);
- **hold rows**: the disk of radius :math:`\rho_{hold}` around :math:`p^\star` is clear,
  :math:`d_i(p^\star) \ge \mu_i + \rho_{hold}`.

**Robustness.** A row's linear model in the flows is :math:`a_W^\top (W - \hat W)`
with :math:`\hat W = (\hat w, .., \hat w)`; its worst case over the flow set is
subtracted from the right-hand side:

- ``tube``: every sequence of the box, step by step:
  :math:`\sum_j a_{W,j}^\top (c - \hat w) - |a_{W,j}|^\top r`;
- ``vertices`` / ``grid``: every constant flow of the listed points,
  :math:`\min_v (\sum_j a_{W,j})^\top (w_v - \hat w)` (the two give the same rows).

**Estimation error.** With the covariance :math:`P` of the state estimate the row is
tightened by :math:`\kappa \sqrt{a_{x_0}^\top P a_{x_0}}`, the initial-state error
propagated along the prediction (closed loop in the hold steps).

Rows that the variable bounds make redundant are dropped: a row is kept only when
:math:`\min_{lb \le z \le ub} a^\top z < b`, which is exact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..barriers import BarrierSet
from ..disturbance import DisturbanceSet
from ..model import NU
from .hold import TerminalSet
from .rollout import Linearization

__all__ = ["RowSet", "certificate_rows"]

_DIRECTIONS = np.array([[math.cos(a), math.sin(a)] for a in np.linspace(0.0, 2.0 * math.pi, 8, endpoint=False)])
_COS8 = math.cos(math.pi / 8.0)  # the octagon of apothem rho cos(pi/8) lies inside the disk of radius rho


@dataclass(frozen=True)
class RowSet:
    """Rows ``A z >= b`` with what each one is.

    Attributes
    ----------
    A : ndarray, shape (m, 3N + 2)
    b : ndarray, shape (m,)
    kind : ndarray of str, shape (m,)
        ``"barrier"``, ``"terminal"`` or ``"hold"``.
    barrier : ndarray of int, shape (m,)
        Barrier index (-1 for terminal rows).
    step : ndarray of int, shape (m,)
        Prediction step ``k`` (``K`` for terminal and hold rows).
    vertex : ndarray of int, shape (m,) or None
        Worst flow point of each row (``vertices``/``grid``), ``None`` for ``tube``.
    dropped : int
        Redundant rows left out.
    """

    A: np.ndarray
    b: np.ndarray
    kind: np.ndarray
    barrier: np.ndarray
    step: np.ndarray
    vertex: np.ndarray | None
    dropped: int


def _worst_flow(aw: np.ndarray, w_hat: np.ndarray, box: DisturbanceSet, robust: str, points: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray | None]:
    """Worst ``a_W (W - W_hat)`` of each row over the flow set; ``aw`` has shape (m, K, 2)."""
    if robust == "tube":
        return (np.einsum("mkj,j->m", aw, box.center - w_hat) - np.abs(aw).sum(axis=1) @ box.half_width), None
    shift = aw.sum(axis=1) @ (points - w_hat).T  # (m, points)
    idx = np.argmin(shift, axis=1)
    return shift[np.arange(len(aw)), idx], idx


def _estimate(a0: np.ndarray, cov: np.ndarray | None, kappa: float) -> np.ndarray:
    if cov is None or kappa == 0.0:
        return np.zeros(len(a0))
    return kappa * np.sqrt(np.maximum(np.einsum("mi,ij,mj->m", a0, cov, a0), 0.0))


def certificate_rows(lin: Linearization, barriers: BarrierSet, box: DisturbanceSet, w_hat: np.ndarray,
                     margin: np.ndarray, terminal: TerminalSet, *, robust: str, points: np.ndarray,
                     growth: float, cov: np.ndarray | None, kappa: float,
                     bounds: tuple[np.ndarray, np.ndarray]) -> RowSet:
    """Every row of the module docstring, for the linearization ``lin``.

    Parameters
    ----------
    lin : Linearization
    barriers : BarrierSet
    box : DisturbanceSet
    w_hat : ndarray, shape (2,)
        The flow the prediction used.
    margin : ndarray, shape (n_b,)
        Base margin of every barrier (m).
    terminal : TerminalSet
    robust : {"tube", "vertices", "grid"}
    points : ndarray, shape (n_p, 2)
        Flow points of ``vertices``/``grid``.
    growth : float
        Margin added per prediction step (m).
    cov : ndarray, shape (6, 6) or None
        Covariance of the state estimate.
    kappa : float
    bounds : (ndarray, ndarray)
        Bounds of ``z`` (for dropping redundant rows).
    """
    K, N, nb = lin.K, lin.N, len(barriers)
    z_bar = np.concatenate([lin.V.ravel(), lin.p_star])
    cv, cp, cw, c0 = lin.cols_v, lin.cols_p, lin.cols_w, lin.cols_x0
    blocks = []
    # barrier rows at every step
    if nb:
        d, g = barriers.distances(lin.X[1:, :2])
        J = g[..., 0, None] * lin.S[1:, None, 0, :] + g[..., 1, None] * lin.S[1:, None, 1, :]  # (K, nb, n_s)
        J = J.reshape(K * nb, -1)
        mu = (margin[None, :] + growth * np.arange(1, K + 1)[:, None]).ravel()
        blocks.append(("barrier", J, mu - d.ravel(), np.tile(np.arange(nb), K), np.repeat(np.arange(1, K + 1), nb)))
    # terminal rows: velocities and the position relative to the hold point
    SK, xK = lin.S[K], lin.X[K]
    bound = np.array([terminal.nu_in, terminal.nu_in, terminal.r_in])
    for j in range(3):
        for sign in (1.0, -1.0):  # sign * x_K[3 + j] <= bound  <=>  -sign * x >= -bound
            row = -sign * SK[3 + j]
            blocks.append(("terminal", row[None, :], np.array([-bound[j] + sign * xK[3 + j]]), np.array([-1]),
                           np.array([K])))
    pos = -(_DIRECTIONS @ SK[0:2])  # -(e . p_K) >= -rho_in - e . p*  (the p* term is added below)
    pos[:, cp] += _DIRECTIONS
    rhs = -terminal.rho_in * _COS8 + _DIRECTIONS @ (xK[0:2] - lin.p_star)
    blocks.append(("terminal", pos, rhs, np.full(8, -1), np.full(8, K)))
    kinds, As, bs, bars, steps, verts = [], [], [], [], [], []
    for kind, J, b0, bar, stp in blocks:
        worst, vert = _worst_flow(J[:, cw].reshape(len(J), K, 2), w_hat, box, robust, points)
        b = b0 - worst + _estimate(J[:, c0], cov, kappa)
        a = np.concatenate([J[:, cv], J[:, cp]], axis=1)
        As.append(a)
        bs.append(b + a @ z_bar)
        kinds += [kind] * len(J)
        bars.append(bar)
        steps.append(stp)
        verts.append(vert if vert is not None else np.full(len(J), -1))
    # hold rows: a disk around p* clear of every barrier (deterministic: p* is a decision variable)
    if nb:
        d_p, g_p = barriers.distances(lin.p_star[None, :])
        a = np.zeros((nb, NU * N + 2))
        a[:, NU * N:] = g_p[0]
        As.append(a)
        bs.append(margin + terminal.rho_hold - d_p[0] + g_p[0] @ lin.p_star)
        kinds += ["hold"] * nb
        bars.append(np.arange(nb))
        steps.append(np.full(nb, K))
        verts.append(np.full(nb, -1))
    A, b = np.concatenate(As), np.concatenate(bs)
    lo, hi = bounds
    keep = np.sum(np.minimum(A * lo, A * hi), axis=1) < b
    vertex = None if robust == "tube" else np.concatenate(verts)[keep]
    return RowSet(A=A[keep], b=b[keep], kind=np.array(kinds)[keep], barrier=np.concatenate(bars)[keep],
                  step=np.concatenate(steps)[keep], vertex=vertex, dropped=int(np.sum(~keep)))
