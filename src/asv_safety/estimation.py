r"""State and flow estimation: sensors, the EKF, and the estimator slot of the loop.

An estimator receives, at every control instant ``t_k``, the thrust applied
over the previous period and the measurements available at ``t_k``. It
returns the estimate ``(x_hat, w_hat)`` that the controller will see, and its
covariance.

**Sensors** (:class:`Sensors`, in :mod:`~asv_safety.sensors`): GNSS position, compass
heading, DVL surge and sway speeds, and a gyro yaw rate, each with its own noise and rate.

**EKF** (:class:`VesselEKF`, a :class:`filterpy.kalman.ExtendedKalmanFilter`)
on the augmented state :math:`\xi = [x, y, \psi, u, v, r, w_x, w_y]`:

.. math::

    \xi_{k+1} = \begin{bmatrix} f_d(x_k, F_k, w_k) \\ w_k \end{bmatrix} + \eta_k,
    \qquad
    Q = \begin{bmatrix} E \Sigma_g E^\top & 0 \\ 0 & \sigma_{\dot w}^2 \Delta t\, I \end{bmatrix}

The prediction is the vessel model's RK4 step, with the plant's number of
sub-steps. Its Jacobian :math:`F` and the flow Jacobian :math:`E` come from
CasADi. Unmodelled forces (gusts, :math:`\Sigma_g = \sigma_g^2 I`) enter
through :math:`E`, and the flow is a random walk (``flow_model = "random-walk"``,
or a bank of them, ``"multi-rate"``, the default).
Measurements are linear selections of the state. The heading residual is
wrapped to :math:`(-\pi, \pi]`, and filterpy's update is the Joseph form.

The flow models are in :mod:`~asv_safety.flow_estimation`: the default runs a
bank of random walks of several rates as an IMM (``"multi-rate"``), ``"path-field"``
adds to that bank members for a field that varies along the path, and
``"linear-field"`` extends the state with the gradient of a local linear
field. Every estimator predicts the flow at any position
(``flow_prediction``), for the controllers' horizon.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import casadi as ca
import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from . import _checks as check
from .errors import ConfigError
from .flow_estimation import FLOW_MODELS, FlowModel, LinearFieldFlow, MultiRateEstimator, RandomWalkFlow, flow_bank
from .model import NU, NW, NX, CyberShipII, wrap_angle
from .sensors import PerfectSensors, Sensors, make_sensors

__all__ = ["EstimatorConfig", "Estimator", "PerfectEstimator", "Sensors", "PerfectSensors", "VesselEKF",
           "EkfEstimator", "MultiRateEstimator", "make_estimator", "make_sensors"]

NA = NX + NW
"""Size of the augmented EKF state."""


@dataclass(frozen=True)
class EstimatorConfig:
    """``[estimator]``: sensors and the EKF."""

    enabled: bool = True
    """When false, controllers see the true state and the true flow at the vessel."""
    sigma_position: float = 0.05
    """GNSS position noise, standard deviation (m)."""
    sigma_heading: float = 0.01
    """Compass noise, standard deviation (rad)."""
    sigma_velocity: float = 0.02
    """DVL surge/sway noise, standard deviation (m/s)."""
    sigma_yaw_rate: float = 0.01
    """Gyro noise, standard deviation (rad/s)."""
    rate_position: float = 1.0
    """GNSS rate (Hz)."""
    rate_heading: float = 5.0
    """Compass rate (Hz)."""
    rate_velocity: float = 5.0
    """DVL rate (Hz)."""
    rate_yaw_rate: float = 5.0
    """Gyro rate (Hz)."""
    gnss_dropout: tuple[float, float] | None = None
    """``[t_start, t_end)`` (s) without GNSS, or none."""
    sigma_force: float = 0.1
    """EKF process noise: unmodelled earth-frame force per control period, standard deviation (N)."""
    sigma_flow_rate: float = 0.5
    """EKF process noise: random-walk intensity of the flow (N / sqrt(s)), for ``random-walk``; for
    ``linear-field``, of the flow at the vessel on top of the field's own change."""
    flow_model: str = "multi-rate"
    """How the EKF models the flow: ``"multi-rate"`` (a bank of random walks, ``flow_rates``),
    ``"path-field"`` (that bank and field members, ``flow_wavenumbers``), ``"random-walk"`` (one,
    ``sigma_flow_rate``) or ``"linear-field"``."""
    flow_rates: tuple[float, ...] = (0.03, 0.15, 0.5)
    """``multi-rate``, ``path-field``: the random-walk intensities of the bank's filters (N / sqrt(s))."""
    flow_switch: float | None = None
    """Probability per control period of switching between the bank's filters; by default 0.01
    for ``multi-rate`` and 0.0005 for ``path-field``, whose field members must not take weight
    from a steady flow (``docs/estimation.md``)."""
    flow_wavenumbers: tuple[float, ...] = (0.6, 1.0, 1.6)
    """``path-field``: the wavenumbers (rad/m) of the field members, one filter each."""
    flow_field_sigma: float = 0.7
    """``path-field``: standard deviation of each component of the field along the path (N)."""
    flow_quality: float = 3.0
    """``path-field``: the field's quality factor (its correlation fades over about that many
    oscillations; 0.5 is critical damping)."""
    sigma_flow_gradient: float = 0.3
    """``linear-field``: random walk of each entry of the field's gradient, per metre travelled
    (N/m / sqrt(m))."""
    p0_flow_gradient: float = 0.3
    """``linear-field``: prior standard deviation of each entry of the gradient (N/m)."""
    p0_position: float = 0.05
    """Prior standard deviation of the position (m)."""
    p0_heading: float = 0.02
    """Prior standard deviation of the heading (rad)."""
    p0_velocity: float = 0.02
    """Prior standard deviation of surge/sway (m/s)."""
    p0_yaw_rate: float = 0.01
    """Prior standard deviation of the yaw rate (rad/s)."""
    p0_flow: float = 1.0
    """Prior standard deviation of each flow component (N); the flow prior mean is zero."""
    kappa: float = 3.0
    """Barrier tightening, in standard deviations of the estimated position along each barrier's gradient."""
    tighten: bool = True
    """Apply the tightening in the ``filter`` and rmpc modes (the non-robust baselines never tighten)."""

    def __post_init__(self) -> None:
        check.set_field(self, "enabled", check.boolean("estimator.enabled", self.enabled))
        check.set_field(self, "tighten", check.boolean("estimator.tighten", self.tighten))
        for name in ("sigma_position", "sigma_heading", "sigma_velocity", "sigma_yaw_rate", "rate_position",
                     "rate_heading", "rate_velocity", "rate_yaw_rate", "sigma_force", "sigma_flow_rate",
                     "p0_position", "p0_heading", "p0_velocity", "p0_yaw_rate", "p0_flow"):
            check.set_field(self, name, check.positive(f"estimator.{name}", getattr(self, name)))
        check.set_field(self, "kappa", check.nonnegative("estimator.kappa", self.kappa))
        check.set_field(self, "flow_model", check.choice("estimator.flow_model", self.flow_model, FLOW_MODELS))
        for name in ("flow_rates", "flow_wavenumbers"):
            check.set_field(self, name, _positive_list(f"estimator.{name}", getattr(self, name)))
        if self.flow_switch is not None:
            switch = check.number("estimator.flow_switch", self.flow_switch)
            if not 0.0 <= switch < 1.0:
                raise ConfigError(f"estimator.flow_switch must lie in [0, 1), got {switch!r}",
                                  field="estimator.flow_switch")
            check.set_field(self, "flow_switch", switch)
        for name in ("sigma_flow_gradient", "p0_flow_gradient", "flow_field_sigma", "flow_quality"):
            check.set_field(self, name, check.positive(f"estimator.{name}", getattr(self, name)))
        if self.gnss_dropout is not None:
            a, b = check.vector("estimator.gnss_dropout", self.gnss_dropout, 2)
            if not 0.0 <= a < b:
                raise ConfigError(f"estimator.gnss_dropout must be [start, end) with 0 <= start < end, got {[a, b]}",
                                  field="estimator.gnss_dropout")
            check.set_field(self, "gnss_dropout", (a, b))

    @property
    def switch_probability(self) -> float:
        """``flow_switch``, or the default of ``flow_model`` when it is not set."""
        if self.flow_switch is not None:
            return self.flow_switch
        return 0.0005 if self.flow_model == "path-field" else 0.01

    @property
    def tightening_kappa(self) -> float:
        """The ``kappa`` the robust controllers use: 0 when the estimator or the tightening is off."""
        return self.kappa if (self.enabled and self.tighten) else 0.0


def _positive_list(where: str, value: Any) -> tuple[float, ...]:
    """A list of 1 to 8 positive numbers (a bank's members), or a :class:`ConfigError` naming ``where``."""
    if not isinstance(value, (list, tuple)) or not 1 <= len(value) <= 8:
        raise ConfigError(f"{where} must be a list of 1 to 8 numbers, got {value!r}", field=where)
    return tuple(check.positive(f"{where}[{i}]", v) for i, v in enumerate(value))


class Estimator(Protocol):
    """``reset(t, x0)`` once, then ``step(t, F_prev, z) -> (x_hat, w_hat)`` every period;
    ``flow_prediction(positions)`` the estimated flow anywhere.
    """

    def reset(self, t: float, x0: np.ndarray) -> None:
        """Start an episode at ``t`` from the prior mean ``x0`` (6,); the flow is not known."""

    def step(self, t: float, F_prev: np.ndarray | None, z: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        """Estimate at ``t`` given the previous thrust (3,) and the measurements ``z``."""

    @property
    def covariance(self) -> np.ndarray | None:
        """Covariance of ``[x_hat, w_hat]``, shape (8, 8), or ``None`` when exact."""

    def flow_prediction(self, positions: Any) -> np.ndarray:
        """The estimated flow at ``positions`` (K, 2), shape (K, 2) (``w_hat`` at the vessel's estimate)."""


class PerfectEstimator:
    """Estimator switched off: the controller sees the true state and the true
    flow force at the vessel's position (``z["state"]``, ``z["flow"]``).
    """

    covariance = None

    def __init__(self) -> None:
        self._w = np.zeros(NW)

    def reset(self, t: float, x0: np.ndarray) -> None:
        """Nothing to initialise."""
        self._w = np.zeros(NW)

    def step(self, t: float, F_prev: np.ndarray | None, z: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        """The truth the perfect sensors pass on."""
        self._w = np.array(z["flow"], dtype=float)
        return np.array(z["state"], dtype=float), self._w.copy()

    def flow_prediction(self, positions: Any) -> np.ndarray:
        """The true flow at the vessel, at every position (the field elsewhere is not sensed)."""
        return np.tile(self._w, (len(np.atleast_2d(positions)), 1))


class VesselEKF(ExtendedKalmanFilter):
    """filterpy's EKF with the vessel model as its (nonlinear) prediction.

    Parameters
    ----------
    model : CyberShipII
        The estimator's own model instance.
    dt : float
        Prediction step (the control period).
    substeps : int
        RK4 sub-steps of the prediction.
    sigma_force : float
        Standard deviation of the unmodelled earth-frame force per period (N).
    sigma_flow_rate : float
        Random-walk intensity of the flow (N / sqrt(s)), when ``flow`` is not given.
    flow : FlowModel, optional
        The flow part of the state (:class:`~asv_safety.flow_estimation.RandomWalkFlow` by default).
    """

    def __init__(self, model: CyberShipII, dt: float, substeps: int, sigma_force: float,
                 sigma_flow_rate: float, flow: FlowModel | None = None) -> None:
        self.flow = RandomWalkFlow(sigma_flow_rate) if flow is None else flow
        na = NX + self.flow.n
        super().__init__(dim_x=na, dim_z=1, dim_u=NU)
        self.model, self.dt = model, dt
        xa, F = ca.SX.sym("xa", na), ca.SX.sym("F", NU)
        x_next, theta_next, E = self.flow.transition(xa[:NX], xa[NX:], F, model.params, dt, substeps)
        xa_next = ca.vertcat(x_next, theta_next)
        self._step = ca.Function("ekf_step", [xa, F], [xa_next, ca.jacobian(xa_next, xa), E])
        self.sigma_force, self.sigma_flow_rate = sigma_force, sigma_flow_rate

    def predict_with(self, F_applied: np.ndarray) -> None:
        """Propagate mean and covariance over one period with the applied thrust."""
        xa = self.x.ravel()
        xa_next, Jx, E = (v.full() for v in self._step(xa, F_applied))
        self.F = Jx
        Q = np.zeros((self.dim_x, self.dim_x))
        Q[:NX, :NX] = self.sigma_force**2 * (E @ E.T)
        Q[NX:, NX:] = self.flow.noise(xa, self.dt)
        self.Q = Q
        self._next = xa_next.reshape(self.dim_x, 1)
        self.predict(u=F_applied)

    def predict_x(self, u: Any = 0) -> None:
        """The nonlinear prediction (replaces filterpy's linear ``F x + B u``)."""
        self.x = self._next


def _heading_residual(index: int | None) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    def residual(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        r = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
        if index is not None:
            r[index] = wrap_angle(r[index])
        return r

    return residual


class EkfEstimator:
    """The :class:`Estimator` built on :class:`VesselEKF`.

    Parameters
    ----------
    model : CyberShipII
    config : EstimatorConfig
    dt : float
    substeps : int
    rng : numpy.random.Generator
        Draws the initial estimate error from the prior (consistency from the start).
    flow : FlowModel, optional
        The flow part of the state; by default the one ``config.flow_model`` names
        (a random walk of ``sigma_flow_rate`` for the banks ``"multi-rate"`` and ``"path-field"``:
        one EKF is one member, and :func:`make_estimator` builds the bank).
    """

    _ROWS = {"position": [0, 1], "heading": [2], "velocity": [3, 4], "yaw_rate": [5]}

    def __init__(self, model: CyberShipII, config: EstimatorConfig, dt: float, substeps: int,
                 rng: np.random.Generator | None = None, flow: FlowModel | None = None) -> None:
        self.config = config
        if flow is None and config.flow_model == "linear-field":
            flow = LinearFieldFlow(config.sigma_flow_rate, config.sigma_flow_gradient, config.p0_flow_gradient)
        self.ekf = VesselEKF(model, dt, substeps, config.sigma_force, config.sigma_flow_rate, flow)
        self.rng = rng
        c = config
        self._sigma = {"position": c.sigma_position, "heading": c.sigma_heading, "velocity": c.sigma_velocity,
                       "yaw_rate": c.sigma_yaw_rate}
        self.P0 = np.zeros((self.ekf.dim_x, self.ekf.dim_x))
        self.P0[:NX, :NX] = np.diag(np.array([c.p0_position] * 2 + [c.p0_heading] + [c.p0_velocity] * 2
                                             + [c.p0_yaw_rate]) ** 2)
        self.P0[NX:, NX:] = self.ekf.flow.prior(c.p0_flow)
        self.log_likelihood = 0.0
        """Log-likelihood of the last update's innovation (0 when nothing was measured)."""

    @property
    def covariance(self) -> np.ndarray:
        """Covariance of ``[x_hat, w_hat]``, shape (8, 8)."""
        return self.ekf.P[:NA, :NA].copy()

    def flow_prediction(self, positions: Any) -> np.ndarray:
        """The flow model's prediction at ``positions``; ``(K, 2) -> (K, 2)``."""
        return self.ekf.flow.at(self.ekf.x.ravel(), np.atleast_2d(np.asarray(positions, dtype=float)))

    def reset(self, t: float, x0: np.ndarray) -> None:
        """Prior: the known start plus an error drawn from ``P0``; the flow guess is a draw from
        ``N(0, p0_flow^2)`` (nobody measures the flow).
        """
        n = self.ekf.dim_x
        mean = np.concatenate([np.asarray(x0, dtype=float), np.zeros(n - NX)])
        err = np.zeros(n) if self.rng is None else self.rng.multivariate_normal(np.zeros(n), self.P0)
        self.ekf.x = (mean + err).reshape(n, 1)
        self.ekf.P = self.P0.copy()

    def step(self, t: float, F_prev: np.ndarray | None, z: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        """Predict with the thrust applied since the last instant, then update with ``z``."""
        if F_prev is not None:
            self.ekf.predict_with(np.asarray(F_prev, dtype=float))
        rows, values, sig = [], [], []
        for name, idx in self._ROWS.items():
            if name in z:
                rows += idx
                values += list(np.atleast_1d(z[name]))
                sig += [self._sigma[name]] * len(idx)
        self.log_likelihood = 0.0
        if rows:
            H = np.zeros((len(rows), self.ekf.dim_x))
            H[np.arange(len(rows)), rows] = 1.0
            zvec = np.array(values).reshape(-1, 1)
            R = np.diag(np.array(sig) ** 2)
            heading_at = rows.index(2) if 2 in rows else None
            self.ekf.update(zvec, lambda _x, H=H: H, lambda x, H=H: H @ x, R=R,
                            residual=_heading_residual(heading_at))
            y, S = self.ekf.y.ravel(), self.ekf.S
            self.log_likelihood = float(-0.5 * (y @ np.linalg.solve(S, y) + np.linalg.slogdet(2.0 * np.pi * S)[1]))
        xa = self.ekf.x.ravel()
        return xa[:NX].copy(), xa[NX:NA].copy()


def make_estimator(scenario: Any, rng: np.random.Generator) -> Estimator:
    """The estimator of a scenario: the EKF of its ``flow_model``, the multi-rate bank, or perfect
    information when disabled.
    """
    c = scenario.estimator
    if not c.enabled:
        return PerfectEstimator()
    args = (c, scenario.controller.dt, scenario.simulation.substeps)
    if c.flow_model in ("multi-rate", "path-field"):
        members = [EkfEstimator(CyberShipII(scenario.vessel), *args, rng=rng if i == 0 else None, flow=flow)
                   for i, flow in enumerate(flow_bank(c))]
        return MultiRateEstimator(members, c.switch_probability)
    return EkfEstimator(CyberShipII(scenario.vessel), *args, rng)
