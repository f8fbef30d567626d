r"""The centre line of a reach: a polyline with its tangent and the channel's half-width along it.

:class:`Centerline` projects points onto the polyline (its first and last segments extended
beyond the ends, so that the whole reach has a nearest point), and gives there the unit tangent
(interpolated between the vertices' tangents, so it turns continuously through a bend), the
distance from the line, and the channel's half-width on the point's side, measured across the
line at each vertex to the banks.

:func:`medial_centerline` computes a centre line from the banks: the medial axis of the exterior
ring, approximated by the Voronoi diagram of points sampled along it (keeping the ridges between
samples of opposite banks), reduced to its longest path, trimmed of the branches into the end
corners, resampled and smoothed.
"""

from __future__ import annotations

from typing import Any

import networkx as nx
import numpy as np
import shapely
from scipy.spatial import Voronoi
from shapely.geometry import Polygon

from .errors import ConfigError, DimensionError

__all__ = ["Centerline", "medial_centerline", "cross_sections"]


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0.0, n, 1.0)


class Centerline:
    """A polyline along a reach, from its first vertex to its last.

    Parameters
    ----------
    vertices : array_like, shape (M, 2)
        At least two distinct points.
    left, right : array_like, shape (M,), optional
        Half-width of the channel on each side of the line at each vertex (m); left is the
        side on the left of the direction of travel. Without them :meth:`half_width` is not
        available.
    """

    def __init__(self, vertices: Any, left: Any = None, right: Any = None) -> None:
        v = np.asarray(vertices, dtype=float)
        if v.ndim != 2 or v.shape[1] != 2:
            raise DimensionError(f"centre line vertices must have shape (M, 2), got {v.shape}")
        keep = np.r_[True, np.any(np.diff(v, axis=0) != 0.0, axis=1)]
        v = v[keep]
        if len(v) < 2:
            raise ConfigError("a centre line needs at least two distinct points", field="flow.centerline")
        self.vertices = v
        self._d = np.diff(v, axis=0)
        self._len2 = np.einsum("ij,ij->i", self._d, self._d)
        seg = _unit(self._d)
        self.tangents = _unit(np.vstack([seg[:1], seg[:-1] + seg[1:], seg[-1:]]))
        """Unit tangent at each vertex (the mean of its two segments'), shape (M, 2)."""
        self.arc = np.concatenate([[0.0], np.cumsum(np.sqrt(self._len2))])
        self.left = None if left is None else np.asarray(left, dtype=float)[keep]
        self.right = None if right is None else np.asarray(right, dtype=float)[keep]

    def __repr__(self) -> str:
        return f"Centerline({len(self.vertices)} vertices, {self.length:.1f} m)"

    @property
    def length(self) -> float:
        """Length of the polyline (m)."""
        return float(self.arc[-1])

    def project(self, points: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Nearest point of the (end-extended) line to each point.

        Returns
        -------
        segment : ndarray of int, shape (...)
            Index of the segment holding the nearest point.
        tau : ndarray, shape (...)
            Position along that segment, clipped to [0, 1] (for interpolating vertex data).
        foot : ndarray, shape (..., 2)
            The nearest point (beyond an end, on the extension of the end segment).
        offset : ndarray, shape (...)
            Signed distance from the line (m), positive on its left.
        """
        p = np.asarray(points, dtype=float)
        if p.shape[-1:] != (2,):
            raise DimensionError(f"points must have shape (..., 2), got {p.shape}")
        q = p.reshape(-1, 2)
        rel = q[:, None, :] - self.vertices[None, :-1, :]
        t = np.einsum("ksj,sj->ks", rel, self._d) / self._len2
        lo = np.zeros(len(self._d))
        hi = np.ones(len(self._d))
        lo[0], hi[-1] = -np.inf, np.inf
        t = np.clip(t, lo, hi)
        feet = self.vertices[None, :-1, :] + t[..., None] * self._d[None]
        gap = q[:, None, :] - feet
        seg = np.argmin(np.einsum("ksj,ksj->ks", gap, gap), axis=1)
        rows = np.arange(len(q))
        foot, away = feet[rows, seg], gap[rows, seg]
        d = self._d[seg]
        offset = np.sign(d[:, 0] * away[:, 1] - d[:, 1] * away[:, 0]) * np.hypot(away[:, 0], away[:, 1])
        lead = p.shape[:-1]
        return (seg.reshape(lead), np.clip(t[rows, seg], 0.0, 1.0).reshape(lead), foot.reshape(lead + (2,)),
                offset.reshape(lead))

    def _blend(self, values: np.ndarray, seg: np.ndarray, tau: np.ndarray) -> np.ndarray:
        w = tau[..., None] if values.ndim > 1 else tau
        return (1.0 - w) * values[seg] + w * values[seg + 1]

    def tangent(self, points: Any) -> np.ndarray:
        """Unit tangent at the nearest point; ``(..., 2) -> (..., 2)``."""
        seg, tau, _, _ = self.project(points)
        return _unit(self._blend(self.tangents, seg, tau))

    def angle(self, points: Any) -> np.ndarray:
        """Direction of the tangent at the nearest point (rad); ``(..., 2) -> (...)``."""
        t = self.tangent(points)
        return np.arctan2(t[..., 1], t[..., 0])

    def half_width(self, points: Any) -> np.ndarray:
        """Half-width of the channel (m) at the nearest point, on the point's side; ``(..., 2) -> (...)``."""
        return self.frame(points)[2]

    def frame(self, points: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Tangent (..., 2), distance from the line (...) and half-width on the point's side (...), in one pass."""
        if self.left is None or self.right is None:
            raise ConfigError("this centre line has no channel half-widths (it needs the banks of a [waterway])",
                              field="waterway")
        seg, tau, _, offset = self.project(points)
        width = np.where(offset >= 0.0, self._blend(self.left, seg, tau), self._blend(self.right, seg, tau))
        return _unit(self._blend(self.tangents, seg, tau)), np.abs(offset), width


def cross_sections(centerline: Centerline, ring: Any) -> tuple[np.ndarray, np.ndarray]:
    """Distances from each vertex along its normal, left and right, to the first crossing of ``ring``.

    A ring segment along the normal itself (an end cap through an end vertex) is not a crossing;
    a normal that meets nothing falls back to the distance to the ring.

    Returns
    -------
    left, right : ndarray, shape (M,)
    """
    c = np.asarray(ring.coords, dtype=float)
    a, e = c[:-1], np.diff(c, axis=0)
    v, m = centerline.vertices, np.column_stack([-centerline.tangents[:, 1], centerline.tangents[:, 0]])
    det = m[:, None, 0] * (-e[None, :, 1]) + m[:, None, 1] * e[None, :, 0]  # det [m, -e]
    rel = a[None] - v[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (rel[..., 0] * (-e[None, :, 1]) + rel[..., 1] * e[None, :, 0]) / det
        mu = (m[:, None, 0] * rel[..., 1] - m[:, None, 1] * rel[..., 0]) / det
    hit = (np.abs(det) > 1e-12) & (mu >= 0.0) & (mu <= 1.0)
    fallback = shapely.distance(shapely.points(v), ring)
    eps = 1e-9

    def first(sign: float) -> np.ndarray:
        ok = hit & (sign * lam > eps)
        dist = np.where(ok, sign * lam, np.inf).min(axis=1)
        return np.where(np.isfinite(dist), dist, fallback)

    return first(1.0), first(-1.0)


def _longest_medial_path(outer: Polygon, step: float) -> np.ndarray:
    """The longest path of the Voronoi approximation of the medial axis, shape (P, 2)."""
    ring = shapely.segmentize(outer.exterior, step)
    pts = np.asarray(ring.coords)[:-1]
    n = len(pts)
    vor = Voronoi(pts)
    rp, rv = vor.ridge_points, np.asarray(vor.ridge_vertices)
    gap = np.abs(rp[:, 0] - rp[:, 1])
    gap = np.minimum(gap, n - gap)
    inside = shapely.contains_xy(outer, vor.vertices[:, 0], vor.vertices[:, 1])
    keep = np.all(rv >= 0, axis=1) & (gap > 4)
    keep[keep] &= inside[rv[keep, 0]] & inside[rv[keep, 1]]
    graph = nx.Graph()
    for i, j in rv[keep]:
        graph.add_edge(int(i), int(j), weight=float(np.linalg.norm(vor.vertices[i] - vor.vertices[j])))
    if graph.number_of_edges() == 0:
        raise ConfigError("cannot compute a centre line for this waterway: give [flow] centerline", field="waterway")
    component = graph.subgraph(max(nx.connected_components(graph), key=len))
    first = next(iter(sorted(component.nodes)))
    far = nx.single_source_dijkstra_path_length(component, first)
    u = max(far, key=lambda k: (far[k], -k))
    far = nx.single_source_dijkstra_path_length(component, u)
    w = max(far, key=lambda k: (far[k], -k))
    return vor.vertices[nx.dijkstra_path(component, u, w)]


def _resample(path: np.ndarray, step: float) -> np.ndarray:
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    s = np.linspace(0.0, arc[-1], max(2, int(np.ceil(arc[-1] / step)) + 1))
    return np.column_stack([np.interp(s, arc, path[:, 0]), np.interp(s, arc, path[:, 1])])


def _at(path: np.ndarray, arc: np.ndarray, s: float) -> np.ndarray:
    return np.array([[np.interp(s, arc, path[:, 0]), np.interp(s, arc, path[:, 1])]])


def medial_centerline(outer: Polygon, step: float | None = None) -> np.ndarray:
    """A centre line of the polygon ``outer`` (holes ignored), from the end nearest its first vertex.

    Parameters
    ----------
    outer : shapely.geometry.Polygon
    step : float, optional
        Sampling step along the banks (m); a quarter of ``area / perimeter`` (about half the
        half-width of a long reach) by default.

    Returns
    -------
    ndarray, shape (M, 2)
    """
    typical = outer.area / outer.length
    step = 0.25 * typical if step is None else float(step)
    path = _resample(_longest_medial_path(outer, step), 0.5 * step)
    clear = shapely.distance(shapely.points(path), outer.exterior)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])

    def grows(i: int, direction: float) -> bool:
        # a branch into a corner or onto a bank: the clearance rises fast going inwards
        return bool(np.interp(arc[i] + direction * clear[i], arc, clear) > 1.25 * clear[i])

    i0, i1 = 0, len(path) - 1
    while i0 < i1 - 1 and grows(i0, 1.0):
        i0 += 1
    while i1 > i0 + 1 and grows(i1, -1.0):
        i1 -= 1
    # what is left of a corner branch lies within about half a half-width of the end: cut it too,
    # the end segments are extended anyway when points are projected
    s0, s1 = arc[i0] + 0.5 * clear[i0], arc[i1] - 0.5 * clear[i1]
    if s1 - s0 > 2.0 * step:
        inner = (arc > s0) & (arc < s1)
        path = np.vstack([_at(path, arc, s0), path[inner], _at(path, arc, s1)])
    else:
        path = path[i0:i1 + 1]
    spacing = max(0.25 * typical, 0.05)
    path = _resample(path, spacing)
    half = max(1, int(round(0.5 * typical / spacing)))
    if len(path) > 2 * half + 1:
        # a moving average over about one half-width removes the sampling noise, not the bends
        pad = np.vstack([np.repeat(path[:1], half, axis=0), path, np.repeat(path[-1:], half, axis=0)])
        kernel = np.ones(2 * half + 1) / (2 * half + 1)
        smooth = np.column_stack([np.convolve(pad[:, j], kernel, mode="valid") for j in range(2)])
        smooth[0], smooth[-1] = path[0], path[-1]
        path = smooth
    first = np.asarray(outer.exterior.coords[0])
    if np.linalg.norm(path[-1] - first) < np.linalg.norm(path[0] - first):
        path = path[::-1]
    return path
