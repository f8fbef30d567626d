r"""Safety functions of obstacles and channel borders, and DCBF helpers.

Obstacle :math:`i` (circle of centre :math:`o_i`, radius :math:`r_i`), with the
hull radius :math:`r_a`:

.. math::

    h^o_i(p) = \frac{\lVert p - o_i\rVert^2}{(r_i + r_a)^2} - 1 .

Border :math:`j` (line :math:`a x + b y + c = 0`, safe side :math:`\ge 0`),
with the hull half-diagonal :math:`d_a = \sqrt{w^2 + l^2}/2`:

.. math::

    h^b_j(p) = \frac{a x + b y + c}{\sqrt{a^2 + b^2}} - d_a .

The waterway (a polygon with holes, :class:`~asv_safety.waterway.Waterway`), with the
hull radius:

.. math::

    h^w(p) = \mathrm{sd}(p) - r_a ,

the signed distance to the water's boundary (positive inside) less the hull radius, in
metres like a border. It is evaluated with NumPy only; its gradient is the unit normal of
the nearest boundary segment (the direction from the nearest vertex where a vertex is the
nearest boundary point).

The discrete-time CBF condition along a prediction is
:math:`h(x_{k+1}) - (1 - \gamma) h(x_k) \ge 0`, :math:`0 < \gamma \le 1`.
Obstacle and border expressions are written once and evaluated with NumPy or CasADi.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import casadi as ca
import numpy as np

from . import _checks as check
from ._ops import CASADI, NUMPY, Ops
from .errors import AsvSafetyError, ConfigError
from .limits import MAX_COORDINATE
from .waterway import Waterway

__all__ = ["CircleObstacle", "Border", "Barrier", "BarrierSet", "dcbf_residual"]


@dataclass(frozen=True)
class CircleObstacle:
    """A circular obstacle.

    Parameters
    ----------
    center : tuple of float, length 2
        Centre ``(o_x, o_y)`` (m).
    radius : float
        Radius ``r_i > 0`` (m).
    """

    center: tuple[float, float]
    radius: float

    def __post_init__(self) -> None:
        check.set_field(self, "center", check.vector("obstacle.center", self.center, 2, maximum=MAX_COORDINATE))
        check.set_field(self, "radius", check.positive("obstacle.radius", self.radius, maximum=MAX_COORDINATE))


@dataclass(frozen=True)
class Border:
    """A straight channel border ``a x + b y + c = 0``; the safe side is ``>= 0``."""

    a: float
    b: float
    c: float

    def __post_init__(self) -> None:
        for name in ("a", "b", "c"):
            check.set_field(self, name, check.number(f"border.{name}", getattr(self, name)))
        norm = math.hypot(self.a, self.b)
        if self.a == 0.0 and self.b == 0.0:
            raise ConfigError("border needs (a, b) != (0, 0)", field="border.a")
        if norm < 1e-9:
            raise ConfigError(f"border.a and b must have a norm of at least 1e-9 (scale the line), got {norm:g}",
                              field="border.a")
        if abs(self.c) / norm > MAX_COORDINATE:
            raise ConfigError(f"border.c puts the line {abs(self.c) / norm:g} m from the origin (|c| / |(a, b)|), "
                              f"beyond the limit of {MAX_COORDINATE:g} m", field="border.c")


@dataclass(frozen=True)
class Barrier:
    """One safety function ``h(p)`` of the position, with its DCBF rate.

    Attributes
    ----------
    name : str
        ``"obstacle[i]"``, ``"border[j]"`` or ``"waterway"``.
    kind : str
        ``"obstacle"``, ``"border"`` or ``"waterway"``.
    gamma : float
        DCBF decay rate in ``(0, 1]``.
    shape : CircleObstacle, Border or Waterway
    inflation : float
        The hull size added to the shape: ``r_a``.
    """

    name: str
    kind: str
    gamma: float
    shape: CircleObstacle | Border | Waterway
    inflation: float

    @property
    def symbolic(self) -> bool:
        """Whether :meth:`expr` has a CasADi form (obstacles and borders; not the waterway)."""
        return not isinstance(self.shape, Waterway)

    def expr(self, position: Any, ops: Ops) -> Any:
        """``h`` at ``position`` (shape (..., 2)) in namespace ``ops``.

        Raises
        ------
        AsvSafetyError
            For the waterway in any namespace but NumPy.
        """
        if isinstance(self.shape, Waterway):
            if ops is not NUMPY:
                raise AsvSafetyError("the waterway barrier has no CasADi expression (see BarrierSet.symbolic)")
            return self.shape.signed_distance(position) - self.inflation
        px, py = ops.get(position, 0), ops.get(position, 1)
        if isinstance(self.shape, CircleObstacle):
            (ox, oy), rr = self.shape.center, self.shape.radius + self.inflation
            return ((px - ox) ** 2 + (py - oy) ** 2) / rr**2 - 1.0
        s = self.shape
        return (s.a * px + s.b * py + s.c) / math.hypot(s.a, s.b) - self.inflation

    def value(self, position: Any) -> Any:
        """NumPy ``h``; ``position`` shape (..., 2) -> shape (...)."""
        return self.expr(np.asarray(position, dtype=float), NUMPY)

    def gradient(self, position: Any) -> np.ndarray:
        """NumPy gradient ``dh/dp``, shape (..., 2)."""
        p = np.asarray(position, dtype=float)
        if isinstance(self.shape, Waterway):
            return self.shape.gradient(p)
        if isinstance(self.shape, CircleObstacle):
            rr = self.shape.radius + self.inflation
            return 2.0 * (p - np.array(self.shape.center)) / rr**2
        n = np.array([self.shape.a, self.shape.b]) / math.hypot(self.shape.a, self.shape.b)
        return np.broadcast_to(n, p.shape).copy()

    def clearance(self, position: Any, heading: Any = None) -> np.ndarray:
        r"""Distance (m) from the hull to the shape: negative when they overlap.

        The hull is the circle of radius :attr:`inflation` around ``position``, so
        :math:`\lVert p - o\rVert - r - r_a` for an obstacle, the signed distance to the
        line minus :math:`r_a` for a border and the signed distance to the water's boundary
        minus :math:`r_a` for the waterway (the waterway's ``h``). ``heading`` (rad, shape
        (...)) is accepted for hull models that are not rotation-invariant; the circle ignores it.

        Parameters
        ----------
        position : array_like, shape (..., 2)
        heading : array_like, shape (...), optional

        Returns
        -------
        ndarray, shape (...)
        """
        p = np.asarray(position, dtype=float)
        if isinstance(self.shape, Waterway):
            return self.shape.signed_distance(p) - self.inflation
        if isinstance(self.shape, CircleObstacle):
            return np.linalg.norm(p - np.array(self.shape.center), axis=-1) - self.shape.radius - self.inflation
        s = self.shape
        return (s.a * p[..., 0] + s.b * p[..., 1] + s.c) / math.hypot(s.a, s.b) - self.inflation


def dcbf_residual(h_next: Any, h_now: Any, gamma: float) -> Any:
    """DCBF residual ``h(x_{k+1}) - (1 - gamma) h(x_k)``; safe when ``>= 0``."""
    return h_next - (1.0 - gamma) * h_now


class BarrierSet:
    """All barriers of a scenario, in a fixed order.

    Obstacles come first (``obstacle[0..]``), then borders (``border[0..]``), then the
    waterway (``"waterway"``) when there is one. Every barrier is in :attr:`names`,
    :attr:`gammas`, :attr:`is_obstacle` (the waterway is not an obstacle), :meth:`values` and
    :meth:`gradients`, so a run's ``h``, its safety and its metrics include the waterway.

    **The symbolic contract.** Only obstacles and borders have a CasADi expression.
    :attr:`symbolic` marks them; :attr:`casadi` is ``h(p[2]) -> h[n_symbolic]`` over exactly
    those barriers, in their order, and since the waterway comes last they are the first
    ``n_symbolic`` barriers: ``casadi`` row ``i`` is barrier ``i``. A controller that builds
    constraints from :attr:`casadi` must take the non-symbolic barriers from NumPy (the
    waterway's half-planes, :meth:`~asv_safety.waterway.Waterway.nearest_half_planes`,
    through :attr:`waterway`), and must size its own per-barrier parameters accordingly.

    Parameters
    ----------
    obstacles : sequence of CircleObstacle
    borders : sequence of Border
    hull_radius : float
        ``r_a``, the ASV radius used for obstacles and the border margin (>= 0).
    gamma_obstacle, gamma_border : float
        DCBF rates in ``(0, 1]`` (a scenario's are checked by its controller settings); the
        waterway, a bank, has the borders' rate.
    waterway : Waterway, optional
        The water area.
    """

    def __init__(
        self,
        obstacles: Sequence[CircleObstacle],
        borders: Sequence[Border],
        hull_radius: float,
        gamma_obstacle: float = 0.15,
        gamma_border: float = 0.9,
        waterway: Waterway | None = None,
    ) -> None:
        self.obstacles = tuple(obstacles)
        self.borders = tuple(borders)
        self.waterway = waterway
        self.hull_radius = float(hull_radius)
        self.barriers: tuple[Barrier, ...] = tuple(
            [Barrier(f"obstacle[{i}]", "obstacle", gamma_obstacle, o, hull_radius) for i, o in enumerate(obstacles)]
            + [Barrier(f"border[{j}]", "border", gamma_border, b, hull_radius) for j, b in enumerate(borders)]
            + ([Barrier("waterway", "waterway", gamma_border, waterway, hull_radius)] if waterway is not None else [])
        )

    def __len__(self) -> int:
        return len(self.barriers)

    def __iter__(self) -> Iterator[Barrier]:
        return iter(self.barriers)

    def __repr__(self) -> str:
        water = ", a waterway" if self.waterway is not None else ""
        return (f"BarrierSet({len(self.obstacles)} obstacles, {len(self.borders)} borders{water}, "
                f"r_a={self.hull_radius:.3f})")

    @property
    def names(self) -> list[str]:
        """Barrier names, in order (``obstacle[i]``, ``border[j]``, ``waterway``)."""
        return [b.name for b in self.barriers]

    @property
    def gammas(self) -> np.ndarray:
        """DCBF rates, shape (n,)."""
        return np.array([b.gamma for b in self.barriers])

    @property
    def is_obstacle(self) -> np.ndarray:
        """Boolean mask, shape (n,)."""
        return np.array([b.kind == "obstacle" for b in self.barriers], dtype=bool)

    @property
    def symbolic(self) -> np.ndarray:
        """Boolean mask, shape (n,): the barriers :attr:`casadi` covers (a prefix of the order)."""
        return np.array([b.symbolic for b in self.barriers], dtype=bool)

    def expr(self, position: Any, ops: Ops) -> list[Any]:
        """``h`` of every barrier (NumPy), or of the symbolic ones (any other namespace), as a list."""
        return [b.expr(position, ops) for b in self.barriers if ops is NUMPY or b.symbolic]

    def values(self, position: Any) -> np.ndarray:
        """NumPy values; ``position`` shape (..., 2) -> shape (..., n)."""
        p = np.asarray(position, dtype=float)
        if not self.barriers:
            return np.zeros(p.shape[:-1] + (0,))
        return np.stack(np.broadcast_arrays(*self.expr(p, NUMPY)), axis=-1)

    def clearances(self, positions: Any, headings: Any = None) -> np.ndarray:
        """Hull-to-barrier distances in metres (negative: overlap), barrier by barrier.

        Parameters
        ----------
        positions : array_like, shape (..., 2)
            Hull centres.
        headings : array_like, shape (...), optional
            Hull headings (rad), for hull models that depend on them.

        Returns
        -------
        ndarray, shape (..., n)
            Obstacle ``i``: hull to the obstacle's edge; border ``j``: hull to the bank; the
            waterway (last): hull to the nearest bank, island or pier.
        """
        p = np.asarray(positions, dtype=float)
        if not self.barriers:
            return np.zeros(p.shape[:-1] + (0,))
        return np.stack([b.clearance(p, headings) for b in self.barriers], axis=-1)

    def gradients(self, position: Any) -> np.ndarray:
        """NumPy gradients, ``position`` shape (2,) -> shape (n, 2)."""
        return np.array([b.gradient(position) for b in self.barriers]).reshape(len(self), 2)

    @cached_property
    def _geometry(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Obstacle centres (n_o, 2) and inflated radii (n_o,), border unit normals (n_j, 2) and offsets (n_j,)."""
        r_a = self.hull_radius
        centres = np.array([o.center for o in self.obstacles], dtype=float).reshape(-1, 2)
        radii = np.array([o.radius + r_a for o in self.obstacles], dtype=float)
        ab = np.array([(b.a, b.b) for b in self.borders], dtype=float).reshape(-1, 2)
        norm = np.hypot(ab[:, 0], ab[:, 1])
        offsets = np.array([b.c for b in self.borders], dtype=float) / np.where(norm > 0, norm, 1.0) - r_a
        return centres, radii, ab / np.where(norm > 0, norm, 1.0)[:, None], offsets

    def distances(self, points: Any) -> tuple[np.ndarray, np.ndarray]:
        r"""Clearances of the hull circle (m) and their gradients, every barrier at every point.

        Obstacle :math:`i`: :math:`d = \lVert p - o_i\rVert - (r_i + r_a)`; border :math:`j`: the
        signed distance to its line minus :math:`r_a` (its :math:`h`). Both are positive when
        safe, and convex in the position (the border's is affine). The waterway (last): its signed
        distance minus :math:`r_a`, with the nearest segment's separating normal as gradient
        (neither convex nor concave: :meth:`waterway_planes` gives affine bounds).

        Parameters
        ----------
        points : array_like, shape (K, 2)

        Returns
        -------
        d : ndarray, shape (K, n_b)
        grad : ndarray, shape (K, n_b, 2)
            Unit vectors (the gradient of a distance).
        """
        p = np.asarray(points, dtype=float).reshape(-1, 2)
        centres, radii, normals, offsets = self._geometry
        rel = p[:, None, :] - centres[None, :, :]
        dist = np.sqrt(np.maximum(np.einsum("kij,kij->ki", rel, rel), 1e-24))
        d_obs = dist - radii[None, :]
        g_obs = rel / dist[..., None]
        d_bor = p @ normals.T + offsets[None, :]
        g_bor = np.broadcast_to(normals[None, :, :], (len(p), len(self.borders), 2))
        d, g = [d_obs, d_bor], [g_obs, g_bor]
        if self.waterway is not None:
            d.append((self.waterway.signed_distance(p) - self.hull_radius)[:, None])
            g.append(self.waterway.gradient(p)[:, None, :])
        return np.concatenate(d, axis=1), np.concatenate(g, axis=1)

    def waterway_planes(self, points: Any, k: int = 2) -> tuple[np.ndarray, np.ndarray]:
        r"""The waterway's ``k`` nearest separating half-planes at each point, as clearances.

        Each is affine and below the hull's clearance to its segment
        (:meth:`~asv_safety.waterway.Waterway.nearest_half_planes`, ``kind="separating"``), so
        keeping every one of them keeps the waterway's clearance near the point, at a concave
        corner of the water too (where the clearance is the smaller of two segments', which one
        tangent does not bound).

        Returns
        -------
        d : ndarray, shape (K, k)
        grad : ndarray, shape (K, k, 2)
        """
        p = np.asarray(points, dtype=float).reshape(-1, 2)
        if self.waterway is None:
            return np.zeros((len(p), 0)), np.zeros((len(p), 0, 2))
        k = min(k, self.waterway.n_segments)
        planes = self.waterway.nearest_half_planes(p, k, kind="separating")
        g = planes[..., :2]
        return np.einsum("kij,kj->ki", g, p) + planes[..., 2] - self.hull_radius, g

    @cached_property
    def casadi(self) -> ca.Function:
        """CasADi Function ``h(p[2]) -> h[n_symbolic]`` of the symbolic barriers (:attr:`symbolic`)."""
        p = ca.SX.sym("p", 2)
        rows = self.expr(p, CASADI)
        out = ca.vertcat(*rows) if rows else ca.SX(0, 1)
        return ca.Function("h", [p], [out], ["p"], ["h"])
