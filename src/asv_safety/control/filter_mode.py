"""Mode ``filter``: the nominal tracking MPC proposes, the robust certificate disposes.

A step solves the nominal MPC (or, when it fails, takes the certified plan's
free inputs shifted by one step), certifies the sequence with
:class:`~asv_safety.control.certify.RobustCbfFilter`, linearized first at the
shifted previous certified plan and its hold point (the candidate that the
certificate keeps feasible), and applies its first input. When no certified
answer exists, the fallback is the certified backup itself: the hold policy
towards the last certified hold point, in feedback at the current state, once
checked again against the present estimate and traffic (the shifted plan, else the
certified plan's own feedback policy continued; when neither keeps clear, the
relaxed answer or stopping here, whichever keeps more); braking only before any
plan was certified.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import numpy as np

from ..model import wrap_angle
from ..planning import Route
from ..traffic import SharedPlan
from ..traffic_forecast import TrafficForecast, TrafficModel
from .ancillary import continued, policy_poses
from .backup import StopPlanner
from .base import FallbackCause, FlowPrediction, Plan, PredictiveController, StepInfo, real_array
from .certify import FilterResult, RobustCbfFilter
from .mpc import MpcController
from .nonlinear_check import check_flows, corner_rollouts, plan_clearance
from .rollout import Tail

__all__ = ["JUMP", "RECHECK_TOL", "FilterController", "Shield"]

RECHECK_TOL = 1e-2
"""A stored plan re-checked when no new one is certified is kept while it violates no hull clearance by more
than this (m), on the nonlinear model: the linearization error a certified plan's later rows may carry."""

JUMP = (0.5, 0.5)
"""A stored certified plan is dropped when the estimate lands farther than this (m, rad) from where the
plan put the vessel one step before (a jump of the estimate, or a call for another state): the plan
certifies nothing for a state it was not made for, and the fallback is then braking."""


def _jumped(x: np.ndarray, expected: np.ndarray) -> bool:
    """The estimate ``x`` is more than :data:`JUMP` from the expected state (position, heading)."""
    e = np.asarray(x, dtype=float) - expected
    return bool(np.hypot(e[0], e[1]) > JUMP[0] or abs(wrap_angle(e[2])) > JUMP[1])


def _over_horizon(U: np.ndarray, N: int) -> np.ndarray:
    """An input sequence (k, 3) cut or extended (its last input held) to ``N`` steps."""
    return U[:N] if len(U) >= N else np.vstack([U, np.repeat(U[-1:], N - len(U), axis=0)])


@dataclasses.dataclass(frozen=True)
class _Policy:
    """A certified plan as the feedback policy it was certified as: its free inputs ``V`` (N, 3) around the
    nominal ``Xbar`` (N+1, 6; ``None`` without ancillary feedback), its stopping ``tail`` with the
    feedforward ``w_ff``, ``age`` steps after it was made.
    """

    V: np.ndarray
    Xbar: np.ndarray | None
    tail: Tail
    w_ff: np.ndarray
    age: int

    def older(self) -> _Policy:
        """The same policy one step later."""
        return dataclasses.replace(self, age=self.age + 1)

    def poses(self, f: RobustCbfFilter, x: np.ndarray, flows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Its poses from ``x`` one step after ``age`` (:func:`policy_poses`) and its input there: while its
        free inputs last, only the steps its certificate checked (its ``N + M`` steps and the settling hold,
        less those gone by), since each later step of the rollout holds the hold point longer than the
        certificate's check did.
        """
        a = self.age + 1
        poses, u0 = policy_poses(f.law, f.open_loop.step, x, self.V, self.Xbar, self.tail, a, flows, self.w_ff,
                                 f.rollouts.settle)
        return (poses[:, : poses.shape[1] - a] if a < len(self.V) else poses), u0


class FilterController(PredictiveController):
    """Nominal tracking MPC, then :class:`RobustCbfFilter`.

    Parameters
    ----------
    nominal : MpcController
        The ``mpc`` controller whose plan is filtered (its own fallback ladder is not used).
    safety_filter : RobustCbfFilter
    stops : StopPlanner
        Where along the route a plan may stop.
    deadline : float or None
        Wall-time deadline of a step (s).
    realtime : bool
        Enforce it (discard late answers).
    traffic : TrafficModel, optional
        The traffic it is built for (its forecast enters the certificate's rows).
    """

    def __init__(self, nominal: MpcController, safety_filter: RobustCbfFilter, stops: StopPlanner,
                 deadline: float | None = None, realtime: bool = False, traffic: TrafficModel | None = None) -> None:
        super().__init__("filter", nominal.model, safety_filter.barriers, nominal.dt, nominal.u_min, nominal.u_max,
                         safety_filter.kappa, deadline, realtime, traffic)
        self.nominal = nominal
        self.filter = safety_filter
        self.stops = self._planned_stops = stops
        self.route_source: Callable[[], Route | None] | None = None
        """Where the route its stops follow comes from (by default its nominal's reference; a shield of another
        mode is given that mode's)."""
        self.last_result: FilterResult | None = None
        """The certificate's full result of the latest step (QP, rows, slack), for diagnostics."""
        self._desired: np.ndarray | None = None  # set only during a shield() step
        self._stored: tuple[np.ndarray, Tail] | None = None  # (V, reference): the plan the fallback continues
        self._provenance = "backup"  # where it comes from: "backup" (certified), "relaxed-plan", "stop-here"
        self._backup: np.ndarray | None = None  # the stored plan's next input, when this step has no new one
        self._expected: np.ndarray | None = None  # where the stored plan puts the vessel at the next step
        self._xbar: np.ndarray | None = None  # the stored plan's nominal states (its feedback's, with ancillary)
        self._extras: dict[str, Any] = {}  # the latest plan's report (its "modified" follows the applied input)
        self._made: tuple[np.ndarray, np.ndarray] | None = None  # the state and flow estimate the stored plan is from
        self._checked = True  # the stored plan is trusted (certified, or its re-check within RECHECK_TOL)
        self._policy: _Policy | None = None  # the last certified plan as the policy it was certified as, and its age

    def reset(self) -> None:
        """Forget the nominal's warm start, the certified plan and the last result."""
        super().reset()
        self.nominal.reset()
        self.stops = self._planned_stops
        self.last_result = None
        self._stored = None
        self._backup = None
        self._provenance = "backup"
        self._checked = True
        self._expected = self._xbar = self._made = self._policy = None

    def shared_plan(self, applied: np.ndarray) -> SharedPlan | None:
        r"""The plan this controller is committed to, as it tells the other vessels of a fleet.

        The stored plan (the latest certified one, or the fallback's) rolled out on the nonlinear
        model from the state it was made from, under every corner of the disturbance set and its
        centre: the points are the centre's rollout, the spread the largest distance of a corner's
        rollout from it. The plan ends at rest at its hold point, which the vessel then keeps.

        Parameters
        ----------
        applied : ndarray, shape (3,)
            The input this step applied. ``None`` is returned when it is not the stored plan's first
            input (braking an implausible estimate, a late answer discarded), and before any plan.
        """
        if self._stored is None or self._made is None:
            return None
        (x, w), (V, tail), f = self._made, self._stored, self.filter
        if np.max(np.abs(np.asarray(applied, dtype=float) - V[0])) > 1e-9:
            return None
        P = corner_rollouts(f.rollouts, f.disturbance, x, V, tail, w)[:, : f.N + f.M, :2]  # the hold it keeps
        spread = np.linalg.norm(P[:-1] - P[-1][None], axis=-1).max(axis=0)
        return SharedPlan(self.dt, np.vstack([x[None, :2], P[-1]]), np.concatenate([[0.0], spread]))

    def margins(self, x: np.ndarray, cov: np.ndarray | None) -> np.ndarray:
        """The least clearance for every barrier (the estimate's error is covered inside the rows)."""
        return np.full(len(self.barriers), self.filter.settings.min_margin)

    def fallback(self, x: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, str]:
        """The stored plan's next input (see :meth:`_safest`), else braking."""
        if self._backup is not None:
            F, rung, self._backup = self._backup, self._provenance, None
        else:
            F, rung = self.ladder.fallback(x, w)
        if "nominal_u" in self._extras:  # what was applied, not the uncertified answer
            self._extras["modified"] = float(np.max(np.abs(np.asarray(F) - self._extras["nominal_u"])))
        return F, rung

    def _candidate(self, x: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, Tail]:
        """The last certified plan from where the vessel is, else stopping from here with the stopping policy.

        Its later free inputs, then its stopping policy in feedback with the plan's own feedforward
        (so the flow met since is answered the way the certificate assumed): the plan the
        certificate keeps feasible.
        """
        if self._stored is not None:
            V, tail = self._stored
            if self._xbar is not None:  # the plan's free steps in feedback around its own nominal
                rest, xk = continued(self.filter.law, self.filter.open_loop.step, x, V[1:], self._xbar[1:], w)
                V = np.vstack([V[:1], rest])
            else:
                xk = self.filter.open_loop.final(x, V[1:], w)
            w_ff = w if tail.w_ff is None else tail.w_ff
            u_next = self.filter.law.track(xk, tail.ref[0], w_ff=w_ff)
            return np.vstack([V[1:], np.asarray(u_next, dtype=float)[None, :]]), tail.shifted()
        return self.filter.stop_here(x, w)

    def shield(self, x_hat: Any, w_hat: Any, u_desired: Any, position_cov: Any = None, state_cov: Any = None,
               traffic: Any = None) -> tuple[np.ndarray, StepInfo]:
        """Certify a desired input from any source (a policy, a joystick, a PID) instead of the nominal MPC.

        The desired input held over the horizon (or a desired sequence, cut to the certificate's
        free steps or its last input held beyond its end) is the sequence the certificate stays
        closest to; the step is otherwise the controller's own (checks, margins, fallback).

        Parameters
        ----------
        x_hat : array_like, shape (6,)
        w_hat : array_like, shape (2,)
        u_desired : array_like, shape (3,) or (k, 3)
            Thrust wanted over the next period (N), or over the next ``k >= 1`` periods (another
            controller's plan); clipped to the bounds.
        position_cov : array_like, shape (2, 2), optional
        state_cov : array_like, shape (6, 6), optional
        traffic : TrafficObservation, optional
            The traffic now (required when the scenario has traffic).

        Returns
        -------
        F : ndarray, shape (3,)
            The safe thrust (equal to the first desired input when that is safe).
        info : StepInfo
            ``extras["modified"]`` tells how far it had to move.
        """
        try:
            shape = np.shape(u_desired)
        except ValueError:  # ragged: real_array names the argument
            shape = ()
        shape = (shape[0], 3) if len(shape) == 2 and shape[0] >= 1 else (3,)
        self._desired = np.clip(real_array("u_desired", u_desired, shape), self.u_min, self.u_max)
        try:
            return self.step(x_hat, w_hat, position_cov, state_cov, traffic)
        finally:
            self._desired = None

    def _nominal(self, x: np.ndarray, w: np.ndarray, forecast: TrafficForecast | None,
                 flow: FlowPrediction | None, candidate: Callable[[], tuple[np.ndarray, Tail]]
                 ) -> tuple[np.ndarray, str, Any]:
        if self._desired is not None:
            return _over_horizon(np.atleast_2d(self._desired), self.filter.N), "desired", None
        nom = self.nominal.optimize(x, w, forecast=forecast, flow=flow)
        if nom.found:
            return _over_horizon(nom.u, self.filter.N), "mpc", nom
        return candidate()[0], "shifted-plan", nom

    def plan(self, x: np.ndarray, w: np.ndarray, margin: np.ndarray, cov: np.ndarray | None = None,
             forecast: TrafficForecast | None = None, flow: FlowPrediction | None = None) -> Plan:
        """Nominal plan (or the shielded desired input), then its certificate."""
        if self._expected is not None and _jumped(x, self._expected):
            self._stored = self._backup = self._policy = None  # a plan made for another state certifies nothing here
        # the shifted candidate, built once and only when a step needs it: most certify the nominal
        candidate = functools.cache(functools.partial(self._candidate, x, w))
        U_nom, source, nom = self._nominal(x, w, forecast, flow, candidate)
        route_of = self.route_source
        route = route_of() if route_of is not None else getattr(self.nominal.reference, "route", None)
        if route is not None and route is not self.stops.source:  # the reference re-planned: stop along its route
            self.stops = self.stops.along(route)
        stop = functools.partial(self.stops.tail, forecast=forecast, tau=self.dt * (self.filter.N + self.filter.M),
                                 w_hat=w)
        # a relaxed answer or a stop the fallback chose was never checked on the nonlinear model (``checked``)
        fr = self.filter.certify(x, U_nom, w, margin, cov=cov, candidate=None if self._stored is None else candidate,
                                 stop=stop, forecast=forecast, checked=self._provenance == "backup" and self._checked)
        self.last_result = fr
        # a plan that is not certified is applied only while no certified one exists: else the last
        # certified plan continues (the fallback), which is what makes the certificate recursive
        found = fr.rung == "hard" or (fr.found and self._stored is None)
        self._expected = None
        detail = fr.detail or f"no certified plan ({fr.rung} rung)"
        if fr.rung == "hard":  # the shifted plan as it is continues the policy it was certified as
            self._store(x, w, (fr.u.copy(), fr.tail), "backup", policy=not fr.linear_only)
        elif self._stored is not None:
            plan, rung, why, checked = self._safest(x, w, candidate(), fr, forecast)
            self._store(x, w, plan, rung, fallback=True, checked=checked)
            detail = why or detail
        cause = None if found else (FallbackCause.INFEASIBLE if fr.found else FallbackCause.of(fr.status))
        self._extras = extras = self._report(fr, U_nom, source, nom)
        return Plan(u=np.vstack([fr.u, fr.u_tail]), x=fr.x, status=fr.status, found=found, cause=cause,
                    detail=detail, binding=fr.binding, binding_value=fr.binding_residual, slack_max=fr.slack,
                    extras=extras)

    def _store(self, x: np.ndarray, w: np.ndarray, plan: tuple[np.ndarray, Tail], rung: str,
               fallback: bool = False, checked: bool = True, policy: bool = True) -> None:
        """Keep ``plan`` (free inputs from now, its stopping reference) as the next step's candidate.

        ``rung`` says where it comes from (``"backup"``: a certified plan, continued); with
        ``fallback``, its first input is also this step's fallback; ``checked``: it may be applied
        as it is without a new nonlinear check (certified, or its re-check within
        :data:`RECHECK_TOL`). A new certified plan is also kept as its policy (:func:`policy_poses`),
        unless ``policy`` is false: the shifted plan certified as it is, for its linear rows alone,
        continues the policy of the plan it was shifted from, the last one checked on the nonlinear model.
        """
        self._stored, self._provenance, self._checked = plan, rung, checked
        self._made = (np.asarray(x, dtype=float).copy(), np.asarray(w, dtype=float).copy())
        self._backup = plan[0][0].copy() if fallback else None
        if self.filter.ancillary:
            self._xbar = self.filter.open_loop.states(x, plan[0], w)
            self._expected = self._xbar[1]
        else:
            self._expected = self.filter.open_loop.step(x, plan[0][0], w)
        if not fallback and policy:
            tail = plan[1]
            self._policy = _Policy(plan[0].copy(), self._xbar, tail, w if tail.w_ff is None else tail.w_ff, 0)
        elif rung == "backup" and self._policy is not None:
            self._policy = self._policy.older()
        else:
            self._policy = None

    def _safest(self, x: np.ndarray, w: np.ndarray, candidate: tuple[np.ndarray, Tail], fr: FilterResult,
                forecast: TrafficForecast | None) -> tuple[tuple[np.ndarray, Tail], str, str | None, bool]:
        """The fallback plan of a step with no certified answer, its rung, why it replaced the stored one, and
        whether it held on the nonlinear model.

        The stored plan continued while it keeps every hull clearance, to within :data:`RECHECK_TOL`,
        on the nonlinear model under every corner of the box, from the present estimate and against
        the present traffic forecast (its hold too, for the forecast's hold time). When the shifted
        plan does not, but the last certified plan's own policy, continued from here, does
        (:func:`policy_poses`: the shift holds the stopping policy's first step as a feedforward
        input, which loses what the saturating policy keeps), the policy's input is applied, rung
        ``"backup"``. New information can break both (a vessel at rest that leaves, an estimate that
        moved more than its covariance said): then, of that plan, the relaxed answer
        (``"relaxed-plan"``) and stopping here (``"stop-here"``), the one whose least clearance is largest.
        """
        f = self.filter
        tau = self.dt * (f.N + f.M)

        def held(tail: Tail) -> float:  # the hold point against the traffic, for the forecast's hold time
            if forecast is None or not len(forecast):
                return float("inf")
            return float(forecast.hull_distances(f.barriers.hull, tail.p_star[None, :], tail.ref[-1:, 4], tau,
                                                 hold=True)[0].min())

        def clearance(plan: tuple[np.ndarray, Tail]) -> float:
            return min(f.clearance(x, plan[0], plan[1], forecast, w), held(plan[1]))

        kept = clearance(candidate)
        if kept >= -RECHECK_TOL:
            return candidate, self._provenance, None, True
        if self._provenance == "backup" and self._policy is not None:  # the certified policy itself, continued
            poses, u0 = self._policy.poses(f, x, check_flows(f.disturbance))
            K = poses.shape[1] - f.rollouts.settle  # the plan's steps, then the hold it settles in
            policy = min(plan_clearance(f.barriers, poses, K, forecast, self.dt), held(self._policy.tail))
            if policy >= -RECHECK_TOL:  # stored with it, the shifted plan is the next linearization, unchecked
                why = f"the shifted plan no longer keeps clear ({kept:.3f} m); its policy keeps {policy:.3f} m"
                return (np.vstack([u0, candidate[0][1:]]), candidate[1]), "backup", why, False
        options = [(kept, 2, candidate, self._provenance)]
        if fr.found:
            options.append((clearance((fr.u, fr.tail)), 1, (fr.u.copy(), fr.tail), "relaxed-plan"))
        V_here, tail_here = f.stop_here(x, w)
        here = (V_here, tail_here.with_feedforward(w))
        options.append((clearance(here), 0, here, "stop-here"))
        best, _, plan, rung = max(options, key=lambda o: (o[0], o[1]))
        return plan, rung, f"the stored plan no longer keeps clear ({kept:.3f} m); {rung} keeps {best:.3f} m", False

    @staticmethod
    def _report(fr: FilterResult, U_nom: np.ndarray, source: str, nom: Any) -> dict[str, Any]:
        """The step's extras: the nominal, the rung, the binding row, how far the input moved, the timings."""
        return {"nominal_u": U_nom[0].copy(), "nominal_status": "-" if nom is None else nom.status.value,
                "nominal_source": source, "rung": fr.rung, "binding_kind": fr.binding_kind,
                "binding_vertex": fr.binding_vertex, "binding_step": fr.binding_step,
                "modified": fr.modified, "p_star": fr.p_star.copy(),
                "nlp_time": 0.0 if nom is None else nom.solve_time,
                "qp_data_time": fr.data_time, "qp_solve_time": fr.solve_time,
                "rows": len(fr.rows.b), "rows_dropped": fr.rows.dropped}

    def commit(self, x: np.ndarray, F: np.ndarray) -> None:
        """The nominal MPC takes its next input increment against the applied input."""
        self.nominal.commit(x, F)


class Shield:
    """A safety shield for any policy: ``filter(x_hat, w_hat, u_desired) -> (F, info)``.

    Built by :func:`asv_safety.shield`; it runs the ``filter`` mode's certificate on the
    desired input instead of the nominal MPC's plan. Between calls it keeps the last certified
    plan, whose next input is the fallback when no new plan is certified (once checked again against
    the present state and traffic, see :meth:`FilterController._safest`). A state more than
    :data:`JUMP` from where that plan put the vessel drops it (the fallback is then braking); call
    :meth:`reset` at the start of each episode all the same.

    Parameters
    ----------
    controller : FilterController
    """

    def __init__(self, controller: FilterController) -> None:
        self.controller = controller
        self.dt = controller.dt

    def __repr__(self) -> str:
        return f"Shield({self.controller.filter!r})"

    def filter(self, x_hat: Any, w_hat: Any, u_desired: Any, position_cov: Any = None, state_cov: Any = None,
               traffic: Any = None) -> tuple[np.ndarray, StepInfo]:
        """The safe thrust nearest ``u_desired`` (see :meth:`FilterController.shield`)."""
        return self.controller.shield(x_hat, w_hat, u_desired, position_cov, state_cov, traffic)

    def reset(self) -> None:
        """Forget the certified plan (start of a new episode)."""
        self.controller.reset()
