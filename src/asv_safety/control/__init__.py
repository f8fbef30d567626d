"""Controllers: the control step, the optimal control problems, the certificate, the factory.

``make_controller(scenario, mode)`` builds one; every controller has
``step(x_hat, w_hat, position_cov=None) -> (F, StepInfo)`` and ``reset()``.
"""

from .base import (
    SOLUTION_PRESENT,
    Controller,
    Fallback,
    FallbackCause,
    Plan,
    PredictiveController,
    SolveStatus,
    StepInfo,
)
from .certify import FilterConfig, FilterResult, RobustCbfFilter
from .factory import make_controller, make_reference, make_shield
from .fallback import FallbackLadder, braking_action
from .filter_mode import FilterController, Shield
from .mpc import MpcController
from .nlp import MpcResult
from .ocp import MODES, BarrierKind, ControllerConfig

__all__ = [
    "BarrierKind",
    "Controller",
    "ControllerConfig",
    "Fallback",
    "FallbackCause",
    "FallbackLadder",
    "FilterConfig",
    "FilterController",
    "FilterResult",
    "MODES",
    "MpcController",
    "MpcResult",
    "Plan",
    "PredictiveController",
    "RobustCbfFilter",
    "SOLUTION_PRESENT",
    "Shield",
    "SolveStatus",
    "StepInfo",
    "braking_action",
    "make_controller",
    "make_reference",
    "make_shield",
]
