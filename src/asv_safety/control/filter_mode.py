"""Mode ``filter``: the nominal tracking MPC proposes, the robust certificate disposes.

A step solves the nominal MPC (or, when it fails, takes the certified plan's
free inputs shifted by one step), certifies the sequence with
:class:`~asv_safety.control.certify.RobustCbfFilter`, linearized first at the
shifted previous certified plan and its hold point (the candidate that the
certificate keeps feasible), and applies its first input. When no certified
answer exists, the fallback is the certified backup itself: the hold policy
towards the last certified hold point, in feedback at the current state; braking
only before any plan was certified.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .base import FallbackCause, Plan, PredictiveController, StepInfo, real_array
from .certify import FilterResult, RobustCbfFilter
from .mpc import MpcController

__all__ = ["FilterController", "Shield"]


class FilterController(PredictiveController):
    """Nominal tracking MPC, then :class:`RobustCbfFilter`.

    Parameters
    ----------
    nominal : MpcController
        The ``mpc`` controller whose plan is filtered (its own fallback ladder is not used).
    safety_filter : RobustCbfFilter
    deadline : float or None
        Wall-time deadline of a step (s).
    realtime : bool
        Enforce it (discard late answers).
    """

    def __init__(self, nominal: MpcController, safety_filter: RobustCbfFilter, deadline: float | None = None,
                 realtime: bool = False) -> None:
        super().__init__("filter", nominal.model, safety_filter.barriers, nominal.dt, nominal.u_min, nominal.u_max,
                         safety_filter.kappa, deadline, realtime)
        self.nominal = nominal
        self.filter = safety_filter
        self.last_result: FilterResult | None = None
        """The certificate's full result of the latest step (QP, rows, slack), for diagnostics."""
        self._desired: np.ndarray | None = None  # set only during a shield() step
        self._certified: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # (V, tail, p*) last certified

    def reset(self) -> None:
        """Forget the nominal's warm start, the certified plan and the last result."""
        super().reset()
        self.nominal.reset()
        self.last_result = None
        self._certified = None

    def margins(self, x: np.ndarray, cov: np.ndarray | None) -> np.ndarray:
        """The least clearance for every barrier (the estimate's error is covered inside the rows)."""
        return np.full(len(self.barriers), self.filter.settings.min_margin)

    def fallback(self, x: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, str]:
        """The certified backup (hold at the last certified hold point), else braking."""
        if self._certified is not None:
            return np.asarray(self.filter.law.force(x, self._certified[2], vane=False), dtype=float), "backup"
        return self.ladder.fallback(x, w)

    def _candidate(self, x: np.ndarray, U_nom: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Where to linearize: the shifted certified plan and its hold point, else the nominal stopping."""
        if self._certified is not None:
            V, tail, p_star = self._certified
            return np.vstack([V[1:], tail[:1]]), p_star
        c, s = np.cos(x[2]), np.sin(x[2])
        velocity = np.array([c * x[3] - s * x[4], s * x[3] + c * x[4]])
        return U_nom, x[:2] + 1.5 * velocity  # about where braking from this speed ends

    def shield(self, x_hat: Any, w_hat: Any, u_desired: Any, position_cov: Any = None, state_cov: Any = None
               ) -> tuple[np.ndarray, StepInfo]:
        """Certify ONE desired input from any source (a policy, a joystick, a PID) instead of the nominal MPC.

        The desired input, held over the horizon, is the sequence the certificate stays closest
        to; the step is otherwise the controller's own (checks, margins, fallback).

        Parameters
        ----------
        x_hat : array_like, shape (6,)
        w_hat : array_like, shape (2,)
        u_desired : array_like, shape (3,)
            Thrust wanted over the next period (N); clipped to the bounds.
        position_cov : array_like, shape (2, 2), optional
        state_cov : array_like, shape (6, 6), optional

        Returns
        -------
        F : ndarray, shape (3,)
            The safe thrust (equal to ``u_desired`` when that is safe).
        info : StepInfo
            ``extras["modified"]`` tells how far it had to move.
        """
        self._desired = np.clip(real_array("u_desired", u_desired, (3,)), self.u_min, self.u_max)
        try:
            return self.step(x_hat, w_hat, position_cov, state_cov)
        finally:
            self._desired = None

    def _nominal(self, x: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, str, Any]:
        N = self.filter.N
        if self._desired is not None:
            return np.tile(self._desired, (N, 1)), "desired", None
        nom = self.nominal.optimize(x, w)
        if nom.found:
            U = nom.u[:N] if len(nom.u) >= N else np.vstack([nom.u, np.repeat(nom.u[-1:], N - len(nom.u), axis=0)])
            return U, "mpc", nom
        if self._certified is not None:
            return self._candidate(x, np.zeros((N, 3)))[0], "shifted-plan", nom
        return np.zeros((N, 3)), "zero", nom

    def plan(self, x: np.ndarray, w: np.ndarray, margin: np.ndarray, cov: np.ndarray | None = None) -> Plan:
        """Nominal plan (or the shielded desired input), then its certificate."""
        U_nom, source, nom = self._nominal(x, w)
        U_lin, p_lin = self._candidate(x, U_nom)
        fr = self.filter.certify(x, U_nom, w, margin, U_lin=U_lin, p_lin=p_lin, cov=cov)
        self.last_result = fr
        if fr.found:
            self._certified = (fr.u.copy(), fr.u_tail.copy(), fr.p_star.copy())
        elif self._certified is not None:  # the stored plan ages by one step
            V, tail, p_star = self._certified
            self._certified = (np.vstack([V[1:], tail[:1]]), np.vstack([tail[1:], tail[-1:]]), p_star)
        return Plan(u=np.vstack([fr.u, fr.u_tail]), x=fr.x, status=fr.status, found=fr.found,
                    cause=None if fr.found else FallbackCause.of(fr.status), detail=fr.detail,
                    binding=fr.binding, binding_value=fr.binding_residual, slack_max=fr.slack,
                    extras={"nominal_u": U_nom[0].copy(), "nominal_status": "-" if nom is None else nom.status.value,
                            "nominal_source": source, "rung": fr.rung, "binding_kind": fr.binding_kind,
                            "binding_vertex": fr.binding_vertex, "binding_step": fr.binding_step,
                            "modified": fr.modified, "p_star": fr.p_star.copy(),
                            "nlp_time": 0.0 if nom is None else nom.solve_time,
                            "qp_data_time": fr.data_time, "qp_solve_time": fr.solve_time,
                            "rows": len(fr.rows.b), "rows_dropped": fr.rows.dropped})

    def commit(self, x: np.ndarray, F: np.ndarray) -> None:
        """The nominal MPC takes its next input increment against the applied input."""
        self.nominal.commit(x, F)


class Shield:
    """A safety shield for any policy: ``filter(x_hat, w_hat, u_desired) -> (F, info)``.

    Built by :func:`asv_safety.shield`; it runs the ``filter`` mode's certificate on the
    desired input instead of the nominal MPC's plan.

    Parameters
    ----------
    controller : FilterController
    """

    def __init__(self, controller: FilterController) -> None:
        self.controller = controller
        self.dt = controller.dt

    def __repr__(self) -> str:
        return f"Shield({self.controller.filter!r})"

    def filter(self, x_hat: Any, w_hat: Any, u_desired: Any, position_cov: Any = None, state_cov: Any = None
               ) -> tuple[np.ndarray, StepInfo]:
        """The safe thrust nearest ``u_desired`` (see :meth:`FilterController.shield`)."""
        return self.controller.shield(x_hat, w_hat, u_desired, position_cov, state_cov)

    def reset(self) -> None:
        """Forget the certified plan (start of a new episode)."""
        self.controller.reset()
