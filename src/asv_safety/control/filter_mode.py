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

import numpy as np

from ..barriers import distance_margins
from .base import FallbackCause, Plan, PredictiveController, tightening
from .certify import FilterResult, RobustCbfFilter
from .fallback import braking_action
from .mpc import MpcController

__all__ = ["FilterController"]


class FilterController(PredictiveController):
    """Nominal tracking MPC, then :class:`RobustCbfFilter`.

    Parameters
    ----------
    nominal : MpcController
        The ``mpc`` controller whose plan is filtered (its own fallback ladder is not used).
    safety_filter : RobustCbfFilter
    kappa : float
        Barrier tightening in position standard deviations (used with ``position_cov``).
    time_budget : float or None
        Wall-time budget of a step (s).
    """

    def __init__(self, nominal: MpcController, safety_filter: RobustCbfFilter, kappa: float = 0.0,
                 time_budget: float | None = None) -> None:
        super().__init__("filter", nominal.model, safety_filter.barriers, nominal.dt, nominal.u_min, nominal.u_max,
                         kappa, time_budget)
        self.nominal = nominal
        self.filter = safety_filter
        self.min_margin = safety_filter.settings.min_margin
        """Least margin, as a clearance (m), also with an exact state (see :func:`distance_margins`)."""
        self.last_result: FilterResult | None = None
        """The filter's full result of the latest step (QP, rows, slack), for diagnostics."""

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

    def plan(self, x: np.ndarray, w: np.ndarray, margin: np.ndarray) -> Plan:
        """Nominal plan, then its certificate."""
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
        return Plan(u=fr.u, x=nom.x, status=fr.status, found=fr.found,
                    cause=None if fr.found else FallbackCause.of(fr.status), detail=fr.detail,
                    binding=fr.binding, binding_value=fr.binding_residual, slack_max=fr.slack_max,
                    extras={"nominal_u": U_nom[0].copy(), "nominal_status": nom.status.value,
                            "nominal_source": nominal_source, "rung": fr.rung, "binding_vertex": fr.binding_vertex,
                            "binding_step": fr.binding_step, "modified": fr.modified, "nlp_time": nom.solve_time,
                            "qp_data_time": fr.data_time, "qp_solve_time": fr.solve_time})

    def commit(self, x: np.ndarray, F: np.ndarray) -> None:
        """The nominal MPC takes its next input increment against the applied input."""
        self.nominal.commit(x, F)
