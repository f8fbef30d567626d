"""Mode -> builder: ``make_controller(scenario, mode, route=...)``.

The only place that knows how each mode is assembled from a scenario's
settings. Nothing in :mod:`asv_safety.control` imports it back.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from ..barriers import BarrierSet
from ..errors import ConfigError, RobustnessWarning
from ..model import CyberShipII
from ..planning import GoalReference, PathReference, Route, braking_distance, plan_route, replan_route
from ..traffic_forecast import TrafficModel
from .arrival import ArrivalProblem
from .backup import StopPlanner
from .base import Controller
from .certify import RobustCbfFilter
from .escape import StallEscape
from .filter_mode import FilterController, Shield
from .give_way import GiveWay
from .mpc import MpcController, build_tracking_problem
from .nlp import NlpProblem
from .ocp import MODES, BarrierKind, ControllerConfig
from .rmpc import RMPC_MODES, build_rmpc_problem
from .rti import RtiProblem
from .rti_ocp import SQP_ITERATIONS, SQP_TOLERANCE, ConstrainedRti
from .terminal import TerminalSet

if TYPE_CHECKING:
    from ..scenario import Scenario

__all__ = ["AIM_FRACTION", "aimed_goal", "make_controller", "make_reference", "make_shield", "traffic_model"]

AIM_FRACTION = 0.5
"""A goal whose hold point lies beyond its tolerance is aimed at this fraction of the tolerance toward that point.
A compromise: the further in, the more room from the barrier, but the less of the 6-state error norm is left to
the heading, the speeds and the hover at arrival (at one half, sqrt(3)/2 of the tolerance)."""


def aimed_goal(scenario: Scenario, goal_hold: np.ndarray) -> np.ndarray | None:
    r"""Where the filter steers when the goal's hold point lies outside the goal's tolerance, or ``None``.

    Near a bank (or an obstacle) the goal may be closer to it than a certified hold disk allows; its hold
    point :math:`p_h` is then moved away (:attr:`~asv_safety.control.backup.StopPlanner.goal_hold`).
    When :math:`\lVert p_h - p_g\rVert` exceeds the tolerance :math:`\epsilon`, no certified plan can
    end at the goal, and one that reaches it must pass through the goal's region and go on to
    :math:`p_h`. The aim lies inside that region, toward :math:`p_h`,

    .. math::

        p_a = p_g + f \epsilon \, \frac{p_h - p_g}{\lVert p_h - p_g \rVert}, \qquad f = \text{AIM\_FRACTION},

    and the controller's route and reference end there (its stops go on to the aim's own hold point).
    The goal itself is unchanged: arrival is judged at the scenario's goal.

    Parameters
    ----------
    scenario : Scenario
        Its goal pose and tolerance.
    goal_hold : ndarray, shape (2,)
        The goal's hold point (m).

    Returns
    -------
    aim : ndarray, shape (2,) or None
        The aim (m); None when the hold point lies within the tolerance.

    Raises
    ------
    ValueError
        When ``goal_hold`` is not two finite numbers.
    """
    goal = np.asarray(scenario.goal.pose[:2], dtype=float)
    hold = np.asarray(goal_hold, dtype=float)
    if hold.shape != (2,) or not np.all(np.isfinite(hold)):
        raise ValueError(f"goal_hold must be two finite numbers (m), got {goal_hold!r}")
    gap = float(np.hypot(*(hold - goal)))
    tol = scenario.goal.tolerance
    if gap <= tol:
        return None
    return goal + AIM_FRACTION * tol * (hold - goal) / gap


def make_reference(scenario: Scenario, route: Route | None = None, clearance: float = 0.3, margin: float = 0.1,
                   escape: bool = True) -> Callable[[np.ndarray], np.ndarray]:
    """The reference generator the scenario asks for: along ``route`` (planned if not given) or the goal.

    The route's reference is a :class:`~.give_way.GiveWay` when the scenario has traffic or a stall escape
    (``escape`` and ``route.escape_after > 0``, the default): it gives way to traffic, keeping ``clearance``
    (m) beyond every traffic vessel's course and ``margin`` (m) from every barrier, and plans the route again
    around traffic that will not move and out of a stall. Otherwise the plain :class:`PathReference`.
    :func:`make_controller` asks for the escape in ``filter`` mode only: a new route is safe to follow
    where a certificate with a backup decides what is safe, not for an OCP that can lose feasibility.
    """
    c = scenario.controller
    if c.reference == "goal":
        return GoalReference(scenario.x_goal, c.horizon)
    route = plan_route(scenario) if route is None else route
    ref = PathReference(route, scenario.x_goal, c.cruise_speed, c.dt, c.horizon)
    replan = functools.partial(replan_route, scenario)
    barriers = scenario.barrier_set()
    after = scenario.route.escape_after
    monitor = StallEscape(replan, barriers, c.dt, after=after) if escape and after > 0.0 else None
    if not scenario.traffic and monitor is None:
        return ref
    return GiveWay(ref, route, barriers, clearance, margin, c.cruise_speed, c.passing, replan=replan, escape=monitor)


def traffic_model(scenario: Scenario) -> TrafficModel:
    """What the scenario's controllers assume of its traffic (``controller.traffic_*``)."""
    c = scenario.controller
    return TrafficModel(len(scenario.traffic), scenario.vessel.hull_radius, c.traffic_margin, c.traffic_rate,
                        c.traffic_hold, c.traffic_departure, 3 if c.traffic_hull == "circles" else 1)


def _mpc(scenario: Scenario, mode: str, model: CyberShipII, reference: Any, nominal: bool = False) -> MpcController:
    """``mpc`` / ``mpc-cbf``; ``nominal``: the filter's nominal (the filter keeps the deadline; its own
    sway and yaw-rate weights, ``filter.nominal_Q``, replace the controller's when given).
    """
    c = scenario.controller
    if nominal and scenario.filter.nominal_Q is not None:
        c = dataclasses.replace(c, Q=scenario.filter.nominal_Q)
    kind = BarrierKind.DCBF if mode == "mpc-cbf" else BarrierKind.NONE
    barriers = scenario.barrier_set()
    traffic = traffic_model(scenario)
    if not nominal:
        problem = _real_time(scenario, model, kind,
                             build_tracking_problem(model, barriers, c, kind, mode, max_wall_time=c.wall_time_limit,
                                                    n_traffic=traffic.slots))
    else:
        problem = _nominal_problem(scenario, model, barriers, c, traffic.slots)
        if scenario.filter.arrival_Q is not None:
            arrival = _nominal_problem(scenario, model, barriers, dataclasses.replace(c, Q=scenario.filter.arrival_Q),
                                       traffic.slots)
            problem = ArrivalProblem(problem, arrival, scenario.x_goal, braking_distance(c.cruise_speed))
    return MpcController(mode, model, barriers, reference, c, problem, deadline=None if nominal else c.deadline,
                         realtime=c.realtime, traffic=traffic, shield_answers=not nominal and c.shields_answers(mode),
                         fallback_shield=None if nominal else _shield(scenario, mode, model, reference))


def _nominal_problem(scenario: Scenario, model: CyberShipII, barriers: BarrierSet, c: ControllerConfig,
                     n_traffic: int) -> Any:
    """The filter's nominal tracking problem on the weights of ``c`` (no barriers, no wall-clock limit: the
    filter keeps the deadline), by real-time iterations with ``filter.nominal = "rti"``.
    """
    problem = build_tracking_problem(model, barriers, c, BarrierKind.NONE, "mpc", max_wall_time=None,
                                     n_traffic=n_traffic)
    return RtiProblem(model, c, problem, scenario.filter.rti_iterations) if scenario.filter.nominal == "rti" \
        else problem


def _rmpc(scenario: Scenario, mode: str, model: CyberShipII, reference: Any) -> MpcController:
    c = scenario.controller
    barriers = scenario.barrier_set()
    traffic = traffic_model(scenario)
    problem = build_rmpc_problem(mode, model, barriers, scenario.disturbance_set(), c,
                                 max_wall_time=c.wall_time_limit, n_traffic=traffic.slots)
    problem = _real_time(scenario, model, RMPC_MODES[mode], problem)
    shield = _shield(scenario, mode, model, reference)
    return MpcController(mode, model, barriers, reference, c, problem, kappa=scenario.estimator.tightening_kappa,
                         deadline=c.deadline, realtime=c.realtime, traffic=traffic, fallback_shield=shield,
                         shield_answers=c.shields_answers(mode))


def _real_time(scenario: Scenario, model: CyberShipII, kind: BarrierKind, problem: NlpProblem
               ) -> NlpProblem | RtiProblem | ConstrainedRti:
    """``problem`` as it is (``controller.method = "converged"``), or solved by real-time iterations (``"rti"``)
    or an SQP to convergence (``"sqp"``) around it.
    """
    c = scenario.controller
    if c.method == "converged" or (c.method == "sqp" and kind is BarrierKind.NONE):
        return problem  # the tracking MPC's own converged solver is an SQP (sqpmethod) by default
    if kind is BarrierKind.NONE:
        return RtiProblem(model, c, problem, c.rti_iterations)
    if c.method == "sqp":
        return ConstrainedRti(model, c, problem, SQP_ITERATIONS, SQP_TOLERANCE)
    return ConstrainedRti(model, c, problem, c.rti_iterations)


def _shield(scenario: Scenario, mode: str, model: CyberShipII, reference: Any) -> Shield | None:
    """The certificate an optimization mode's fallback passes through (``controller.fallback``), on the route
    of the mode's ``reference``.
    """
    if scenario.controller.fallback != "shield":
        return None
    try:
        shield = Shield(_filter(scenario, model, make_reference(scenario, getattr(reference, "route", None),
                                                               escape=False)))
        if hasattr(reference, "route"):  # its stops follow the mode's route when the mode's reference re-plans
            shield.controller.route_source = lambda: reference.route
        shield.controller.mode = f"{mode} shield"  # its own fallbacks' warnings name the mode they serve
        return shield
    except ConfigError as exc:
        raise ConfigError(f"{exc}; the fallback of mode {mode!r} passes through the filter's "
                          'certificate (controller.fallback = "shield"): set controller.fallback = "ladder" '
                          '(and controller.shield = "fallback") to run without it', field=exc.field) from exc


def _filter(scenario: Scenario, model: CyberShipII, reference: Any) -> FilterController:
    c = scenario.controller
    nominal = _mpc(scenario, "mpc", model, reference, nominal=True)
    planned = getattr(reference, "route", None)
    # regulation to the goal: the straight line there is where a plan may stop
    route = planned if planned is not None else Route(np.array([scenario.x0[:2], scenario.x_goal[:2]]))
    flt, stops = _certificate(scenario, model, nominal.barriers, route, scenario.filter.backup_steps)
    if planned is not None:  # a straight line may cross an obstacle: its chord is no passage to cross
        flt, stops = _lengthened(scenario, model, nominal.barriers, route, flt, stops)
    if isinstance(reference, GiveWay):  # the reference keeps room for a certified hold wherever it leads
        reference.clearance = reference.margin = stops.clearance
        reference.circles = not nominal.barriers.hull.rotation_invariant  # circle by circle, as the rows are
    return FilterController(nominal, flt, stops, deadline=c.deadline, realtime=c.realtime,
                            traffic=traffic_model(scenario))


def _lengthened(scenario: Scenario, model: CyberShipII, barriers: Any, route: Route, flt: RobustCbfFilter,
                stops: StopPlanner) -> tuple[RobustCbfFilter, StopPlanner]:
    """The certificate with the stopping steps that cross the route's longest stretch without a hold
    (:meth:`~.backup.StopPlanner.steps_to_cross`), up to ``filter.backup_steps_max``.

    A longer stop asks a little more margin of a hold (``margin_growth`` per step), which can widen a
    stretch a little; the steps are measured once, on the shortest stop.
    """
    cap = scenario.filter.steps_cap
    needed = stops.steps_to_cross()
    if needed > flt.M and flt.M < cap:
        flt, stops = _certificate(scenario, model, barriers, route, min(needed, cap), terminal=flt.terminal)
    if needed > flt.M:
        warnings.warn(f"the route's longest stretch without a hold point needs {needed} stopping steps; "
                      f"filter.backup_steps_max allows {flt.M}: the vessel may stop, safe, in front of it",
                      RobustnessWarning, stacklevel=4)
    return flt, stops


def _certificate(scenario: Scenario, model: CyberShipII, barriers: Any, route: Route, steps: int,
                 terminal: TerminalSet | None = None) -> tuple[RobustCbfFilter, StopPlanner]:
    """The certificate with ``steps`` stopping steps, and where along ``route`` its plans may stop
    (``terminal``: an already calibrated terminal set, which does not depend on ``steps``).
    """
    c = scenario.controller
    settings = dataclasses.replace(scenario.filter, backup_steps=steps)
    flt = RobustCbfFilter(model, barriers, scenario.disturbance_set(), c, settings,
                          kappa=scenario.estimator.tightening_kappa, terminal=terminal)
    # a hold point needs its hold disk (the tube at rest, with room for a plan that has not quite
    # settled) and the margin it has at the end of a plan
    reach = max(float(flt.terminal.radius(0.0, offset=o).max()) for o in flt.barriers.hull.offsets)
    need = 1.5 * reach + settings.min_margin + settings.margin_growth * (flt.N + flt.M)
    stops = StopPlanner(route, flt.barriers, need, c.dt, flt.M, c.cruise_speed,
                        hold_heading=flt.terminal.nearest_heading)
    return flt, stops


def make_controller(scenario: Scenario, mode: str | None = None, *, model: CyberShipII | None = None,
                    route: Route | None = None) -> Controller:
    """Build the controller of ``mode`` (default: the scenario's) for a scenario.

    Parameters
    ----------
    scenario : Scenario
    mode : str, optional
        One of ``mpc``, ``mpc-cbf``, ``rmpc-hard``, ``rmpc-cbf``, ``filter``.
    model : CyberShipII, optional
        The controller's model; by default a new instance with the scenario's
        vessel parameters (the plant always has its own instance).
    route : Route, optional
        The route to track (``reference = "path"``); planned from the scenario when not given.

    Raises
    ------
    ConfigError
        On an unknown mode or an invalid scenario.

    Notes
    -----
    A ``filter`` whose goal is too close to a barrier for a certified hold there steers to
    :func:`aimed_goal` instead: its route's last point (the goal) is replaced by the aim.
    """
    if not hasattr(scenario, "controller") or not hasattr(scenario, "barrier_set"):
        raise ConfigError(f"make_controller needs a Scenario, got {type(scenario).__name__}")
    mode = scenario.controller.mode if mode is None else mode
    if mode not in MODES:
        raise ConfigError(f"unknown mode {mode!r} (choose from {', '.join(MODES)})", field="mode")
    model = CyberShipII(scenario.vessel) if model is None else model
    reference = make_reference(scenario, route, escape=mode == "filter")
    if mode in RMPC_MODES:
        return _rmpc(scenario, mode, model, reference)
    if mode == "filter":
        return _aimed_filter(scenario, model, reference)
    return _mpc(scenario, mode, model, reference)


def _aimed_filter(scenario: Scenario, model: CyberShipII, reference: Any) -> FilterController:
    """The filter of ``scenario``, built again toward :func:`aimed_goal` when its goal's hold point lies beyond
    the tolerance: its route's last point (the goal) replaced by the aim, its reference ending there (its stops
    go on to the aim's hold point). The simulation still judges the scenario's goal. Such a goal costs a second
    build.
    """
    controller = _filter(scenario, model, reference)
    aim = aimed_goal(scenario, controller.stops.goal_hold)
    if aim is None:
        return controller
    pose = (float(aim[0]), float(aim[1]), scenario.goal.pose[2])
    try:
        aimed = scenario.replace(goal=dataclasses.replace(scenario.goal, pose=pose))
    except ConfigError as exc:  # the aimed scenario may be invalid, e.g. its start within the tolerance of the aim
        warnings.warn(f"{scenario.name}: the goal's hold point lies {np.hypot(*(controller.stops.goal_hold - aim)):.2f}"
                      f" m beyond the aim, which is no goal here ({exc}); steering to the goal itself: the vessel "
                      "may stop, safe, short of it", RobustnessWarning, stacklevel=4)
        return controller
    planned = getattr(reference, "route", None)
    to_aim = None if planned is None else Route(np.vstack([planned.waypoints[:-1], aim[None, :]]))
    return _filter(aimed, model, make_reference(aimed, to_aim, escape=True))


def make_shield(scenario: Scenario, *, model: CyberShipII | None = None) -> Shield:
    """A shield for any policy on a scenario: its ``filter`` mode's robust certificate.

    ``shield.filter(x_hat, w_hat, u_desired, position_cov=None) -> (F, info)`` returns the safe
    thrust nearest the desired one (``u_desired`` (3,), or a desired sequence (k, 3));
    ``shield.reset()`` between episodes.
    """
    if not hasattr(scenario, "controller"):
        raise ConfigError(f"shield needs a Scenario, got {type(scenario).__name__}")
    model = CyberShipII(scenario.vessel) if model is None else model
    route = plan_route(scenario) if scenario.controller.reference == "path" else None
    controller = _filter(scenario, model, make_reference(scenario, route))
    return Shield(controller)
