"""Controllers and the factory that builds them from a scenario."""

from __future__ import annotations

from ..errors import ConfigError
from ..model import CyberShipII
from ..planning import GoalReference, PathReference, plan_route
from ..scenario import MODES, Scenario
from .base import SOLUTION_PRESENT, Controller, SolveStatus, StepInfo, braking_action
from .mpc import MpcResult, TrackingMpc

__all__ = [
    "Controller",
    "MpcResult",
    "SOLUTION_PRESENT",
    "SolveStatus",
    "StepInfo",
    "TrackingMpc",
    "braking_action",
    "make_controller",
    "make_reference",
]


def make_reference(scenario: Scenario):
    """The reference generator the scenario asks for (route or goal)."""
    c = scenario.controller
    if c.reference == "goal":
        return GoalReference(scenario.x_goal, c.horizon)
    return PathReference(plan_route(scenario), scenario.x_goal, c.cruise_speed, c.dt, c.horizon)


def resolve_solver(name: str, *, constrained: bool) -> str:
    """``"auto"`` -> sqpmethod for bound-only problems, IPOPT when barrier constraints are present."""
    if name != "auto":
        return name
    return "ipopt" if constrained else "sqpmethod"


def make_nominal_mpc(scenario: Scenario, *, use_cbf: bool, model: CyberShipII | None = None,
                     mode: str | None = None, budget: bool = True) -> TrackingMpc:
    """The tracking MPC of a scenario (``use_cbf`` adds the DCBF constraints).

    ``budget=False`` leaves the step budget to an enclosing controller (the filter's nominal).
    """
    c = scenario.controller
    return TrackingMpc(
        model if model is not None else CyberShipII(scenario.vessel),
        scenario.barrier_set(),
        make_reference(scenario),
        horizon=c.horizon, dt=c.dt, Q=c.Q, QT=c.QT, R=c.R, u_min=c.u_min, u_max=c.u_max,
        use_cbf=use_cbf, solver=resolve_solver(c.solver, constrained=use_cbf), mode=mode,
        time_budget=c.budget if budget else None,
    )


def make_controller(scenario: Scenario, mode: str | None = None, *, model: CyberShipII | None = None) -> Controller:
    """Build the controller of ``mode`` (default: the scenario's) for a scenario.

    Parameters
    ----------
    scenario : Scenario
    mode : str, optional
        One of ``mpc``, ``mpc-cbf``, ``rmpc-hard``, ``rmpc-cbf``, ``filter``.
    model : CyberShipII, optional
        The controller's model; by default a new instance with the scenario's
        vessel parameters (the plant always has its own instance).

    Raises
    ------
    ConfigError
        On an unknown mode or an invalid scenario.
    """
    if not isinstance(scenario, Scenario):
        raise ConfigError(f"make_controller needs a Scenario, got {type(scenario).__name__}")
    mode = scenario.controller.mode if mode is None else mode
    if mode not in MODES:
        raise ConfigError(f"unknown mode {mode!r} (choose from {', '.join(MODES)})")
    if mode == "mpc":
        return make_nominal_mpc(scenario, use_cbf=False, model=model)
    if mode == "mpc-cbf":
        return make_nominal_mpc(scenario, use_cbf=True, model=model)
    if mode == "filter":
        from .safety_filter import make_filter_controller

        return make_filter_controller(scenario, model=model)
    from .rmpc import make_rmpc_controller

    return make_rmpc_controller(scenario, mode, model=model)
