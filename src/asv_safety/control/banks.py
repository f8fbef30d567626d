r"""The waterway's banks in the optimal control problems: per-step half-planes as parameters.

The waterway barrier :math:`h^w = \mathrm{sd}(q_c) - \rho` of each hull circle has no CasADi form
(:attr:`~asv_safety.barriers.BarrierSet.symbolic`). The OCPs hold it through affine
half-planes instead, re-chosen at every solve and passed as parameters, so the NLP is built
once. They are kept for every circle of the hull (:class:`~asv_safety.hull.Hull`: the one
circle of radius :math:`\rho` at the reference point, or a chain whose centres
:math:`q_c = p + o_c e(\psi)` follow the heading). For prediction :math:`P` (the nominal one,
then the robust ones), step :math:`k = 0..N-1` and circle :math:`c`, the planes
:math:`(n_{kcj}, c_{kcj})`, :math:`j = 1..K`, are the separating half-planes of the :math:`K`
boundary segments nearest :math:`\bar q_{c,k+1}`, the circle's centre at position :math:`k+1`
of the initial guess of :math:`P` (the shifted previous plan; a zero-input rollout when there is
none) (:meth:`~asv_safety.waterway.Waterway.nearest_half_planes` with ``kind="separating"``).
Each gives the clearance

.. math::

    h_{kcj}(x) = n_{kcj}^\top q_c(x) + c_{kcj} - \rho - \mu ,

affine in the position (and, for a chain, smooth in the heading), with the waterway's margin
:math:`\mu`, and the rows of step :math:`k` are
:math:`h_{kcj}(x_{k+1}) - (1-\gamma)\,h_{kcj}(x_k) \ge 0` (``dcbf``, with the waterway's rate)
or :math:`h_{kcj}(x_{k+1}) \ge 0` (``hard``). A plane equal to an earlier one of its step and
circle (the two segments of a vertex that is the nearest point give the same tangent) is
replaced by :data:`DISABLED_PLANE`, whose rows hold whatever the positions.

Each plane is at most the distance to its own segment, everywhere, and every other segment is
at least :math:`d_{K+1}(\bar q)` (the next-nearest distance) from :math:`\bar q`. For a
:math:`\bar q` in the water, a centre within :math:`d_{K+1}(\bar q) - r` of it that keeps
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
from ..errors import DimensionError
from ..hull import Hull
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
    hull : Hull
        The circles that carry the rows (:attr:`~asv_safety.barriers.BarrierSet.hull`).
    horizon : int
        ``N``.
    n_predictions : int
        Predictions that carry the rows (the nominal one first).
    per_step : int
        Planes per step ``K`` (at most the number of boundary segments).

    Attributes
    ----------
    symbol : casadi.SX, shape (n_predictions * N * n_rows * 3,)
        The parameters, in the C order of :meth:`values`' array.
    """

    def __init__(self, waterway: Waterway, hull: Hull, horizon: int, n_predictions: int,
                 per_step: int = PLANES_PER_STEP) -> None:
        self.waterway, self.hull = waterway, hull
        self.N, self.n_predictions = int(horizon), int(n_predictions)
        self.per_step = min(int(per_step), waterway.n_segments)
        self.symbol = ca.SX.sym("planes", self.n_predictions * self.N * self.n_rows * 3)

    @property
    def n_rows(self) -> int:
        """Rows per prediction step: ``K`` planes for each of the hull's circles, circle-major."""
        return self.hull.n * self.per_step

    @property
    def shape(self) -> tuple[int, int, int, int]:
        """``(n_predictions, N, n_rows, 3)``: row ``c K + j`` is plane ``j`` of circle ``c``."""
        return self.n_predictions, self.N, self.n_rows, 3

    def rows(self, index: int, k: int, X: Any, margin: Any, gamma: float, hard: bool) -> Any:
        r"""The ``n_rows`` rows (``>= 0``) of prediction ``index`` at step ``k``, circle-major.

        Parameters
        ----------
        index : int
            The prediction (0: nominal).
        k : int
            The step, ``0 <= k < N``: the rows constrain state ``k+1``.
        X : casadi.SX, shape (6, N+1)
            The prediction's states.
        margin : casadi.SX scalar
            The waterway's margin :math:`\mu` (m).
        gamma : float
            The waterway's DCBF rate.
        hard : bool
            :math:`h_{kcj}(x_{k+1})` instead of the DCBF residual.

        Returns
        -------
        casadi.SX, shape (n_rows, 1)
        """
        n = self.n_rows
        base = (index * self.N + k) * n * 3
        P = ca.reshape(self.symbol[base:base + 3 * n], 3, n).T  # (n_rows, 3): row c K + j is (n_x, n_y, c)
        K, rho = self.per_step, self.hull.radius

        def h(x: Any) -> Any:
            return ca.vertcat(*[ca.mtimes(P[c * K:(c + 1) * K, 0:2], q) + P[c * K:(c + 1) * K, 2]
                                for c, q in enumerate(self.hull.casadi_centres(x))]) - rho - margin

        h1 = h(X[0:3, k + 1])
        return h1 if hard else dcbf_residual(h1, h(X[0:3, k]), gamma)

    def values(self, centres: Any) -> np.ndarray:
        """The planes for the linearization points ``centres`` (n_predictions, N, n_circles, 2) -> :attr:`shape`.

        Rows ``[i, k, c K : (c+1) K]`` hold the planes of circle ``c`` at step ``k`` of prediction
        ``i``, chosen at ``centres[i, k, c]`` (its centre at position ``k+1``); duplicates within a
        circle's ``K`` are disabled. For one circle, ``centres`` may be (n_predictions, N, 2).

        Raises
        ------
        DimensionError
            When ``centres`` is not of one of those shapes.
        """
        q = np.asarray(centres, dtype=float)
        lead = (self.n_predictions, self.N)
        if q.shape not in {(*lead, self.hull.n, 2), *([(*lead, 2)] if self.hull.n == 1 else [])}:
            raise DimensionError(f"centres has shape {q.shape}, expected {(*lead, self.hull.n, 2)}")
        q = q.reshape(-1, 2)
        planes = self.waterway.nearest_half_planes(q, self.per_step, kind="separating")
        for j in range(1, self.per_step):
            twin = np.any(np.all(np.abs(planes[:, j:j + 1] - planes[:, :j]) <= 1e-12, axis=-1), axis=1)
            planes[twin, j] = DISABLED_PLANE
        return planes.reshape(self.shape)

    def from_predictions(self, predictions: Sequence[np.ndarray]) -> np.ndarray:
        """:meth:`values` at the circles' centres at positions ``1..N`` of each prediction, each (N+1, 6), in order."""
        X = np.stack([np.asarray(Xp)[1:] for Xp in predictions])
        return self.values(self.hull.centres(X[..., 0:2], X[..., 2]))
