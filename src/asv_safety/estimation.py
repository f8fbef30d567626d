"""State and flow estimation: the estimator slot of the closed loop.

An estimator receives, at every control instant ``t_k``, the thrust applied
over the previous period and the measurements available at ``t_k``, and
returns the estimate ``(x_hat, w_hat)`` the controller will see.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol

import numpy as np

__all__ = ["Estimator", "PerfectEstimator"]


class Estimator(Protocol):
    """``reset(t, x0, w0)`` once, then ``step(t, F_prev, z) -> (x_hat, w_hat)`` every period."""

    def reset(self, t: float, x0: np.ndarray, w0: np.ndarray) -> None:
        """Start an episode at ``t`` from the prior ``x0`` (6,) and ``w0`` (2,)."""

    def step(self, t: float, F_prev: np.ndarray | None, z: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        """Estimate at ``t`` given the previous thrust (3,) and the measurements ``z``."""


class PerfectEstimator:
    """Estimator switched off: the controller sees the true state and the true
    flow force at the vessel's position (``z["state"]``, ``z["flow"]``).
    """

    def reset(self, t: float, x0: np.ndarray, w0: np.ndarray) -> None:
        """Nothing to initialise."""

    def step(self, t: float, F_prev: np.ndarray | None, z: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        return np.array(z["state"], dtype=float), np.array(z["flow"], dtype=float)
