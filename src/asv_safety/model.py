r"""CyberShip II, 3 DOF, written once for NumPy and CasADi.

State :math:`x = [x, y, \psi, u, v, r]` (north m, east m, heading rad, surge
m/s, sway m/s, yaw rate rad/s), thrust :math:`F = [f_1, f_2, f_3]` (N) and
earth-frame flow force :math:`w = [w_x, w_y]` (N).

.. math::

    \dot\eta = J(\psi)\,\nu, \qquad
    M\dot\nu + C(\nu)\nu + D(\nu)\nu = B_T F + \tau_d, \qquad
    \tau_d = \begin{bmatrix} R(\psi)^\top w \\ 0 \end{bmatrix}

with :math:`M = M_{RB} + M_A`, :math:`C = C_{RB} + C_A` and the damping
:math:`D` in its dissipative form (the paper prints the hydrodynamic
coefficients without the minus sign; see ``docs/model.md``).

The right-hand side :func:`vessel_rhs` is written as scalar expressions over
an :class:`~asv_safety._ops.Ops` namespace; :class:`CyberShipII` evaluates it
with NumPy (plant, tests) and builds CasADi Functions from it (MPC, Jacobians).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import casadi as ca
import numpy as np

from . import _checks as check
from ._ops import CASADI, NUMPY, Ops
from .errors import ConfigError, DimensionError
from .hull import HULLS

__all__ = ["NX", "NU", "NW", "THRUST_MATRICES", "VesselParams", "CyberShipII", "vessel_rhs", "coriolis_force",
           "damping_force", "flow_in_body", "rk4", "wrap_angle"]

NX, NU, NW = 6, 3, 2
"""Sizes of the state, thrust and flow-force vectors."""

THRUST_MATRICES: dict[str, Callable[[float, float], list[list[float]]]] = {
    # The matrix printed in the paper: f3 surge, f1 sway, f2 a pure yaw moment.
    "paper": lambda lx, ly: [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [lx, -ly, ly]],
    # Kordabad et al. (2021): two stern thrusters that both push forward.
    "twin-stern": lambda lx, ly: [[0.0, 1.0, 1.0], [1.0, 0.0, 0.0], [lx, -ly, ly]],
}
"""Named thrust allocation matrices ``B_T(lx, ly)``."""


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles to (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=float), 2.0 * np.pi)


_DISSIPATIVE = {"surge": ("Xu", "Xuu", "Xuuu"), "sway": ("Yv", "Yvv"), "yaw": ("Nr", "Nrr")}
"""Each axis's damping on itself: every one <= 0 and not all of an axis 0 (the axis dissipates)."""


@dataclass(frozen=True)
class VesselParams:
    """Physical parameters of CyberShip II (Skjetne, Smogeli & Fossen 2004).

    Hydrodynamic coefficients carry the signs of the literature (negative
    damping derivatives); :func:`vessel_rhs` negates them into a dissipative
    damping matrix.
    """

    m: float = 23.8
    """Mass (kg)."""
    Iz: float = 1.76
    """Yaw moment of inertia (kg m^2)."""
    xg: float = 0.046
    """Longitudinal position of the centre of gravity (m)."""
    Xud: float = -2.0
    """Added mass in surge."""
    Yvd: float = -10.0
    """Added mass in sway."""
    Yrd: float = 0.0
    """Added mass, sway force from yaw acceleration."""
    Nvd: float = 0.0
    """Added mass, yaw moment from sway acceleration."""
    Nrd: float = -1.0
    """Added inertia in yaw."""
    Xu: float = -0.72253
    """Linear surge damping."""
    Xuu: float = -1.32742
    """Quadratic surge damping X_{|u|u}."""
    Xuuu: float = -5.86643
    """Cubic surge damping X_{uuu}."""
    Yv: float = -0.88965
    """Linear sway damping."""
    Yvv: float = -36.47287
    """Y_{|v|v}."""
    Yrv: float = -0.805
    """Y_{|r|v}."""
    Yr: float = -7.250
    """Linear sway damping from yaw rate."""
    Yvr: float = -0.845
    """Y_{|v|r}."""
    Yrr: float = -3.450
    """Y_{|r|r}."""
    Nv: float = 0.03130
    """Linear yaw damping from sway."""
    Nvv: float = 3.95645
    """N_{|v|v}."""
    Nrv: float = 0.130
    """N_{|r|v}."""
    Nr: float = -1.900
    """Linear yaw damping."""
    Nvr: float = 0.080
    """N_{|v|r}."""
    Nrr: float = -0.750
    """N_{|r|r}."""
    length: float = 1.255
    """Hull length l (m)."""
    beam: float = 0.29
    """Hull beam w (m)."""
    hull: str = "circle"
    """How the barriers see the hull: ``"circle"`` (one of radius ``r_a`` around it, the paper's, and what
    ``safe`` and ``min_h_*`` mean when a scenario names no hull) or ``"circles"`` (three along its centre line,
    what the shipped scenarios name); :mod:`asv_safety.hull`."""
    lx: float = 0.5
    """Longitudinal thruster offset (m); not given in the paper."""
    ly: float = 0.1
    """Lateral thruster offset (m); not given in the paper."""
    thrust_matrix: str | tuple[tuple[float, ...], ...] = "paper"
    """Name in :data:`THRUST_MATRICES` or an explicit invertible 3x3 matrix."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if f.name in ("m", "Iz", "length", "beam"):
                check.set_field(self, f.name, check.positive(f"vessel.{f.name}", getattr(self, f.name)))
            elif f.name == "hull":
                check.choice("vessel.hull", self.hull, HULLS)
            elif f.name != "thrust_matrix":
                check.set_field(self, f.name, check.number(f"vessel.{f.name}", getattr(self, f.name)))
        tm = self.thrust_matrix
        if isinstance(tm, str):
            check.choice("vessel.thrust_matrix", tm, sorted(THRUST_MATRICES))
        else:
            if not isinstance(tm, (list, tuple, np.ndarray)) or len(tm) != 3:
                raise ConfigError(f"vessel.thrust_matrix must be a name or a 3x3 matrix, got {tm!r}",
                                  field="vessel.thrust_matrix")
            rows = tuple(check.vector(f"vessel.thrust_matrix[{i}]", row, 3) for i, row in enumerate(tm))
            check.set_field(self, "thrust_matrix", rows)
        for axis, names in _DISSIPATIVE.items():
            bad = [n for n in names if getattr(self, n) > 0.0]
            if bad or all(getattr(self, n) == 0.0 for n in names):
                raise ConfigError(f"vessel.{bad[0]} must be <= 0 (dissipative {axis} damping; the literature's sign "
                                  f"is negative), got {getattr(self, bad[0])!r}" if bad else
                                  f"vessel.{', '.join(names)} are all 0: the {axis} is undamped",
                                  field=f"vessel.{(bad or names)[0]}")
        if abs(np.linalg.det(self.B_T)) < 1e-9:
            raise ConfigError("vessel.thrust_matrix must be invertible", field="vessel.thrust_matrix")
        if np.linalg.eigvalsh(0.5 * (self.M + self.M.T)).min() <= 0.0:
            raise ConfigError("vessel inertia M = M_RB + M_A must be positive definite (check m, Iz, xg and the "
                              "added masses)", field="vessel.m")

    @property
    def B_T(self) -> np.ndarray:
        """Thrust allocation matrix, shape (3, 3): ``tau = B_T @ F``."""
        tm = self.thrust_matrix
        if isinstance(tm, str):
            return np.array(THRUST_MATRICES[tm](self.lx, self.ly), dtype=float)
        return np.array(tm, dtype=float)

    @property
    def M(self) -> np.ndarray:
        """Inertia matrix ``M_RB + M_A``, shape (3, 3)."""
        m, xg = self.m, self.xg
        m_rb = np.array([[m, 0.0, 0.0], [0.0, m, m * xg], [0.0, m * xg, self.Iz]])
        m_a = -np.array([[self.Xud, 0.0, 0.0], [0.0, self.Yvd, self.Yrd], [0.0, self.Nvd, self.Nrd]])
        return m_rb + m_a

    @cached_property
    def M_inv(self) -> np.ndarray:
        """``M^{-1}``, shape (3, 3); computed once (the dynamics use it at every evaluation)."""
        return np.linalg.inv(self.M)

    @property
    def hull_radius(self) -> float:
        """Half-diagonal of the hull, ``sqrt(w^2 + l^2) / 2`` (m)."""
        return 0.5 * math.hypot(self.beam, self.length)

    def replace(self, **changes: Any) -> VesselParams:
        """Return a copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)


def coriolis_force(nu: Any, p: VesselParams, ops: Ops) -> list[Any]:
    r"""Return :math:`C(\nu)\nu = (C_{RB} + C_A)\nu` as three scalars.

    :math:`C` is skew-symmetric, so :math:`\nu^\top C(\nu)\nu = 0`.

    Parameters
    ----------
    nu : array or casadi.SX, shape (..., 3)
        Body velocities ``[u, v, r]``.
    p : VesselParams
    ops : Ops
        Math namespace.
    """
    u, v, r = ops.get(nu, 0), ops.get(nu, 1), ops.get(nu, 2)
    m, xg = p.m, p.xg
    c13 = p.Yvd * v + 0.5 * (p.Nvd + p.Yrd) * r
    c23 = -p.Xud * u
    return [
        -m * (xg * r + v) * r + c13 * r,
        m * u * r + c23 * r,
        m * (xg * r + v) * u - m * u * v - c13 * u - c23 * v,
    ]


def damping_force(nu: Any, p: VesselParams, ops: Ops) -> list[Any]:
    r"""Return :math:`D(\nu)\nu` as three scalars, :math:`D` in its dissipative form.

    .. math::

        d_{11} = -(X_u + X_{|u|u}|u| + X_{uuu}u^2),\;
        d_{22} = -(Y_v + Y_{|v|v}|v| + Y_{|r|v}|r|),\;
        d_{23} = -(Y_r + Y_{|v|r}|v| + Y_{|r|r}|r|),

        d_{32} = -(N_v + N_{|v|v}|v| + N_{|r|v}|r|),\;
        d_{33} = -(N_r + N_{|v|r}|v| + N_{|r|r}|r|).
    """
    u, v, r = ops.get(nu, 0), ops.get(nu, 1), ops.get(nu, 2)
    au, av, ar = ops.abs(u), ops.abs(v), ops.abs(r)
    # The literature's hydrodynamic derivatives are negative; D = -(...) dissipates.
    d11 = -(p.Xu + p.Xuu * au + p.Xuuu * u * u)
    d22 = -(p.Yv + p.Yvv * av + p.Yrv * ar)
    d23 = -(p.Yr + p.Yvr * av + p.Yrr * ar)
    d32 = -(p.Nv + p.Nvv * av + p.Nrv * ar)
    d33 = -(p.Nr + p.Nvr * av + p.Nrr * ar)
    return [d11 * u, d22 * v + d23 * r, d32 * v + d33 * r]


def flow_in_body(psi: Any, w: Any, ops: Ops) -> list[Any]:
    r"""Rotate the earth-frame flow force into the body frame: :math:`\tau_d`.

    Returns the three scalars of ``[R(psi)^T w, 0]``.
    """
    c, s = ops.cos(psi), ops.sin(psi)
    wx, wy = ops.get(w, 0), ops.get(w, 1)
    return [c * wx + s * wy, -s * wx + c * wy, 0.0 * wx]


def vessel_rhs(x: Any, F: Any, w: Any, p: VesselParams, ops: Ops) -> Any:
    r"""Continuous-time dynamics :math:`\dot x = f(x, F, w)`.

    Parameters
    ----------
    x : array or casadi.SX, shape (..., 6)
    F : array or casadi.SX, shape (..., 3)
        Thruster forces (N).
    w : array or casadi.SX, shape (..., 2)
        Earth-frame flow force (N).
    p : VesselParams
    ops : Ops

    Returns
    -------
    array or casadi.SX, shape (..., 6)
    """
    psi = ops.get(x, 2)
    u, v, r = ops.get(x, 3), ops.get(x, 4), ops.get(x, 5)
    nu = ops.stack([u, v, r])
    c, s = ops.cos(psi), ops.sin(psi)
    B = p.B_T
    f = [ops.get(F, j) for j in range(3)]
    tau = [B[i, 0] * f[0] + B[i, 1] * f[1] + B[i, 2] * f[2] for i in range(3)]
    tau_d = flow_in_body(psi, w, ops)
    cn, dn = coriolis_force(nu, p, ops), damping_force(nu, p, ops)
    rhs = [tau[i] + tau_d[i] - cn[i] - dn[i] for i in range(3)]
    Minv = p.M_inv
    nu_dot = [Minv[i, 0] * rhs[0] + Minv[i, 1] * rhs[1] + Minv[i, 2] * rhs[2] for i in range(3)]
    return ops.stack([c * u - s * v, s * u + c * v, r, *nu_dot])


def rk4(f: Callable[[Any], Any], x: Any, dt: float, substeps: int = 1) -> Any:
    """Integrate ``x' = f(x)`` over ``dt`` with ``substeps`` classic RK4 steps.

    Works on NumPy arrays and CasADi expressions alike.
    """
    h = dt / substeps
    for _ in range(substeps):
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


def _as_vector(name: str, value: Any, size: int) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape[-1:] != (size,):
        raise DimensionError(f"{name} must have shape ({size},), got {arr.shape}")
    return arr


class CyberShipII:
    """The CyberShip II model: one expression, NumPy and CasADi views.

    Parameters
    ----------
    params : VesselParams, optional
        Physical parameters; the literature values by default.

    Notes
    -----
    Controllers, the estimator and the plant each hold their own instance, so
    a plant with different parameters (model mismatch) is one argument away.
    """

    def __init__(self, params: VesselParams | None = None) -> None:
        self.params = params if params is not None else VesselParams()
        self.B_T = self.params.B_T
        self.B_T_inv = np.linalg.inv(self.B_T)

    def __repr__(self) -> str:
        return f"CyberShipII({self.params!r})"

    # -- NumPy ---------------------------------------------------------------------
    def derivatives(self, x: Any, F: Any, w: Any) -> np.ndarray:
        """Continuous-time state derivative (NumPy).

        Parameters
        ----------
        x : array_like, shape (6,) or (..., 6)
        F : array_like, shape (3,) or (..., 3)
        w : array_like, shape (2,) or (..., 2)
            Earth-frame flow force (N).

        Returns
        -------
        ndarray, shape (6,) or (..., 6)
        """
        x = _as_vector("x", x, NX)
        F = _as_vector("F", F, NU)
        w = _as_vector("w", w, NW)
        return vessel_rhs(x, F, w, self.params, NUMPY)

    def step(self, x: Any, F: Any, w: Any, dt: float, substeps: int = 1) -> np.ndarray:
        """RK4 step of ``dt`` with constant thrust and constant flow (NumPy)."""
        x = _as_vector("x", x, NX)
        F = _as_vector("F", F, NU)
        w = _as_vector("w", w, NW)
        return rk4(lambda z: vessel_rhs(z, F, w, self.params, NUMPY), x, dt, substeps)

    def thrust_equivalent(self, psi: Any, w: Any) -> np.ndarray:
        r"""The flow force expressed in thruster space, :math:`w_F = B_T^{-1}\tau_d`.

        Parameters
        ----------
        psi : float or ndarray, shape (...)
        w : array_like, shape (..., 2)

        Returns
        -------
        ndarray, shape (..., 3)
        """
        w = _as_vector("w", w, NW)
        tau_d = NUMPY.stack(flow_in_body(np.asarray(psi, dtype=float), w, NUMPY))
        return tau_d @ self.B_T_inv.T

    # -- CasADi --------------------------------------------------------------------
    @cached_property
    def continuous(self) -> ca.Function:
        """CasADi Function ``f(x[6], F[3], w[2]) -> xdot[6]``."""
        x, F, w = ca.SX.sym("x", NX), ca.SX.sym("F", NU), ca.SX.sym("w", NW)
        return ca.Function("f", [x, F, w], [vessel_rhs(x, F, w, self.params, CASADI)],
                           ["x", "F", "w"], ["xdot"])

    def discrete(self, dt: float, substeps: int = 1) -> ca.Function:
        """CasADi Function ``fd(x, F, w) -> x_next``: RK4 with constant ``F`` and ``w``."""
        x, F, w = ca.SX.sym("x", NX), ca.SX.sym("F", NU), ca.SX.sym("w", NW)
        xn = rk4(lambda z: vessel_rhs(z, F, w, self.params, CASADI), x, dt, substeps)
        return ca.Function("fd", [x, F, w], [xn], ["x", "F", "w"], ["x_next"])

    def discrete_jacobians(self, dt: float, substeps: int = 1) -> ca.Function:
        """CasADi Function ``(x, F, w) -> (x_next, A, B, E)`` with the exact Jacobians
        ``A = d x_next / d x`` (6x6), ``B = d x_next / d F`` (6x3), ``E = d x_next / d w`` (6x2).
        """
        x, F, w = ca.SX.sym("x", NX), ca.SX.sym("F", NU), ca.SX.sym("w", NW)
        xn = rk4(lambda z: vessel_rhs(z, F, w, self.params, CASADI), x, dt, substeps)
        return ca.Function(
            "fd_jac", [x, F, w], [xn, ca.jacobian(xn, x), ca.jacobian(xn, F), ca.jacobian(xn, w)],
            ["x", "F", "w"], ["x_next", "A", "B", "E"],
        )

    def thrust_equivalent_sym(self, psi: Any, w: Any) -> Any:
        """CasADi form of :meth:`thrust_equivalent` (returns a 3-vector expression)."""
        tau_d = ca.vertcat(*flow_in_body(psi, w, CASADI))
        return ca.mtimes(ca.DM(self.B_T_inv), tau_d)


