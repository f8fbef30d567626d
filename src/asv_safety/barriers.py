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

With a hull of several circles (:class:`~asv_safety.hull.Hull`, ``vessel.hull = "circles"``),
each of these is written for every circle, at its centre :math:`p + o_c e(\psi)` and with its
radius :math:`\rho` in place of :math:`r_a` and :math:`d_a`; a barrier's value is the least over
the circles.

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

from ._ops import CASADI, NUMPY, Ops
from .errors import AsvSafetyError, ConfigError
from .hull import Hull
from .shapes import Border, CircleObstacle
from .waterway import Waterway

__all__ = ["CircleObstacle", "Border", "Barrier", "BarrierSet", "dcbf_residual"]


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
        (...)) is accepted and ignored: one barrier is one circle (:meth:`BarrierSet.clearances`
        places the hull's circles).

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
    hull : Hull, optional
        The hull as circles (:mod:`~asv_safety.hull`); by default the one circle of ``hull_radius``.
        With several circles, :meth:`values` and :meth:`clearances` given the headings are the
        least over the circles, and ``circles=True`` in :meth:`distances` and
        :meth:`waterway_planes` gives one circle's; without headings (and in :attr:`casadi`) every
        barrier keeps the enclosing circle ``hull_radius``, which is never less safe.
    """

    def __init__(self, obstacles: Sequence[CircleObstacle], borders: Sequence[Border], hull_radius: float,
                 gamma_obstacle: float = 0.15, gamma_border: float = 0.9, waterway: Waterway | None = None,
                 hull: Hull | None = None) -> None:
        self.obstacles = tuple(obstacles)
        self.borders = tuple(borders)
        self.waterway = waterway
        self.hull_radius = float(hull_radius)
        self.hull = Hull((0.0,), self.hull_radius, self.hull_radius) if hull is None else hull
        if abs(self.hull.enclosing - self.hull_radius) > 1e-12:
            raise ConfigError(f"hull.enclosing {self.hull.enclosing!r} differs from hull_radius {hull_radius!r}",
                              field="vessel.hull")
        self.barriers = self._make(gamma_obstacle, gamma_border, self.hull_radius)
        self._circle = self._make(gamma_obstacle, gamma_border, self.hull.radius)  # one of the hull's circles

    def _make(self, gamma_obstacle: float, gamma_border: float, inflation: float) -> tuple[Barrier, ...]:
        water, o_, b_ = self.waterway, self.obstacles, self.borders
        return tuple([Barrier(f"obstacle[{i}]", "obstacle", gamma_obstacle, o, inflation) for i, o in enumerate(o_)]
                     + [Barrier(f"border[{j}]", "border", gamma_border, b, inflation) for j, b in enumerate(b_)]
                     + ([Barrier("waterway", "waterway", gamma_border, water, inflation)] if water is not None else []))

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

    def values(self, position: Any, headings: Any = None) -> np.ndarray:
        """NumPy values; ``position`` shape (..., 2) -> shape (..., n); with ``headings`` (...), the hull's circles'."""
        p = np.asarray(position, dtype=float)
        if not self.barriers:
            return np.zeros(p.shape[:-1] + (0,))
        if headings is None or self.hull.rotation_invariant:
            return np.stack(np.broadcast_arrays(*self.expr(p, NUMPY)), axis=-1)
        q = self.hull.centres(p, headings)  # (..., n_c, 2)
        return np.stack([np.min(b.value(q), axis=-1) for b in self._circle], axis=-1)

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
            waterway (last): hull to the nearest bank, island or pier. With several circles and
            the headings, the least over the circles.
        """
        p = np.asarray(positions, dtype=float)
        if not self.barriers:
            return np.zeros(p.shape[:-1] + (0,))
        if headings is None or self.hull.rotation_invariant:
            return np.stack([b.clearance(p, headings) for b in self.barriers], axis=-1)
        q = self.hull.centres(p, headings)
        return np.stack([np.min(b.clearance(q), axis=-1) for b in self._circle], axis=-1)

    def gradients(self, position: Any) -> np.ndarray:
        """NumPy gradients, ``position`` shape (2,) -> shape (n, 2)."""
        return np.array([b.gradient(position) for b in self.barriers]).reshape(len(self), 2)

    def circle_gradients(self, position: Any, heading: float) -> np.ndarray:
        """Gradients of each hull circle's barriers at its centre, by the position: shape (n_c, n, 2)."""
        q = self.hull.centres(np.asarray(position, dtype=float), heading)
        return np.array([[b.gradient(qc) for b in self._circle] for qc in q]).reshape(self.hull.n, len(self), 2)

    @cached_property
    def _geometries(self) -> dict[bool, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
        """:meth:`_geometry` of the enclosing circle (``False``) and of one of the hull's circles (``True``)."""
        return {c: self._geometry(self._inflation(c)) for c in (False, True)}

    def _inflation(self, circles: bool) -> float:
        """The radius a barrier is inflated by: one of the hull's circles', or the enclosing circle's."""
        return self.hull.radius if circles else self.hull_radius

    def _geometry(self, r_a: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Obstacle centres (n_o, 2) and inflated radii (n_o,), border unit normals (n_j, 2) and offsets (n_j,)."""
        centres = np.array([o.center for o in self.obstacles], dtype=float).reshape(-1, 2)
        radii = np.array([o.radius + r_a for o in self.obstacles], dtype=float)
        ab = np.array([(b.a, b.b) for b in self.borders], dtype=float).reshape(-1, 2)
        norm = np.hypot(ab[:, 0], ab[:, 1])
        offsets = np.array([b.c for b in self.borders], dtype=float) / np.where(norm > 0, norm, 1.0) - r_a
        return centres, radii, ab / np.where(norm > 0, norm, 1.0)[:, None], offsets

    def distances(self, points: Any, circles: bool = False) -> tuple[np.ndarray, np.ndarray]:
        r"""Clearances of the hull circle (m) and their gradients, every barrier at every point.

        Obstacle :math:`i`: :math:`d = \lVert p - o_i\rVert - (r_i + r_a)`; border :math:`j`: the
        signed distance to its line minus :math:`r_a` (its :math:`h`). Both are positive when
        safe, and convex in the position (the border's is affine). The waterway (last): its signed
        distance minus :math:`r_a`, with the nearest segment's separating normal as gradient
        (neither convex nor concave: :meth:`waterway_planes` gives affine bounds).

        Parameters
        ----------
        points : array_like, shape (K, 2)
        circles : bool
            Circles of the hull's circle radius at the points (:attr:`hull`), instead of the
            enclosing circle :math:`r_a`.

        Returns
        -------
        d : ndarray, shape (K, n_b)
        grad : ndarray, shape (K, n_b, 2)
            Unit vectors (the gradient of a distance).
        """
        p = np.asarray(points, dtype=float).reshape(-1, 2)
        centres, radii, normals, offsets = self._geometries[circles]
        r_a = self._inflation(circles)
        rel = p[:, None, :] - centres[None, :, :]
        dist = np.sqrt(np.maximum(np.einsum("kij,kij->ki", rel, rel), 1e-24))
        d_obs = dist - radii[None, :]
        g_obs = rel / dist[..., None]
        d_bor = p @ normals.T + offsets[None, :]
        g_bor = np.broadcast_to(normals[None, :, :], (len(p), len(self.borders), 2))
        d, g = [d_obs, d_bor], [g_obs, g_bor]
        if self.waterway is not None:
            d.append((self.waterway.signed_distance(p) - r_a)[:, None])
            g.append(self.waterway.gradient(p)[:, None, :])
        return np.concatenate(d, axis=1), np.concatenate(g, axis=1)

    def waterway_planes(self, points: Any, k: int = 2, circles: bool = False) -> tuple[np.ndarray, np.ndarray]:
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
        return np.einsum("kij,kj->ki", g, p) + planes[..., 2] - self._inflation(circles), g

    @cached_property
    def casadi(self) -> ca.Function:
        """CasADi Function ``h(p[2]) -> h[n_symbolic]`` of the symbolic barriers (:attr:`symbolic`)."""
        p = ca.SX.sym("p", 2)
        rows = self.expr(p, CASADI)
        out = ca.vertcat(*rows) if rows else ca.SX(0, 1)
        return ca.Function("h", [p], [out], ["p"], ["h"])

    @cached_property
    def casadi_hull(self) -> ca.Function:
        r"""CasADi Function ``h(pose[3]) -> h[n_c n_symbolic]``: every symbolic barrier of each hull circle.

        Circle-major (circle 0's barriers, then circle 1's, ...), each at its centre
        :math:`p + o_c e(\psi)` with the circle's radius. For the one circle it is :attr:`casadi` at
        ``pose[0:2]``.
        """
        x = ca.SX.sym("pose", 3)
        if self.hull.rotation_invariant:
            return ca.Function("h_hull", [x], [self.casadi(x[0:2])], ["pose"], ["h"])
        rows = [b.expr(q, CASADI) for q in self.hull.casadi_centres(x) for b in self._circle if b.symbolic]
        return ca.Function("h_hull", [x], [ca.vertcat(*rows) if rows else ca.SX(0, 1)], ["pose"], ["h"])
