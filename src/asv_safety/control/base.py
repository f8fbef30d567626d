"""What every controller shares: the step protocol, statuses and the fallback ladder."""

from __future__ import annotations

import enum
import math
import time
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..barriers import position_margins
from ..errors import DimensionError
from ..model import NU, NW, NX, CyberShipII

__all__ = [
    "SolveStatus",
    "SOLUTION_PRESENT",
    "StepInfo",
    "Controller",
    "braking_action",
    "check_step_inputs",
    "tightening",
    "over_budget",
    "FallbackLadder",
]


class SolveStatus(enum.Enum):
    """Outcome of one optimizer call, mapped from each backend's native codes."""

    OPTIMAL = "optimal"
    OPTIMAL_INACCURATE = "optimal_inaccurate"
    INFEASIBLE = "infeasible"
    MAX_ITER = "max_iter"
    TIME_LIMIT = "time_limit"
    SOLVER_ERROR = "solver_error"


SOLUTION_PRESENT = frozenset({SolveStatus.OPTIMAL, SolveStatus.OPTIMAL_INACCURATE})
"""Statuses whose solution may be applied."""


@dataclass(frozen=True)
class StepInfo:
    """What a controller reports about one control step.

    Attributes
    ----------
    status : SolveStatus
        Status of the controller's own optimizer (for ``filter``: of the QP).
    solve_time : float
        Wall time of the whole control step (s), every solver included.
    binding : str or None
        Barrier with the smallest constraint residual along the plan
        (``"obstacle[i]"`` / ``"border[j]"``), ``None`` without barriers.
    binding_value : float
        That residual (>= 0 when satisfied; ``nan`` without barriers).
    slack_max : float
        Largest constraint slack used (0 for hard-constrained controllers).
    fallback : str or None
        ``None`` when the optimizer's answer was applied, otherwise the rung of
        the fallback ladder used: ``"shifted-plan"`` or ``"brake"``.
    reason : str or None
        Why a fallback was needed.
    plan_u : ndarray, shape (N, 3) or None
        Input sequence the step committed to (first row applied).
    plan_x : ndarray, shape (N+1, 6) or None
        Its nominal prediction.
    extras : dict
        Controller-specific diagnostics (e.g. ``nominal_u`` of the filter).
    """

    status: SolveStatus
    solve_time: float
    binding: str | None = None
    binding_value: float = math.nan
    slack_max: float = 0.0
    fallback: str | None = None
    reason: str | None = None
    plan_u: np.ndarray | None = None
    plan_x: np.ndarray | None = None
    extras: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class Controller(Protocol):
    """A feedback controller: ``step(x_hat, w_hat) -> (F, info)``."""

    mode: str
    dt: float

    def step(self, x_hat: Any, w_hat: Any, position_cov: Any = None) -> tuple[np.ndarray, StepInfo]:
        """Thrust to apply over the next control period, shape (3,), and a report.

        ``position_cov`` (2, 2), optional: covariance of the position estimate, used by
        the controllers that tighten their barriers.
        """

    def reset(self) -> None:
        """Forget warm starts and memories (start of a new episode)."""


def check_step_inputs(x_hat: Any, w_hat: Any) -> tuple[np.ndarray, np.ndarray]:
    """Validate ``step`` arguments: shapes (6,) and (2,), finite.

    Raises
    ------
    DimensionError
        On a wrong shape or a non-finite entry (both are ``ValueError``).
    """
    x = np.asarray(x_hat, dtype=float)
    w = np.asarray(w_hat, dtype=float)
    if x.shape != (NX,):
        raise DimensionError(f"x_hat must have shape ({NX},), got {x.shape}")
    if w.shape != (NW,):
        raise DimensionError(f"w_hat must have shape ({NW},), got {w.shape}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(w))):
        raise DimensionError("x_hat and w_hat must be finite (got NaN or inf)")
    return x, w


def over_budget(t0: float, budget: float | None) -> str | None:
    """The reason string when more than ``budget`` seconds passed since ``t0``, else ``None``."""
    if budget is None:
        return None
    elapsed = time.perf_counter() - t0
    if elapsed > budget:
        return f"time budget exceeded ({1e3 * elapsed:.1f} ms > {1e3 * budget:.1f} ms)"
    return None


def tightening(barriers: Any, x: np.ndarray, position_cov: Any, kappa: float) -> np.ndarray:
    """Barrier margins from the position covariance (zero without one or with ``kappa = 0``).

    Raises
    ------
    DimensionError
        When ``position_cov`` is not a finite (2, 2) matrix.
    """
    if position_cov is None or kappa == 0.0:
        return np.zeros(len(barriers))
    cov = np.asarray(position_cov, dtype=float)
    if cov.shape != (2, 2) or not np.all(np.isfinite(cov)):
        raise DimensionError(f"position_cov must be a finite (2, 2) matrix, got shape {cov.shape}")
    return position_margins(barriers, x[:2], cov, kappa)


def braking_action(model: CyberShipII, x: np.ndarray, w: np.ndarray, u_min: np.ndarray, u_max: np.ndarray,
                   gain: float = 20.0) -> np.ndarray:
    r"""The documented last-resort action: hold the heading and slow down.

    .. math::

        \tau = -K\nu - \tau_d(\psi, w), \qquad F = \mathrm{clip}(B_T^{-1}\tau, u_{min}, u_{max})

    with :math:`K = \mathrm{gain}\cdot I`: the body velocities, yaw rate
    included, are damped towards zero and the estimated flow is cancelled, so
    the vessel comes to rest where it is with its heading held.

    Parameters
    ----------
    model : CyberShipII
    x : ndarray, shape (6,)
    w : ndarray, shape (2,)
    u_min, u_max : ndarray, shape (3,)
    gain : float
        Velocity feedback gain (N per m/s).

    Returns
    -------
    ndarray, shape (3,)
    """
    nu = x[3:6]
    tau = -gain * nu * np.array([1.0, 1.0, 0.2]) - model.thrust_equivalent(x[2], w) @ model.B_T.T
    return np.clip(model.B_T_inv @ tau, u_min, u_max)


class FallbackLadder:
    """The shifted previous plan, then braking.

    Keeps the last input sequence that was applied from a successful solve.
    ``fallback()`` returns its next unused input while there is one, then the
    braking action.
    """

    def __init__(self, model: CyberShipII, u_min: np.ndarray, u_max: np.ndarray) -> None:
        self.model = model
        self.u_min = np.asarray(u_min, dtype=float)
        self.u_max = np.asarray(u_max, dtype=float)
        self.reset()

    def reset(self) -> None:
        self._plan: np.ndarray | None = None
        self._age = 0

    def accept(self, plan_u: np.ndarray) -> None:
        """Record a plan whose first input is being applied now."""
        self._plan = np.array(plan_u, dtype=float).reshape(-1, NU)
        self._age = 0

    def remaining(self) -> np.ndarray:
        """The not yet applied rest of the recorded plan, shape (k, 3) (possibly empty)."""
        if self._plan is None:
            return np.zeros((0, NU))
        return self._plan[self._age + 1:].copy()

    def fallback(self, x: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, str]:
        """Next input of the ladder and the rung used."""
        if self._plan is not None and self._age + 1 < len(self._plan):
            self._age += 1
            return self._plan[self._age].copy(), "shifted-plan"
        self._plan = None
        return braking_action(self.model, x, w, self.u_min, self.u_max), "brake"
