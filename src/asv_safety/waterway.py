r"""Water areas bounded by polygons: the ``[waterway]`` table and the geometry built from it.

The navigable water is a polygon (the banks) with optional holes (islands, bridge piers,
jetties), given in the scenario file or read from a GeoJSON file in a local metric frame (the rings'
checks and the GeoJSON reader are in :mod:`~asv_safety.rings`).
:class:`Waterway` holds it once, with every boundary segment as NumPy arrays, oriented so that
the water lies on the left of each segment (exterior counter-clockwise, holes clockwise). For a
segment from :math:`a` to :math:`b` with unit direction :math:`d`, the unit normal
:math:`n = (-d_y, d_x)` points into the water and the segment's half-plane is

.. math::

    n^\top p + c \ge 0, \qquad c = -n^\top a ,

whose left-hand side is the signed distance from :math:`p` to the segment's line. The signed
distance to the water, :math:`\mathrm{sd}(p)`, is the distance to the nearest boundary point,
positive inside the water (inside the polygon and outside every hole) and negative elsewhere.
``docs/waterways.md`` states what a controller may conclude from the nearest segment's
half-plane at convex and at concave corners.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
import shapely
from shapely.geometry import Polygon
from shapely.geometry.polygon import orient

from . import _checks as check
from .centerline import Centerline, cross_sections, medial_centerline
from .errors import ConfigError, DimensionError
from .rings import Ring, check_holes, check_ring, read_geojson

__all__ = ["WaterwayConfig", "Waterway", "read_geojson"]

_CHUNK = 2_000_000
"""Points x segments evaluated at once (bounds the memory of a large query)."""


@dataclass(frozen=True)
class WaterwayConfig:
    """``[waterway]``: the water area as a polygon with holes, or a GeoJSON file.

    Exactly one of ``polygon`` and ``geojson``. Rings are closed (the last point repeats the
    first) and simple; holes lie inside the polygon, apart from each other.
    The rings actually used are ``exterior`` and ``interiors`` (read from the file for
    ``geojson``).
    """

    polygon: Any = None
    """``[[x, y], ...]`` (m): the banks, a closed ring around the water."""
    holes: Any = ()
    """``[[[x, y], ...], ...]`` (m): closed rings of islands and piers inside the polygon."""
    geojson: str | None = None
    """A GeoJSON file (Polygon, MultiPolygon, or a FeatureCollection of one feature) in a local metric
    frame; a relative path is relative to the scenario file (to the working directory in Python)."""
    origin: tuple[float, float] = (0.0, 0.0)
    """Subtracted from the GeoJSON coordinates (m), e.g. the UTM coordinates of the local origin."""
    exterior: Ring = field(init=False, repr=False)
    """The exterior ring used (closed)."""
    interiors: tuple[Ring, ...] = field(init=False, repr=False)
    """The holes used (closed rings)."""

    def __post_init__(self) -> None:
        origin = check.vector("waterway.origin", self.origin, 2)
        check.set_field(self, "origin", origin)
        if (self.polygon is None) == (self.geojson is None):
            raise ConfigError("[waterway] needs exactly one of 'polygon' and 'geojson'", field="waterway.polygon")
        if self.geojson is not None:
            check.set_field(self, "geojson", check.label("waterway.geojson", self.geojson, max_length=4096))
            if self.holes not in ((), []):
                raise ConfigError("waterway.holes cannot be combined with geojson (the file holds the holes)",
                                  field="waterway.holes")
            check.set_field(self, "holes", ())
            exterior, interiors = read_geojson(self.geojson, origin)
        else:
            if origin != (0.0, 0.0):
                raise ConfigError("waterway.origin applies to a geojson file only", field="waterway.origin")
            exterior = check_ring("waterway.polygon", self.polygon)
            if not isinstance(self.holes, (list, tuple)):
                raise ConfigError(f"waterway.holes must be a list of rings, got {self.holes!r}",
                                  field="waterway.holes")
            interiors = tuple(check_ring(f"waterway.holes[{i}]", h) for i, h in enumerate(self.holes))
            check_holes(exterior, interiors, "waterway.polygon", "waterway.holes")
            check.set_field(self, "polygon", exterior)
            check.set_field(self, "holes", interiors)
        check.set_field(self, "exterior", exterior)
        check.set_field(self, "interiors", interiors)

    def geometry(self, centerline: Sequence[Sequence[float]] | None = None) -> Waterway:
        """The :class:`Waterway` of these rings (``centerline`` replaces the computed one)."""
        return Waterway(self.exterior, self.interiors, centerline=centerline)


class Waterway:
    """A water area with its boundary segments as arrays, built once.

    Parameters
    ----------
    exterior : sequence of (x, y)
        The banks, a ring (closed or not) around the water.
    holes : sequence of rings
        Islands and piers inside it.
    centerline : sequence of (x, y), optional
        The centre line of the reach, from one end to the other; computed from the
        exterior ring when not given (:func:`~asv_safety.centerline.medial_centerline`).

    Attributes
    ----------
    polygon : shapely.geometry.Polygon
        The water, exterior counter-clockwise and holes clockwise.
    a, b : ndarray, shape (S, 2)
        Start and end of every boundary segment (water on the left).
    normals : ndarray, shape (S, 2)
        Unit normals pointing into the water.
    """

    def __init__(self, exterior: Sequence[Sequence[float]], holes: Sequence[Sequence[Sequence[float]]] = (),
                 centerline: Sequence[Sequence[float]] | None = None) -> None:
        self.polygon: Polygon = orient(Polygon(exterior, holes), sign=1.0)
        a, b = [], []
        for ring in [self.polygon.exterior, *self.polygon.interiors]:
            c = np.asarray(ring.coords, dtype=float)
            c = c[np.r_[True, np.any(np.diff(c, axis=0) != 0.0, axis=1)]]  # drop repeated points
            a.append(c[:-1])
            b.append(c[1:])
        self.a, self.b = np.concatenate(a), np.concatenate(b)
        self._d = self.b - self.a
        self._len2 = np.einsum("ij,ij->i", self._d, self._d)
        self.normals = np.column_stack([-self._d[:, 1], self._d[:, 0]]) / np.sqrt(self._len2)[:, None]
        shapely.prepare(self.polygon)
        self._given = None if centerline is None else np.asarray(centerline, dtype=float)

    def __repr__(self) -> str:
        return (f"Waterway({len(self.polygon.exterior.coords) - 1} bank points, {len(self.polygon.interiors)} holes, "
                f"area {self.polygon.area:.1f} m^2)")

    @property
    def n_segments(self) -> int:
        """Number of boundary segments ``S``."""
        return len(self.a)

    # -- distances ------------------------------------------------------------------------
    def _feet(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest point of every segment to every point: feet (K, S, 2) and distances (K, S).

        A foot at a segment's end is that vertex exactly, so the two segments meeting there
        tie exactly (the tie-break in :meth:`_nearest` relies on it).
        """
        rel = p[:, None, :] - self.a[None, :, :]
        t = np.clip(np.einsum("ksj,sj->ks", rel, self._d) / self._len2, 0.0, 1.0)
        foot = self.a[None] + t[..., None] * self._d[None]
        foot = np.where((t >= 1.0)[..., None], self.b[None], foot)
        return foot, np.hypot(*np.moveaxis(p[:, None, :] - foot, -1, 0))

    def _points(self, points: Any) -> tuple[np.ndarray, tuple[int, ...]]:
        p = np.asarray(points, dtype=float)
        if p.shape[-1:] != (2,):
            raise DimensionError(f"points must have shape (..., 2), got {p.shape}")
        return p.reshape(-1, 2), p.shape[:-1]

    def contains(self, points: Any) -> np.ndarray:
        """Inside the water (inside the polygon, outside every hole); ``(..., 2) -> (...)`` bool."""
        p, lead = self._points(points)
        return shapely.contains_xy(self.polygon, p[:, 0], p[:, 1]).reshape(lead)

    def signed_distance(self, points: Any) -> np.ndarray:
        """Distance (m) to the boundary, positive inside the water; ``(..., 2) -> (...)``."""
        p, lead = self._points(points)
        out = np.empty(len(p))
        step = max(1, _CHUNK // max(1, self.n_segments))
        for i in range(0, len(p), step):
            out[i:i + step] = self._feet(p[i:i + step])[1].min(axis=1)
        inside = shapely.contains_xy(self.polygon, p[:, 0], p[:, 1])
        return np.where(inside, out, -out).reshape(lead)

    def _nearest(self, p: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Indices (K, k) of the k nearest segments, their feet (K, k, 2) and distances (K, k).

        Ties (the two segments of a vertex that is the nearest point) go to the segment whose
        line is farther from the point, so the chosen line value never jumps at the switch.
        """
        foot, dist = self._feet(p)
        line = np.einsum("ksj,sj->ks", p[:, None, :] - self.a[None], self.normals)
        idx = np.lexsort((-line, dist), axis=-1)[:, :k]
        take = np.arange(len(p))[:, None]
        return idx, foot[take, idx], dist[take, idx]

    def nearest_half_planes(self, points: Any, k: int = 1, kind: str = "line") -> np.ndarray:
        r"""Half-planes ``(n_x, n_y, c)`` of the ``k`` nearest boundary segments of each point.

        Parameters
        ----------
        points : array_like, shape (K, 2)
        k : int
            Segments per point, nearest first (``1 <= k <= S``).
        kind : {"line", "separating"}
            ``"line"``: the segment's own line, ``n`` its unit normal into the water, so that
            :math:`n^\top p + c` is the signed distance to that line (affine, and exactly the
            signed distance to the water wherever the segment's interior holds the nearest
            boundary point). ``"separating"``: the plane through the segment's nearest point
            :math:`q` with normal :math:`\pm (p - q)/\lVert p - q\rVert` (sign of
            :math:`\mathrm{sd}(p)`): the same as ``"line"`` when :math:`q` is interior to the
            segment, the tangent of the circle around the vertex otherwise; the whole segment
            lies on its far side, so :math:`n^\top x + c \le \mathrm{dist}(x, \text{segment})`
            for every :math:`x`, with equality at :math:`x = p`.

        Returns
        -------
        ndarray, shape (K, k, 3)
        """
        p, lead = self._points(points)
        if len(lead) != 1:
            raise DimensionError(f"points must have shape (K, 2), got {np.shape(points)}")
        k = check.integer("k", k, 1, self.n_segments)
        check.choice("kind", kind, ("line", "separating"))
        idx, foot, dist = self._nearest(p, k)
        n = self.normals[idx]
        if kind == "separating":
            sign = np.where(shapely.contains_xy(self.polygon, p[:, 0], p[:, 1]), 1.0, -1.0)[:, None, None]
            away = p[:, None, :] - foot
            ok = dist[..., None] > 1e-12
            n = np.where(ok, sign * away / np.where(ok, dist[..., None], 1.0), n)
        c = -np.einsum("kij,kij->ki", n, foot)
        return np.concatenate([n, c[..., None]], axis=-1)

    def gradient(self, points: Any) -> np.ndarray:
        """Gradient of :meth:`signed_distance` (unit vectors); ``(..., 2) -> (..., 2)``.

        The separating normal of the nearest segment: the segment's normal where the nearest
        boundary point is interior to a segment, the direction from the nearest vertex otherwise.
        """
        p, lead = self._points(points)
        planes = self.nearest_half_planes(p, 1, kind="separating")
        return planes[:, 0, :2].reshape(lead + (2,))

    # -- the reach's centre line ---------------------------------------------------------------
    @cached_property
    def _centerline(self) -> Centerline:
        outer = Polygon(self.polygon.exterior)
        line = Centerline(self._given if self._given is not None else medial_centerline(outer))
        left, right = cross_sections(line, self.polygon.exterior)
        return Centerline(line.vertices, left, right)

    def centerline(self) -> Centerline:
        """The centre line of the reach (given, or computed once from the banks), with the channel's
        half-width on each side at each vertex, measured across the line to the banks (holes are
        not banks: a pier does not narrow the current's profile).
        """
        return self._centerline

    def channel_angle(self, points: Any) -> np.ndarray:
        """Direction (rad) of the centre line at the point of it nearest each point; ``(..., 2) -> (...)``."""
        return self._centerline.angle(points)

    def half_width(self, points: Any) -> np.ndarray:
        """Half-width (m) of the channel at the point of the centre line nearest each point; ``(..., 2) -> (...)``."""
        return self._centerline.half_width(points)
