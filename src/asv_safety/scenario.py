"""Scenario files: TOML mapped onto frozen, validated dataclasses.

Every table is optional except ``[start]`` and ``[goal]``; an unknown table or
key is a :class:`~asv_safety.errors.ConfigError` naming it. All validation
lives in the dataclasses' ``__post_init__``, so scenarios built in Python are
checked exactly as files are. See ``docs/scenarios.md`` for every key.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .barriers import BarrierSet, Border, CircleObstacle
from .disturbance import DisturbanceSet, FlowField, make_flow_field
from .errors import ConfigError
from .model import VesselParams

__all__ = [
    "MODES",
    "StartConfig",
    "GoalConfig",
    "FlowConfig",
    "ControllerConfig",
    "FilterConfig",
    "EstimatorConfig",
    "RouteConfig",
    "SimulationConfig",
    "Scenario",
    "load_scenario",
    "scenario_from_dict",
]

MODES = ("mpc", "mpc-cbf", "rmpc-hard", "rmpc-cbf", "filter")
"""Controller modes (SPEC section 4)."""


# -- field checkers -------------------------------------------------------------------
def _num(where: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ConfigError(f"{where} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ConfigError(f"{where} must be finite, got {value!r}")
    return v


def _positive(where: str, value: Any) -> float:
    v = _num(where, value)
    if v <= 0.0:
        raise ConfigError(f"{where} must be positive, got {value!r}")
    return v


def _nonnegative(where: str, value: Any) -> float:
    v = _num(where, value)
    if v < 0.0:
        raise ConfigError(f"{where} must be >= 0, got {value!r}")
    return v


def lookahead_times(value: Any) -> tuple[float, float]:
    """``filter.lookahead`` as ``(tau_u, tau_v)``: one number (both axes) or two, each finite and >= 0.

    Raises
    ------
    ConfigError
    """
    if isinstance(value, (list, tuple, np.ndarray)):
        tu, tv = _vec("filter.lookahead", value, 2)
    else:
        tu = tv = _num("filter.lookahead", value)
    return _nonnegative("filter.lookahead", tu), _nonnegative("filter.lookahead", tv)


def _int(where: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ConfigError(f"{where} must be an integer, got {value!r}")
    if value < minimum:
        raise ConfigError(f"{where} must be >= {minimum}, got {value!r}")
    return int(value)


def _bool(where: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(f"{where} must be true or false, got {value!r}")
    return value


def _vec(where: str, value: Any, n: int) -> tuple[float, ...]:
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__"):
        raise ConfigError(f"{where} must be a list of {n} numbers, got {value!r}")
    if len(value) != n:
        raise ConfigError(f"{where} must have {n} components, got {len(value)}")
    return tuple(_num(f"{where}[{i}]", v) for i, v in enumerate(value))


def _choice(where: str, value: Any, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise ConfigError(f"{where} must be one of {', '.join(repr(c) for c in choices)}, got {value!r}")
    return value


def _set(obj: Any, name: str, value: Any) -> None:
    object.__setattr__(obj, name, value)


# -- tables ------------------------------------------------------------------------------
@dataclass(frozen=True)
class StartConfig:
    """``[start]``: initial pose and body velocity."""

    pose: tuple[float, float, float]
    """``[x, y, psi]`` (m, m, rad)."""
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """``[u, v, r]`` (m/s, m/s, rad/s)."""

    def __post_init__(self) -> None:
        _set(self, "pose", _vec("start.pose", self.pose, 3))
        _set(self, "velocity", _vec("start.velocity", self.velocity, 3))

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
        _set(self, "pose", _vec("goal.pose", self.pose, 3))
        _set(self, "tolerance", _positive("goal.tolerance", self.tolerance))

    @property
    def state(self) -> np.ndarray:
        """Goal state with zero velocity, shape (6,)."""
        return np.array(self.pose + (0.0, 0.0, 0.0))


@dataclass(frozen=True)
class FlowConfig:
    """``[flow]``: the true flow field and the controllers' uncertainty set."""

    field: str = "paper"
    """``"paper"``, ``"uniform"`` or ``"none"``."""
    bound: float = math.sqrt(2.0)
    """Half-width of the disturbance box per component (N)."""
    levels: int = 20
    """Quantization levels per component (``N_w``)."""
    value: tuple[float, float] = (0.0, 0.0)
    """The constant force of a ``uniform`` field, or the constant offset added to the ``paper`` field (N)."""
    scale: float = 1.0
    """Multiplier on the ``paper`` field."""
    gust_sigma: float = 0.0
    """Plant only: a random earth-frame force, constant over each control period, of this standard
    deviation (N), drawn from the run's generator and recorded (``gx, gy``); 0 for none."""

    def __post_init__(self) -> None:
        _set(self, "field", _choice("flow.field", self.field, ("paper", "uniform", "none")))
        _set(self, "bound", _nonnegative("flow.bound", self.bound))
        _set(self, "levels", _int("flow.levels", self.levels, 2))
        _set(self, "value", _vec("flow.value", self.value, 2))
        _set(self, "scale", _num("flow.scale", self.scale))
        _set(self, "gust_sigma", _nonnegative("flow.gust_sigma", self.gust_sigma))


def _diag(where: str, value: Any, n: int) -> tuple[float, ...]:
    d = _vec(where, value, n)
    if any(v < 0.0 for v in d):
        raise ConfigError(f"{where} must be non-negative (diagonal weights), got {value!r}")
    return d


@dataclass(frozen=True)
class ControllerConfig:
    """``[controller]``: mode, horizon, DCBF rates, costs and bounds."""

    mode: str = "filter"
    """One of :data:`MODES`."""
    dt: float = 0.2
    """Control period and prediction step (s)."""
    horizon: int = 10
    """Prediction horizon ``N`` (steps)."""
    gamma_obstacle: float = 0.15
    """DCBF rate of obstacle barriers, in (0, 1]."""
    gamma_border: float = 0.9
    """DCBF rate of border barriers, in (0, 1]."""
    Q: tuple[float, ...] = (2.0, 2.0, 2.0, 1.0, 1.0, 1.0)
    """Stage state weight (diagonal, 6)."""
    QT: tuple[float, ...] = (3.0, 3.0, 3.0, 1.0, 1.0, 1.0)
    """Terminal state weight (diagonal, 6)."""
    R: tuple[float, ...] = (0.1, 0.1, 0.01)
    """Weight on input increments (diagonal, 3)."""
    u_min: tuple[float, float, float] = (-8.0, -8.0, -8.0)
    """Lower thrust bounds (N)."""
    u_max: tuple[float, float, float] = (8.0, 8.0, 8.0)
    """Upper thrust bounds (N)."""
    reference: str = "path"
    """``"path"`` (track the planned route) or ``"goal"`` (the paper's pure regulation)."""
    cruise_speed: float = 0.5
    """Speed along the route (m/s) for ``reference = "path"``."""
    minmax: str = "vertices"
    """rmpc modes: epigraph over the 4 ``"vertices"`` or the whole ``"grid"``."""
    robust_prediction: str = "vertices"
    """rmpc modes: barrier constraints on the ``"nominal"`` prediction only (the paper) or also on one
    prediction per disturbance ``"vertices"`` (robust constraints)."""
    solver: str = "auto"
    """NLP solver: ``"ipopt"``, ``"sqpmethod"`` (CasADi SQP with qrqp) or ``"auto"``
    (sqpmethod for the bound-constrained nominal MPC, IPOPT where DCBF constraints make the NLP non-convex)."""
    time_budget: float | None = None
    """Wall-time budget of one control step (s); ``None`` means the control period."""
    enforce_time_budget: bool = True
    """Discard an optimizer answer that arrives after the budget and apply the fallback ladder
    (a real-time loop would have to); switch off to measure complete solves (benchmarks, the grid)."""

    def __post_init__(self) -> None:
        _set(self, "mode", _choice("controller.mode", self.mode, MODES))
        _set(self, "dt", _positive("controller.dt", self.dt))
        _set(self, "horizon", _int("controller.horizon", self.horizon, 1))
        for name in ("gamma_obstacle", "gamma_border"):
            g = _num(f"controller.{name}", getattr(self, name))
            if not 0.0 < g <= 1.0:
                raise ConfigError(f"controller.{name} must lie in (0, 1], got {g!r}")
            _set(self, name, g)
        _set(self, "Q", _diag("controller.Q", self.Q, 6))
        _set(self, "QT", _diag("controller.QT", self.QT, 6))
        _set(self, "R", _diag("controller.R", self.R, 3))
        lo, hi = _vec("controller.u_min", self.u_min, 3), _vec("controller.u_max", self.u_max, 3)
        for i in range(3):
            if not lo[i] < hi[i]:
                raise ConfigError(f"controller.u_min[{i}] = {lo[i]} must be below controller.u_max[{i}] = {hi[i]}")
            if not lo[i] <= 0.0 <= hi[i]:
                raise ConfigError(f"controller thrust bounds must contain 0 (component {i}: [{lo[i]}, {hi[i]}])")
        _set(self, "u_min", lo)
        _set(self, "u_max", hi)
        _set(self, "reference", _choice("controller.reference", self.reference, ("path", "goal")))
        _set(self, "cruise_speed", _positive("controller.cruise_speed", self.cruise_speed))
        _set(self, "minmax", _choice("controller.minmax", self.minmax, ("vertices", "grid")))
        _set(self, "robust_prediction",
             _choice("controller.robust_prediction", self.robust_prediction, ("nominal", "vertices")))
        _set(self, "solver", _choice("controller.solver", self.solver, ("auto", "ipopt", "sqpmethod")))
        if self.time_budget is not None:
            _set(self, "time_budget", _positive("controller.time_budget", self.time_budget))
        _set(self, "enforce_time_budget", _bool("controller.enforce_time_budget", self.enforce_time_budget))

    @property
    def budget(self) -> float | None:
        """The enforced step budget (s), or ``None`` when not enforced."""
        if not self.enforce_time_budget:
            return None
        return self.time_budget if self.time_budget is not None else self.dt


@dataclass(frozen=True)
class FilterConfig:
    """``[filter]``: the robust multi-step CBF safety filter."""

    robust: str = "vertices"
    """``"vertices"``, ``"grid"`` (same constraints, literal form) or ``"tube"``."""
    backend: str = "qpsolvers:daqp"
    """``"cvxpy"`` (DPP + OSQP) or ``"qpsolvers:<solver>"``."""
    horizon: int | None = None
    """Steps checked by the filter; ``None`` uses the MPC horizon."""
    first_step_weight: float = 10.0
    """Weight of the first input in the least-squares objective (later steps weigh 1)."""
    slack_penalty: float = 1.0e5
    """Linear and quadratic penalty on constraint slacks (large enough to be exact)."""
    iterations: int = 2
    """Linearize-and-solve rounds per step (the second re-linearizes at the first answer)."""
    lookahead: tuple[float, float] = (1.0, 4.0)
    """``[tau_u, tau_v]`` (s): terminal rows ``h(p_N + R(psi_N) [tau_u u_N, tau_v v_N]) >= 0``, the
    final surge and sway velocities extrapolated over their own stopping times. One number sets
    both; ``0`` drops the rows (the plain DCBF chain)."""

    min_margin: float = 0.03
    """Least barrier margin, as a clearance (m): the filter aims at least this far from every
    barrier even when the state is known exactly, for the linearization error it does not bound.
    The estimator's tightening applies where it is larger."""

    def __post_init__(self) -> None:
        _set(self, "robust", _choice("filter.robust", self.robust, ("vertices", "grid", "tube")))
        if not isinstance(self.backend, str) or not (
            self.backend == "cvxpy" or self.backend.startswith("qpsolvers:") or self.backend.startswith("cvxpy:")
        ):
            raise ConfigError(
                f"filter.backend must be 'cvxpy', 'cvxpy:<SOLVER>' or 'qpsolvers:<name>', got {self.backend!r}"
            )
        if self.horizon is not None:
            _set(self, "horizon", _int("filter.horizon", self.horizon, 1))
        _set(self, "first_step_weight", _positive("filter.first_step_weight", self.first_step_weight))
        _set(self, "slack_penalty", _positive("filter.slack_penalty", self.slack_penalty))
        _set(self, "iterations", _int("filter.iterations", self.iterations, 1))
        _set(self, "lookahead", lookahead_times(self.lookahead))
        _set(self, "min_margin", _nonnegative("filter.min_margin", self.min_margin))


@dataclass(frozen=True)
class EstimatorConfig:
    """``[estimator]``: sensors and the EKF (SPEC section 5)."""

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
    """EKF process noise: random-walk intensity of the flow (N / sqrt(s))."""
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
        _set(self, "enabled", _bool("estimator.enabled", self.enabled))
        _set(self, "tighten", _bool("estimator.tighten", self.tighten))
        for name in ("sigma_position", "sigma_heading", "sigma_velocity", "sigma_yaw_rate", "rate_position",
                     "rate_heading", "rate_velocity", "rate_yaw_rate", "sigma_force", "sigma_flow_rate",
                     "p0_position", "p0_heading", "p0_velocity", "p0_yaw_rate", "p0_flow"):
            _set(self, name, _positive(f"estimator.{name}", getattr(self, name)))
        _set(self, "kappa", _nonnegative("estimator.kappa", self.kappa))
        if self.gnss_dropout is not None:
            a, b = _vec("estimator.gnss_dropout", self.gnss_dropout, 2)
            if not 0.0 <= a < b:
                raise ConfigError(f"estimator.gnss_dropout must be [start, end) with 0 <= start < end, got {[a, b]}")
            _set(self, "gnss_dropout", (a, b))


@dataclass(frozen=True)
class RouteConfig:
    """``[route]``: the collision-free route planned once per scenario."""

    clearance: float = 0.3
    """Extra distance (m) kept from every inflated obstacle and border when possible."""
    corner_points: int = 16
    """Vertices of the polygon approximating each inflated obstacle circle."""

    def __post_init__(self) -> None:
        _set(self, "clearance", _nonnegative("route.clearance", self.clearance))
        _set(self, "corner_points", _int("route.corner_points", self.corner_points, 6))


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
        _set(self, "t_max", _positive("simulation.t_max", self.t_max))
        _set(self, "seed", _int("simulation.seed", self.seed, 0))
        _set(self, "substeps", _int("simulation.substeps", self.substeps, 4))


@dataclass(frozen=True)
class Scenario:
    """A complete, validated scenario.

    Cross-field checks: start and goal must lie inside the channel and outside
    every hull-inflated obstacle (all barriers ``h >= 0``).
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
        if not isinstance(self.name, str) or not self.name:
            raise ConfigError(f"name must be a non-empty string, got {self.name!r}")
        _set(self, "borders", tuple(self.borders))
        _set(self, "obstacles", tuple(self.obstacles))
        barriers = self.barrier_set()
        for label, pose in (("start", self.start.pose), ("goal", self.goal.pose)):
            h = barriers.values(np.array(pose[:2]))
            for b, hv in zip(barriers, h, strict=False):
                if hv < 0.0:
                    where = "inside" if b.kind == "obstacle" else "outside the channel at"
                    raise ConfigError(
                        f"{label}.pose {list(pose[:2])} is {where} {b.name} (h = {hv:.3f} < 0 with the hull radius)"
                    )

    # -- derived objects -----------------------------------------------------------
    def barrier_set(self) -> BarrierSet:
        """The scenario's barriers with the controller's DCBF rates."""
        return BarrierSet(
            self.obstacles,
            self.borders,
            self.vessel.hull_radius,
            self.controller.gamma_obstacle,
            self.controller.gamma_border,
        )

    def flow_field(self) -> FlowField:
        """The true flow field of the plant."""
        return make_flow_field(self.flow.field, value=self.flow.value, scale=self.flow.scale)

    def disturbance_set(self) -> DisturbanceSet:
        """The controllers' quantized uncertainty box ``[-bound, bound]^2``."""
        return DisturbanceSet.symmetric(self.flow.bound, self.flow.levels)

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
        raise ConfigError(f"[{where}] must be a table")
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"[{where}] unknown key {unknown[0]!r} (allowed: {', '.join(sorted(names))})")
    kwargs = dict(data)
    try:
        return cls(**kwargs)
    except TypeError as exc:  # a required key is missing
        raise ConfigError(f"[{where}] {exc}") from exc


def scenario_from_dict(data: Mapping[str, Any], source: str = "<dict>") -> Scenario:
    """Build a :class:`Scenario` from the parsed TOML mapping.

    Raises
    ------
    ConfigError
        On an unknown table or key, a missing ``[start]``/``[goal]``, a value of
        the wrong type or range, or an unsafe start/goal.
    """
    unknown = sorted(set(data) - set(_TABLES) - set(_ARRAYS) - _TOP_KEYS)
    if unknown:
        raise ConfigError(f"{source}: unknown table or key {unknown[0]!r}")
    for required in ("start", "goal"):
        if required not in data:
            raise ConfigError(f"{source}: missing required table [{required}]")
    kwargs: dict[str, Any] = {}
    if "name" in data:
        kwargs["name"] = data["name"]
    for key, cls in _TABLES.items():
        if key in data:
            kwargs[key] = _table(cls, data[key], key)
    for key, cls in _ARRAYS.items():
        items = data.get(key, [])
        if not isinstance(items, list):
            raise ConfigError(f"{source}: {key} must be an array of tables ([[{key}]])")
        kwargs[key + "s"] = tuple(_table(cls, item, f"{key}[{i}]") for i, item in enumerate(items))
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
    return scenario_from_dict(data, source=str(path))
