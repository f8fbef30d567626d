"""Scenario files: TOML mapped onto frozen, validated settings objects.

Every table is optional except ``[start]`` and ``[goal]``; an unknown table or
key is a :class:`~asv_safety.errors.ConfigError` naming it. Each settings class
lives beside the class it configures (``VesselParams`` in :mod:`~asv_safety.model`,
``FlowConfig`` in :mod:`~asv_safety.disturbance`, ``ControllerConfig`` and
``FilterConfig`` in :mod:`~asv_safety.control`, ``EstimatorConfig`` in
:mod:`~asv_safety.estimation`, ``RouteConfig`` in :mod:`~asv_safety.planning`,
``WaterwayConfig`` in :mod:`~asv_safety.waterway`)
and validates itself in ``__post_init__``, so scenarios built in Python are
checked exactly as files are. This module holds the scenario's own tables
(start, goal, simulation) and the loader. See ``docs/scenarios.md`` for every key.
"""

from __future__ import annotations

import dataclasses
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from . import _checks as check
from .barriers import BarrierSet, Border, CircleObstacle
from .centerline import Centerline
from .control.certify import FilterConfig
from .control.ocp import MODES, ControllerConfig
from .disturbance import DisturbanceSet, FlowConfig, FlowField
from .errors import ConfigError
from .estimation import EstimatorConfig
from .model import VesselParams
from .planning import RouteConfig
from .waterway import Waterway, WaterwayConfig

__all__ = [
    "MODES",
    "StartConfig",
    "GoalConfig",
    "SimulationConfig",
    "Scenario",
    "load_scenario",
    "scenario_from_dict",
]


@dataclass(frozen=True)
class StartConfig:
    """``[start]``: initial pose and body velocity."""

    pose: tuple[float, float, float]
    """``[x, y, psi]`` (m, m, rad)."""
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """``[u, v, r]`` (m/s, m/s, rad/s)."""

    def __post_init__(self) -> None:
        check.set_field(self, "pose", check.vector("start.pose", self.pose, 3))
        check.set_field(self, "velocity", check.vector("start.velocity", self.velocity, 3))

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
        check.set_field(self, "pose", check.vector("goal.pose", self.pose, 3))
        check.set_field(self, "tolerance", check.positive("goal.tolerance", self.tolerance))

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
        check.set_field(self, "substeps", check.integer("simulation.substeps", self.substeps, 4))


@dataclass(frozen=True)
class Scenario:
    """A complete, validated scenario.

    Cross-field checks: start and goal must lie inside the channel (inside the water with
    ``vessel.hull_radius`` of clearance) and outside every hull-inflated obstacle (all barriers
    ``h >= 0``); a ``river`` flow needs a ``[waterway]``; a channel-frame flow box needs a
    centre line.
    """

    start: StartConfig
    goal: GoalConfig
    name: str = "scenario"
    vessel: VesselParams = field(default_factory=VesselParams)
    borders: tuple[Border, ...] = ()
    obstacles: tuple[CircleObstacle, ...] = ()
    waterway: WaterwayConfig | None = None
    flow: FlowConfig = field(default_factory=FlowConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    route: RouteConfig = field(default_factory=RouteConfig)
    simulation: SimulationConfig = field(default_factory=SimulationConfig)

    def __post_init__(self) -> None:
        check.set_field(self, "name", check.label("name", self.name))
        check.set_field(self, "borders", tuple(self.borders))
        check.set_field(self, "obstacles", tuple(self.obstacles))
        if self.flow.field == "river" and self.waterway is None:
            raise ConfigError("flow.field = 'river' needs a [waterway] (its banks give the channel's width)",
                              field="flow.field")
        if self.flow.bound_frame == "channel" and self.waterway is None and self.flow.centerline is None:
            raise ConfigError("flow.bound_frame = 'channel' needs a centre line: a [waterway] or flow.centerline",
                              field="flow.bound_frame")
        barriers = self.barrier_set()
        for label, pose in (("start", self.start.pose), ("goal", self.goal.pose)):
            h = barriers.values(np.array(pose[:2]))
            for b, hv in zip(barriers, h, strict=True):
                if hv < 0.0:
                    where = {"obstacle": "inside", "border": "outside the channel at"}.get(b.kind, "not inside the")
                    raise ConfigError(
                        f"{label}.pose {list(pose[:2])} is {where} {b.name} (h = {hv:.3f} < 0 with the hull radius)",
                        field=f"{label}.pose",
                    )

    def __repr__(self) -> str:
        water = ", waterway" if self.waterway is not None else ""
        return (f"Scenario(name={self.name!r}, mode={self.controller.mode!r}, obstacles={len(self.obstacles)}, "
                f"borders={len(self.borders)}{water}, flow={self.flow.field!r})")

    # -- derived objects -----------------------------------------------------------
    @cached_property
    def _water(self) -> Waterway | None:
        if self.waterway is None:
            return None
        return self.waterway.geometry(centerline=self.flow.centerline)

    def water(self) -> Waterway | None:
        """The waterway's geometry (built once per scenario), ``None`` without a ``[waterway]``.

        Its centre line is ``flow.centerline`` when given, else computed from the banks.
        """
        return self._water

    def centerline(self) -> Centerline | None:
        """The reach's centre line: the waterway's, or ``flow.centerline`` alone, or ``None``."""
        if self._water is not None:
            return self._water.centerline()
        return None if self.flow.centerline is None else Centerline(self.flow.centerline)

    def barrier_set(self) -> BarrierSet:
        """The scenario's barriers with the controller's DCBF rates (the waterway last)."""
        return BarrierSet(self.obstacles, self.borders, self.vessel.hull_radius, self.controller.gamma_obstacle,
                          self.controller.gamma_border, waterway=self._water)

    def flow_field(self) -> FlowField:
        """The true flow field of the plant."""
        return self.flow.flow_field(self.centerline() if self.flow.field == "river" else None)

    def disturbance_set(self) -> DisturbanceSet:
        """The controllers' quantized uncertainty box ``[-bound, bound]`` (earth or channel frame)."""
        return self.flow.disturbance_set(self.centerline() if self.flow.bound_frame == "channel" else None)

    @property
    def x0(self) -> np.ndarray:
        """Initial state, shape (6,)."""
        return self.start.state

    @property
    def x_goal(self) -> np.ndarray:
        """Goal state, shape (6,)."""
        return self.goal.state

    def replace(self, **changes: Any) -> Scenario:
        """A copy with top-level fields replaced (validated again)."""
        return dataclasses.replace(self, **changes)

    def with_mode(self, mode: str) -> Scenario:
        """A copy whose controller runs ``mode``."""
        return self.replace(controller=dataclasses.replace(self.controller, mode=mode))


# -- loading -------------------------------------------------------------------------------
_TABLES: dict[str, type] = {
    "start": StartConfig,
    "goal": GoalConfig,
    "flow": FlowConfig,
    "controller": ControllerConfig,
    "filter": FilterConfig,
    "estimator": EstimatorConfig,
    "route": RouteConfig,
    "simulation": SimulationConfig,
    "vessel": VesselParams,
    "waterway": WaterwayConfig,
}
_ARRAYS: dict[str, type] = {"border": Border, "obstacle": CircleObstacle}
_TOP_KEYS = {"name"}


def _table(cls: type, data: Any, where: str) -> Any:
    if not isinstance(data, Mapping):
        raise ConfigError(f"[{where}] must be a table", field=where)
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    check.unknown_keys(f"[{where}]", list(data), names, table=where)
    required = [f.name for f in dataclasses.fields(cls)
                if f.init and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    missing = [n for n in required if n not in data]
    if missing:
        raise ConfigError(f"[{where}] missing required key {missing[0]!r}", field=f"{where}.{missing[0]}")
    return cls(**dict(data))


def _resolved(table: Any, base_dir: str | Path | None) -> Any:
    """``[waterway]`` with a relative ``geojson`` path made relative to ``base_dir``."""
    if base_dir is None or not isinstance(table, Mapping) or not isinstance(table.get("geojson"), str):
        return table
    path = Path(table["geojson"])
    return {**table, "geojson": str(path if path.is_absolute() else Path(base_dir) / path)}


def scenario_from_dict(data: Mapping[str, Any], source: str = "<dict>", base_dir: str | Path | None = None
                       ) -> Scenario:
    """Build a :class:`Scenario` from the parsed TOML mapping.

    ``base_dir`` is where a relative ``waterway.geojson`` path starts (the scenario file's
    folder when loading a file; the working directory by default).

    Raises
    ------
    ConfigError
        On an unknown table or key, a missing ``[start]``/``[goal]``, a value of
        the wrong type or range, or an unsafe start/goal.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(f"{source}: a scenario must be a table")
    check.unknown_keys(f"{source}:", list(data), list(_TABLES) + list(_ARRAYS) + sorted(_TOP_KEYS),
                       noun="table or key")
    for required in ("start", "goal"):
        if required not in data:
            raise ConfigError(f"{source}: missing required table [{required}]", field=required)
    kwargs: dict[str, Any] = {}
    if "name" in data:
        kwargs["name"] = data["name"]
    for key, cls in _TABLES.items():
        if key in data:
            kwargs[key] = _table(cls, _resolved(data[key], base_dir) if key == "waterway" else data[key], key)
    for key, cls in _ARRAYS.items():
        items = data.get(key, [])
        if not isinstance(items, list):
            raise ConfigError(f"{source}: {key} must be an array of tables ([[{key}]])", field=key)
        parsed = []
        for i, item in enumerate(items):
            try:
                parsed.append(_table(cls, item, key))
            except ConfigError as exc:
                raise exc.within(key, f"{key}[{i}]") from None
        kwargs[key + "s"] = tuple(parsed)
    return Scenario(**kwargs)


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a TOML scenario file.

    Raises
    ------
    ConfigError
        If the file cannot be read or parsed, or any value is invalid.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read scenario {str(path)!r}: {exc.strerror or exc}") from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from exc
    data.setdefault("name", path.stem)
    return scenario_from_dict(data, source=str(path), base_dir=path.parent)
