r"""The stopping policy of the certificate: track a reference that comes to rest, then hold it.

Every plan the ``filter`` mode certifies ends with this state feedback, which tracks
a reference :math:`(r, \dot r, \psi_r, \ddot r)` running along the route and coming
to rest at a hold point (:mod:`~asv_safety.control.backup`), and which, left
running, holds that point for ever (:mod:`~asv_safety.control.terminal`). Written
once for NumPy and CasADi:

.. math::

    F_e = -K_p (p - r) - K_d (\dot p - \dot r), \qquad
    [\tau_u, \tau_v] = R(\psi)^\top F_e + M \ddot r_b + D(\dot r_b) \dot r_b - R(\psi)^\top \hat w, \qquad
    \tau_r = -K_h \sin(\psi - \psi_r) - K_r r,

with :math:`\dot r_b, \ddot r_b` the reference's velocity and acceleration in the
body frame: the feedforward makes the reference itself a trajectory of the model
under the flow estimate :math:`\hat w`, so the feedback only answers the errors.

The thrust allocation keeps yaw first, then surge, then sway:
:math:`\tau_r` is clipped to the yaw authority, :math:`\tau_u` to what the
thrusters that do not act in sway allow, and :math:`\tau_v` to the interval in
which every thruster stays within its bounds; a final clip keeps
:math:`u_{min} \le F \le u_{max}` whatever the matrix. With the printed thrust
matrix a sway force :math:`f_1` comes with a yaw moment :math:`0.5 f_1` that only
:math:`0.1 (f_3 - f_2)` can balance, which is why the held heading matters
(:class:`~asv_safety.control.terminal.TerminalSet`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import linprog

from .._ops import NUMPY, Ops
from ..model import CyberShipII, damping_force

__all__ = ["STOP_GAINS", "HoldGains", "HoldLaw"]


@dataclass(frozen=True)
class HoldGains:
    """Gains of the stopping policy (tuned for CyberShip II, about 24 kg)."""

    kp: float = 10.0
    """Position gain (N/m)."""
    kd: float = 35.0
    """Earth-frame velocity gain (N s/m)."""
    kr: float = 6.0
    """Yaw-rate damping (N m s)."""
    kh: float = 4.0
    """Heading gain (N m/rad) towards the reference heading."""


STOP_GAINS = HoldGains()
"""A critically damped tracking (about 3 s to settle) of a reference along the route: a smooth closed
loop, well linearized, whose robust tube at rest is about 0.2 m for the paper's flow box."""


class HoldLaw:
    r"""The hold policy :math:`\\pi(x; p^\\star)` of the module docstring.

    Parameters
    ----------
    model : CyberShipII
        Its thrust matrix and parameters.
    u_min, u_max : array_like, shape (3,)
    gains : HoldGains
    """

    def __init__(self, model: CyberShipII, u_min: Any, u_max: Any, gains: HoldGains | None = None) -> None:
        self.model = model
        self.gains = HoldGains() if gains is None else gains
        self.u_min = np.asarray(u_min, dtype=float)
        self.u_max = np.asarray(u_max, dtype=float)
        self.Binv = model.B_T_inv
        b2, b3 = self.Binv[:, 1], self.Binv[:, 2]
        self._sway = [j for j in range(3) if abs(b2[j]) > 1e-12]
        self._rest = [j for j in range(3) if abs(b2[j]) <= 1e-12]
        self.yaw_range = self._yaw_authority(b2, b3)

    def _yaw_authority(self, b2: np.ndarray, b3: np.ndarray) -> tuple[float, float]:
        """The yaw moments reachable with no surge force, any sway force (an LP over (tau_v, tau_r))."""
        A = np.column_stack([b2, b3])
        A_ub = np.vstack([A, -A])
        b_ub = np.concatenate([self.u_max, -self.u_min])
        out = []
        for sign in (-1.0, 1.0):
            res = linprog([0.0, -sign], A_ub=A_ub, b_ub=b_ub, bounds=[(None, None)] * 2, method="highs")
            out.append(float(res.x[1]) if res.success else 0.0)
        return out[0], out[1]

    def track(self, x: Any, ref: Any, ops: Ops = NUMPY, smooth: bool = False, w_ff: Any = None) -> Any:
        r"""Thrust tracking ``ref = [r_x, r_y, \dot r_x, \dot r_y, \psi_r, \ddot r_x, \ddot r_y]`` (..., 7).

        :math:`F_e = -K_p (p - r) - K_d (\dot p - \dot r)` plus the feedforward that makes the
        reference itself a trajectory of the model (inertia times the reference's acceleration, the
        damping at its velocity, minus the flow ``w_ff`` when given), :math:`\tau_r = -K_h
        \sin(\psi - \psi_r) - K_r r`, allocated like :meth:`force`. With the feedforward the
        nominal prediction barely needs feedback, so it stays far from the thrust bounds and its
        linearization is accurate. ``smooth=True``: the unsaturated policy.
        """
        g = self.gains
        get = ops.get
        psi, u, v, r = get(x, 2), get(x, 3), get(x, 4), get(x, 5)
        c, s = ops.cos(psi), ops.sin(psi)
        Fx = -g.kp * (get(x, 0) - get(ref, 0)) - g.kd * (c * u - s * v - get(ref, 2))
        Fy = -g.kp * (get(x, 1) - get(ref, 1)) - g.kd * (s * u + c * v - get(ref, 3))
        tau_u, tau_v = c * Fx + s * Fy, -s * Fx + c * Fy
        p = self.model.params
        rdx, rdy, rax, ray = get(ref, 2), get(ref, 3), get(ref, 5), get(ref, 6)
        nu_ref = ops.stack([c * rdx + s * rdy, -s * rdx + c * rdy, 0.0 * rdx])
        damp = damping_force(nu_ref, p, ops)
        tau_u = tau_u + (p.m - p.Xud) * (c * rax + s * ray) + damp[0]
        tau_v = tau_v + (p.m - p.Yvd) * (-s * rax + c * ray) + damp[1]
        if w_ff is not None:
            tau_u = tau_u - (c * get(w_ff, 0) + s * get(w_ff, 1))
            tau_v = tau_v - (-s * get(w_ff, 0) + c * get(w_ff, 1))
        tau_r = -g.kh * ops.sin(psi - get(ref, 4)) - g.kr * r
        if smooth:
            B = self.Binv
            tau = [tau_u, tau_v, tau_r]
            return ops.stack([B[j, 0] * tau[0] + B[j, 1] * tau[1] + B[j, 2] * tau[2] for j in range(3)])
        return self.allocate(tau_u, tau_v, tau_r, ops)

    def allocate(self, tau_u: Any, tau_v: Any, tau_r: Any, ops: Ops) -> Any:
        """Thrusts for a body force, yaw first, then surge, then sway (see the module docstring)."""
        B, lo, hi = self.Binv, self.u_min, self.u_max

        def clip(val: Any, a: Any, b: Any) -> Any:
            return ops.fmin(ops.fmax(val, a), b)

        tau_r = clip(tau_r, self.yaw_range[0], self.yaw_range[1])
        for j in self._rest:  # thrusters without a sway share bound the surge force
            if abs(B[j, 0]) > 1e-12:
                a = (lo[j] - B[j, 2] * tau_r) / B[j, 0]
                b = (hi[j] - B[j, 2] * tau_r) / B[j, 0]
                tau_u = clip(tau_u, ops.fmin(a, b), ops.fmax(a, b))
        for j in self._sway:  # and the sway force takes what is left
            base = B[j, 0] * tau_u + B[j, 2] * tau_r
            a, b = (lo[j] - base) / B[j, 1], (hi[j] - base) / B[j, 1]
            tau_v = clip(tau_v, ops.fmin(a, b), ops.fmax(a, b))
        F = [B[j, 0] * tau_u + B[j, 1] * tau_v + B[j, 2] * tau_r for j in range(3)]
        return ops.stack([clip(F[j], lo[j], hi[j]) for j in range(3)])

