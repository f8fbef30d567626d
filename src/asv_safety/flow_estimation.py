r"""How the EKF models the flow, and the multi-rate estimator.

The EKF's state is the vessel's :math:`x` followed by the flow model's parameters
:math:`\theta`, whose first two entries are the flow :math:`w` at the vessel. A flow model
says how :math:`\theta` moves over one control period, what process noise it gets, and what
flow it predicts at other positions (:meth:`FlowModel.at`, the controllers' horizon).

- :class:`RandomWalkFlow` (``flow_model = "random-walk"``): :math:`\theta = w`, a random walk
  in time of intensity :math:`\sigma_{\dot w}`; the prediction is :math:`w` everywhere.
- :class:`LinearFieldFlow` (``"linear-field"``): a local linear field
  :math:`w(q) = w + G (q - p)` around the vessel's position :math:`p`,
  :math:`\theta = [w, G_{11}, G_{12}, G_{21}, G_{22}]`. Over a period the plant model feels
  :math:`w + G (p(t) - p_k)` along its path, :math:`w` is carried to the new position
  (:math:`w_{k+1} = w_k + G (p_{k+1} - p_k)`), and :math:`G` is a random walk in space: its
  variance grows by :math:`\sigma_G^2` per metre travelled.
- :class:`PathFieldFlow`: the flow at the vessel as a slow mean plus a field that varies
  along the path, :math:`w = m + f`. :math:`m` is a random walk in time; each component of
  :math:`f` is a stationary Gauss-Markov process in the distance travelled :math:`s`, the
  stochastic damped oscillator :math:`f'' + (k/Q) f' + k^2 f = \xi(s)` of wavenumber
  :math:`k` (rad/m), quality :math:`Q` and variance :math:`\sigma_f^2` (the state-space form of
  a Gaussian-process prior on the field seen along the path). :math:`\theta = [w, f', m]`.
- :class:`MultiRateEstimator` (``"multi-rate"`` and ``"path-field"``): an interacting
  multiple-model (IMM) bank of EKFs with different flow priors: random walks of different
  intensities, and for ``"path-field"`` field members of several wavenumbers besides. Each
  period the filters' estimates are mixed with the switching probabilities, each filter
  predicts and updates, and its probability is reweighted by the likelihood of its
  innovation. The output is the probability-weighted mixture. A steady flow is tracked by
  the slow members and a field that changes along the path by the fast ones (or by the
  field member whose wavenumber fits), without choosing the rate or the scale by hand.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, Protocol

import casadi as ca
import numpy as np

from ._ops import CASADI
from .model import NX, VesselParams, rk4, vessel_rhs, wrap_angle

__all__ = ["FlowModel", "RandomWalkFlow", "LinearFieldFlow", "PathFieldFlow", "MultiRateEstimator", "FLOW_MODELS",
           "flow_bank", "expm2"]

FLOW_MODELS = ("random-walk", "multi-rate", "linear-field", "path-field")
"""Names of ``[estimator] flow_model``."""


class FlowModel(Protocol):
    """The flow part of the EKF state: ``n`` parameters, the first two the flow at the vessel."""

    n: int

    def transition(self, x: Any, theta: Any, F: Any, params: VesselParams, dt: float, substeps: int
                   ) -> tuple[Any, Any, Any]:
        """CasADi: the vessel state and the parameters after one period, and ``dx_next / d(force)``."""

    def noise(self, xa: np.ndarray, dt: float) -> np.ndarray:
        """Process noise of the parameters over one period, shape (n, n)."""

    def prior(self, p0_flow: float) -> np.ndarray:
        """Prior covariance of the parameters, shape (n, n); ``p0_flow`` is that of each component of ``w``."""

    def at(self, xa: np.ndarray, positions: np.ndarray) -> np.ndarray:
        """Predicted flow at ``positions`` (K, 2) from the EKF state ``xa``, shape (K, 2)."""


class RandomWalkFlow:
    """The flow at the vessel as a random walk in time.

    Parameters
    ----------
    sigma_rate : float
        Intensity (N / sqrt(s)).
    """

    n = 2

    def __init__(self, sigma_rate: float) -> None:
        self.sigma_rate = sigma_rate

    def transition(self, x: Any, theta: Any, F: Any, params: VesselParams, dt: float, substeps: int
                   ) -> tuple[Any, Any, Any]:
        """The flow is held over the period and carried unchanged."""
        x_next = rk4(lambda s: vessel_rhs(s, F, theta, params, CASADI), x, dt, substeps)
        return x_next, theta, ca.jacobian(x_next, theta)

    def noise(self, xa: np.ndarray, dt: float) -> np.ndarray:
        """``sigma_rate^2 dt I``."""
        return self.sigma_rate**2 * dt * np.eye(2)

    def prior(self, p0_flow: float) -> np.ndarray:
        """``p0_flow^2 I``."""
        return p0_flow**2 * np.eye(2)

    def at(self, xa: np.ndarray, positions: np.ndarray) -> np.ndarray:
        """The flow at the vessel, everywhere."""
        return np.tile(xa[NX:NX + 2], (len(positions), 1))


class LinearFieldFlow:
    """A local linear field ``w + G (q - p)`` around the vessel, carried along its path.

    Parameters
    ----------
    sigma_rate : float
        Random walk in time of ``w`` (N / sqrt(s)).
    sigma_gradient : float
        Random walk in space of each entry of ``G`` (N/m per sqrt(m) travelled).
    p0_gradient : float
        Prior standard deviation of each entry of ``G`` (N/m); its prior mean is zero.
    """

    n = 6

    def __init__(self, sigma_rate: float, sigma_gradient: float, p0_gradient: float) -> None:
        self.sigma_rate, self.sigma_gradient, self.p0_gradient = sigma_rate, sigma_gradient, p0_gradient

    def transition(self, x: Any, theta: Any, F: Any, params: VesselParams, dt: float, substeps: int
                   ) -> tuple[Any, Any, Any]:
        """The model feels the linear field along its predicted path; ``w`` moves with the vessel."""
        w, G = theta[0:2], ca.reshape(theta[2:6], 2, 2).T  # theta[2:6] = G row by row
        extra = ca.SX.sym("extra_force", 2)
        p0 = x[0:2]
        x_next = rk4(lambda s: vessel_rhs(s, F, w + ca.mtimes(G, s[0:2] - p0) + extra, params, CASADI),
                     x, dt, substeps)
        E = ca.substitute(ca.jacobian(x_next, extra), extra, ca.DM.zeros(2))
        x_next = ca.substitute(x_next, extra, ca.DM.zeros(2))
        w_next = w + ca.mtimes(G, x_next[0:2] - p0)
        return x_next, ca.vertcat(w_next, theta[2:6]), E

    def noise(self, xa: np.ndarray, dt: float) -> np.ndarray:
        """``w``: ``sigma_rate^2 dt``; ``G``: ``sigma_gradient^2`` times the distance of the period."""
        travelled = float(np.hypot(xa[3], xa[4])) * dt
        return np.diag([self.sigma_rate**2 * dt] * 2 + [self.sigma_gradient**2 * travelled] * 4)

    def prior(self, p0_flow: float) -> np.ndarray:
        """``p0_flow`` for ``w``, ``p0_gradient`` for each entry of ``G``, independent."""
        return np.diag([p0_flow**2] * 2 + [self.p0_gradient**2] * 4)

    def at(self, xa: np.ndarray, positions: np.ndarray) -> np.ndarray:
        """``w + G (q - p)`` at each position ``q``."""
        w, G = xa[NX:NX + 2], xa[NX + 2:NX + 6].reshape(2, 2)
        return w + (np.asarray(positions, dtype=float) - xa[0:2]) @ G.T


class PathFieldFlow:
    r"""The flow at the vessel as a slow mean plus a field seen along the path, ``w = m + f``.

    Each component of :math:`f` is the stochastic damped oscillator in the distance travelled
    :math:`s`, :math:`f'' + (k/Q) f' + k^2 f = \xi(s)`, with the white noise's intensity set so
    that the stationary variance of :math:`f` is :math:`\sigma_f^2` (then that of :math:`f'` is
    :math:`k^2 \sigma_f^2`). Over a period the vessel travels :math:`d = |(u, v)|\, \Delta t`,
    and :math:`(f, f')` moves by the exact discretization :math:`\Phi(d) = e^{A d}`,
    :math:`A = [[0, 1], [-k^2, -k/Q]]`, with the noise
    :math:`P_\infty - \Phi P_\infty \Phi^\top`, :math:`P_\infty = \operatorname{diag}(\sigma_f^2,
    k^2 \sigma_f^2)`. :math:`m` is a random walk in time of intensity ``sigma_rate``. The plant model
    feels the period's mean flow to first order, :math:`w + f' d / 2`. With ``field_sigma = 0``
    the member has no field of its own: its :math:`w` is the random walk :math:`m`, plus whatever
    :math:`f` the bank's mixing gave it, which then follows the oscillator of ``wavenumber``
    without noise and fades with ``quality``.

    Parameters
    ----------
    sigma_rate : float
        Random walk in time of the mean ``m`` (N / sqrt(s)).
    field_sigma : float
        Standard deviation of each component of the field ``f`` (N); 0 for a random walk.
    wavenumber : float
        ``k`` (rad/m): the field repeats about every ``2 pi / k`` metres along the path.
    quality : float
        ``Q``, the quality factor: the correlation's envelope falls by ``e^-pi`` over about ``Q``
        oscillations; 0.5 is critical damping (no oscillation), below it overdamped.

    Notes
    -----
    :math:`\theta = [w_x, w_y, f'_x, f'_y, m_x, m_y]`. In CasADi, :math:`\Phi(d)` is computed
    by scaling and squaring: the exponential's series (``SERIES_TERMS`` terms) of
    :math:`A d / 2^s`, squared :math:`s` times, with :math:`s` chosen so that
    :math:`|A d| / 2^s \le 1/2` up to ``MAX_SPEED``; its error is then below 1e-12. In NumPy
    (:meth:`noise`, :meth:`at`) it is the closed form :func:`expm2`; both are tested against
    :func:`scipy.linalg.expm`.
    """

    n = 6
    SERIES_TERMS = 14
    MAX_SPEED = 5.0
    """Speed (m/s) up to which the CasADi propagator keeps its accuracy; the hull's top speed is below 2."""

    def __init__(self, sigma_rate: float, field_sigma: float, wavenumber: float, quality: float) -> None:
        self.sigma_rate, self.field_sigma, self.wavenumber, self.quality = sigma_rate, field_sigma, wavenumber, quality
        k = wavenumber
        self.A = np.array([[0.0, 1.0], [-k**2, -k / quality]])
        self.P_inf = field_sigma**2 * np.diag([1.0, k**2])

    def transition(self, x: Any, theta: Any, F: Any, params: VesselParams, dt: float, substeps: int
                   ) -> tuple[Any, Any, Any]:
        """The field moves by ``Phi(d)`` over the distance of the period; ``m`` is held."""
        w, g, m = theta[0:2], theta[2:4], theta[4:6]
        d = dt * ca.sqrt(x[3] ** 2 + x[4] ** 2 + 1e-12)  # smooth at rest: |dd/du| <= dt
        x_next = rk4(lambda s: vessel_rhs(s, F, w + 0.5 * d * g, params, CASADI), x, dt, substeps)
        squarings = max(0, math.ceil(math.log2(2.0 * np.linalg.norm(self.A, 2) * dt * self.MAX_SPEED)))
        Ad, term, Phi = ca.SX(self.A) * d / 2**squarings, ca.SX.eye(2), ca.SX.eye(2)
        for j in range(1, self.SERIES_TERMS + 1):
            term = ca.mtimes(term, Ad) / j
            Phi = Phi + term
        for _ in range(squarings):
            Phi = ca.mtimes(Phi, Phi)
        f = [ca.mtimes(Phi, ca.vertcat(w[i] - m[i], g[i])) for i in range(2)]
        theta_next = ca.vertcat(m[0] + f[0][0], m[1] + f[1][0], f[0][1], f[1][1], m)
        return x_next, theta_next, ca.jacobian(x_next, theta[0:2])

    def propagator(self, d: Any) -> np.ndarray:
        """``Phi(d) = exp(A d)``: shape (2, 2) for a scalar ``d``, (K, 2, 2) for ``K`` distances."""
        return expm2(self.A * np.asarray(d, dtype=float)[..., None, None])

    def noise(self, xa: np.ndarray, dt: float) -> np.ndarray:
        """The field's exact noise over the period's distance plus ``sigma_rate^2 dt`` on the mean."""
        Phi = self.propagator(dt * float(np.hypot(xa[3], xa[4])))
        return self._embed(self.P_inf - Phi @ self.P_inf @ Phi.T, self.sigma_rate**2 * dt)

    def prior(self, p0_flow: float) -> np.ndarray:
        """``m ~ N(0, p0_flow^2)`` and the field at its stationary law, independent."""
        return self._embed(self.P_inf, p0_flow**2)

    @staticmethod
    def _embed(field: np.ndarray, mean: float) -> np.ndarray:
        """The covariance of ``[w, f', m]`` per component from that of ``(f, f')`` and of ``m``."""
        Q = np.zeros((6, 6))
        for i in range(2):
            w, g, m = i, 2 + i, 4 + i
            Q[w, w], Q[w, g], Q[g, g] = field[0, 0] + mean, field[0, 1], field[1, 1]
            Q[g, w] = Q[w, g]
            Q[w, m] = Q[m, w] = Q[m, m] = mean
        return Q

    def at(self, xa: np.ndarray, positions: np.ndarray) -> np.ndarray:
        """``m + [Phi(d) (f, f')]_0`` at the distance ``d = |q - p|`` of each position ``q``.

        ``d`` is the straight distance: for the positions of a horizon ahead it is the chord of
        the path (shorter than the arc on a bend), and a position behind the vessel is treated as
        one ahead at the same distance.
        """
        w, g, m = xa[NX:NX + 2], xa[NX + 2:NX + 4], xa[NX + 4:NX + 6]
        d = np.linalg.norm(np.asarray(positions, dtype=float) - xa[0:2], axis=1)
        head = self.propagator(d)[:, 0, :]  # (K, 2): the first row of Phi(d)
        return m + head[:, :1] * (w - m) + head[:, 1:] * g


def expm2(M: np.ndarray) -> np.ndarray:
    r"""The exponential of real 2x2 matrices, shape (..., 2, 2), in closed form.

    With :math:`t = \operatorname{tr} M / 2`, :math:`N = M - t I` and :math:`q = -\det N`
    (:math:`N^2 = q I`): :math:`e^M = e^t (\cosh\sqrt q\, I + \frac{\sinh \sqrt q}{\sqrt q} N)`,
    with :math:`\cos` and :math:`\sin` for :math:`q < 0` and the series near :math:`q = 0`.
    """
    t = 0.5 * (M[..., 0, 0] + M[..., 1, 1])
    N = M - t[..., None, None] * np.eye(2)
    q = N[..., 0, 0] ** 2 + N[..., 0, 1] * N[..., 1, 0]
    r = np.sqrt(np.abs(q))
    small = r < 1e-6
    rs = np.where(small, 1.0, r)
    rh = np.where(q > 0.0, r, 0.0)  # e^t cosh r as (e^(t+r) + e^(t-r)) / 2: no 0 * inf when overdamped
    up, down, et = np.exp(t + rh), np.exp(t - rh), np.exp(t)
    c = np.where(small, et * (1.0 + 0.5 * q), np.where(q > 0.0, 0.5 * (up + down), et * np.cos(rs)))
    sc = np.where(small, et * (1.0 + q / 6.0), np.where(q > 0.0, 0.5 * (up - down), et * np.sin(rs)) / rs)
    return c[..., None, None] * np.eye(2) + sc[..., None, None] * N


def flow_bank(config: Any) -> list[Any]:
    """The members of the IMM bank that ``config.flow_model`` names (``EstimatorConfig``).

    ``"multi-rate"``: a :class:`RandomWalkFlow` per ``flow_rates``. ``"path-field"``: a
    :class:`PathFieldFlow` random walk (``field_sigma = 0``) per ``flow_rates``, then a field
    member per ``flow_wavenumbers`` (``flow_field_sigma``, ``flow_quality``, its mean on the
    slowest rate). Every member of a bank has the same state layout, as the mixing requires.
    """
    if config.flow_model == "multi-rate":
        return [RandomWalkFlow(rate) for rate in config.flow_rates]
    k0, q = config.flow_wavenumbers[0], config.flow_quality
    return ([PathFieldFlow(rate, 0.0, k0, q) for rate in config.flow_rates]
            + [PathFieldFlow(min(config.flow_rates), config.flow_field_sigma, k, q) for k in config.flow_wavenumbers])


class MultiRateEstimator:
    """An IMM bank of EKF estimators that differ in their flow model (random walks, fields).

    Parameters
    ----------
    members : sequence of EkfEstimator
        The filters, each with its own flow model (all with the same state layout).
    switch : float
        Probability per period of switching from one member to another (shared equally).
    """

    def __init__(self, members: Sequence[Any], switch: float) -> None:
        self.members = list(members)
        m = len(self.members)
        self.transition = np.full((m, m), switch / max(1, m - 1))
        np.fill_diagonal(self.transition, 1.0 - switch if m > 1 else 1.0)
        self.probabilities = np.full(m, 1.0 / m)
        self._x = np.zeros(self.members[0].ekf.dim_x)
        self._P = np.eye(self.members[0].ekf.dim_x)

    def reset(self, t: float, x0: np.ndarray) -> None:
        """One prior draw (the first member's), shared by every member, each with its own prior
        covariance; equal probabilities.
        """
        lead = self.members[0]
        lead.reset(t, x0)
        for f in self.members[1:]:
            f.ekf.x, f.ekf.P = lead.ekf.x.copy(), f.P0.copy()
        self.probabilities = np.full(len(self.members), 1.0 / len(self.members))
        self._x, self._P = _moments(self.probabilities, np.array([f.ekf.x.ravel() for f in self.members]),
                                    np.array([f.ekf.P for f in self.members]))

    def _mix(self) -> None:
        X = np.array([f.ekf.x.ravel() for f in self.members])
        P = np.array([f.ekf.P for f in self.members])
        c = self.transition.T @ self.probabilities
        # [i, j] = P(i was | j is); a member that cannot be reached (no switching) keeps its own estimate
        weights = np.where(c[None, :] > 1e-300, self.transition * self.probabilities[:, None]
                           / np.maximum(c, 1e-300)[None, :], np.eye(len(c)))
        for j, f in enumerate(self.members):
            mean, cov = _moments(weights[:, j], X, P)
            f.ekf.x, f.ekf.P = mean.reshape(-1, 1), cov
        self._predicted = c

    def step(self, t: float, F_prev: np.ndarray | None, z: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        """Mix, run every member, reweight by the innovations' likelihoods, combine."""
        self._mix()
        for f in self.members:
            f.step(t, F_prev, z)
        logl = np.array([f.log_likelihood for f in self.members])
        weights = self._predicted * np.exp(logl - logl.max())
        self.probabilities = weights / weights.sum()
        self._x, self._P = _moments(self.probabilities, np.array([f.ekf.x.ravel() for f in self.members]),
                                    np.array([f.ekf.P for f in self.members]))
        return self._x[:NX].copy(), self._x[NX:NX + 2].copy()

    @property
    def covariance(self) -> np.ndarray:
        """Covariance of the mixture's ``[x_hat, w_hat]``, shape (8, 8)."""
        return self._P[:NX + 2, :NX + 2].copy()

    def flow_prediction(self, positions: Any) -> np.ndarray:
        """The members' predictions weighted by their probabilities; ``(K, 2) -> (K, 2)``.

        For a bank of :class:`RandomWalkFlow` members it is the mixture's flow at the vessel, at
        every position.
        """
        preds = np.array([f.flow_prediction(positions) for f in self.members])
        return np.einsum("j,jkd->kd", self.probabilities, preds)


def _moments(weights: np.ndarray, X: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and covariance of a Gaussian mixture (the heading averaged across the cut at pi)."""
    d = X - X[0]
    d[:, 2] = wrap_angle(d[:, 2])
    mean = X[0] + weights @ d
    spread = d - (mean - X[0])
    cov = np.einsum("i,ijk->jk", weights, P + np.einsum("ij,ik->ijk", spread, spread))
    return mean, cov
