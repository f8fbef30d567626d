r"""The waterway's banks in the optimal control problems: per-step half-planes as parameters.

The waterway barrier :math:`h^w(p) = \mathrm{sd}(p) - r_a` has no CasADi form
(:attr:`~asv_safety.barriers.BarrierSet.symbolic`). The OCPs hold it through affine
half-planes instead, re-chosen at every solve and passed as parameters, so the NLP is built
once. For prediction :math:`P` (the nominal one, then the robust ones) and step
:math:`k = 0..N-1`, the planes :math:`(n_{kj}, c_{kj})`, :math:`j = 1..K`, are the separating
half-planes of the :math:`K` boundary segments nearest :math:`\bar p_{k+1}`, the position
:math:`k+1` of the initial guess of :math:`P` (the shifted previous plan; a zero-input rollout
when there is none) (:meth:`~asv_safety.waterway.Waterway.nearest_half_planes` with
``kind="separating"``). Each gives the affine clearance

.. math::

    h_{kj}(p) = n_{kj}^\top p + c_{kj} - r_a - \mu ,

with the waterway's margin :math:`\mu`, and the rows of step :math:`k` are
:math:`h_{kj}(p_{k+1}) - (1-\gamma)\,h_{kj}(p_k) \ge 0` (``dcbf``, with the waterway's rate)
or :math:`h_{kj}(p_{k+1}) \ge 0` (``hard``). A plane equal to an earlier one of its step (the
two segments of a vertex that is the nearest point give the same tangent) is replaced by
:data:`DISABLED_PLANE`, whose rows hold whatever the positions.

Each plane is at most the distance to its own segment, everywhere, and every other segment is
at least :math:`d_{K+1}(\bar p)` (the next-nearest distance) from :math:`\bar p`. For a
:math:`\bar p` in the water, a position within :math:`d_{K+1}(\bar p) - r` of it that keeps
the planes at :math:`r \ge 0` is therefore in the water and at least :math:`r` from the
boundary: the rows are an inner bound of the free water near the warm start, and say nothing
farther away. ``docs/formulation.md`` (*Polygon banks in the OCP modes*) states this
assumption and its limits, ``docs/waterways.md`` the corner cases.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import casadi as ca
import numpy as np

from ..barriers import dcbf_residual
from ..waterway import Waterway

__all__ = ["DISABLED_PLANE", "PLANES_PER_STEP", "BankPlanes"]

PLANES_PER_STEP = 2
"""Half-planes per prediction step: the separating planes of the two nearest segments."""

DISABLED_PLANE = (0.0, 0.0, 1.0e3)
"""``(n_x, n_y, c)`` of a plane that is always satisfied: a constant clearance of 1 km."""


class BankPlanes:
    """The half-plane parameters of the waterway and their constraint rows.

    Parameters
    ----------
    waterway : Waterway
    hull_radius : float
        ``r_a`` (m).
    horizon : int
        ``N``.
    n_predictions : int
        Predictions that carry the rows (the nominal one first).
    per_step : int
        Planes per step ``K`` (at most the number of boundary segments).

    Attributes
    ----------
    symbol : casadi.SX, shape (n_predictions * N * K * 3,)
        The parameters, in the C order of :meth:`values`' array.
    """

    def __init__(self, waterway: Waterway, hull_radius: float, horizon: int, n_predictions: int,
                 per_step: int = PLANES_PER_STEP) -> None:
        self.waterway, self.hull_radius = waterway, float(hull_radius)
        self.N, self.n_predictions = int(horizon), int(n_predictions)
        self.per_step = min(int(per_step), waterway.n_segments)
        self.symbol = ca.SX.sym("planes", self.n_predictions * self.N * self.per_step * 3)

    @property
    def shape(self) -> tuple[int, int, int, int]:
        """``(n_predictions, N, K, 3)``."""
        return self.n_predictions, self.N, self.per_step, 3

    def rows(self, index: int, k: int, X: Any, margin: Any, gamma: float, hard: bool) -> Any:
        r"""The ``K`` rows (``>= 0``) of prediction ``index`` at step ``k``.

        Parameters
        ----------
        index : int
            The prediction (0: nominal).
        k : int
            The step, ``0 <= k < N``: the rows constrain position ``k+1``.
        X : casadi.SX, shape (6, N+1)
            The prediction's states.
        margin : casadi.SX scalar
            The waterway's margin :math:`\mu` (m).
        gamma : float
            The waterway's DCBF rate.
        hard : bool
            :math:`h_{kj}(p_{k+1})` instead of the DCBF residual.

        Returns
        -------
        casadi.SX, shape (K, 1)
        """
        K = self.per_step
        base = (index * self.N + k) * K * 3
        P = ca.reshape(self.symbol[base:base + 3 * K], 3, K).T  # (K, 3): row j is (n_x, n_y, c)

        def h(p: Any) -> Any:
            return ca.mtimes(P[:, 0:2], p) + P[:, 2] - self.hull_radius - margin

        h1 = h(X[0:2, k + 1])
        return h1 if hard else dcbf_residual(h1, h(X[0:2, k]), gamma)

    def values(self, positions: Any) -> np.ndarray:
        """The planes for the linearization points ``positions`` (n_predictions, N, 2) -> (n_predictions, N, K, 3).

        Row ``[i, k]`` holds the planes of step ``k`` of prediction ``i``, chosen at
        ``positions[i, k]`` (its position ``k+1``); duplicates within a step are disabled.
        """
        p = np.asarray(positions, dtype=float).reshape(-1, 2)
        planes = self.waterway.nearest_half_planes(p, self.per_step, kind="separating")
        for j in range(1, self.per_step):
            twin = np.any(np.all(np.abs(planes[:, j:j + 1] - planes[:, :j]) <= 1e-12, axis=-1), axis=1)
            planes[twin, j] = DISABLED_PLANE
        return planes.reshape(self.shape)

    def from_predictions(self, predictions: Sequence[np.ndarray]) -> np.ndarray:
        """:meth:`values` at positions ``1..N`` of each prediction, each of shape (N+1, 6), in order."""
        return self.values(np.stack([np.asarray(X)[1:, 0:2] for X in predictions]))
