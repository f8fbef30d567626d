r"""The tracking MPC (``mpc``) and the non-robust MPC-DCBF (``mpc-cbf``): the controller around an NLP.

:class:`MpcController` runs one :class:`~asv_safety.control.nlp.NlpProblem` per
step: it asks its reference for the states to track, warm-starts from the
shifted previous solution, retries once from a cold start when the warm solve
fails, and remembers the applied input (the next step's input increment is
taken against it). The rmpc modes run the same controller around their own
problem (:mod:`asv_safety.control.rmpc`); ``filter`` uses it as its nominal.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import numpy as np

from ..barriers import BarrierSet
from ..margins import largest_position_sigma
from ..model import CyberShipII
from ..traffic_forecast import TrafficForecast, TrafficModel
from .base import FallbackCause, FlowPrediction, Plan, PredictiveController, SafetyShield, real_array
from .nlp import MpcResult, NlpProblem
from .ocp import BarrierKind, ControllerConfig, OcpBuilder

__all__ = ["MpcController", "build_tracking_problem"]


def build_tracking_problem(model: CyberShipII, barriers: BarrierSet, config: ControllerConfig, barrier: BarrierKind,
                           name: str, max_wall_time: float | None = None, n_traffic: int = 0) -> NlpProblem:
    """The tracking OCP with the nominal cost and the given barrier kind (with rows for ``n_traffic``
    traffic vessels unless the kind is ``none``), built once.
    """
    builder = OcpBuilder(model, barriers, config, barrier, n_traffic)
    solver = config.nlp_solver(constrained=barrier is not BarrierKind.NONE)
    return builder.build(builder.nominal_cost(), f"{name.replace('-', '_')}_nlp", solver, max_wall_time)


class MpcController(PredictiveController):
    """A predictive controller that solves one NLP per step.

    Parameters
    ----------
    mode : str
        ``"mpc"``, ``"mpc-cbf"``, ``"rmpc-hard"`` or ``"rmpc-cbf"``.
    model : CyberShipII
    barriers : BarrierSet
    reference : callable
        ``reference(x_hat) -> ndarray (N+1, 6)``, with a ``reset()`` method.
    config : ControllerConfig
    problem : NlpProblem
        The OCP, built once.
    kappa : float
        Barrier tightening in position standard deviations.
    deadline : float or None
        Wall-time deadline of a step (s).
    realtime : bool
        Enforce it (discard late answers).
    traffic : TrafficModel, optional
        The traffic its problem has rows for.
    fallback_shield : SafetyShield, optional
        What the fallback ladder's input passes through (``controller.fallback = "shield"``).
    shield_answers : bool
        The optimizer's answers pass through it too (``controller.shield = "always"``).
    """

    def __init__(self, mode: str, model: CyberShipII, barriers: BarrierSet,
                 reference: Callable[[np.ndarray], np.ndarray], config: ControllerConfig, problem: NlpProblem,
                 kappa: float = 0.0, deadline: float | None = None, realtime: bool = False,
                 traffic: TrafficModel | None = None, fallback_shield: SafetyShield | None = None,
                 shield_answers: bool = False) -> None:
        super().__init__(mode, model, barriers, config.dt, config.u_min, config.u_max, kappa, deadline,
                         realtime, traffic, fallback_shield, shield_answers)
        self.reference = reference
        self.problem = problem
        self.N = config.horizon
        self.flow_model = config.flow_model
        self.reset()

    def reset(self) -> None:
        """Forget warm starts, the previous input and the reference progress."""
        super().reset()
        self.problem.reset()
        self._prev: tuple[np.ndarray, float] | None = None
        if hasattr(self.reference, "reset"):
            self.reference.reset()

    def optimize(self, x: np.ndarray, w: np.ndarray, margin: np.ndarray | None = None,
                 forecast: TrafficForecast | None = None, cov: np.ndarray | None = None,
                 flow: FlowPrediction | None = None) -> MpcResult:
        """Reference, warm start and solve for the current estimate (no fallback).

        With ``flow_model = "none"`` the problem predicts with zero flow whatever the estimate; with
        ``"prediction"`` and a ``flow`` (``positions (K, 2) -> flows (K, 2)``), with that flow at the
        positions of the warm start. The traffic's rows keep ``kappa`` standard deviations of the
        position estimate (its largest axis) on top of the forecast's margins.
        """
        extra = 0.0 if forecast is None else self.kappa * largest_position_sigma(cov)
        w = w if self.flow_model != "none" else np.zeros_like(w)
        ahead = None  # also on the cold retry below: the flow at the warm start's positions is the best guess
        if self.flow_model == "prediction" and flow is not None:
            ahead = real_array("flow prediction", flow(self.problem.predicted_positions(x, w)), (self.N, 2))
        solve = functools.partial(self.problem.solve, forecast=forecast, traffic_margin=extra, flow_ahead=ahead)
        ref = self.reference(x, forecast) if getattr(self.reference, "gives_way", False) else self.reference(x)
        # at start-up the thrusters are taken to hold the previous "net" input u~ = 0 against the flow
        F_prev, psi_prev = self._prev if self._prev is not None else (self.model.thrust_equivalent(x[2], w), x[2])
        warm = self.problem.has_warm_start
        res = solve(x, w, ref, F_prev, psi_prev, margin)
        if not res.found and warm:
            # One cold retry: a stale warm start is the usual cause of a failed re-solve.
            cold = solve(x, w, ref, F_prev, psi_prev, margin, warm=False)
            if cold.found:
                res = cold
        return res

    def plan(self, x: np.ndarray, w: np.ndarray, margin: np.ndarray, cov: np.ndarray | None = None,
             forecast: TrafficForecast | None = None, flow: FlowPrediction | None = None) -> Plan:
        """One NLP solve as a :class:`Plan`, with its tightest barrier constraint."""
        res = self.optimize(x, w, margin, forecast, cov, flow)
        names = self.barriers.names + ([] if forecast is None else forecast.names)
        binding, value = _binding(names, res.constraint_values)
        return Plan(u=res.u, x=res.x, status=res.status, found=res.found,
                    cause=None if res.found else FallbackCause.of(res.status),
                    detail=f"{self.problem.solver_name}: {res.native_status or res.status.value}",
                    binding=binding, binding_value=value,
                    extras={"iterations": res.iterations, "nlp_time": res.solve_time, "cost": res.cost})

    def commit(self, x: np.ndarray, F: np.ndarray) -> None:
        """Remember the input actually applied (the next step's ``du`` is taken against it)."""
        self._prev = (np.array(F, dtype=float), float(x[2]))


def _binding(names: list[str], values: np.ndarray) -> tuple[str | None, float]:
    """The barrier with the smallest residual over the plan."""
    if values.size == 0:
        return None, float("nan")
    k, i = np.unravel_index(int(np.argmin(values)), values.shape)
    return names[i], float(values[k, i])
