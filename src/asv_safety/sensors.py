"""The sensors of the loop: GNSS position, compass heading, DVL surge and sway, gyro yaw rate.

Each sensor has its own standard deviation and rate (``[estimator]``), and GNSS has an
optional dropout window. Noise is drawn from the run's seeded generator. A sensor of rate
``f`` reports at the control instants where ``floor(t f)`` advances, so rates above the
control rate report at every instant. With the estimator off, :class:`PerfectSensors` pass
the true state and the true flow at the vessel on.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from .model import wrap_angle

if TYPE_CHECKING:
    from .estimation import EstimatorConfig

__all__ = ["PerfectSensors", "Sensors", "make_sensors"]


class PerfectSensors:
    """No sensor model: the truth itself (``z = {"state": x, "flow": w}``)."""

    def measure(self, t: float, x: np.ndarray, w: np.ndarray) -> dict[str, Any]:
        """The true state and the true flow at the vessel."""
        return {"state": np.array(x, dtype=float), "flow": np.array(w, dtype=float)}


class Sensors:
    """GNSS, compass, DVL and gyro with their own noise, rates and a GNSS dropout window.

    Parameters
    ----------
    config : EstimatorConfig
    rng : numpy.random.Generator
        The run's seeded generator.
    """

    CHANNELS = ("position", "heading", "velocity", "yaw_rate")

    def __init__(self, config: EstimatorConfig, rng: np.random.Generator) -> None:
        self.config = config
        self.rng = rng
        self._last_tick = {c: -1 for c in self.CHANNELS}

    def _due(self, channel: str, t: float) -> bool:
        rate = getattr(self.config, f"rate_{channel}")
        tick = math.floor(t * rate + 1e-9)
        if tick > self._last_tick[channel]:
            self._last_tick[channel] = tick
            return True
        return False

    def measure(self, t: float, x: np.ndarray, w: np.ndarray) -> dict[str, Any]:
        """Measurements available at ``t`` from the true state ``x`` (the flow is not measured)."""
        c, z = self.config, {}
        dropout = c.gnss_dropout
        if self._due("position", t) and not (dropout is not None and dropout[0] <= t < dropout[1]):
            z["position"] = x[0:2] + c.sigma_position * self.rng.standard_normal(2)
        if self._due("heading", t):
            z["heading"] = float(wrap_angle(x[2] + c.sigma_heading * self.rng.standard_normal()))
        if self._due("velocity", t):
            z["velocity"] = x[3:5] + c.sigma_velocity * self.rng.standard_normal(2)
        if self._due("yaw_rate", t):
            z["yaw_rate"] = float(x[5] + c.sigma_yaw_rate * self.rng.standard_normal())
        return z


def make_sensors(scenario: Any, rng: np.random.Generator) -> Sensors | PerfectSensors:
    """The sensors of a scenario (perfect when the estimator is off)."""
    return Sensors(scenario.estimator, rng) if scenario.estimator.enabled else PerfectSensors()
