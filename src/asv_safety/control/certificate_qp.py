r"""The certificate's QP, built from its rows.

.. math::

    \min_{V, p^\star, s}\; \sum_k \omega_k \lVert V_k - \bar U_k\rVert^2
        + \epsilon \lVert p^\star - \bar p^\star\rVert^2 + \textstyle\sum_j c_j (s_j + s_j^2)
    \quad\text{s.t.}\quad A (V, p^\star) + s \ge b,\quad s \ge 0,\quad
    \max(u_{min}, \bar V_k - \delta_u) \le V_k \le \min(u_{max}, \bar V_k + \delta_u),\quad
    |p^\star - \bar p^\star|_\infty \le \delta_p,

with one slack :math:`s_j` per soft row and price :math:`c_j`: the first step's rows are hard
(:math:`c_j = \infty`, no slack) on the ``"hard"`` rung and cost ``100 c`` on the ``"relaxed"``
one, the later free steps' ``10 c``, the stopping plan's and the hold rows' ``c``
(``slack_penalty``). :math:`\bar V, \bar p^\star` is the linearization point, ``delta_u`` and
``delta_p`` the trust regions (``input_trust``, ``trust_region``).
"""

from __future__ import annotations

import numpy as np

from ..model import NU
from .qp import QpProblem
from .rows import TERMINAL, RowSet

__all__ = ["CertificateQp"]

_POINT_WEIGHT = 1e-3
"""Weight of the hold point's move: small, it only makes the QP strictly convex in ``p*``."""


class CertificateQp:
    """Builds the certificate's QP for ``N`` free steps (see the module docstring).

    Parameters
    ----------
    N : int
    u_min, u_max : ndarray, shape (3,)
    first_step_weight, slack_penalty, trust_region, input_trust : float
        As in :class:`~asv_safety.control.certify.FilterConfig`.
    """

    def __init__(self, N: int, u_min: np.ndarray, u_max: np.ndarray, first_step_weight: float,
                 slack_penalty: float, trust_region: float, input_trust: float) -> None:
        self.N, self.u_min, self.u_max = N, u_min, u_max
        self.omega = np.ones(N)
        self.omega[0] = first_step_weight
        self.penalty, self.trust_region, self.input_trust = slack_penalty, trust_region, input_trust

    def bounds(self, V_lin: np.ndarray, p_lin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The box: the thrust bounds within the input trust region, the hold point's trust region."""
        tr, tu = self.trust_region, self.input_trust
        V = np.asarray(V_lin, dtype=float).ravel()
        lo = np.maximum(np.tile(self.u_min, self.N), V - tu)
        hi = np.minimum(np.tile(self.u_max, self.N), V + tu)
        return np.concatenate([lo, p_lin - tr]), np.concatenate([hi, p_lin + tr])

    def problem(self, rows: RowSet, U_nom: np.ndarray, z_lin: np.ndarray, relaxed: bool) -> QpProblem:
        """The QP for ``rows`` linearized at ``z_lin`` (``relaxed`` lets the first step's rows give way)."""
        n = NU * self.N
        w = np.repeat(self.omega, NU)
        diag = np.concatenate([2.0 * w, [2.0 * _POINT_WEIGHT] * 2])
        p_lin = z_lin[n:]
        q = np.concatenate([-2.0 * w * U_nom.ravel(), -2.0 * _POINT_WEIGHT * p_lin])
        lb, ub = self.bounds(z_lin[:n], p_lin)
        # one slack per soft row, so only the rows that must give way do
        price = self.prices(rows, relaxed)
        soft = np.flatnonzero(price > 0.0)
        E = np.zeros((len(rows.b), len(soft)))
        E[soft, np.arange(len(soft))] = -1.0
        G, h = np.hstack([-rows.A, E]), -rows.b
        diag, q = np.concatenate([diag, 2.0 * price[soft]]), np.concatenate([q, price[soft]])
        lb, ub = np.concatenate([lb, np.zeros(len(soft))]), np.concatenate([ub, np.full(len(soft), np.inf)])
        return QpProblem(np.diag(diag), q, G, h, lb, ub)

    def prices(self, rows: RowSet, relaxed: bool) -> np.ndarray:
        """Slack price of every row: 0 for a hard row (the first step's, unless ``relaxed``)."""
        p = self.penalty
        price = np.where(rows.kind == TERMINAL, p, np.where(rows.step > self.N, p, 10.0 * p))
        first = (rows.kind != TERMINAL) & (rows.step == 1)
        price[first] = 100.0 * p if relaxed else 0.0
        return price

    def slacks(self, rows: RowSet, x_qp: np.ndarray, relaxed: bool) -> tuple[float, dict[str, float]]:
        """The slack an answer used: on the first step (the relaxed rung's), and per kind of soft row."""
        price = self.prices(rows, relaxed)
        soft = np.flatnonzero(price > 0.0)
        values = np.zeros(len(rows.b))
        values[soft] = np.maximum(x_qp[NU * self.N + 2: NU * self.N + 2 + len(soft)], 0.0)
        barrier = rows.kind != TERMINAL
        groups = {"first": barrier & (rows.step == 1), "free": barrier & (rows.step > 1) & (rows.step <= self.N),
                  "stop": barrier & (rows.step > self.N), "terminal": ~barrier}
        out = {k: float(np.max(values[m], initial=0.0)) for k, m in groups.items()}
        return out["first"], out
