"""Scenario files: TOML mapped onto frozen, validated settings objects.

Every table is optional except ``[start]`` and ``[goal]``; an unknown table or
key is a :class:`~asv_safety.errors.ConfigError` naming it. Each settings class
lives beside the class it configures (``VesselParams`` in :mod:`~asv_safety.model`,
``FlowConfig`` in :mod:`~asv_safety.disturbance`, ``ControllerConfig`` and
``FilterConfig`` in :mod:`~asv_safety.control`, ``EstimatorConfig`` in
:mod:`~asv_safety.estimation`, ``RouteConfig`` in :mod:`~asv_safety.planning`)
and validates itself in ``__post_init__``, so scenarios built in Python are
checked exactly as files are. This module holds the scenario's own tables
(start, goal, simulation) and the loader. See ``docs/scenarios.md`` for every key.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import _checks as check
from . import limits
from ._files import read_text_file
from .barriers import BarrierSet, Border, CircleObstacle
from .control.certify import FilterConfig
from .control.ocp import MODES, ControllerConfig
from .disturbance import DisturbanceSet, FlowConfig, FlowField
from .errors import ConfigError
from .estimation import EstimatorConfig
from .model import VesselParams, wrap_angle
from .planning import RouteConfig

__all__ = [
    "MODES",
    "StartConfig",
    "GoalConfig",
    "SimulationConfig",
    "Scenario",
    "goal_error",
    "apply_overrides",
    "load_scenario",
    "read_scenario_data",
    "scenario_from_dict",
    "scenario_to_dict",
]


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
class Scenario:
    """A complete, validated scenario.

    Cross-field checks: the resource limits of :mod:`~asv_safety.limits`; start
    and goal must lie inside the channel and outside every hull-inflated obstacle
    (all barriers ``h >= 0``), and the goal must be farther from the start than its
    tolerance.
    """

    start: StartConfig
    goal: GoalConfig
    name: str = "scenario"
    vessel: VesselParams = field(default_factory=VesselParams)
    borders: tuple[Border, ...] = ()
    obstacles: tuple[CircleObstacle, ...] = ()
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
        limits.check_scenario(self)
        barriers = self.barrier_set()
        for label, pose in (("start", self.start.pose), ("goal", self.goal.pose)):
            h = barriers.values(np.array(pose[:2]))
            for b, hv in zip(barriers, h, strict=True):
                if hv < 0.0:
                    where = "inside" if b.kind == "obstacle" else "outside the channel at"
                    raise ConfigError(
                        f"{label}.pose {list(pose[:2])} is {where} {b.name} (h = {hv:.3f} < 0 with the hull radius)",
                        field=f"{label}.pose",
                    )
        error = goal_error(self.start.state, self.goal.state)
        if error <= self.goal.tolerance:
            raise ConfigError(f"goal.tolerance = {self.goal.tolerance:g} is not below the start's distance to the goal "
                              f"(6-state error {error:.3g}): the run would end before its first step",
                              field="goal.tolerance")

    def __repr__(self) -> str:
        return (f"Scenario(name={self.name!r}, mode={self.controller.mode!r}, obstacles={len(self.obstacles)}, "
                f"borders={len(self.borders)}, flow={self.flow.field!r})")

    # -- derived objects -----------------------------------------------------------
    def barrier_set(self) -> BarrierSet:
        """The scenario's barriers with the controller's DCBF rates."""
        return BarrierSet(self.obstacles, self.borders, self.vessel.hull_radius, self.controller.gamma_obstacle,
                          self.controller.gamma_border)

    def flow_field(self) -> FlowField:
        """The true flow field of the plant."""
        return self.flow.flow_field()

    def disturbance_set(self) -> DisturbanceSet:
        """The controllers' quantized uncertainty box ``[-bound, bound]^2``."""
        return self.flow.disturbance_set()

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


def scenario_from_dict(data: Mapping[str, Any], source: str = "<dict>") -> Scenario:
    """Build a :class:`Scenario` from the parsed TOML mapping.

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
            kwargs[key] = _table(cls, data[key], key)
    for key, cls in _ARRAYS.items():
        items = data.get(key, [])
        if not isinstance(items, list):
            raise ConfigError(f"{source}: {key} must be an array of tables ([[{key}]])", field=key)
        parsed = []
        for i, item in enumerate(items):
            if not isinstance(item, Mapping):
                raise ConfigError(f"{key}[{i}] must be a table, got {type(item).__name__}", field=f"{key}[{i}]")
            try:
                parsed.append(_table(cls, item, key))
            except ConfigError as exc:
                raise exc.within(key, f"{key}[{i}]") from None
        kwargs[key + "s"] = tuple(parsed)
    return Scenario(**kwargs)


def read_scenario_data(path: str | Path) -> dict[str, Any]:
    """The parsed TOML mapping of a scenario file (``name`` defaults to the file's stem), unvalidated.

    Only a regular file of at most :data:`~asv_safety.limits.MAX_FILE_BYTES` bytes of UTF-8
    text is read (a directory, a FIFO or a device is refused without being opened for reading).

    Raises
    ------
    ConfigError
        If the file cannot be read or parsed.
    """
    path = Path(path)
    text = read_text_file(path, "scenario", limits.MAX_FILE_BYTES)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from exc
    except RecursionError:
        raise ConfigError(f"{path}: invalid TOML: arrays or tables nested too deeply") from None
    data.setdefault("name", path.stem[:200] or "scenario")
    return data


def load_scenario(path: str | Path, overrides: Sequence[str] = ()) -> Scenario:
    """Read and validate a TOML scenario file.

    Only a regular file of at most :data:`~asv_safety.limits.MAX_FILE_BYTES` bytes of UTF-8
    text is read (a directory, a FIFO or a device is refused without being opened for reading).

    Parameters
    ----------
    path : str or Path
    overrides : sequence of str
        ``"TABLE.KEY=VALUE"`` settings applied on top of the file (see :func:`apply_overrides`).

    Raises
    ------
    ConfigError
        If the file cannot be read or parsed, or any value is invalid.
    """
    data = apply_overrides(read_scenario_data(path), overrides)
    return scenario_from_dict(data, source=str(path))


def scenario_to_dict(sc: Scenario) -> dict[str, Any]:
    """A scenario as plain data in the TOML file's structure: ``scenario_from_dict`` rebuilds it exactly."""
    d = dataclasses.asdict(sc)
    d["border"] = d.pop("borders")
    d["obstacle"] = d.pop("obstacles")
    return json.loads(json.dumps(d, default=lambda o: list(o) if isinstance(o, tuple) else str(o)))


_OVERRIDE = re.compile(r"^(?P<table>[A-Za-z_][\w-]*)(?:\[(?P<index>\d+)\])?(?:\.(?P<key>[A-Za-z_][\w-]*))?$")


def _toml_value(text: str) -> Any:
    """``text`` as a TOML value (``20``, ``0.5``, ``true``, ``[1, 2]``, ``"goal"``); a bare word stays a string."""
    try:
        return tomllib.loads(f"value = {text}")["value"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(data: Mapping[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    """A copy of a scenario mapping with ``"TABLE.KEY=VALUE"`` settings applied.

    ``VALUE`` is parsed as a TOML value (a bare word is a string); ``obstacle[1].radius=0.5``
    sets one element of an array of tables and ``name=...`` the scenario's name. The result
    is validated later exactly like a file (unknown keys get a suggestion).

    Raises
    ------
    ConfigError
        On a malformed setting, an unknown table or an element that does not exist.
    """
    out = copy.deepcopy(dict(data))
    for item in overrides:
        target, sep, text = item.partition("=")
        m = _OVERRIDE.match(target.strip())
        if not sep or m is None or (m["key"] is None and (m["index"] is not None or m["table"] not in _TOP_KEYS)):
            raise ConfigError(f"setting {item!r} must read TABLE.KEY=VALUE (e.g. controller.horizon=20)")
        table, index, key = m["table"], m["index"], m["key"]
        allowed = list(_TABLES) + list(_ARRAYS) + sorted(_TOP_KEYS)
        check.unknown_keys(f"setting {item!r}:", [table], allowed, noun="table")
        value = _toml_value(text.strip())
        if key is None:
            out[table] = value
        elif table in _ARRAYS:
            items = out.get(table, [])
            if index is None or not isinstance(items, list) or int(index) >= len(items):
                raise ConfigError(f"setting {item!r}: name an existing element, {table}[0] to "
                                  f"{table}[{len(items) - 1 if isinstance(items, list) else -1}]", field=table)
            items[int(index)][key] = value
        elif index is not None:
            raise ConfigError(f"setting {item!r}: [{table}] is a table, not an array of tables", field=table)
        else:
            out.setdefault(table, {})[key] = value
    return out
