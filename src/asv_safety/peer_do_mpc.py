"""do-mpc's robust multi-stage MPC on the same model, costs and DCBFs (benchmark peer).

Optional: needs ``pip install 'asv_safety[bench]'``. The model is the
library's own CasADi expression of CyberShip II (RK4, ``dt``) with the flow
``w = [w_x, w_y]`` as two uncertain parameters. Each takes the two box
bounds, so do-mpc's scenario tree (``n_robust = 1``) branches over the 4
vertices. The tracking reference is a time-varying parameter filled from the
same route reference. Stage and terminal costs are ``Q`` and ``QT``, input
increments are penalized by ``R`` through do-mpc's ``rterm``, and the DCBF
condition of every barrier is a nonlinear constraint ``h(f(x, u, w)) - (1-gamma)
h(x) >= 0`` on every scenario. do-mpc penalizes ``dF`` rather than the paper's
shifted ``du~``; everything else is the same problem as ``rmpc-cbf``.
"""

from __future__ import annotations

import time
import warnings

import casadi as ca
import numpy as np

with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # do-mpc warns about optional features at import
    import do_mpc

from ._ops import CASADI
from .control import make_reference
from .model import rk4, vessel_rhs
from .scenario import Scenario

__all__ = ["build_do_mpc", "replay_do_mpc"]


def build_do_mpc(scenario: Scenario):
    """The do-mpc controller and a setter for its reference."""
    c = scenario.controller
    params = scenario.vessel
    model = do_mpc.model.Model("discrete", "SX")
    x = model.set_variable("_x", "x", (6, 1))
    F = model.set_variable("_u", "F", (3, 1))
    wx = model.set_variable("_p", "wx")
    wy = model.set_variable("_p", "wy")
    ref = model.set_variable("_tvp", "ref", (6, 1))
    w = ca.vertcat(wx, wy)
    x_next = rk4(lambda z: vessel_rhs(z, F, w, params, CASADI), x, c.dt, 1)
    model.set_rhs("x", x_next)
    e = x - ref
    model.set_expression("lterm", ca.mtimes([e.T, ca.DM(np.diag(c.Q)), e]))
    model.set_expression("mterm", ca.mtimes([e.T, ca.DM(np.diag(c.QT)), e]))
    bs = scenario.barrier_set()
    hfun = bs.casadi
    model.set_expression("dcbf", hfun(x_next[0:2]) - (1.0 - ca.DM(bs.gammas)) * hfun(x[0:2]))
    model.setup()

    mpc = do_mpc.controller.MPC(model)
    mpc.settings.n_horizon = c.horizon
    mpc.settings.t_step = c.dt
    mpc.settings.n_robust = 1
    mpc.settings.store_full_solution = False
    mpc.settings.nlpsol_opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0}
    mpc.set_objective(mterm=model.aux["mterm"], lterm=model.aux["lterm"])
    mpc.set_rterm(F=np.array(c.R))
    mpc.bounds["lower", "_u", "F"] = np.array(c.u_min)
    mpc.bounds["upper", "_u", "F"] = np.array(c.u_max)
    bx, by = scenario.flow.half_widths  # earth frame
    mpc.set_uncertainty_values(wx=np.array([-bx, bx]), wy=np.array([-by, by]))
    mpc.set_nl_cons("dcbf", -model.aux["dcbf"], ub=np.zeros((len(bs), 1)))
    tvp = mpc.get_tvp_template()
    current = {"ref": np.tile(scenario.x_goal, (c.horizon + 1, 1))}

    def tvp_fun(t_now: float):
        for k in range(c.horizon + 1):
            tvp["_tvp", k, "ref"] = current["ref"][k]
        return tvp

    mpc.set_tvp_fun(tvp_fun)
    mpc.setup()
    return mpc, current


def replay_do_mpc(scenario: Scenario, X: np.ndarray, W: np.ndarray, every: int = 1) -> list[float]:
    """Wall time (ms) of do-mpc's ``make_step`` on the recorded states."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)  # raised inside do-mpc by casadi's numpy dispatch
        return _replay(scenario, X, W, every)


def _replay(scenario: Scenario, X: np.ndarray, W: np.ndarray, every: int) -> list[float]:
    mpc, current = build_do_mpc(scenario)
    reference = make_reference(scenario, escape=False)  # the peer follows the route as the OCP modes do
    times = []
    first = True
    for k in range(0, len(X), every):
        x = X[k].reshape(-1, 1)
        if first:
            mpc.x0 = x
            mpc.set_initial_guess()
            first = False
        t0 = time.perf_counter()
        current["ref"] = reference(X[k])
        mpc.make_step(x)
        times.append(1e3 * (time.perf_counter() - t0))
    return times
