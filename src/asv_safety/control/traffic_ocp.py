r"""Traffic in the optimal control problems: each vessel's forecast as parameters, its DCBF rows.

For traffic vessel :math:`j` the parameters are its observed position :math:`c_j`, its swept
velocity :math:`v_j` (the observed one, plus the departure allowance of a vessel at rest), the
inflated radius :math:`R_j(\tau) = R_{0j} + \dot R_j \tau` and a switch
:math:`a_j \in \{0, 1\}` (:meth:`~asv_safety.traffic_forecast.TrafficForecast.parameters`). At
prediction step :math:`k` (time :math:`\tau_k = k\,\Delta t` ahead) its barrier is

.. math::

    h_j(p, \tau) = \frac{\operatorname{dist}\big(p, [c_j, c_j + v_j \tau]\big)^2}{R_j(\tau)^2} - 1 ,

the distance to the segment the vessel sweeps at any speed up to that one
(:mod:`asv_safety.traffic_forecast`), and the row of step :math:`k = 0..N-1` is the DCBF condition of a
moving obstacle, :math:`h_j(p_{k+1}, \tau_{k+1}) - (1-\gamma)\,h_j(p_k, \tau_k) \ge 0`, or
:math:`h_j(p_{k+1}, \tau_{k+1}) \ge 0` for the hard constraint; with :math:`a_j = 0` the row is the
constant 1. The rate :math:`\gamma` is the obstacles' rate. The NLP is built once for the
scenario's number of vessels; only the parameters change from step to step.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from .._ops import CASADI
from ..barriers import dcbf_residual
from ..traffic_forecast import TrafficForecast, segment_residual

__all__ = ["PARAMETERS_PER_VESSEL", "TrafficParameters"]

PARAMETERS_PER_VESSEL = 7
"""``(c_x, c_y, v_x, v_y, R_0, R_dot, a)`` per traffic vessel."""


class TrafficParameters:
    """The traffic's parameters in an NLP and their rows.

    Parameters
    ----------
    count : int
        Traffic vessels (``>= 1``).
    dt : float
        The prediction step (s).

    Attributes
    ----------
    symbol : casadi.SX, shape (count * 7,)
    """

    def __init__(self, count: int, dt: float) -> None:
        self.count, self.dt = int(count), float(dt)
        self.symbol = ca.SX.sym("traffic", self.count * PARAMETERS_PER_VESSEL)

    def barrier(self, j: int, p: Any, tau: float) -> Any:
        """``h_j(p, tau)`` (CasADi) for position ``p`` (2,) ``tau`` s ahead."""
        q = self.symbol[j * PARAMETERS_PER_VESSEL:(j + 1) * PARAMETERS_PER_VESSEL]
        rx, ry = segment_residual(p, q[0:2], q[2:4] * tau, CASADI)
        R = q[4] + q[5] * tau
        return (rx * rx + ry * ry) / (R * R) - 1.0

    def rows(self, k: int, X: Any, gamma: float, hard: bool) -> Any:
        """The ``count`` rows (``>= 0``) of step ``k`` (constraining position ``k+1``) of a prediction ``X``
        (6, N+1); shape (count, 1).
        """
        out = []
        for j in range(self.count):
            h1 = self.barrier(j, X[0:2, k + 1], (k + 1) * self.dt)
            row = h1 if hard else dcbf_residual(h1, self.barrier(j, X[0:2, k], k * self.dt), gamma)
            on = self.symbol[j * PARAMETERS_PER_VESSEL + 6]
            out.append(on * row + (1.0 - on))
        return ca.vertcat(*out)

    def values(self, forecast: TrafficForecast | None, extra: float = 0.0) -> np.ndarray:
        """The parameter vector for a forecast (``extra``: a further margin, m); every row off without one."""
        if forecast is None:
            off = np.zeros((self.count, PARAMETERS_PER_VESSEL))
            off[:, 4] = 1.0  # a finite radius keeps the (unused) expression finite
            return off.ravel()
        return forecast.parameters(extra).ravel()
