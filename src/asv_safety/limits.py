"""Resource and magnitude limits of a scenario, each stated in the message that enforces it.

A scenario that passes every field check can still ask for work no machine finishes (a
horizon of 500, ten thousand obstacles, a control period of 0.1 microseconds) or for numbers
whose squares overflow. The limits below refuse such requests up front with a
:class:`~asv_safety.errors.ConfigError` that names the field and the bound. Each is generous
for real use; ``docs/scenarios.md`` gives the reasoning and the measured cost at the limit.

The plausibility bounds of a controller's inputs (:data:`MAX_SPEED`, :data:`MAX_YAW_RATE`,
:data:`MAX_POSITION`, :data:`MAX_HEADING`, :data:`FLOW_THRUST_RATIO`) live here too, so the
scenario's own start velocity is held to the bounds the control step applies.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from ._ops import NUMPY
from .errors import ConfigError
from .model import VesselParams, vessel_rhs

if TYPE_CHECKING:
    from .scenario import Scenario

__all__ = [
    "DT_MAX",
    "DT_MIN",
    "FLOW_THRUST_RATIO",
    "MAX_BORDERS",
    "MAX_CONTROL_STEPS",
    "MAX_EPISODES",
    "MAX_JOBS",
    "MAX_COORDINATE",
    "MAX_FILE_BYTES",
    "MAX_GEOJSON_BYTES",
    "MAX_FILTER_GRID_TERMS",
    "MAX_GRID_ROWS",
    "MAX_HEADING",
    "MAX_HORIZON",
    "MAX_LEVELS",
    "MAX_OBSTACLES",
    "MAX_PLANT_SUBSTEPS",
    "MAX_POSITION",
    "MAX_RING_POINTS",
    "MAX_ROUTE_CORNERS",
    "MAX_SPEED",
    "MAX_SUBSTEPS",
    "MAX_THRUST",
    "MAX_YAW_RATE",
    "ROBUST_MARGIN",
    "ROBUST_MODES",
    "check_scenario",
    "check_run_length",
    "robust_authority",
    "route_corners",
    "waterway_corners",
    "stiffness",
    "top_speeds",
    "STIFFNESS_LIMIT",
]

MAX_FILE_BYTES = 1 << 20
"""Largest scenario file read (1 MiB); the shipped ones are about 1 kB."""
MAX_COORDINATE = 1.0e5
"""Largest magnitude of a scenario coordinate, obstacle radius or border offset (m): 100 km."""
MAX_RING_POINTS = 100_000
"""Most points of one waterway ring (banks or a hole) or of a flow centre line."""
MAX_GEOJSON_BYTES = 16 << 20
"""Largest GeoJSON file of a ``[waterway]`` read (16 MiB: a detailed river reach is a few MB)."""
MAX_HEADING = 100.0
"""Largest magnitude of a scenario heading (rad); any angle is representable below it."""
MAX_SPEED = 20.0
"""Largest plausible surge or sway speed (m/s): twenty times CyberShip II's top speed."""
MAX_YAW_RATE = 10.0
"""Largest plausible yaw rate (rad/s)."""
MAX_POSITION = 10.0 * MAX_COORDINATE
"""Largest plausible position estimate (m): ten times the largest scenario coordinate."""
FLOW_THRUST_RATIO = 10.0
"""A flow estimate larger than this many times the largest thrust bound is implausible."""
MAX_THRUST = 1.0e6
"""Largest thrust bound (N)."""
MAX_HORIZON = 100
"""Largest prediction horizon of the MPC and of the filter (steps)."""
MAX_OBSTACLES = 100
"""Most obstacles in a scenario."""
MAX_BORDERS = 100
"""Most borders in a scenario."""
MAX_ROUTE_CORNERS = 800
"""Most polygon corners in the route planner's visibility graph (obstacles x corners per obstacle, plus
the waterway's concave corners, :func:`waterway_corners`)."""
MAX_LEVELS = 1000
"""Most quantization levels of the disturbance box per component."""
MAX_GRID_ROWS = 10_000
"""``minmax = "grid"``: most epigraph rows, ``levels^2 x horizon`` (the paper's 20^2 x 10 = 4000)."""
MAX_FILTER_GRID_TERMS = 5_000_000
"""``filter.robust = "grid"``: most disturbance-point terms the filter evaluates per step,
``levels^2 x (horizon + 1) x barriers`` (every row against every grid point)."""
DT_MIN, DT_MAX = 1.0e-3, 2.0
"""Bounds of the control period (s)."""
MAX_SUBSTEPS = 1000
"""Most plant RK4 sub-steps per control period."""
MAX_CONTROL_STEPS = 50_000
"""Most control steps of one run, ``t_max / dt``."""
MAX_PLANT_SUBSTEPS = 1_000_000
"""Most plant RK4 sub-steps of one run, ``substeps x t_max / dt``."""
MAX_EPISODES = 100_000
"""Most episodes of one campaign."""
MAX_JOBS = 1024
"""Most parallel workers of one campaign."""
ROBUST_MODES = ("rmpc-hard", "rmpc-cbf", "filter")
"""The modes that reason about the disturbance box ``[-bound, bound]^2``."""
ROBUST_MARGIN = 0.8
"""The robust modes expect rejecting the worst flow to take at most this share of the thrust."""
STIFFNESS_LIMIT = 2.0
"""Largest ``step x stiffness`` an RK4 step may take (RK4 is stable up to about 2.78 on the real axis)."""


def clip_estimate(x: np.ndarray, w: np.ndarray, thrust: float) -> tuple[np.ndarray, np.ndarray]:
    """A state (6,) and flow estimate (2,) clipped to the plausibility bounds (``thrust``: the largest thrust, N)."""
    bounds = np.array([MAX_POSITION, MAX_POSITION, MAX_HEADING, MAX_SPEED, MAX_SPEED, MAX_YAW_RATE])
    top = FLOW_THRUST_RATIO * thrust
    return np.clip(x, -bounds, bounds), np.clip(w, -top, top)


def _refuse(field: str, message: str) -> ConfigError:
    return ConfigError(f"{field} {message}", field=field)


def route_corners(n_obstacles: int, corner_points: int) -> int:
    """Corners of the route planner's visibility graph: ``4 max(2, corner_points // 4)`` per obstacle."""
    return n_obstacles * 4 * max(2, corner_points // 4)


def waterway_corners(sc: Scenario) -> int:
    """Corners the waterway adds to the route planner's graph: the concave corners of the water shrunk
    by the hull's lateral radius plus ``route.clearance`` (0 without a ``[waterway]``).
    """
    from .planning import concave_corners, shrunk_water  # here: the control layer imports limits, not networkx

    water = shrunk_water(sc, sc.route.clearance, sc.route.corner_points) if sc.waterway is not None else None
    return 0 if water is None or water.is_empty else len(concave_corners(water))


def check_run_length(t_max: float, dt: float, substeps: int, where: str = "simulation.t_max") -> None:
    """Refuse a run of no step, or of more than :data:`MAX_CONTROL_STEPS` steps or :data:`MAX_PLANT_SUBSTEPS`
    sub-steps.
    """
    steps = t_max / dt
    if steps < 1.0 - 1e-9:  # a run that takes no step has no verdict: it could only read "safe"
        raise _refuse(where, f"= {t_max:g} s is shorter than one control period (controller.dt = {dt:g} s): "
                             f"the run would take no step")
    if steps > MAX_CONTROL_STEPS:
        raise _refuse(where, f"/ controller.dt = {steps:.3g} control steps exceeds the limit of "
                             f"{MAX_CONTROL_STEPS} (raise dt or lower t_max)")
    if steps * substeps > MAX_PLANT_SUBSTEPS:
        raise _refuse("simulation.substeps", f"x t_max / dt = {steps * substeps:.3g} plant sub-steps exceeds "
                                             f"the limit of {MAX_PLANT_SUBSTEPS}")


def _check_controller(sc: Scenario) -> None:
    c, f = sc.controller, sc.filter
    if not DT_MIN <= c.dt <= DT_MAX:
        raise _refuse("controller.dt", f"must lie in [{DT_MIN:g}, {DT_MAX:g}] s, got {c.dt:g}")
    if c.horizon > MAX_HORIZON:
        raise _refuse("controller.horizon", f"must be <= {MAX_HORIZON}, got {c.horizon}")
    if f.horizon is not None and f.horizon > MAX_HORIZON:
        raise _refuse("filter.horizon", f"must be <= {MAX_HORIZON}, got {f.horizon}")
    for name in ("u_min", "u_max"):
        worst = max(abs(v) for v in getattr(c, name))
        if worst > MAX_THRUST:
            raise _refuse(f"controller.{name}", f"must not exceed {MAX_THRUST:g} N in magnitude, got {worst:g}")
    points = sc.flow.levels**2
    if c.minmax == "grid" and points * c.horizon > MAX_GRID_ROWS:
        raise _refuse("flow.levels", f"= {sc.flow.levels} gives levels^2 x controller.horizon = {points * c.horizon} "
                                     f"grid rows, over the limit of {MAX_GRID_ROWS} for controller.minmax = 'grid'")
    terms = points * ((f.horizon or c.horizon) + 1) * (len(sc.obstacles) + len(sc.borders))
    if f.robust == "grid" and terms > MAX_FILTER_GRID_TERMS:
        raise _refuse("flow.levels", f"= {sc.flow.levels} gives levels^2 x (filter horizon + 1) x barriers = {terms} "
                                     f"terms per step, over the limit of {MAX_FILTER_GRID_TERMS} for "
                                     f"filter.robust = 'grid'")


def _check_geometry(sc: Scenario) -> None:
    if len(sc.obstacles) > MAX_OBSTACLES:
        raise _refuse("obstacle", f"count {len(sc.obstacles)} exceeds the limit of {MAX_OBSTACLES}")
    if len(sc.borders) > MAX_BORDERS:
        raise _refuse("border", f"count {len(sc.borders)} exceeds the limit of {MAX_BORDERS}")
    corners = route_corners(len(sc.obstacles), sc.route.corner_points)
    if corners > MAX_ROUTE_CORNERS:
        raise _refuse("route.corner_points", f"x obstacles = {corners} route corners exceeds the limit of "
                                             f"{MAX_ROUTE_CORNERS} (fewer corner_points or obstacles)")
    corners += waterway_corners(sc)
    if corners > MAX_ROUTE_CORNERS:
        raise _refuse("waterway", f"with its obstacles gives the route planner {corners} corners, over the limit of "
                                  f"{MAX_ROUTE_CORNERS} (a simpler polygon, fewer obstacles or corner_points)")


def stiffness(params: VesselParams, nu: np.ndarray) -> float:
    r"""Largest eigenvalue magnitude of :math:`\partial\dot\nu / \partial\nu` at body velocities ``nu`` (1/s).

    ``nu`` has shape (3,) or (k, 3) (the largest over the k velocities). Damping and Coriolis
    terms, without thrust or flow, by central differences in one batched model evaluation. An
    RK4 step of length ``h`` resolves the dynamics there while ``h x stiffness`` stays below
    :data:`STIFFNESS_LIMIT`.
    """
    nus = np.atleast_2d(np.asarray(nu, dtype=float))
    eps = 1e-6 * max(1.0, float(np.max(np.abs(nus))))
    X = np.zeros((len(nus), 3, 2, 6))
    X[..., 3:] = nus[:, None, None, :]
    for j in range(3):
        X[:, j, 0, 3 + j] += eps
        X[:, j, 1, 3 + j] -= eps
    nu_dot = vessel_rhs(X.reshape(-1, 6), np.zeros(3), np.zeros(2), params, NUMPY).reshape(X.shape)[..., 3:]
    J = np.swapaxes((nu_dot[:, :, 0] - nu_dot[:, :, 1]) / (2.0 * eps), 1, 2)  # J[k, i, j] = d nudot_i / d nu_j
    return float(np.max(np.abs(np.linalg.eigvals(J))))


def _terminal(coefficients: tuple[float, float, float], force: float) -> float:
    """The speed ``s >= 0`` with ``c1 s + c2 s^2 + c3 s^3 = force`` (every ``c >= 0``, not all 0)."""
    def drag(speed: float) -> float:
        return sum(c * speed ** (k + 1) for k, c in enumerate(coefficients))

    lo, hi = 0.0, 1.0
    while drag(hi) < force and hi < 1e9:
        lo, hi = hi, 2.0 * hi
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if drag(mid) < force else (lo, mid)
    return hi


def top_speeds(sc: Scenario) -> np.ndarray:
    """Surge and sway speeds and yaw rate the vessel reaches under full thrust and the strongest flow.

    Each axis alone: its own damping (the derivatives of :data:`~asv_safety.model` that must be
    negative) against the largest force the thrusters give on it plus, in surge and sway, the
    flow (peak of the field with three gust sigmas, or the robust bound if larger) turned onto it.
    """
    v, f = sc.vessel, sc.flow
    reach = np.maximum(np.abs(sc.controller.u_min), np.abs(sc.controller.u_max))
    thrust = np.abs(sc.vessel.B_T) @ reach
    flow = max(math.sqrt(2.0) * (_flow_peak(sc) + 3.0 * f.gust_sigma), math.hypot(*f.half_widths))
    return np.array([_terminal((-v.Xu, -v.Xuu, -v.Xuuu), thrust[0] + flow),
                     _terminal((-v.Yv, -v.Yvv, 0.0), thrust[1] + flow),
                     _terminal((-v.Nr, -v.Nrr, 0.0), thrust[2])])


def _check_integration(sc: Scenario) -> None:
    """RK4 resolves the vessel's fastest mode up to its top speeds (or its start velocity, if faster): in
    the plant's sub-step and in the controllers' one-step prediction over ``controller.dt``.
    """
    top = np.maximum(top_speeds(sc), np.abs(sc.start.velocity))
    cases = [np.zeros(3), top * [1.0, 0.0, 0.0], top * [0.0, 1.0, 0.0], top * [0.0, 0.0, 1.0]]
    cases += [top * [su, sv, 1.0] for su in (1.0, -1.0) for sv in (1.0, -1.0)]
    rate = stiffness(sc.vessel, np.array(cases))
    dt, n = sc.controller.dt, sc.simulation.substeps
    where = f"the vessel's fastest mode ({1.0 / rate:.3g} s, at speeds up to {np.round(top, 3).tolist()})"
    if rate * dt / n > STIFFNESS_LIMIT:
        raise _refuse("simulation.substeps", f"= {n} is too few for {where}: RK4 needs at least "
                                             f"{math.ceil(dt * rate / STIFFNESS_LIMIT)} per control period")
    if rate * dt > STIFFNESS_LIMIT:
        raise _refuse("controller.dt", f"= {dt:g} s is too long for {where}: the controllers' one-step RK4 "
                                       f"prediction needs dt <= {STIFFNESS_LIMIT / rate:.3g} s")


def _flow_peak(sc: Scenario) -> float:
    """Largest component of the plant's flow field (N), gusts aside (the river's force mid-channel)."""
    f = sc.flow
    if f.field == "none":
        return 0.0
    if f.field == "river":
        return abs(f.max_force)
    return max(abs(v) for v in f.value) + (abs(f.scale) if f.field == "paper" else 0.0)


def _thrust_scale(sc: Scenario) -> float:
    return max(max(abs(v) for v in sc.controller.u_min), max(abs(v) for v in sc.controller.u_max))


def _check_flow(sc: Scenario) -> None:
    """The flow, its gusts and the robust set stay within :data:`FLOW_THRUST_RATIO` times the thrust."""
    f, limit, peak = sc.flow, FLOW_THRUST_RATIO * _thrust_scale(sc), _flow_peak(sc)
    # the key that sets the peak: the paper field's own 1 N comes from its scale, not from the offset
    peak_field = {"river": "flow.max_force", "paper": "flow.scale"}.get(f.field, "flow.value")
    if f.field == "paper" and max(abs(v) for v in f.value) > abs(f.scale):
        peak_field = "flow.value"
    for field, value, what in ((peak_field, peak, "peak force"), ("flow.gust_sigma", 3.0 * f.gust_sigma,
                                                                    "3-sigma gust"),
                               ("flow.bound", max(f.half_widths), "disturbance bound")):
        if value > limit:
            raise _refuse(field, f"gives a {what} of {value:g} N, over {FLOW_THRUST_RATIO:g} x the largest thrust "
                                 f"bound ({limit:g} N)")


def robust_authority(sc: Scenario) -> str | None:
    r"""Why the thrusters cannot reject the robust set, or ``None`` when they can.

    In the body frame the flow box :math:`[-b_1, b_1] \times [-b_2, b_2]` (earth or channel
    frame) turns with the heading and fills the disc of radius :math:`\rho = \sqrt{b_1^2 + b_2^2}`
    (:math:`b\sqrt 2` for one bound on both components). The translational thrust the box
    ``[u_min, u_max]`` can produce along a body direction :math:`d` is the support
    :math:`\sum_j \max(c_j u_{max,j}, c_j u_{min,j})`, :math:`c = B_T[:2]^\top d`. The robust
    modes need :math:`\rho` to stay below :data:`ROBUST_MARGIN` times the least support.
    """
    rho = math.hypot(*sc.flow.half_widths)
    if rho == 0.0:
        return None
    angles = np.linspace(0.0, 2.0 * math.pi, 720, endpoint=False)
    c = np.column_stack([np.cos(angles), np.sin(angles)]) @ sc.vessel.B_T[:2]
    lo, hi = np.array(sc.controller.u_min), np.array(sc.controller.u_max)
    support = np.maximum(c * hi, c * lo).sum(axis=1)
    k = int(np.argmin(support))
    if rho <= ROBUST_MARGIN * support[k]:
        return None
    bound = f"[{', '.join(f'{b:g}' for b in sc.flow.half_widths)}]" if isinstance(sc.flow.bound, tuple) else \
        f"{sc.flow.bound:g}"
    return (f"flow.bound = {bound} N needs up to {rho:.3g} N of thrust in the body frame, but the "
            f"thrusters give only {support[k]:.3g} N at {math.degrees(angles[k]):.0f} deg off the bow "
            f"(controller.u_min/u_max, vessel.thrust_matrix; at most {ROBUST_MARGIN:.0%} may go to the flow): "
            f"the robust modes cannot reject the disturbance set")


def check_scenario(sc: Scenario) -> None:
    """Every cross-field resource limit of a scenario.

    Raises
    ------
    ConfigError
        Naming the first field over its limit, with the limit.
    """
    _check_controller(sc)
    _check_geometry(sc)
    _check_flow(sc)
    check_run_length(sc.simulation.t_max, sc.controller.dt, sc.simulation.substeps)
    _check_integration(sc)
