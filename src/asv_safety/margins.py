r"""Barrier margins: how much clearance a barrier row keeps, from the position's uncertainty or in metres."""

from __future__ import annotations

import numpy as np

from .barriers import BarrierSet

__all__ = ["distance_margins", "largest_position_sigma", "position_margins", "tightening"]


def position_margins(barriers: BarrierSet, position: np.ndarray, cov_position: np.ndarray | None,
                     kappa: float, heading: float | None = None) -> np.ndarray:
    r"""Barrier tightening from position uncertainty: :math:`\mu_i = \kappa \sqrt{\nabla h_i^\top \Sigma_p \nabla h_i}`.

    Parameters
    ----------
    barriers : BarrierSet
    position : ndarray, shape (2,)
        Estimated position.
    cov_position : ndarray, shape (2, 2) or (3, 3), or None
        Its covariance (with the heading's, for (3, 3)); ``None`` (exact knowledge) gives zero margins.
    kappa : float
        Number of standard deviations.
    heading : float, optional
        Estimated heading (rad): with a hull of several circles, the largest margin of a barrier's
        circles, each at its centre :math:`q_c = p + o_c e(\psi)`. With a (3, 3) ``cov_position``
        (position and heading) the gradient is :math:`(\nabla h, \nabla h^\top o_c e'(\psi))`: the
        heading's error moves an end circle too.

    Returns
    -------
    ndarray, shape (n_barriers,)
    """
    if cov_position is None or kappa == 0.0 or len(barriers) == 0:
        return np.zeros(len(barriers))
    if heading is None or barriers.hull.rotation_invariant:
        G, P2 = barriers.gradients(position), np.asarray(cov_position, dtype=float)[:2, :2]
        return kappa * np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", G, P2, G), 0.0))
    G = barriers.circle_gradients(position, heading)  # (n_c, n, 2)
    P = np.asarray(cov_position, dtype=float)
    if P.shape == (3, 3):
        lever = np.einsum("cij,cj->ci", G, barriers.hull.levers(heading))  # d h / d psi of each circle
        G = np.concatenate([G, lever[..., None]], axis=-1)
    return kappa * np.sqrt(np.maximum(np.einsum("cij,jk,cik->ci", G, P, G), 0.0)).max(axis=0)


def distance_margins(barriers: BarrierSet, position: np.ndarray, distance: float) -> np.ndarray:
    r"""Margins worth a clearance of ``distance`` metres: :math:`\mu_i = d\,\lVert\nabla h_i(p)\rVert`.

    To first order, :math:`h_i(p) \ge \mu_i` keeps the hull ``distance`` metres clear of
    barrier :math:`i` (exactly so for a border, whose gradient has unit norm).

    Parameters
    ----------
    barriers : BarrierSet
    position : ndarray, shape (2,)
    distance : float
        Clearance (m), >= 0.

    Returns
    -------
    ndarray, shape (n_barriers,)
    """
    if distance == 0.0 or len(barriers) == 0:
        return np.zeros(len(barriers))
    return distance * np.linalg.norm(barriers.gradients(position), axis=1)


def largest_position_sigma(cov: np.ndarray | None) -> float:
    """The position estimate's standard deviation along its largest axis (m), from the covariance's
    leading (2, 2) block; 0 without a covariance (the margin of a direction-free barrier, such as traffic).
    """
    if cov is None:
        return 0.0
    return float(np.sqrt(max(np.linalg.eigvalsh(np.asarray(cov)[:2, :2])[-1], 0.0)))


def tightening(barriers: BarrierSet, x: np.ndarray, cov: np.ndarray | None, kappa: float) -> np.ndarray:
    """Barrier margins from the position block of the state covariance (zero without one or with ``kappa = 0``)."""
    if cov is None or kappa == 0.0:
        return np.zeros(len(barriers))
    return position_margins(barriers, x[:2], cov[:3, :3], kappa, heading=float(x[2]))
