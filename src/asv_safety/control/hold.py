r"""The backup policy of the certificate: hold a position, weathervaning into the flow.

The certificate of the ``filter`` mode ends every plan with this policy, which
brings the vessel to rest at a point :math:`p^\star` and holds it there. It is a
state feedback (it never sees the flow), written once for NumPy and CasADi:

.. math::

    F_e = -K_p (p - p^\star) - K_d \dot p, \qquad
    [\tau_u, \tau_v] = R(\psi)^\top F_e, \qquad
    \tau_r = -K_r r - K_\psi\,\sigma(|e|)\,\delta(\psi, e),

with :math:`e = p - p^\star`, :math:`\sigma(|e|) = \min(|e|/e_0, 1)` and
:math:`\delta` the heading error to the nearer of the bow-upstream and
stern-upstream directions (upstream is :math:`-e`: a steady flow pushes the hull
downstream of the hold point). The flow then comes from ahead or astern, where the
surge thrusters take it: with the printed thrust matrix a sway force :math:`f_1`
comes with a yaw moment :math:`0.5 f_1` that only :math:`0.1 (f_3 - f_2)` can
balance, so a beam flow of 2 N cannot be held at a fixed heading.

The thrust allocation keeps yaw first, then surge, then sway:
:math:`\tau_r` is clipped to the yaw authority, :math:`\tau_u` to what the
thrusters that do not act in sway allow, and :math:`\tau_v` to the interval in
which every thruster stays within its bounds; a final clip keeps
:math:`u_{min} \le F \le u_{max}` whatever the matrix.

:func:`hold_radius` measures, on the nonlinear model, how far the held vessel
strays from :math:`p^\star`: from every state of the terminal set (near
:math:`p^\star`, nearly at rest, any heading) under every constant flow of the box
(its corners and the directions of its circumscribed circle). The certificate
keeps a disk of that radius around :math:`p^\star` clear of every barrier.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy.optimize import linprog

from .._ops import NUMPY, Ops
from ..disturbance import DisturbanceSet
from ..model import CyberShipII, rk4, vessel_rhs

__all__ = ["HoldGains", "HoldLaw", "TerminalSet", "hold_radius"]


@dataclass(frozen=True)
class HoldGains:
    """Gains of the hold policy (tuned for CyberShip II, about 24 kg)."""

    kp: float = 15.0
    """Position gain (N/m)."""
    kd: float = 100.0
    """Earth-frame velocity gain (N s/m): it saturates above a few cm/s, so the policy brakes hard."""
    kr: float = 6.0
    """Yaw-rate damping (N m s)."""
    kpsi: float = 5.0
    """Weathervaning gain (N m/rad)."""
    vane_distance: float = 0.2
    """Offset (m) from the hold point at which weathervaning reaches its full gain."""
    vane_start: float = 0.2
    """Offset (m) below which the policy does not weathervane (a transient, not the flow)."""
    force_limit: float = 1e9
    """Largest earth-frame holding force (N): the demand is scaled down as a vector (its direction kept)."""


@dataclass(frozen=True)
class TerminalSet:
    """Where every certified plan ends, and what the hold policy guarantees from there.

    A plan ends inside ``{|p - p*| <= rho_in, |u|, |v| <= nu_in, |r| <= r_in}``; from any such
    state the hold policy keeps ``|p - p*| <= rho_hold`` under every constant flow of the box.
    """

    rho_in: float = 0.2
    nu_in: float = 0.05
    r_in: float = 0.15
    rho_hold: float = 0.5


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

    def force(self, x: Any, p_star: Any, ops: Ops = NUMPY, vane: bool = True) -> Any:
        """Thrust ``F`` (shape (..., 3)) at states ``x`` (..., 6) holding at ``p_star`` (..., 2).

        ``vane=False`` leaves out the weathervaning: the policy of the certificate's prediction,
        which uses the flow estimate (never stronger than the thrusters can hold at any heading
        when it lies in the box's inscribed circle); weathervaning is for the worst flows of the box.
        """
        g = self.gains
        get = ops.get
        psi, u, v, r = get(x, 2), get(x, 3), get(x, 4), get(x, 5)
        c, s = ops.cos(psi), ops.sin(psi)
        ex, ey = get(x, 0) - get(p_star, 0), get(x, 1) - get(p_star, 1)
        Fx = -g.kp * ex - g.kd * (c * u - s * v)
        Fy = -g.kp * ey - g.kd * (s * u + c * v)
        scale = ops.fmin(1.0, g.force_limit / ops.sqrt(Fx * Fx + Fy * Fy + 1e-12))
        Fx, Fy = scale * Fx, scale * Fy
        tau_u, tau_v = c * Fx + s * Fy, -s * Fx + c * Fy
        dist = ops.sqrt(ex * ex + ey * ey + 1e-12)
        a = psi - ops.atan2(-ey, -ex) + 0.5 * math.pi
        delta = a - math.pi * ops.floor(a / math.pi) - 0.5 * math.pi  # to the nearer of bow or stern upstream
        weight = ops.fmin(ops.fmax((dist - g.vane_start) / g.vane_distance, 0.0), 1.0) if vane else 0.0
        tau_r = -g.kr * r - g.kpsi * weight * delta
        return self.allocate(tau_u, tau_v, tau_r, ops)

    def smooth_force(self, x: Any, p_star: Any, ops: Ops = NUMPY) -> Any:
        """The policy without weathervaning and without saturation: its smooth part.

        The certificate propagates disturbances through the hold steps with this feedback (a
        well-conditioned linearization); the nominal prediction uses :meth:`force` itself.
        """
        g = self.gains
        get = ops.get
        psi, u, v, r = get(x, 2), get(x, 3), get(x, 4), get(x, 5)
        c, s = ops.cos(psi), ops.sin(psi)
        ex, ey = get(x, 0) - get(p_star, 0), get(x, 1) - get(p_star, 1)
        Fx = -g.kp * ex - g.kd * (c * u - s * v)
        Fy = -g.kp * ey - g.kd * (s * u + c * v)
        tau = [c * Fx + s * Fy, -s * Fx + c * Fy, -g.kr * r]
        B = self.Binv
        return ops.stack([B[j, 0] * tau[0] + B[j, 1] * tau[1] + B[j, 2] * tau[2] for j in range(3)])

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


def _key(law: HoldLaw, box: DisturbanceSet, terminal: TerminalSet, dt: float) -> str:
    blob = json.dumps({"vessel": repr(law.model.params), "gains": asdict(law.gains), "lo": box.lower,
                       "hi": box.upper, "u": [list(law.u_min), list(law.u_max)], "terminal": asdict(terminal),
                       "dt": dt}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:24]


def hold_radius(law: HoldLaw, box: DisturbanceSet, terminal: TerminalSet, dt: float, *, seconds: float = 50.0,
                headings: int = 12, directions: int = 8, seed: int = 0) -> float:
    """The largest distance from ``p*`` the held vessel reaches, over constant flows of the box.

    Simulates the nonlinear model (RK4, 4 sub-steps) from states of the terminal set (its
    corners in velocity and position, at ``headings`` headings, plus random states inside it)
    under the box's corners and ``directions`` flows on its circumscribed circle, clipped to the
    box, for ``seconds``. Deterministic (seeded).

    Returns
    -------
    float
        The radius (m).
    """
    rng = np.random.default_rng(seed)
    flows = [np.array(v) for v in itertools.product(*zip(box.lower, box.upper, strict=True))]
    rad = np.hypot(*box.half_width)
    for a in np.linspace(0.0, 2.0 * math.pi, directions, endpoint=False):
        flows.append(np.clip(box.center + rad * np.array([math.cos(a), math.sin(a)]), box.lower, box.upper))
    starts = []
    t = terminal
    for psi in np.linspace(0.0, 2.0 * math.pi, headings, endpoint=False):
        starts.append([0.0, 0.0, psi, 0.0, 0.0, 0.0])
        for _ in range(3):
            ang = rng.uniform(0.0, 2.0 * math.pi)
            starts.append([t.rho_in * math.cos(ang), t.rho_in * math.sin(ang), psi,
                           t.nu_in * rng.choice([-1.0, 1.0]), t.nu_in * rng.choice([-1.0, 1.0]),
                           t.r_in * rng.choice([-1.0, 1.0])])
    X = np.array([s for s in starts for _ in flows], dtype=float)
    W = np.array([w for _ in starts for w in flows])
    zero = np.zeros((len(X), 2))
    worst = float(np.max(np.hypot(X[:, 0], X[:, 1])))
    params = law.model.params
    for _ in range(int(round(seconds / dt))):
        F = law.force(X, zero)
        X = rk4(lambda z, F=F: vessel_rhs(z, F, W, params, NUMPY), X, dt, 4)
        worst = max(worst, float(np.max(np.hypot(X[:, 0], X[:, 1]))))
    return worst


def cached_hold_radius(law: HoldLaw, box: DisturbanceSet, terminal: TerminalSet, dt: float) -> float:
    """:func:`hold_radius`, remembered on disk (next to the compiled functions) by its inputs."""
    from .codegen import cache_directory

    path = cache_directory() / "hold" / f"{_key(law, box, terminal, dt)}.json"
    try:
        return float(json.loads(path.read_text())["rho_hold"])
    except (OSError, ValueError, KeyError):
        pass
    rho = hold_radius(law, box, terminal, dt)
    try:
        from .._files import atomic_write_text

        atomic_write_text(path, json.dumps({"rho_hold": rho}))
    except OSError:
        pass  # a cache that cannot be written only costs the computation next time
    return rho
