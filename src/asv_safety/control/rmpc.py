r"""The paper's robust min-max MPC: ``rmpc-cbf`` (the reference mode) and ``rmpc-hard``.

Algorithm 1 of the paper, as one CasADi/IPOPT NLP built once:

.. math::

    \min_{X, F, t}\; V(x_N) + \sum_{k=0}^{N-1} \big(\ell(x_k) + t_k\big)
    \quad\text{s.t.}\quad t_k \ge \Delta\tilde u_k(w)^\top R\,\Delta\tilde u_k(w)\;\; \forall w \in \mathcal W_q,

    x_0 = \hat x,\; x_{k+1} = f_d(x_k, F_k, \hat w),\; u_{min} \le F_k \le u_{max},

    \text{rmpc-cbf: } h_i(x_{k+1}) - (1-\gamma_i) h_i(x_k) \ge 0, \qquad
    \text{rmpc-hard: } h_i(x_{k+1}) \ge 0,

with the tracking term :math:`\ell(x_k) = (x_k - r_k)^\top Q (x_k - r_k)` and
:math:`\Delta\tilde u_k(w) = (F_k - w_F(\psi_k, w)) - (F_{k-1} - w_F(\psi_{k-1}, w))`.
The paper's stage cost is :math:`L = \ell + \Delta\tilde u^\top R \Delta\tilde u`;
since :math:`\ell` does not depend on :math:`w`, bounding only the increment by
the epigraph variable has the same optimum with a much smaller Hessian.
:math:`\mathcal W_q` is the quantized set: all ``levels^2`` points
(``minmax = "grid"``, the paper-literal form) or its 4 corners
(``"vertices"``). The increment is a convex quadratic in :math:`w`, so its
maximum over the box, and over any grid containing the corners, is attained at
a corner: the two forms have the same optimum (the test-suite checks this).

``robust_prediction = "vertices"`` adds one prediction per corner of the box,
with constant disturbance and shared inputs, and enforces the barrier
constraints on each: the mode is then robust in its constraints, not only in
its cost. ``"nominal"`` is the paper's form. ``docs/formulation.md`` explains
each reading of the paper and the default.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from ..barriers import BarrierSet
from ..disturbance import DisturbanceSet
from ..model import CyberShipII
from .nlp import NlpProblem
from .ocp import BarrierKind, ControllerConfig, OcpBuilder

__all__ = ["RMPC_MODES", "add_minmax_epigraph", "add_robust_predictions", "build_rmpc_problem"]

RMPC_MODES = {"rmpc-cbf": BarrierKind.DCBF, "rmpc-hard": BarrierKind.HARD}
"""The rmpc modes and the barrier kind of each."""


def add_minmax_epigraph(builder: OcpBuilder, points: np.ndarray) -> Any:
    """Epigraph variables ``t_k`` bounding the increment cost for every disturbance point.

    Adds ``N`` variables and ``N * len(points)`` rows ``t_k - du~_k(w)' R du~_k(w) >= 0``;
    returns the min-max objective.
    """
    N = builder.N
    T = ca.SX.sym("t", N)
    builder.blocks.append(T)
    builder.n_t = N
    for k in range(N):
        for wp in points:
            builder.inequalities.append(T[k] - builder.increment(k, ca.DM(wp)))
    builder.n_epigraph = len(builder.inequalities)
    return sum(builder.tracking(k) for k in range(N)) + ca.sum1(T) + builder.terminal()


def add_robust_predictions(builder: OcpBuilder, points: np.ndarray) -> None:
    """One prediction per point (constant flow, inputs shared); the barrier rows hold on each."""
    for wv in points:
        builder.add_prediction(wv)


def build_rmpc_problem(mode: str, model: CyberShipII, barriers: BarrierSet, disturbance: DisturbanceSet,
                       config: ControllerConfig, max_wall_time: float | None = None, n_traffic: int = 0
                       ) -> NlpProblem:
    """The NLP of ``rmpc-cbf`` or ``rmpc-hard`` with rows for ``n_traffic`` traffic vessels, built once."""
    builder = OcpBuilder(model, barriers, config, RMPC_MODES[mode], n_traffic)
    disturbance = disturbance.earth_cover()  # the predictions take earth-frame flows
    minmax = np.asarray(disturbance.points(config.minmax), dtype=float).reshape(-1, 2)
    cost = add_minmax_epigraph(builder, minmax)
    if config.robust_prediction == "vertices":
        add_robust_predictions(builder, disturbance.vertices())
    problem = builder.build(cost, f"{mode.replace('-', '_')}_nlp", config.nlp_solver(constrained=True),
                            max_wall_time)
    problem.epigraph_points = minmax  # what real-time iterations of this problem linearize
    return problem
