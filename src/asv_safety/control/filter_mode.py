"""Mode ``filter``: the nominal tracking MPC proposes, the robust CBF certificate disposes.

A step solves the nominal MPC (or, when it fails, takes the shifted previous
certified plan padded with braking), certifies the sequence with
:class:`~asv_safety.control.certify.RobustCbfFilter`, linearized first at the
rest of the last certified plan, and applies its first input. When the QP
itself cannot be solved, the one control step of
:class:`~asv_safety.control.base.PredictiveController` applies the shifted
previous *certified* plan, then brakes.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..barriers import distance_margins
from .base import FallbackCause, Plan, PredictiveController, StepInfo, real_array, tightening
from .certify import FilterResult, RobustCbfFilter
from .fallback import braking_action
from .mpc import MpcController

__all__ = ["FilterController", "Shield"]


class FilterController(PredictiveController):
    """Nominal tracking MPC, then :class:`RobustCbfFilter`.

    Parameters
    ----------
    nominal : MpcController
        The ``mpc`` controller whose plan is filtered (its own fallback ladder is not used).
    safety_filter : RobustCbfFilter
    kappa : float
        Barrier tightening in position standard deviations (used with ``position_cov``).
    deadline : float or None
        Wall-time deadline of a step (s).
    realtime : bool
        Enforce it (discard late answers).
    """

    def __init__(self, nominal: MpcController, safety_filter: RobustCbfFilter, kappa: float = 0.0,
                 deadline: float | None = None, realtime: bool = False) -> None:
        super().__init__("filter", nominal.model, safety_filter.barriers, nominal.dt, nominal.u_min, nominal.u_max,
                         kappa, deadline, realtime)
        self.nominal = nominal
        self.filter = safety_filter
        self.min_margin = safety_filter.settings.min_margin
        """Least margin, as a clearance (m), also with an exact state (see :func:`distance_margins`)."""
        self.last_result: FilterResult | None = None
        """The filter's full result of the latest step (QP, rows, slack), for diagnostics."""
        self._desired: np.ndarray | None = None  # set only during a shield() step

    def reset(self) -> None:
        """Forget the nominal's warm start, the certified plan and the last result."""
        super().reset()
        self.nominal.reset()
        self.last_result = None

    def margins(self, x: np.ndarray, position_cov: np.ndarray | None) -> np.ndarray:
        """The larger of the estimate's tightening and the least clearance, barrier by barrier."""
        return np.maximum(tightening(self.barriers, x, position_cov, self.kappa),
                          distance_margins(self.barriers, x[:2], self.min_margin))

    def _nominal_sequence(self, res_u: np.ndarray) -> np.ndarray:
        Nf, N = self.filter.N, len(res_u)
        if Nf <= N:
            return res_u[:Nf]
        return np.vstack([res_u, np.repeat(res_u[-1:], Nf - N, axis=0)])

    def _shifted_plan(self, x: np.ndarray, w: np.ndarray) -> np.ndarray:
        """The nominal when the MPC fails: the rest of the last certified plan, padded with braking."""
        rest = self.ladder.remaining()
        brake = braking_action(self.model, x, w, self.u_min, self.u_max)
        pad = np.repeat(brake[None, :], self.filter.N - min(len(rest), self.filter.N), axis=0)
        return np.vstack([rest[: self.filter.N], pad])

    def shield(self, x_hat: Any, w_hat: Any, u_desired: Any, position_cov: Any = None
               ) -> tuple[np.ndarray, StepInfo]:
        """Certify ONE desired input from any source (a policy, a joystick, a PID) instead of the nominal MPC.

        The desired input, held over the horizon, is the sequence the certificate stays closest
        to; the step is otherwise the controller's own (checks, margins, fallback ladder).

        Parameters
        ----------
        x_hat : array_like, shape (6,)
        w_hat : array_like, shape (2,)
        u_desired : array_like, shape (3,)
            Thrust wanted over the next period (N); clipped to the bounds.
        position_cov : array_like, shape (2, 2), optional

        Returns
        -------
        F : ndarray, shape (3,)
            The safe thrust (equal to ``u_desired`` when that is safe).
        info : StepInfo
            ``extras["modified"]`` tells how far it had to move.
        """
        self._desired = np.clip(real_array("u_desired", u_desired, (3,)), self.u_min, self.u_max)
        try:
            return self.step(x_hat, w_hat, position_cov)
        finally:
            self._desired = None

    def plan(self, x: np.ndarray, w: np.ndarray, margin: np.ndarray) -> Plan:
        """Nominal plan (or the shielded desired input), then its certificate."""
        if self._desired is not None:
            nom = None
            U_nom, nominal_source = np.tile(self._desired, (self.filter.N, 1)), "desired"
        else:
            nom = self.nominal.optimize(x, w)
            if nom.found:
                U_nom, nominal_source = self._nominal_sequence(nom.u), "mpc"
            else:
                U_nom, nominal_source = self._shifted_plan(x, w), "shifted-plan"
        prev = self.ladder.remaining()
        U_lin = None
        if len(prev):
            # the rest of the last certified plan, padded with its last input: a safe linearization point
            U_lin = np.vstack([prev, np.repeat(prev[-1:], self.filter.N - len(prev), axis=0)])[: self.filter.N]
        fr = self.filter.certify(x, U_nom, w, margin, U_lin=U_lin)
        self.last_result = fr
        return Plan(u=fr.u, x=None if nom is None else nom.x, status=fr.status, found=fr.found,
                    cause=None if fr.found else FallbackCause.of(fr.status), detail=fr.detail,
                    binding=fr.binding, binding_value=fr.binding_residual, slack_max=fr.slack_max,
                    extras={"nominal_u": U_nom[0].copy(), "nominal_status": "-" if nom is None else nom.status.value,
                            "nominal_source": nominal_source, "rung": fr.rung, "binding_vertex": fr.binding_vertex,
                            "binding_step": fr.binding_step, "modified": fr.modified,
                            "nlp_time": 0.0 if nom is None else nom.solve_time,
                            "qp_data_time": fr.data_time, "qp_solve_time": fr.solve_time})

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

    def filter(self, x_hat: Any, w_hat: Any, u_desired: Any, position_cov: Any = None
               ) -> tuple[np.ndarray, StepInfo]:
        """The safe thrust nearest ``u_desired`` (see :meth:`FilterController.shield`)."""
        return self.controller.shield(x_hat, w_hat, u_desired, position_cov)

    def reset(self) -> None:
        """Forget the certified plan (start of a new episode)."""
        self.controller.reset()
