"""The scenario's own tables: ``[start]``, ``[goal]`` and ``[simulation]``, and the goal test.

Every other table's settings class lives beside the class it configures; these three
configure the run itself, so they live beside :class:`~asv_safety.scenario.Scenario` (which
re-exports them). Positions and headings obey the limits of :mod:`~asv_safety.limits`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import _checks as check
from . import limits
from .errors import ConfigError
from .model import wrap_angle

__all__ = ["FleetVessel", "GoalConfig", "SimulationConfig", "StartConfig", "goal_error"]


def goal_error(x: np.ndarray, goal: np.ndarray) -> float:
    """6-state error norm with the heading difference wrapped (Algorithm 1's goal test)."""
    e = np.asarray(x, dtype=float) - goal
    e[..., 2] = wrap_angle(e[..., 2])
    return float(np.linalg.norm(e))


def _pose(where: str, value: Any) -> tuple[float, float, float]:
    """``[x, y, psi]`` with the coordinate and heading limits of :mod:`~asv_safety.limits`."""
    x, y, psi = check.vector(where, value, 3)
    for i, v in enumerate((x, y)):
        if abs(v) > limits.MAX_COORDINATE:
            raise ConfigError(f"{where}[{i}] must not exceed {limits.MAX_COORDINATE:g} m in magnitude, got {v:g}",
                              field=where)
    if abs(psi) > limits.MAX_HEADING:
        raise ConfigError(f"{where}[2] (heading) must not exceed {limits.MAX_HEADING:g} rad in magnitude, "
                          f"got {psi:g}", field=where)
    return x, y, psi


@dataclass(frozen=True)
class StartConfig:
    """``[start]``: initial pose and body velocity."""

    pose: tuple[float, float, float]
    """``[x, y, psi]`` (m, m, rad)."""
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """``[u, v, r]`` (m/s, m/s, rad/s)."""

    def __post_init__(self) -> None:
        check.set_field(self, "pose", _pose("start.pose", self.pose))
        u, v, r = check.vector("start.velocity", self.velocity, 3)
        for i, value, bound in ((0, u, limits.MAX_SPEED), (1, v, limits.MAX_SPEED), (2, r, limits.MAX_YAW_RATE)):
            if abs(value) > bound:
                raise ConfigError(f"start.velocity[{i}] must not exceed {bound:g} in magnitude, got {value:g}",
                                  field="start.velocity")
        check.set_field(self, "velocity", (u, v, r))

    @property
    def state(self) -> np.ndarray:
        """Initial state, shape (6,)."""
        return np.array(self.pose + self.velocity)


@dataclass(frozen=True)
class GoalConfig:
    """``[goal]``: target pose (reached at rest) and tolerance."""

    pose: tuple[float, float, float]
    """``[x, y, psi]`` (m, m, rad)."""
    tolerance: float = 0.3
    """Goal reached when the 6-state error norm is below this (Algorithm 1)."""

    def __post_init__(self) -> None:
        check.set_field(self, "pose", _pose("goal.pose", self.pose))
        check.set_field(self, "tolerance", check.positive("goal.tolerance", self.tolerance,
                                                          maximum=limits.MAX_COORDINATE))

    @property
    def state(self) -> np.ndarray:
        """Goal state with zero velocity, shape (6,)."""
        return np.array(self.pose + (0.0, 0.0, 0.0))


@dataclass(frozen=True)
class SimulationConfig:
    """``[simulation]``: horizon of the closed loop and randomness."""

    t_max: float = 90.0
    """Simulated time limit (s)."""
    seed: int = 0
    """Seed of the run's ``numpy.random.Generator``."""
    substeps: int = 4
    """RK4 sub-steps of the plant per control period (>= 4)."""

    def __post_init__(self) -> None:
        check.set_field(self, "t_max", check.positive("simulation.t_max", self.t_max))
        check.set_field(self, "seed", check.integer("simulation.seed", self.seed, 0))
        check.set_field(self, "substeps", check.integer("simulation.substeps", self.substeps, 4,
                                                        limits.MAX_SUBSTEPS))


@dataclass(frozen=True)
class FleetVessel:
    """``[[fleet]]``: one more vessel of ours, with its own start and goal (``docs/traffic.md``).

    ``start`` and ``goal`` are tables like ``[start]`` and ``[goal]`` (inline in TOML:
    ``start = { pose = [0.0, 4.0, 0.0] }``); the hull, controller and estimator are the scenario's.
    """

    start: StartConfig
    goal: GoalConfig
    name: str = ""
    """A label (``fleet[i]`` by default), unique in the fleet; ``own`` is the scenario's vessel."""

    def __post_init__(self) -> None:
        for key, cls in (("start", StartConfig), ("goal", GoalConfig)):
            value = getattr(self, key)
            if isinstance(value, Mapping):
                names = [f.name for f in dataclasses.fields(cls)]
                check.unknown_keys(f"[fleet.{key}]", list(value), names, table=f"fleet.{key}")
                if "pose" not in value:
                    raise ConfigError(f"fleet.{key} needs a pose", field=f"fleet.{key}.pose")
                try:
                    value = cls(**dict(value))
                except ConfigError as exc:
                    raise exc.within(key, f"fleet.{key}") from None
            if not isinstance(value, cls):
                raise ConfigError(f"fleet.{key} must be a table with a pose", field=f"fleet.{key}")
            check.set_field(self, key, value)
        if self.name != "":
            check.set_field(self, "name", check.label("fleet.name", self.name))
