r"""Predictions and their sensitivities, from one compiled RK4 step mapped over the horizon.

A prediction has ``N`` free steps, with inputs :math:`V = (v_0 .. v_{N-1})`, then
``M`` steps of the hold policy :math:`\pi(x; p^\star)` (``M = 0`` for the nominal
MPC), under one flow :math:`w_k` per step:

.. math::

    x_{k+1} = f_d(x_k, v_k, w_k) \;(k < N), \qquad
    x_{k+1} = f_d(x_k, \pi(x_k; p^\star), w_k) \;(k \ge N).

One CasADi graph (``mapaccum`` over the free step, then over the hold step; both
step functions carry their Jacobians) returns every state and every step Jacobian
in one call; it is compiled once per structure (:mod:`asv_safety.control.codegen`)
and called through :class:`~asv_safety.control.fastcall.FastFunction`. A second graph, the
same states without the sensitivities, gives the last state alone (:meth:`Prediction.final`). The
condensing is NumPy: with :math:`K = N + M` and the sensitivity matrix of step
:math:`k`

.. math::

    S_k = \frac{\partial x_k}{\partial (V, p^\star, W, x_0)} \in \mathbb R^{6 \times (3N + 2 + 2K + 6)},
    \qquad S_{k+1} = A_k S_k + [\,B_k \text{ at } v_k \,|\, B^\star_k \text{ at } p^\star \,|\,
    E_k \text{ at } w_k\,],

with :math:`A_k` the closed-loop Jacobian in the hold steps, so that a disturbance
in the tail is answered by the policy (the tube contracts) while the free steps
are open loop (with ``ancillary``, in feedback around their nominal: the flows' and the
initial state's columns then take :math:`A_k + B_k K_k`, :mod:`~asv_safety.control.ancillary`).
In the hold steps the sensitivities follow the policy's smooth part
(:meth:`~asv_safety.control.hold.HoldLaw.smooth_force`), whose linearization is
well conditioned; the states follow the policy itself.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .._ops import CASADI
from ..model import NU, NW, NX, CyberShipII, rk4, vessel_rhs
from .ancillary import feedback
from .codegen import compiled
from .fastcall import FastFunction
from .hold import HoldLaw

__all__ = ["Linearization", "Prediction", "Tail"]


@dataclass(frozen=True)
class Tail:
    """The reference the policy of the hold steps tracks.

    Attributes
    ----------
    ref : ndarray, shape (M, 7)
        ``[r_x, r_y, dr_x, dr_y, psi_r, ddr_x, ddr_y]`` per hold step: along the route, coming to rest.
    alpha : ndarray, shape (M,)
        How much a move of the hold point shifts each reference point (0 .. 1, 1 at rest).
    p_star : ndarray, shape (2,)
        The hold point this reference ends at (the reference's own, before any shift).
    w_ff : ndarray, shape (2,) or None
        The flow the policy's feedforward cancels, fixed with the plan once certified (``None``:
        the estimate of the step that certifies it).
    """

    ref: np.ndarray
    alpha: np.ndarray
    p_star: np.ndarray
    w_ff: np.ndarray | None = None

    def shifted(self) -> Tail:
        """The reference one step later: its first point dropped, the last one repeated."""
        return Tail(np.vstack([self.ref[1:], self.ref[-1:]]), np.append(self.alpha[1:], self.alpha[-1]),
                    self.p_star, self.w_ff)

    def moved(self, p_star: np.ndarray) -> Tail:
        """The reference with its hold point moved (each point by its ``alpha``)."""
        ref = self.ref.copy()
        ref[:, 0:2] += self.alpha[:, None] * (np.asarray(p_star) - self.p_star)
        return Tail(ref, self.alpha, np.asarray(p_star, dtype=float).copy(), self.w_ff)

    def with_feedforward(self, w_ff: np.ndarray) -> Tail:
        """The same reference with its feedforward flow fixed."""
        return Tail(self.ref, self.alpha, self.p_star, np.asarray(w_ff, dtype=float).copy())


@dataclass(frozen=True)
class Linearization:
    """A prediction and its sensitivities (see the module docstring).

    Attributes
    ----------
    X : ndarray, shape (K+1, 6)
        States ``x_0 .. x_K``.
    U : ndarray, shape (K, 3)
        The inputs applied: ``V``, then the policy's.
    S : ndarray, shape (K+1, 6, n_s)
        ``d x_k / d (V, p*, W, x_0)``; the column blocks are :attr:`cols_v`, :attr:`cols_p`,
        :attr:`cols_w` and :attr:`cols_x0`.
    V : ndarray, shape (N, 3)
    p_star : ndarray, shape (2,)
    W : ndarray, shape (K, 2)
        The flows it was computed with.
    tail : Tail or None
        The reference of the hold steps.
    """

    X: np.ndarray
    U: np.ndarray
    S: np.ndarray
    V: np.ndarray
    p_star: np.ndarray
    W: np.ndarray
    tail: Tail | None = None

    @property
    def N(self) -> int:
        """Free steps."""
        return len(self.V)

    @property
    def K(self) -> int:
        """All steps."""
        return len(self.U)

    @property
    def cols_v(self) -> slice:
        """Columns of the free inputs (3N)."""
        return slice(0, NU * self.N)

    @property
    def cols_p(self) -> slice:
        """Columns of the hold point (2)."""
        return slice(NU * self.N, NU * self.N + 2)

    @property
    def cols_w(self) -> slice:
        """Columns of the flows (2K, step by step)."""
        start = NU * self.N + 2
        return slice(start, start + NW * self.K)

    @property
    def cols_x0(self) -> slice:
        """Columns of the initial state (6)."""
        start = NU * self.N + 2 + NW * self.K
        return slice(start, start + NX)


def _hold_target(ref: ca.SX, alpha: ca.SX, p_star: ca.SX, p_bar: ca.SX) -> ca.SX:
    """The hold steps' reference, shifted by ``alpha`` times the hold point's move from ``p_bar``."""
    return ca.vertcat(ref[0:2] + alpha * (p_star - p_bar), ref[2:7])


class Prediction:
    """The free-then-hold prediction of a controller, built and compiled once.

    Parameters
    ----------
    model : CyberShipII
        The controller's model.
    dt : float
        Prediction step (s).
    N : int
        Free steps.
    M : int
        Hold-policy steps (0: free steps only).
    law : HoldLaw, optional
        The policy of the hold steps (required when ``M > 0`` or ``ancillary``).
    ancillary : bool
        Free steps in feedback around their nominal (:mod:`~asv_safety.control.ancillary`).
    """

    def __init__(self, model: CyberShipII, dt: float, N: int, M: int = 0, law: HoldLaw | None = None,
                 ancillary: bool = False) -> None:
        if (M or ancillary) and law is None:
            raise ValueError("a prediction with hold steps or ancillary feedback needs the hold law")
        self.model, self.dt, self.N, self.M, self.law = model, float(dt), int(N), int(M), law
        self.ancillary = bool(ancillary)
        self.K = self.N + self.M
        self._fn = FastFunction(compiled(self._graph()), copy=False)
        self._final = FastFunction(compiled(self._states_graph())) if self.M else None

    @property
    def n_s(self) -> int:
        """Columns of a sensitivity matrix: ``(V, p*, W, x_0)``."""
        return NU * self.N + 2 + NW * self.K + NX

    def _steps(self) -> tuple[ca.Function, ca.Function | None]:
        """One step with its sensitivity update ``S+ = A S + [B e_k | B* | E e_k]`` (``e`` one-hot).

        The step and its Jacobians are an SX function (scalar code); the update is MX (dense
        matrix products), which keeps the generated code small and quick to compile.
        """
        p, N, K, n_s = self.model.params, self.N, self.K, self.n_s
        x, u, w, ps = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("w", NW), ca.SX.sym("p", 2)

        def fd(u_: ca.SX) -> ca.SX:
            return rk4(lambda z: vessel_rhs(z, u_, w, p, CASADI), x, self.dt, 1)

        xn = fd(u)
        jac = [xn, ca.jacobian(xn, x), ca.jacobian(xn, u), ca.jacobian(xn, w)]
        if self.ancillary:  # the feedback's gain at the nominal (where x is its own nominal)
            xb = ca.SX.sym("xb", NX)
            jac.append(ca.substitute(ca.jacobian(feedback(self.law, x, xb, CASADI), x), xb, x))
        f_sx = ca.Function("free_jac", [x, u, w], jac)
        X, S = ca.MX.sym("x", NX), ca.MX.sym("S", NX, n_s)
        Uin, Win, Pin = ca.MX.sym("u", NU), ca.MX.sym("w", NW), ca.MX.sym("p", 2)
        ev, ew = ca.MX.sym("ev", N), ca.MX.sym("ew", K)  # which free input, which flow, this step is
        zeros_x0 = ca.MX.zeros(NX, NX)
        xf, A, B, E, *gain = f_sx(X, Uin, Win)
        Sf = ca.mtimes(A, S) + ca.horzcat(ca.kron(ev.T, B), ca.MX.zeros(NX, 2), ca.kron(ew.T, E), zeros_x0)
        if gain:  # the inputs' columns move the nominal too (no feedback); the flows' and x0's are answered
            Sf = Sf + ca.mtimes(ca.mtimes(B, gain[0]), ca.horzcat(ca.MX.zeros(NX, NU * N), S[:, NU * N:]))
        free = ca.Function("free_step", [X, S, Uin, Win, ev, ew], [xf, Sf])
        if not self.M:
            return free, None
        # the tail tracks a reference that the hold point shifts (by alpha): the nominal step applies
        # the policy, disturbances propagate through its smooth part
        ref, alpha, pbar, what = ca.SX.sym("ref", 7), ca.SX.sym("alpha"), ca.SX.sym("pbar", 2), ca.SX.sym("what", 2)
        target = _hold_target(ref, alpha, ps, pbar)
        uh = self.law.track(x, target, CASADI, w_ff=what)
        # disturbances propagate through the unsaturated policy: a thruster at its bound for the nominal
        # still answers a deviation that asks for less, and the tube is an estimate of the deviations'
        # size, not of one side of them (the saturated side is the limit docs/filter.md states)
        us = self.law.track(x, target, CASADI, smooth=True, w_ff=what)
        step = ca.Function("step", [x, u, w], [xn, ca.jacobian(xn, x), ca.jacobian(xn, u), ca.jacobian(xn, w)])
        xh, Ax, Bu, Ew = step(x, uh, w)
        A_cl = Ax + ca.mtimes(Bu, ca.jacobian(us, x))
        B_p = ca.mtimes(Bu, ca.jacobian(us, ps))
        h_sx = ca.Function("hold_jac", [x, ps, w, ref, alpha, pbar, what], [xh, A_cl, B_p, Ew, uh])
        Ref, Alpha, Pbar, What = ca.MX.sym("ref", 7), ca.MX.sym("alpha"), ca.MX.sym("pbar", 2), ca.MX.sym("what", 2)
        xh_, Ah, Bh, Eh, uh_ = h_sx(X, Pin, Win, Ref, Alpha, Pbar, What)
        Sh = ca.mtimes(Ah, S) + ca.horzcat(ca.MX.zeros(NX, NU * N), Bh, ca.kron(ew.T, Eh), zeros_x0)
        hold = ca.Function("hold_step", [X, S, Pin, Win, Ref, Alpha, Pbar, What, ev, ew], [xh_, Sh, uh_])
        return free, hold

    def _graph(self) -> ca.Function:
        free, hold = self._steps()
        N, M, K = self.N, self.M, self.K
        x0, V, P = ca.MX.sym("x0", NX), ca.MX.sym("V", NU, N), ca.MX.sym("p", 2)
        Wf = ca.MX.sym("Wf", NW, N)
        S0 = ca.MX(ca.DM(np.hstack([np.zeros((NX, self.n_s - NX)), np.eye(NX)])))
        eye_k = ca.DM.eye(K)
        ev_f = ca.DM.eye(N)
        Xf, Sf = free.mapaccum("free_roll", N, [0, 1], [0, 1])(x0, S0, V, Wf, ev_f, eye_k[:, :N])
        outs, ins = [Xf, Sf], [x0, V, Wf]
        if M:
            Wh, R, Al = ca.MX.sym("Wh", NW, M), ca.MX.sym("R", 7, M), ca.MX.sym("alpha", 1, M)
            Pb, Wff = ca.MX.sym("pb", 2), ca.MX.sym("wff", 2)
            xN, SN = Xf[:, N - 1], Sf[:, (N - 1) * self.n_s:]
            Xh, Sh, Uh = hold.mapaccum("hold_roll", M, [0, 1], [0, 1])(
                xN, SN, ca.repmat(P, 1, M), Wh, R, Al, ca.repmat(Pb, 1, M), ca.repmat(Wff, 1, M), ca.DM.zeros(N, M),
                eye_k[:, N:])
            outs += [Xh, Sh, Uh]
            ins += [P, Wh, R, Al, Pb, Wff]
        return ca.Function(f"rollout_{N}_{M}" + ("_fb" if self.ancillary else ""), ins, outs)

    def _states_graph(self) -> ca.Function:
        """The last state alone, the same expressions as :meth:`_graph`'s states (without the sensitivities,
        a fifteenth of the work): the state a plan comes to rest at, asked before linearizing it.
        """
        N, M = self.N, self.M
        x, w, ps = ca.SX.sym("x", NX), ca.SX.sym("w", NW), ca.SX.sym("p", 2)
        ref, alpha, pbar, what = ca.SX.sym("ref", 7), ca.SX.sym("alpha"), ca.SX.sym("pbar", 2), ca.SX.sym("what", 2)
        free = self.model.discrete(self.dt)  # the RK4 step of _steps, without its Jacobians
        hold = ca.Function("hold_x", [x, ps, w, ref, alpha, pbar, what],
                           [free(x, self.law.track(x, _hold_target(ref, alpha, ps, pbar), CASADI, w_ff=what), w)])
        x0, V, Wf, P = ca.MX.sym("x0", NX), ca.MX.sym("V", NU, N), ca.MX.sym("Wf", NW, N), ca.MX.sym("p", 2)
        Wh, R, Al = ca.MX.sym("Wh", NW, M), ca.MX.sym("R", 7, M), ca.MX.sym("alpha", 1, M)
        Pb, Wff = ca.MX.sym("pb", 2), ca.MX.sym("wff", 2)
        Xf = free.mapaccum("free_roll", N)(x0, V, Wf)
        Xh = hold.mapaccum("hold_roll", M)(Xf[:, N - 1], ca.repmat(P, 1, M), Wh, R, Al, ca.repmat(Pb, 1, M),
                                           ca.repmat(Wff, 1, M))
        return ca.Function(f"final_{N}_{M}", [x0, V, Wf, P, Wh, R, Al, Pb, Wff], [Xh[:, M - 1]])

    def final(self, x0: np.ndarray, V: np.ndarray, p_star: np.ndarray, W: np.ndarray, tail: Tail,
              w_ff: np.ndarray | None = None) -> np.ndarray:
        """The prediction's last state (6,), as :meth:`__call__`'s ``X[K]`` (with hold steps only)."""
        if self._final is None:
            raise ValueError("the last state alone is computed for a prediction with hold steps (M > 0)")
        V = np.asarray(V, dtype=float).reshape(self.N, NU)
        W = np.asarray(W, dtype=float).reshape(self.K, NW)
        return self._final(x0, V.T, W[:self.N].T, p_star, W[self.N:].T, tail.ref.T, tail.alpha[None, :],
                           tail.p_star, W[0] if w_ff is None else w_ff)[0]

    def __call__(self, x0: np.ndarray, V: np.ndarray, p_star: np.ndarray | None, W: np.ndarray,
                 tail: Tail | None = None, w_ff: np.ndarray | None = None) -> Linearization:
        """States and sensitivities for the inputs ``V`` (N, 3), hold point, flows ``W`` (K, 2) and the tail's
        reference (required when ``M > 0``).
        """
        N, M, K, n_s = self.N, self.M, self.K, self.n_s
        V = np.asarray(V, dtype=float).reshape(N, NU)
        W = np.asarray(W, dtype=float).reshape(K, NW)
        p_star = np.zeros(2) if p_star is None else np.asarray(p_star, dtype=float)
        X = np.empty((K + 1, NX))
        S = np.empty((K + 1, NX, n_s))
        U = np.empty((K, NU))
        X[0], U[:N] = x0, V
        S[0] = 0.0
        S[0, :, n_s - NX:] = np.eye(NX)
        if M:
            if tail is None:
                raise ValueError("a prediction with hold steps needs the tail's reference")
            Xf, Sf, Xh, Sh, Uh = self._fn(x0, V.T, W[:N].T, p_star, W[N:].T, tail.ref.T, tail.alpha[None, :],
                                          tail.p_star, W[0] if w_ff is None else w_ff)
            X[N + 1:] = Xh.reshape(NX, M).T
            S[N + 1:] = Sh.reshape(NX, M, n_s).transpose(1, 0, 2)
            U[N:] = Uh.reshape(NU, M).T
        else:
            Xf, Sf = self._fn(x0, V.T, W.T)
        X[1:N + 1] = Xf.reshape(NX, N).T
        S[1:N + 1] = Sf.reshape(NX, N, n_s).transpose(1, 0, 2)
        return Linearization(X=X, U=U, S=S, V=V, p_star=p_star, W=W, tail=tail)
