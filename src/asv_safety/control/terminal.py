r"""Where a certified plan ends: at rest at a hold point, inside the stopping policy's robust tube.

Every certified plan ends with the stopping policy :math:`\pi` of
:mod:`~asv_safety.control.hold` tracking a reference that comes to rest at a hold
point :math:`p^\star` with a heading :math:`\psi^\star`. Left running after the
plan, the same policy keeps holding there, so the plan's promise for ever is the
closed loop at rest, linearized: with :math:`x^\star = (p^\star, \psi^\star, 0, 0, 0)`,

.. math::

    \delta x_{n+1} = A\,\delta x_n + E\,(w_n - \hat w), \qquad
    A = \frac{\partial f_d(x, \pi(x), w)}{\partial x}\Big|_{x^\star}, \quad
    E = \frac{\partial f_d}{\partial w}\Big|_{x^\star},

under any flow sequence of the box (the policy's feedforward is the estimate
:math:`\hat w`). For a direction :math:`g` (a barrier's gradient) the position
:math:`g^\top C \delta x_n` (:math:`C` picks the position) then never exceeds

.. math::

    R(\delta x_K) = \max_g \Big[\, \max_{n \ge 0} |g^\top C A^n|\, |\delta x_K|
        + \sum_{n \ge 0} |g^\top C A^n E|\, \Delta \Big],
    \qquad \Delta = |c - \hat w| + r,

after the plan's last step :math:`K`, where :math:`|\delta x_K|` bounds how far
the plan's last state may be from :math:`x^\star` (its nominal distance plus its
tube, component by component) and :math:`(c, r)` is the box's centre and half
width. The second sum is the minimal robust invariant set of the linear closed
loop (Kolmanovsky and Gilbert, 1998), truncated where :math:`A^n` has decayed
below :data:`_DECAY`. The certificate keeps the disk of radius :math:`R` around
:math:`p^\star` clear of every barrier.

**Holding needs thrust.** At rest the thrusters must cancel the flow, and with the
printed thrust matrix a sway force comes with a yaw moment that the surge
thrusters balance only up to about 1.6 N: a beam flow of 2 N (the box's corner
at 45 degrees to the hull) cannot be held. :class:`TerminalSet` therefore lists
the headings at which every corner of the box is held with
:math:`B_T^{-1}\tau` inside the thrust bounds less a headroom for the feedback,
and the plan comes to rest at a holdable heading. A box that no heading holds is
refused: no plan could end safely.

**Holding needs thrust to spare.** Holdable is not enough: at the edge of a holdable
window every corner is held with only the headroom to spare, and the flow actually
met may use most of the rest. The policy's position feedback then saturates at a few
centimetres of error, the linear tube no longer describes the hold, and the flow
carries the vessel off its hold point. Under a flow at the box's bound across the
hull (a bank the flow pushes toward) this is what happens at the windows nearest a
heading along the route. With the flow estimate :math:`\hat w` known, the heading is
therefore the holdable one nearest the vessel's at which the thrusters hold
:math:`\hat w` with at least the force the feedback uses at the edge of the linear
tube, :math:`k_p \rho_0` (:attr:`TerminalSet.feedback_force`; :math:`\rho_0` the
linear tube's radius at rest, without the nonlinear factor), to spare on every
thruster: the linear tube describes the hold only while that feedback fits. When
no holdable heading leaves that much, the one that leaves most.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from .._ops import CASADI
from ..disturbance import DisturbanceSet
from ..errors import ConfigError
from ..model import NX, rk4, vessel_rhs
from .hold import HoldLaw

__all__ = ["TerminalSet"]

_DECAY = 1e-6
"""The tube sums stop once every entry of :math:`A^n` is below this."""
_HEADINGS = 360
"""Headings (a full turn) at which holding is checked and the tube bounds are computed."""
_DIRECTIONS = 16
"""Directions ``g`` (a full turn) of the default fan."""
_SLACK = 1e-3
"""Excursion (m) the calibration leaves to the radius's own rounding: with a box of zero width the
spread is zero and only the nonlinear error of the nominal drift remains, which no factor scales."""
_MAX_FACTOR = 64.0
"""A hold that strays further than this many linear tubes is not described by them: refused."""


class TerminalSet:
    """The hold points' robust tube (see the module docstring).

    Parameters
    ----------
    law : HoldLaw
        The stopping policy (it holds the last reference point for ever).
    box : DisturbanceSet
    dt : float
        Control period (s).
    headroom : float
        Thrust (N per thruster) kept free of the holding force for the feedback.
    """

    def __init__(self, law: HoldLaw, box: DisturbanceSet, dt: float, headroom: float = 0.3,
                 offsets: tuple[float, ...] = (0.0,)) -> None:
        self.law, self.box, self.dt, self.headroom = law, box, float(dt), float(headroom)
        self.offsets = tuple(float(o) for o in offsets)
        psi = np.linspace(0.0, 2.0 * math.pi, _HEADINGS, endpoint=False)
        self.headings = psi
        self.holdable = self._holdable(psi)
        if not self.holdable.any():
            raise ConfigError("flow.bound exceeds what the thrusters hold at rest at any heading "
                              f"(keeping {headroom:g} N for the feedback): no plan could end at rest",
                              field="flow.bound")
        self._jac = self._jacobian()
        g = np.linspace(0.0, 2.0 * math.pi, _DIRECTIONS, endpoint=False)
        self.directions = np.column_stack([np.cos(g), np.sin(g)])
        self._cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # per whole degree of heading: (x, y, psi) rows
        self._lever_cache: dict[tuple[int, float], tuple[np.ndarray, np.ndarray]] = {}  # seen at a circle's offset
        self.factor = 1.0
        self.factor = self._calibrate()
        mean, spread = self._parts(self.nearest_heading(0.0), None, None, None, None, None, 0.0, None, None)
        self.feedback_force = self.law.gains.kp * float(np.max(mean + spread))
        r"""Thrust (N per thruster) a hold keeps to spare under the flow estimate: the position feedback at
        the edge of the linear tube at rest, :math:`k_p \rho_0` (see the module docstring)."""

    def __repr__(self) -> str:
        return (f"TerminalSet(holdable={int(self.holdable.sum())}/{_HEADINGS} headings, "
                f"rho={self.radius(0.0).max():.3f} m at rest, nonlinear factor {self.factor:.2f})")

    def _holdable(self, psi: np.ndarray) -> np.ndarray:
        """Headings at which every corner of the box is held at rest inside the thrust bounds less the headroom."""
        ok = np.ones(len(psi), dtype=bool)
        for w in self.box.vertices():
            ok &= self.spare(psi, w) >= self.headroom
        return ok

    def spare(self, psi: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Thrust (N) the most loaded thruster has to spare when holding the flow ``w`` (2,) at rest at each
        heading of ``psi`` (K,): negative where ``w`` cannot be held there.
        """
        psi = np.asarray(psi, dtype=float)
        c, s = np.cos(psi), np.sin(psi)
        tau = np.column_stack([-(c * w[0] + s * w[1]), -(-s * w[0] + c * w[1]), np.zeros(len(psi))])
        F = tau @ self.law.Binv.T
        return np.min(np.minimum(self.law.u_max - F, F - self.law.u_min), axis=1)

    def nearest_heading(self, psi: float, w_hat: np.ndarray | None = None) -> float:
        """The holdable heading nearest ``psi`` (rad), on the same branch as ``psi``.

        With a flow estimate ``w_hat`` (2,), the nearest of those that hold it with
        :attr:`feedback_force` to spare, or the one that spares most when none does (the module
        docstring, *Holding needs thrust to spare*).
        """
        diff = np.angle(np.exp(1j * (self.headings - psi)))
        ok = self.holdable
        if w_hat is not None:
            spare = self.spare(self.headings, np.asarray(w_hat, dtype=float))
            best = float(spare[ok].max())
            ok = ok & (spare >= min(self.feedback_force, best) - 1e-9)
        j = int(np.argmin(np.where(ok, np.abs(diff), np.inf)))
        return float(psi + diff[j])

    def _jacobian(self) -> ca.Function:
        """``(A, E)`` of the stopping policy's closed loop at a state, holding a reference at rest."""
        p = self.law.model.params
        x, w, ref, wff = ca.SX.sym("x", NX), ca.SX.sym("w", 2), ca.SX.sym("ref", 7), ca.SX.sym("wff", 2)
        u = self.law.track(x, ref, CASADI, smooth=True, w_ff=wff)
        xn = rk4(lambda z: vessel_rhs(z, u, w, p, CASADI), x, self.dt, 1)
        return ca.Function("hold_closed_loop", [x, w, ref, wff], [ca.jacobian(xn, x), ca.jacobian(xn, w)])

    def gains(self, psi: float, offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        r"""The closed loop at rest at heading ``psi``, seen at a point ``offset`` (m) ahead on the centre line.

        That point (a hull circle's centre) moves as :math:`C_o \delta x` with
        :math:`C_o = [\,I_2 \;|\; o\, e'(\psi) \;|\; 0\,]`, :math:`e'(\psi) = (-\sin\psi, \cos\psi)`: the
        position and the heading's lever, linearized.

        Returns
        -------
        CA : ndarray, shape (n, 2, 6)
            :math:`C_o A^n` for ``n = 0 .. n-1``, until :math:`A^n` has decayed below :data:`_DECAY`.
        CAE : ndarray, shape (n, 2, 2)
            :math:`C_o A^n E`.
        """
        key = int(round(math.degrees(psi))) % 360
        CA3, CAE3 = self._gains(key)
        if offset == 0.0:
            return CA3[:, :2], CAE3[:, :2]
        if (key, offset) not in self._lever_cache:
            lever = offset * np.array([-math.sin(math.radians(key)), math.cos(math.radians(key))])[:, None]
            self._lever_cache[(key, offset)] = (CA3[:, :2] + lever * CA3[:, 2:3], CAE3[:, :2] + lever * CAE3[:, 2:3])
        return self._lever_cache[(key, offset)]

    def _gains(self, key: int) -> tuple[np.ndarray, np.ndarray]:
        """``A^n`` and ``A^n E``, rows ``x, y, psi``, at rest at heading ``key`` (whole degrees), cached."""
        if key not in self._cache:
            psi_k = math.radians(key)
            x = np.array([0.0, 0.0, psi_k, 0.0, 0.0, 0.0])
            ref = np.array([0.0, 0.0, 0.0, 0.0, psi_k, 0.0, 0.0])
            A, E = (np.asarray(M) for M in self._jac(x, np.zeros(2), ref, np.zeros(2)))
            if np.max(np.abs(np.linalg.eigvals(A))) >= 1.0:
                raise ConfigError("the stopping policy does not hold a point at rest (unstable closed loop)",
                                  field="filter")
            CA, An = [], np.eye(NX)
            while np.max(np.abs(An)) >= _DECAY and len(CA) < 10000:
                CA.append(An[:3].copy())
                An = A @ An
            CA_arr = np.array(CA)
            self._cache[key] = (CA_arr, CA_arr @ E)
        return self._cache[key]

    def _calibrate(self, seconds: float = 20.0, seed: int = 0) -> float:
        """How much the nonlinear, saturating hold strays beyond the linear spread: :attr:`factor`.

        Simulates, in one batch on the nonlinear model, holds at holdable headings (at most 8), with
        the feedforward at the box's centre and corners, under every corner of the box held constant
        and under random sequences of the box, from rest and from deviations the size of a plan's
        end; returns the least factor (at least 1, to 1 %) with which :meth:`radius` bounds every
        excursion along every direction. Deterministic (``seed``).
        """
        rng = np.random.default_rng(seed)
        psi_all = self.headings[self.holdable]
        psi_all = psi_all[np.linspace(0, len(psi_all) - 1, min(8, len(psi_all))).astype(int)]
        c, r = self.box.center, self.box.half_width
        signs = np.array([[0, 0], [1, 1], [1, -1], [-1, 1], [-1, -1]], float)
        w_ffs, flows = c + signs * r, self.box.vertices()
        dev = np.array([0.0, 0.0, 0.02, 0.03, 0.03, 0.01])  # a plan's end: positions on target, some motion
        cases = [(psi, wf, kind, sgn) for psi in psi_all for wf in w_ffs for kind in range(len(flows) + 1)
                 for sgn in (0.0, 1.0)]
        n = len(cases)
        psi = np.array([k[0] for k in cases])
        w_ff = np.array([k[1] for k in cases])
        x = np.zeros((n, NX))
        x[:, 2] = psi
        x += np.array([k[3] for k in cases])[:, None] * dev * rng.choice([-1.0, 1.0], (n, NX))
        e0 = x - np.column_stack([np.zeros((n, 2)), psi, np.zeros((n, 3))])
        ref = np.zeros((n, 7))
        ref[:, 4] = psi
        kinds = np.array([k[2] for k in cases])
        offs = np.asarray(self.offsets)
        far = np.full((n, len(offs), len(self.directions)), -np.inf)  # every circle of the hull, every direction
        for _ in range(int(round(seconds / self.dt))):
            w = np.where((kinds < len(flows))[:, None], flows[np.minimum(kinds, len(flows) - 1)],
                         c + r * rng.uniform(-1.0, 1.0, (n, 2)))
            x = self.law.model.step(x, self.law.track(x, ref, w_ff=w_ff), w, self.dt)
            lever = np.column_stack([np.cos(x[:, 2]) - np.cos(psi), np.sin(x[:, 2]) - np.sin(psi)])
            q = x[:, None, :2] + offs[None, :, None] * lever[:, None, :]
            far = np.maximum(far, -(q @ self.directions.T))
        parts = [[self._parts(float(psi[i]), e0[i], None, w_ff[i], None, None, 0.0, None, None, o) for o in offs]
                 for i in range(n)]

        def holds(f: float) -> bool:
            return all(np.all(far[i, j] <= np.max(m + f * s, axis=0) + _SLACK)
                       for i, circles in enumerate(parts) for j, (m, s) in enumerate(circles))

        lo, hi = 1.0, 1.0
        while not holds(hi):
            if hi >= _MAX_FACTOR:
                raise ConfigError(f"the stopping policy strays more than {_MAX_FACTOR:g} times its linear tube "
                                  "beyond it under the flow box: the hold radius would not bound it",
                                  field="flow.bound")
            lo, hi = hi, 2.0 * hi
        while hi - lo > 0.01:
            mid = 0.5 * (lo + hi)
            lo, hi = (lo, mid) if holds(mid) else (mid, hi)
        return hi

    def spread(self, w_hat: np.ndarray) -> np.ndarray:
        """``Delta = |c - w_hat| + r`` (2,): how far the true flow may be from the policy's feedforward."""
        return np.abs(self.box.center - np.asarray(w_hat, dtype=float)) + self.box.half_width

    def radius(self, psi: float, e: np.ndarray | None = None, S_w: np.ndarray | None = None,
               w_hat: np.ndarray | None = None, S_0: np.ndarray | None = None, cov: np.ndarray | None = None,
               kappa: float = 0.0, directions: np.ndarray | None = None, w_plan: np.ndarray | None = None,
               offset: float = 0.0) -> np.ndarray:
        r"""How far, against each direction, the held vessel may stray from the hold point (m), for ever
        after the plan.

        With :math:`m_n` the nominal offset after ``n`` more steps (the plan's end deviation and the
        box's centre acting, both propagated) and :math:`\sigma_n` the spread the box's half width
        and the initial estimate add,

        .. math::

            R_g = \max_n \big[ -g^\top m_n + c_{nl}\, \sigma_{g,n} \big], \quad
            m_n = C A^n \big(e + S_W \bar c\big) + \sum_{i<n} C A^i E\,(c - w_{ff}),

            \sigma_{g,n} = \sum_j |g^\top C A^n S_j|\, r + \sum_{i<n} |g^\top C A^i E|\, r
                + \kappa \sqrt{g^\top C A^n S_0 P S_0^\top A^{n\top} C^\top g},

        with :math:`\bar c = (c - \hat w, \dots)` the box's centre relative to the plan's flow and
        :math:`c_{nl}` (:attr:`factor`) what the saturating nonlinear hold adds to the linear
        spread (measured at construction). Both terms are those of the linear reachable set, so
        the radius does not depend on the flow the plan was predicted with (to first order): the
        shifted plan keeps its radius when the estimate changes. For a barrier whose clearance
        :math:`d` is convex in the position and :math:`g` its gradient at :math:`p^\star`,
        :math:`d \ge d(p^\star) - R_g` over the whole hold.

        Parameters
        ----------
        psi : float
            Heading at rest (rad).
        e : ndarray, shape (6,), optional
            The plan's last state minus the state at rest at the hold point (under ``w_plan``).
        S_w : ndarray, shape (6, 2K), optional
            Its sensitivity to the plan's flows, step by step.
        w_hat : ndarray, shape (2,), optional
            The hold's feedforward flow (the box's centre by default).
        S_0, cov, kappa : optional
            Its sensitivity to the initial state, that state's covariance and how many deviations count.
        directions : ndarray, shape (n_g, 2), optional
            Unit directions (the barriers' gradients); by default a full fan of them.
        w_plan : ndarray, shape (2,), optional
            The flow the plan was predicted with; ``w_hat`` by default.
        offset : float
            Where on the centre line the excursion is measured (m ahead of the reference point: a
            hull circle's centre, whose rest point is :math:`p^\star + o\, e(\psi)`; :meth:`gains`).

        Returns
        -------
        ndarray, shape (n_g,)
        """
        mean, spread = self._parts(psi, e, S_w, w_hat, S_0, cov, kappa, directions, w_plan, offset)
        return np.max(mean + self.factor * spread, axis=0)

    def _parts(self, psi: float, e: np.ndarray | None, S_w: np.ndarray | None, w_ff: np.ndarray | None,
               S_0: np.ndarray | None, cov: np.ndarray | None, kappa: float, directions: np.ndarray | None,
               w_plan: np.ndarray | None, offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """``-g^T m_n`` and ``sigma_{g,n}`` of :meth:`radius`, each (n, n_g)."""
        CA, CAE = self.gains(psi, offset)
        G = self.directions if directions is None else np.asarray(directions, dtype=float)
        c, r = self.box.center, self.box.half_width
        w_ff = c if w_ff is None else np.asarray(w_ff, dtype=float)
        w_plan = w_ff if w_plan is None else np.asarray(w_plan, dtype=float)
        T = G @ CA  # (n, n_g, 6); matmul broadcasts over n, ten times faster than einsum here
        TE = G @ CAE  # (n, n_g, 2)
        zero = np.zeros((1, len(G)))
        mean = np.concatenate([zero, np.cumsum(TE @ (c - w_ff), axis=0)[:-1]])
        spread = np.concatenate([zero, np.cumsum(np.abs(TE) @ r, axis=0)[:-1]])
        dx = np.zeros(NX) if e is None else np.asarray(e, dtype=float).copy()
        if S_w is not None:
            K = S_w.shape[1] // 2
            dx = dx + S_w @ np.tile(c - w_plan, K)
            # one (n n_g, 6) x (6, 2K) product, not n stacked small ones, and its absolute value in place (a
            # second array this large costs fresh pages at every call): the same sums, ten times faster
            rows = T.reshape(-1, NX) @ S_w
            spread = spread + (np.abs(rows, out=rows) @ np.tile(r, K)).reshape(len(T), len(G))
        mean = mean + T @ dx
        if cov is not None and S_0 is not None and kappa > 0.0:
            TS = T.reshape(-1, NX) @ S_0
            quad = np.sum((TS @ cov) * TS, axis=1).reshape(len(T), len(G))
            spread = spread + kappa * np.sqrt(np.maximum(quad, 0.0))
        return -mean, spread

    def rest(self, p_star: np.ndarray, psi_star: float) -> np.ndarray:
        """The state at rest at the hold point (6,)."""
        return np.array([p_star[0], p_star[1], psi_star, 0.0, 0.0, 0.0])
