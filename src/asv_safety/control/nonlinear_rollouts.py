r"""The plans' rollouts on the nonlinear, saturating model (compiled): no sensitivities.

:class:`OpenLoop` steps the model through a few inputs (a stored plan shifted to the present,
the free inputs before a stopping reference); :class:`VertexRollouts` rolls a plan out once per
constant flow (the vertices of the disturbance set and the estimate), the certificate's check of
a plan on the nonlinear model. The linearized predictions are :mod:`~asv_safety.control.rollout`.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from .._ops import CASADI
from ..model import NU, NW, NX, CyberShipII, rk4, vessel_rhs
from .ancillary import feedback
from .codegen import compiled
from .fastcall import FastFunction
from .hold import HoldLaw
from .rollout import Tail

__all__ = ["OpenLoop", "VertexRollouts"]


class OpenLoop:
    r"""The model's RK4 step :math:`x_{k+1} = f_d(x_k, v_k, w)` on NumPy arrays, compiled.

    The controllers' own rollouts of a few inputs (a stored plan shifted to the present, the
    free inputs before a stopping reference) call it once per step; the NumPy form of the model
    (:meth:`~asv_safety.model.CyberShipII.step`) costs about 0.8 ms a step, this one about 10 us.
    The same expression as the NumPy form: the two agree to rounding (1e-15).

    Parameters
    ----------
    model : CyberShipII
    dt : float
        Step (s).
    """

    def __init__(self, model: CyberShipII, dt: float) -> None:
        self.dt = float(dt)
        self._fn = FastFunction(compiled(model.discrete(self.dt)))

    def step(self, x: np.ndarray, v: np.ndarray, w: np.ndarray) -> np.ndarray:
        """One step from ``x`` (6,) under thrust ``v`` (3,) and flow ``w`` (2,); returns (6,)."""
        return self._fn(x, v, w)[0]

    def final(self, x: np.ndarray, V: np.ndarray, w: np.ndarray) -> np.ndarray:
        """The state (6,) after the inputs ``V`` (n, 3), in order, under the flow ``w`` (2,)."""
        xk = np.asarray(x, dtype=float)
        for v in V:
            xk = self._fn(xk, v, w)[0]
        return xk

    def states(self, x: np.ndarray, V: np.ndarray, w: np.ndarray) -> np.ndarray:
        """The states (n + 1, 6) from ``x`` through the inputs ``V`` (n, 3) under the flow ``w`` (2,)."""
        X = np.empty((len(V) + 1, NX))
        X[0] = x
        for k, v in enumerate(V):
            X[k + 1] = self._fn(X[k], v, w)[0]
        return X


class VertexRollouts:
    """A plan's poses on the nonlinear, saturating model, one rollout per constant flow (compiled).

    The free inputs ``V`` (N, 3) (with ``ancillary``, in feedback around their nominal under the
    nominal flow), then the stopping policy tracking the tail's reference with its
    feedforward, from ``x0`` under each of ``n_flows`` flows held constant, then ``settle`` more
    steps of the same policy holding the reference's last point: the hold the plan promises, on
    the nonlinear model until it has settled. Built once per filter.

    Parameters
    ----------
    model : CyberShipII
    law : HoldLaw
    dt : float
    N, M : int
        Free and stopping steps.
    n_flows : int
    ancillary : bool
        Free steps in feedback (:mod:`~asv_safety.control.ancillary`).
    settle : int
        Steps of the hold after the plan's ``N + M``.
    """

    def __init__(self, model: CyberShipII, law: HoldLaw, dt: float, N: int, M: int, n_flows: int,
                 ancillary: bool = False, settle: int = 0) -> None:
        p = model.params
        x, u, w = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("w", NW)
        ref, wff = ca.SX.sym("ref", 7), ca.SX.sym("wff", 2)
        free = ca.Function("free", [x, u, w], [rk4(lambda z: vessel_rhs(z, u, w, p, CASADI), x, dt, 1)])
        uh = law.track(x, ref, CASADI, w_ff=wff)
        hold = ca.Function("hold", [x, w, ref, wff], [rk4(lambda z: vessel_rhs(z, uh, w, p, CASADI), x, dt, 1)])
        X0, Vs, Wv = ca.MX.sym("x0", NX), ca.MX.sym("V", NU, N), ca.MX.sym("w", NW)
        R, Wff, Wn = ca.MX.sym("R", 7, M), ca.MX.sym("wff", NW), ca.MX.sym("wn", NW)
        ins = [X0, Vs, Wv, R, Wff]
        if ancillary:  # the nominal under the nominal flow, then each flow's rollout in feedback around it
            xb = ca.SX.sym("xb", NX)
            uf = ca.fmin(ca.fmax(u + feedback(law, x, xb, CASADI), law.u_min), law.u_max)
            fed = ca.Function("fed", [x, u, w, xb], [rk4(lambda z: vessel_rhs(z, uf, w, p, CASADI), x, dt, 1)])
            Xb = free.mapaccum("nominal_roll", N)(X0, Vs, ca.repmat(Wn, 1, N))
            Xf = fed.mapaccum("free_roll", N)(X0, Vs, ca.repmat(Wv, 1, N), ca.horzcat(X0, Xb[:, :N - 1]))
            ins.append(Wn)
        else:
            Xf = free.mapaccum("free_roll", N)(X0, Vs, ca.repmat(Wv, 1, N))
        Xh = hold.mapaccum("hold_roll", M)(Xf[:, N - 1], ca.repmat(Wv, 1, M), R, ca.repmat(Wff, 1, M))
        poses = [Xf[0:3, :], Xh[0:3, :]]
        if settle > 0:  # the hold point kept, as the plan promises for ever after its end
            Xs = hold.mapaccum("settle_roll", settle)(Xh[:, M - 1], ca.repmat(Wv, 1, settle),
                                                      ca.repmat(R[:, M - 1], 1, settle), ca.repmat(Wff, 1, settle))
            poses.append(Xs[0:3, :])
        name = "vertex_rollout" + ("_fb" if ancillary else "") + (f"_s{settle}" if settle > 0 else "")
        one = ca.Function(name, ins, [ca.horzcat(*poses)])
        self.N, self.M, self.n_flows, self.dt, self.ancillary = N, M, n_flows, float(dt), bool(ancillary)
        self.settle = int(settle)
        self._fn = FastFunction(compiled(one.map(n_flows)))

    def __call__(self, x0: np.ndarray, V: np.ndarray, tail: Tail, flows: np.ndarray, w_ff: np.ndarray,
                 w_nom: np.ndarray | None = None) -> np.ndarray:
        """Poses ``(x, y, psi)``, shape (n_flows, N + M + settle, 3); ``w_nom`` (by default ``w_ff``) is the flow of the
        nominal the free steps' feedback tracks (with ``ancillary``).
        """
        n = self.n_flows
        args = [np.tile(np.asarray(x0, dtype=float)[:, None], (1, n)),
                np.tile(np.asarray(V, dtype=float).reshape(self.N, NU).T, (1, n)),
                np.asarray(flows, dtype=float).T, np.tile(tail.ref.T, (1, n)),
                np.tile(np.asarray(w_ff, dtype=float)[:, None], (1, n))]
        if self.ancillary:
            args.append(np.tile(np.asarray(w_ff if w_nom is None else w_nom, dtype=float)[:, None], (1, n)))
        (P,) = self._fn(*args)
        return P.reshape(3, self.n_flows, self.N + self.M + self.settle).transpose(1, 2, 0)
