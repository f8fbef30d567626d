"""asv_safety: safe, robust motion planning for autonomous surface vessels.

The public API::

    from asv_safety import load_scenario, make_controller, simulate, CyberShipII

    scenario = load_scenario("configs/paper.toml")
    controller = make_controller(scenario, "filter")
    F, info = controller.step(x_hat, w_hat)
    result = simulate(scenario, mode="filter", seed=0)
"""

import logging as _logging

from ._version import __version__ as __version__
from .barriers import BarrierSet, Border, CircleObstacle
from .control import MODES, Controller, Fallback, FallbackCause, Shield, SolveStatus, StepInfo, make_controller
from .control import make_shield as shield
from .disturbance import DisturbanceSet, make_flow_field
from .errors import (
    AsvSafetyError,
    AsvSafetyWarning,
    BackendNotFound,
    ConfigError,
    DimensionError,
    FallbackWarning,
    SolverError,
)
from .model import CyberShipII, VesselParams
from .planning import Route, plan_route
from .result import Result
from .scenario import Scenario, load_scenario, scenario_from_dict
from .simulation import Plant, simulate
from .traffic import TrafficObservation, TrafficVessel, observe_traffic

# The library's one logger; applications decide where its records go.
_logging.getLogger(__name__).addHandler(_logging.NullHandler())

# Exported but imported on first use: the file writers bring pandas' and matplotlib's import time
_LAZY = {"write_run": "io", "plot_trajectory": "plotting"}


def __getattr__(name: str):
    """``write_run`` and ``plot_trajectory``, imported when first asked for."""
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

__all__ = [
    "AsvSafetyError",
    "AsvSafetyWarning",
    "BackendNotFound",
    "BarrierSet",
    "Border",
    "CircleObstacle",
    "ConfigError",
    "Controller",
    "CyberShipII",
    "DimensionError",
    "DisturbanceSet",
    "Fallback",
    "FallbackCause",
    "FallbackWarning",
    "MODES",
    "Plant",
    "Result",
    "Route",
    "Scenario",
    "Shield",
    "SolveStatus",
    "SolverError",
    "StepInfo",
    "TrafficObservation",
    "TrafficVessel",
    "VesselParams",
    "load_scenario",
    "make_controller",
    "make_flow_field",
    "observe_traffic",
    "plan_route",
    "plot_trajectory",
    "scenario_from_dict",
    "shield",
    "simulate",
    "write_run",
]
