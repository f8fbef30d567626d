"""What every controller shares: statuses, the typed fallback, and the ONE control step.

Every mode runs :meth:`PredictiveController.step`:

1. check the inputs (``x_hat``, ``w_hat``, ``position_cov``): real finite numbers of the right
   shapes, else an error naming the argument; a state or flow estimate beyond the plausibility
   bounds of :mod:`~asv_safety.limits` skips the optimizer and brakes (``IMPLAUSIBLE_INPUT``);
2. compute the barrier margins (tightening from the position covariance);
3. ``plan``: the mode's own optimizer, which always returns a :class:`Plan`;
4. the deadline: a step later than it is counted as a deadline miss, and with ``realtime``
   its answer is not applied;
5. accept the plan's first input, or take the next rung of the :class:`FallbackLadder`
   (a :class:`Fallback` record, a :class:`~asv_safety.errors.FallbackWarning` and a log record),
   passed through the controller's :class:`SafetyShield` when it has one (rung ``"shield"`` when
   the shield's answer is certified and applied);
6. ``commit`` the applied input;
7. report a :class:`StepInfo`.
"""

from __future__ import annotations

import abc
import enum
import logging
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from .. import limits
from .._threads import BlasThreads, one_blas_thread
from ..barriers import BarrierSet
from ..errors import ConfigError, FallbackWarning
from ..margins import tightening
from ..model import CyberShipII
from ..traffic_forecast import TrafficForecast, TrafficModel
from .fallback import FallbackLadder, SafetyShield, braking_action, shield_answer, through_shield
from .inputs import check_flow, check_step_inputs, implausibility, real_array

FlowPrediction = Callable[[np.ndarray], np.ndarray]
"""The estimated flow at positions: ``(K, 2) -> (K, 2)`` (an estimator's ``flow_prediction``)."""

__all__ = ["SolveStatus", "SOLUTION_PRESENT", "FallbackCause", "Fallback", "Plan", "StepInfo", "Controller",
           "PredictiveController", "SafetyShield", "FlowPrediction", "check_step_inputs", "implausibility",
           "real_array", "tightening"]

logger = logging.getLogger(__name__)


class SolveStatus(enum.Enum):
    """Outcome of one optimizer call, mapped from each backend's native codes."""

    OPTIMAL = "optimal"
    OPTIMAL_INACCURATE = "optimal_inaccurate"
    INFEASIBLE = "infeasible"
    MAX_ITER = "max_iter"
    TIME_LIMIT = "time_limit"
    SOLVER_ERROR = "solver_error"
    SKIPPED = "skipped"
    """The optimizer was not called (an implausible input)."""


SOLUTION_PRESENT = frozenset({SolveStatus.OPTIMAL, SolveStatus.OPTIMAL_INACCURATE})
"""Statuses whose solution may be applied."""


class FallbackCause(enum.Enum):
    """Why a step could not apply its optimizer's answer."""

    INFEASIBLE = "infeasible"
    ITERATION_LIMIT = "iteration_limit"
    SOLVER_ERROR = "solver_error"
    DEADLINE = "deadline"
    IMPLAUSIBLE_INPUT = "implausible_input"
    """A finite estimate beyond the plausibility bounds: the optimizer is not asked, the vessel brakes."""

    @classmethod
    def of(cls, status: SolveStatus) -> FallbackCause:
        """The cause a failed status stands for."""
        return {SolveStatus.INFEASIBLE: cls.INFEASIBLE, SolveStatus.MAX_ITER: cls.ITERATION_LIMIT,
                SolveStatus.TIME_LIMIT: cls.DEADLINE}.get(status, cls.SOLVER_ERROR)


@dataclass(frozen=True)
class Fallback:
    """A fallback taken by one control step.

    Attributes
    ----------
    rung : str
        ``"shifted-plan"`` (the next input of the last accepted plan) or ``"brake"``, or ``"shield"``
        when the controller's shield certified a plan near that input and its first input was applied
        (``detail`` says which rung went through, and what the shield did); ``filter``:
        ``"backup"`` (the stored certified plan, continued), or ``"relaxed-plan"`` / ``"stop-here"``
        when that plan no longer keeps clear.
    cause : FallbackCause
    detail : str
        What the optimizer said (native status, exception text, the late time).
    """

    rung: str
    cause: FallbackCause
    detail: str = ""

    def as_dict(self) -> dict[str, str]:
        """JSON-able form (``summary.json``)."""
        return {"rung": self.rung, "cause": self.cause.value, "detail": self.detail}


@dataclass(frozen=True)
class Plan:
    """What a mode's optimizer proposes for one step (always returned, never ``None``).

    Attributes
    ----------
    u : ndarray, shape (N, 3) or None
        Input sequence; its first row is applied when ``found``.
    x : ndarray, shape (N+1, 6) or None
        Its prediction.
    status : SolveStatus
    found : bool
        The answer may be applied.
    cause : FallbackCause or None
        Why not, when not ``found``.
    detail : str
        The optimizer's own words (native status, exception text).
    binding : str or None
        Barrier of the tightest constraint of the plan.
    binding_value : float
        Its residual (>= 0 when satisfied; ``nan`` without barriers).
    slack_max : float
        Largest slack the plan uses.
    extras : dict
        Mode-specific diagnostics, copied into :attr:`StepInfo.extras`.
    """

    u: np.ndarray | None
    x: np.ndarray | None
    status: SolveStatus
    found: bool
    cause: FallbackCause | None = None
    detail: str = ""
    binding: str | None = None
    binding_value: float = math.nan
    slack_max: float = 0.0
    extras: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class StepInfo:
    """What a controller reports about one control step.

    Attributes
    ----------
    status : SolveStatus
        Status of the controller's own optimizer (for ``filter``: of the QP).
    step_time : float
        Wall time of the whole control step (s), every solver included.
    binding : str or None
        Barrier with the smallest constraint residual along the plan
        (``"obstacle[i]"`` / ``"border[j]"``), ``None`` without barriers.
    binding_value : float
        That residual (>= 0 when satisfied; ``nan`` without barriers).
    slack_max : float
        Largest constraint slack used (0 for hard-constrained controllers).
    fallback : Fallback or None
        ``None`` when the optimizer's answer was applied.
    deadline_miss : bool
        The optimizer answered after the step's deadline (applied anyway unless ``realtime``).
    plan_u : ndarray, shape (N, 3) or None
        Input sequence the step committed to (first row applied).
    plan_x : ndarray, shape (N+1, 6) or None
        Its nominal prediction.
    extras : dict
        Controller-specific diagnostics (e.g. ``nominal_u`` of the filter).
    """

    status: SolveStatus
    step_time: float
    binding: str | None = None
    binding_value: float = math.nan
    slack_max: float = 0.0
    fallback: Fallback | None = None
    deadline_miss: bool = False
    plan_u: np.ndarray | None = None
    plan_x: np.ndarray | None = None
    extras: dict[str, Any] = field(default_factory=dict)

    def __repr__(self) -> str:
        fb = "" if self.fallback is None else f", fallback={self.fallback.rung} ({self.fallback.cause.value})"
        return (f"StepInfo(status={self.status.value}, step_time={1e3 * self.step_time:.2f} ms, "
                f"binding={self.binding}, slack_max={self.slack_max:.3g}{fb})")


@runtime_checkable
class Controller(Protocol):
    """A feedback controller: ``step(x_hat, w_hat) -> (F, info)``."""

    mode: str
    dt: float

    def step(self, x_hat: Any, w_hat: Any, position_cov: Any = None, state_cov: Any = None, traffic: Any = None,
             flow: Any = None) -> tuple[np.ndarray, StepInfo]:
        """Thrust to apply over the next control period, shape (3,), and a report.

        ``position_cov`` (2, 2) or ``state_cov`` (6, 6), optional: covariance of the estimate,
        used by the controllers that tighten their barriers. ``traffic``: a
        :class:`~asv_safety.traffic.TrafficObservation` (required when the scenario has traffic).
        ``flow``: the estimated flow at any positions, ``(K, 2) -> (K, 2)``; the loop passes it
        only with ``controller.flow_model = "prediction"``, so a controller that ignores the flow
        along the horizon may leave it out.
        """

    def reset(self) -> None:
        """Forget warm starts and memories (start of a new episode)."""


class PredictiveController(abc.ABC):
    """Base of every mode: the one control step around a mode's ``plan`` and ``commit``.

    Parameters
    ----------
    mode : str
        The name reported by :attr:`mode`.
    model : CyberShipII
        The controller's own model instance.
    barriers : BarrierSet
    dt : float
        Control period (s).
    u_min, u_max : array_like, shape (3,)
    kappa : float
        Barrier tightening in position standard deviations (used with ``position_cov``).
    deadline : float or None
        Wall-time deadline of a step (s); a later step is a deadline miss. ``None``: no deadline.
    realtime : bool
        Discard an answer that misses the deadline and take the fallback ladder instead.
    traffic : TrafficModel, optional
        The traffic the controller is built for (none by default).
    fallback_shield : SafetyShield, optional
        What the fallback ladder's input passes through before it is applied (none by default: the
        ladder's input as it is).
    shield_answers : bool
        The optimizer's answers pass through ``fallback_shield`` too (:func:`shield_answer`).
    """

    def __init__(self, mode: str, model: CyberShipII, barriers: BarrierSet, dt: float, u_min: Any, u_max: Any,
                 kappa: float = 0.0, deadline: float | None = None, realtime: bool = False,
                 traffic: TrafficModel | None = None, fallback_shield: SafetyShield | None = None,
                 shield_answers: bool = False) -> None:
        if shield_answers and fallback_shield is None:
            raise ConfigError("shield_answers needs a fallback_shield to pass the answers through")
        self.mode = mode
        self.model = model
        self.barriers = barriers
        self.dt = float(dt)
        self.u_min = np.asarray(u_min, dtype=float)
        self.u_max = np.asarray(u_max, dtype=float)
        self.kappa = float(kappa)
        self.deadline = deadline
        self.realtime = realtime
        self.traffic = TrafficModel(0, barriers.hull_radius) if traffic is None else traffic
        self.ladder = FallbackLadder(model, self.u_min, self.u_max)
        self.fallback_shield = fallback_shield
        self.shield_answers = shield_answers
        self._shielding = False
        self._blas = BlasThreads()  # the step's products on one thread (_threads.py)

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(mode={self.mode!r}, dt={self.dt}, barriers={len(self.barriers)}, "
                f"kappa={self.kappa}, deadline={self.deadline}, realtime={self.realtime})")

    @abc.abstractmethod
    def plan(self, x: np.ndarray, w: np.ndarray, margin: np.ndarray, cov: np.ndarray | None,
             forecast: TrafficForecast | None = None, flow: FlowPrediction | None = None) -> Plan:
        """The mode's optimizer: a :class:`Plan` for the checked estimate, the margins, the state covariance,
        the traffic's forecast and the estimated flow along the horizon.
        """

    @abc.abstractmethod
    def commit(self, x: np.ndarray, F: np.ndarray) -> None:
        """Remember the input applied at state ``x`` (warm starts, input increments)."""

    def margins(self, x: np.ndarray, cov: np.ndarray | None) -> np.ndarray:
        """Barrier margins for this step (the covariance tightening by default)."""
        return tightening(self.barriers, x, cov, self.kappa)

    def fallback(self, x: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, str]:
        """The input when the plan cannot be applied, and the rung (the ladder by default)."""
        return self.ladder.fallback(x, w)

    def reset(self) -> None:
        """Forget the fallback ladder's plan and the shield's memory (modes extend this)."""
        self.ladder.reset()
        if self.fallback_shield is not None:
            self.fallback_shield.reset()
        self._shielding = False

    def _forget_shield(self) -> None:
        """Reset the shield if it was used since: its stored plan was made for the states it last saw."""
        if self._shielding and not self.shield_answers:
            self.fallback_shield.reset()
        self._shielding = False

    def _fall_back(self, x: np.ndarray, w: np.ndarray, cause: FallbackCause, detail: str, cov: np.ndarray | None,
                   traffic: Any) -> tuple[np.ndarray, Fallback]:
        """The ladder's next rung, through the shield when there is one; warned and logged."""
        F, rung = self.fallback(x, w)
        if self.fallback_shield is not None:  # fallback.through_shield: a certified answer, or F as it is
            self._shielding = True
            F, rung, shielded = through_shield(self.fallback_shield, x, w, F, rung, cov, traffic)
            F, detail = np.clip(F, self.u_min, self.u_max), f"{detail}; {shielded}"
        record = Fallback(rung, cause, detail)
        self._announce(record)
        return F, record

    def _announce(self, record: Fallback) -> None:
        """Log and warn a fallback (the warning points at the caller of :meth:`step`)."""
        message = f"{self.mode}: fell back to {record.rung} ({record.cause.value}: {record.detail})"
        logger.warning(message)
        warnings.warn(message, FallbackWarning, stacklevel=5)  # past step and its BLAS wrapper

    @one_blas_thread
    def step(self, x_hat: Any, w_hat: Any, position_cov: Any = None, state_cov: Any = None, traffic: Any = None,
             flow: FlowPrediction | None = None) -> tuple[np.ndarray, StepInfo]:
        """Thrust for the next period, shape (3,), and a :class:`StepInfo`.

        Parameters
        ----------
        x_hat : array_like, shape (6,)
            State estimate.
        w_hat : array_like, shape (2,)
            Earth-frame flow force estimate (N).
        position_cov : array_like, shape (2, 2), optional
            Covariance of the position estimate; with ``kappa > 0`` every barrier is tightened
            by ``kappa`` standard deviations along its gradient.
        state_cov : array_like, shape (6, 6), optional
            Instead of ``position_cov``: the whole state's (the filter propagates it).
        traffic : TrafficObservation, optional
            The traffic now (:func:`~asv_safety.traffic.observe_traffic`); required if built for traffic.
        flow : callable, optional
            ``positions (K, 2) -> flows (K, 2)`` (``flow_prediction``), for ``flow_model = "prediction"``.

        Raises
        ------
        DimensionError, ConfigError
            On a wrong shape, an entry that is not a real finite number, or a covariance that is
            not symmetric positive semi-definite. A finite estimate beyond the plausibility bounds
            (:func:`implausibility`) is not an error: the step brakes (``IMPLAUSIBLE_INPUT``).
        """
        t0 = time.perf_counter()
        x, w, cov = check_step_inputs(x_hat, w_hat, position_cov, state_cov)
        check_flow(flow)
        forecast = self.traffic.forecast(traffic)
        thrust = float(np.max(np.abs(np.concatenate([self.u_min, self.u_max]))))
        if (why := implausibility(x, w, thrust, self.model.params, self.dt)) is not None:
            return self._brake(x, w, thrust, why, t0)
        margin = self.margins(x, cov)
        plan = self.plan(x, w, margin, cov, forecast, flow)
        elapsed = time.perf_counter() - t0
        late = self.deadline is not None and elapsed > self.deadline
        fallback = None if plan.found else (plan.cause or FallbackCause.SOLVER_ERROR, plan.detail)
        if fallback is None and late and self.realtime:
            fallback = (FallbackCause.DEADLINE,
                        f"deadline missed ({1e3 * elapsed:.1f} ms > {1e3 * (self.deadline or 0.0):.1f} ms)")
        record, shielded = None, {}
        if fallback is None and plan.u is not None:
            F = np.clip(plan.u[0], self.u_min, self.u_max)
            self.ladder.accept(plan.u)
            self._forget_shield()
            if self.shield_answers:  # the certificate's stored plan follows the answers (fallback.shield_answer)
                F, shielded = shield_answer(self.fallback_shield, x, w, F, plan.u, cov, traffic)
        else:
            cause, detail = fallback or (FallbackCause.SOLVER_ERROR, "no input sequence")
            F, record = self._fall_back(x, w, cause, detail, cov, traffic)
        self.commit(x, F)
        step_time = time.perf_counter() - t0
        late = self.deadline is not None and step_time > self.deadline  # the whole step, the shield's time too
        info = StepInfo(status=plan.status, step_time=step_time, binding=plan.binding,
                        binding_value=plan.binding_value, slack_max=plan.slack_max if plan.found else 0.0,
                        fallback=record, deadline_miss=late, plan_u=plan.u, plan_x=plan.x,
                        extras={**plan.extras, **shielded, "margin_max": float(np.max(margin, initial=0.0))})
        return F, info

    def _brake(self, x: np.ndarray, w: np.ndarray, thrust: float, why: str, t0: float
               ) -> tuple[np.ndarray, StepInfo]:
        """The braking rung for an implausible estimate, computed on the estimate clipped to the bounds."""
        x_c, w_c = limits.clip_estimate(x, w, thrust)
        F = braking_action(self.model, x_c, w_c, self.u_min, self.u_max)
        self.ladder.reset()  # the last plan was made for a state this estimate contradicts
        if self.fallback_shield is not None:  # and so was the shield's
            self.fallback_shield.reset()
        record = Fallback("brake", FallbackCause.IMPLAUSIBLE_INPUT, why)
        self._announce(record)
        self.commit(x_c, F)
        return F, StepInfo(status=SolveStatus.SKIPPED, step_time=time.perf_counter() - t0, fallback=record)
