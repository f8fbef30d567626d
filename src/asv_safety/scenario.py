"""Scenario files: TOML mapped onto frozen, validated settings objects.

Every table is optional except ``[start]`` and ``[goal]``; an unknown table or
key is a :class:`~asv_safety.errors.ConfigError` naming it. Each settings class
lives beside the class it configures (``VesselParams`` in :mod:`~asv_safety.model`,
``FlowConfig`` in :mod:`~asv_safety.disturbance`, ``ControllerConfig`` and
``FilterConfig`` in :mod:`~asv_safety.control`, ``EstimatorConfig`` in
:mod:`~asv_safety.estimation`, ``RouteConfig`` in :mod:`~asv_safety.planning`,
``WaterwayConfig`` in :mod:`~asv_safety.waterway`)
and validates itself in ``__post_init__``, so scenarios built in Python are
checked exactly as files are. This module holds the :class:`Scenario`, the loader and
the ``--set`` overrides; the scenario's own tables (start, goal, simulation) are in
:mod:`~asv_safety.scenario_tables` and re-exported here. See ``docs/scenarios.md`` for every key.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from . import _checks as check
from . import limits
from ._files import read_text_file
from .barriers import BarrierSet, Border, CircleObstacle
from .centerline import Centerline
from .control.certify import FilterConfig
from .control.ocp import MODES, ControllerConfig
from .disturbance import DisturbanceSet, FlowConfig, FlowField
from .errors import ConfigError
from .estimation import EstimatorConfig
from .hull import vessel_hull
from .model import VesselParams
from .planning import RouteConfig
from .scenario_fleet import check_fleet, fleet_member, member_view
from .scenario_tables import FleetVessel, GoalConfig, SimulationConfig, StartConfig, goal_error
from .traffic import TrafficVessel, check_clear_start, name_traffic
from .waterway import Waterway, WaterwayConfig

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


@dataclass(frozen=True)
class Scenario:
    """A complete, validated scenario.

    Cross-field checks: the resource limits of :mod:`~asv_safety.limits`; start and goal must
    lie inside the channel (inside the water with the hull's clearance, ``vessel.hull``, at their
    heading) and outside every hull-inflated obstacle (all barriers ``h >= 0``), and the goal must be
    farther from the start than its tolerance; a ``river`` flow needs a ``[waterway]``; a
    channel-frame flow box needs a centre line.
    """

    start: StartConfig
    goal: GoalConfig
    name: str = "scenario"
    vessel: VesselParams = field(default_factory=VesselParams)
    borders: tuple[Border, ...] = ()
    obstacles: tuple[CircleObstacle, ...] = ()
    traffic: tuple[TrafficVessel, ...] = ()
    fleet: tuple[FleetVessel, ...] = ()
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
        check.set_field(self, "traffic", name_traffic(self.traffic))
        check.set_field(self, "fleet", tuple(self.fleet))
        if self.flow.field == "river" and self.waterway is None:
            raise ConfigError("flow.field = 'river' needs a [waterway] (its banks give the channel's width)",
                              field="flow.field")
        if self.flow.bound_frame == "channel" and self.waterway is None and self.flow.centerline is None:
            raise ConfigError("flow.bound_frame = 'channel' needs a centre line: a [waterway] or flow.centerline",
                              field="flow.bound_frame")
        limits.check_scenario(self)
        barriers = self.barrier_set()
        for label, pose in (("start", self.start.pose), ("goal", self.goal.pose)):
            h = barriers.values(np.array(pose[:2]), pose[2])
            for b, hv in zip(barriers, h, strict=True):
                if hv < 0.0:
                    where = {"obstacle": "inside", "border": "outside the channel at"}.get(b.kind, "not inside the")
                    raise ConfigError(
                        f"{label}.pose {list(pose[:2])} is {where} {b.name} (h = {hv:.3f} < 0 for the hull)",
                        field=f"{label}.pose",
                    )
        check_clear_start(self.traffic, self.start.pose, self.vessel.hull_radius)
        check_fleet(self)
        error = goal_error(self.start.state, self.goal.state)
        if error <= self.goal.tolerance:
            raise ConfigError(f"goal.tolerance = {self.goal.tolerance:g} is not below the start's distance to the goal "
                              f"(6-state error {error:.3g}): the run would end before its first step",
                              field="goal.tolerance")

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
                          self.controller.gamma_border, waterway=self._water,
                          hull=vessel_hull(self.vessel))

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

    def member(self, i: int) -> Scenario:
        """The fleet's member ``i`` alone: ``0`` is this scenario's vessel, ``i >= 1`` the ``[[fleet]]`` table
        ``i - 1`` (its start and goal), without the fleet.
        """
        return fleet_member(self, i)

    def member_name(self, i: int) -> str:
        """``own`` for the scenario's vessel, else the ``[[fleet]]`` table's name (``fleet[i-1]`` by default)."""
        return "own" if i == 0 else (self.fleet[i - 1].name or f"fleet[{i - 1}]")

    def for_member(self, i: int) -> Scenario:
        """Member ``i`` as its controller sees it: every other member is one more traffic vessel (its hull,
        at its start; a controller is told where it is at every step).
        """
        return member_view(self, i)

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
_ARRAYS: dict[str, type] = {"border": Border, "obstacle": CircleObstacle, "traffic": TrafficVessel,
                            "fleet": FleetVessel}
_FIELDS = {"border": "borders", "obstacle": "obstacles", "traffic": "traffic", "fleet": "fleet"}  # [[key]] -> field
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
            if not isinstance(item, Mapping):
                raise ConfigError(f"{key}[{i}] must be a table, got {type(item).__name__}", field=f"{key}[{i}]")
            try:
                parsed.append(_table(cls, item, key))
            except ConfigError as exc:
                raise exc.within(key, f"{key}[{i}]") from None
        kwargs[_FIELDS[key]] = tuple(parsed)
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
    return scenario_from_dict(data, source=str(path), base_dir=Path(path).parent)


def _plain(value: Any) -> Any:
    """A settings value as plain data: a dataclass's init fields only (not what it derives, like the
    waterway's rings read from a GeoJSON file), sequences as lists, no absent table.
    """
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)
                if f.init and not (f.name == "waterway" and getattr(value, f.name) is None)}
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    return value


def scenario_to_dict(sc: Scenario) -> dict[str, Any]:
    """A scenario as plain data in the TOML file's structure: ``scenario_from_dict`` rebuilds it exactly."""
    d = _plain(sc)
    d["border"] = d.pop("borders")
    d["obstacle"] = d.pop("obstacles")
    for key in ("traffic", "fleet"):
        if not d[key]:
            d.pop(key)
    return json.loads(json.dumps(d, default=str))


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
    if not isinstance(data, Mapping):
        raise ConfigError("a scenario must be a table")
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
            _section(items[int(index)], item, f"{table}[{index}]")[key] = value
        elif index is not None:
            raise ConfigError(f"setting {item!r}: [{table}] is a table, not an array of tables", field=table)
        else:
            _section(out.setdefault(table, {}), item, table)[key] = value
    return out


def _section(value: Any, item: str, where: str) -> dict[str, Any]:
    """The table a setting writes into; a scenario that holds something else there is refused."""
    if not isinstance(value, dict):
        raise ConfigError(f"setting {item!r}: {where} must be a table, got {type(value).__name__}", field=where)
    return value
