r"""The paper's robust min-max MPC: ``rmpc-cbf`` (the reference mode) and ``rmpc-hard``.

Algorithm 1 of the paper, as one CasADi/IPOPT NLP built once:

.. math::

    \min_{X, F, t}\; V(x_N) + \sum_{k=0}^{N-1} t_k
    \quad\text{s.t.}\quad t_k \ge L(x_k, F_k, w)\;\; \forall w \in \mathcal W_q,

    x_0 = \hat x,\; x_{k+1} = f_d(x_k, F_k, \hat w),\; u_{min} \le F_k \le u_{max},

    \text{rmpc-cbf: } h_i(x_{k+1}) - (1-\gamma_i) h_i(x_k) \ge 0, \qquad
    \text{rmpc-hard: } h_i(x_{k+1}) \ge 0,

with :math:`L(x_k, F_k, w) = (x_k - r_k)^\top Q (x_k - r_k) + \Delta\tilde u_k(w)^\top R\,\Delta\tilde u_k(w)`
and :math:`\Delta\tilde u_k(w) = (F_k - w_F(\psi_k, w)) - (F_{k-1} - w_F(\psi_{k-1}, \hat w))`.
:math:`\mathcal W_q` is the quantized set: all ``levels^2`` points
(``minmax = "grid"``, the paper-literal form) or its 4 corners
(``"vertices"``). :math:`L` is a convex quadratic in :math:`w`, so its maximum over
the box, and over any grid containing the corners, is attained at a corner.
The two forms therefore have the same optimum; the test-suite checks this.

``robust_prediction = "vertices"`` adds one prediction per corner of the box,
with constant disturbance and shared inputs, and enforces the barrier
constraints on each. The mode is then robust in its constraints, not only in
its cost. ``"nominal"`` is the paper's form. ``docs/formulation.md`` explains
each reading of the paper and the default.
"""

from __future__ import annotations

from typing import Any

from ..errors import ConfigError
from ..model import CyberShipII
from .mpc import TrackingMpc

__all__ = ["make_rmpc_controller"]


def make_rmpc_controller(scenario: Any, mode: str, model: CyberShipII | None = None) -> TrackingMpc:
    """The ``rmpc-cbf`` or ``rmpc-hard`` controller of a scenario."""
    from . import make_reference, resolve_solver

    if mode not in ("rmpc-cbf", "rmpc-hard"):
        raise ConfigError(f"not an rmpc mode: {mode!r}")
    c = scenario.controller
    W = scenario.disturbance_set()
    ctrl = TrackingMpc(
        model if model is not None else CyberShipII(scenario.vessel),
        scenario.barrier_set(),
        make_reference(scenario),
        horizon=c.horizon, dt=c.dt, Q=c.Q, QT=c.QT, R=c.R, u_min=c.u_min, u_max=c.u_max,
        use_cbf=True, solver=resolve_solver(c.solver, constrained=True), mode=mode,
        hard=(mode == "rmpc-hard"),
        minmax_points=W.points(c.minmax),
        robust_points=W.vertices() if c.robust_prediction == "vertices" else None,
        time_budget=c.budget,
    )
    e = scenario.estimator
    ctrl.kappa = e.kappa if (e.enabled and e.tighten) else 0.0
    return ctrl
