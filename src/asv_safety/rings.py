"""Closed rings of a water area: their checks, and reading them from a GeoJSON file.

A ring is a tuple of ``(x, y)`` points whose last point repeats the first. The checks give
one-line :class:`~asv_safety.errors.ConfigError` messages naming the field (``waterway.polygon``,
``waterway.holes[1]``) or the file (``waterway.geojson``); :mod:`~asv_safety.waterway` builds the
geometry from the rings.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from shapely.geometry import LinearRing, Polygon

from . import _checks as check
from ._files import read_text_file
from .errors import ConfigError
from .limits import MAX_COORDINATE, MAX_GEOJSON_BYTES, MAX_RING_POINTS

__all__ = ["Ring", "check_holes", "check_ring", "read_geojson"]

Ring = tuple[tuple[float, float], ...]


def _fail(where: str, message: str, key: str = "") -> ConfigError:
    return ConfigError(f"{where} {message}", field=key or where)


def check_ring(where: str, value: Any, key: str = "", maximum: float | None = MAX_COORDINATE) -> Ring:
    """A closed ring of ``[x, y]`` points: numbers (at most ``maximum`` in magnitude), at least 3
    corners, last point = first, simple (a ring folded onto a line is not simple, so a simple ring
    encloses an area).
    """
    if isinstance(value, (list, tuple, np.ndarray)) and len(value) < 4:
        raise _fail(where, f"needs at least 3 corners and the first point repeated at the end (4 points), "
                           f"got {len(value)}", key)
    pts = check.points(where, value, minimum=4, maximum=maximum, limit=MAX_RING_POINTS)
    if pts[0] != pts[-1]:
        raise _fail(where, f"is an open ring: its last point {list(pts[-1])} must repeat the first {list(pts[0])}",
                    key)
    ring = LinearRing(pts)
    if not ring.is_simple:
        raise _fail(where, f"is not a simple ring: it crosses or touches itself{_near(Polygon(pts))}", key)
    return pts


def _near(poly: Polygon) -> str:
    """`` near [x, y]`` from shapely's validity reason, when it names a point."""
    m = re.search(r"\[([-\d.eE+]+) ([-\d.eE+]+)\]", shapely.is_valid_reason(poly))
    return f" near [{float(m.group(1)):g}, {float(m.group(2)):g}]" if m else ""


def check_holes(exterior: Ring, holes: Sequence[Ring], where: str, hole_where: str, key: str = "") -> None:
    """Holes inside the polygon, apart from each other; the whole a valid polygon."""
    outer = Polygon(exterior)
    inner = [Polygon(h) for h in holes]
    for i, h in enumerate(inner):
        if not outer.contains(h):
            raise _fail(f"{hole_where}[{i}]", f"is not inside {where}", key or f"{hole_where}[{i}]")
        for j in range(i):
            if h.intersects(inner[j]):
                raise _fail(f"{hole_where}[{i}]", f"overlaps or touches {hole_where}[{j}]",
                            key or f"{hole_where}[{i}]")
    poly = Polygon(exterior, holes)
    if not poly.is_valid:
        raise _fail(where, f"with its holes is not a valid polygon ({shapely.is_valid_reason(poly)})", key)


def _geojson_geometry(data: Any, where: str) -> dict[str, Any]:
    """The one Polygon or MultiPolygon of a GeoJSON object (a FeatureCollection of one feature too)."""
    if not isinstance(data, dict):
        raise _fail(where, "must hold a GeoJSON object", "waterway.geojson")
    kind = data.get("type")
    if kind == "FeatureCollection":
        features = data.get("features") or []
        if len(features) != 1:
            raise _fail(where, f"must hold exactly one feature, got {len(features)}", "waterway.geojson")
        return _geojson_geometry(features[0], where)
    if kind == "Feature":
        return _geojson_geometry(data.get("geometry"), where)
    if kind not in ("Polygon", "MultiPolygon"):
        raise _fail(where, f"must be a Polygon or a MultiPolygon, got {kind!r}", "waterway.geojson")
    return data


def _read_json(path: str | Path, where: str) -> Any:
    """The JSON in a GeoJSON file, read like a scenario file (a regular file, size limit, UTF-8)."""
    try:
        return json.loads(read_text_file(Path(path), "waterway.geojson", MAX_GEOJSON_BYTES))
    except ConfigError as exc:  # the guarded read's own reasons (missing, a FIFO, too large, not UTF-8)
        reason = str(exc).removeprefix(f"cannot read {where}: ")
        raise _fail(where, f"cannot be read: {reason}", "waterway.geojson") from None
    except RecursionError:
        raise _fail(where, "is not valid JSON: arrays nested too deeply", "waterway.geojson") from None
    except json.JSONDecodeError as exc:
        raise _fail(where, f"is not valid JSON: {exc}", "waterway.geojson") from None


_GEOGRAPHIC = re.compile(r"(EPSG:{1,2}4326|CRS84|EPSG:{1,2}4258)", re.IGNORECASE)


def read_geojson(path: str | Path, origin: tuple[float, float] = (0.0, 0.0)) -> tuple[Ring, tuple[Ring, ...]]:
    """The exterior ring and the holes of a GeoJSON water area, shifted by ``-origin``.

    Parameters
    ----------
    path : str or Path
        A Polygon, a MultiPolygon (its parts must merge into one area), a Feature or a
        FeatureCollection of one feature, in a local metric frame (metres).
    origin : tuple of float, length 2
        Subtracted from every coordinate (e.g. the UTM coordinates of the scenario's origin).

    Raises
    ------
    ConfigError
        On a missing or malformed file, a geographic (longitude/latitude) frame, or a bad ring.
    """
    where = f"waterway.geojson {str(path)!r}"
    data = _read_json(path, where)
    if _GEOGRAPHIC.search(json.dumps(data.get("crs", "")) if isinstance(data, dict) else ""):
        raise _fail(where, "is in longitude/latitude: project it to a local metric frame (e.g. UTM) first",
                    "waterway.geojson")
    geom = _geojson_geometry(data, where)
    coords = geom.get("coordinates")
    polygons = coords if geom["type"] == "MultiPolygon" else [coords]
    if not isinstance(polygons, list) or not polygons or not all(isinstance(p, list) and p for p in polygons):
        raise _fail(where, "has no polygon coordinates", "waterway.geojson")
    parts = []
    for i, rings in enumerate(polygons):
        label = f"{where} polygon {i}" if len(polygons) > 1 else where
        flat = [[p[:2] if isinstance(p, list) and len(p) == 3 else p for p in r] if isinstance(r, list) else r
                for r in rings]
        # raw coordinates may be projected (UTM: millions of metres): bounded after the shift by origin
        ext = check_ring(f"{label} exterior ring", flat[0], "waterway.geojson", maximum=None)
        holes = tuple(check_ring(f"{label} holes[{j}]", r, "waterway.geojson", maximum=None)
                      for j, r in enumerate(flat[1:]))
        check_holes(ext, holes, f"{label} exterior ring", f"{label} holes", "waterway.geojson")
        parts.append(Polygon(ext, holes))
    merged = shapely.union_all(parts) if len(parts) > 1 else parts[0]
    if not isinstance(merged, Polygon):
        raise _fail(where, f"holds {len(shapely.get_parts(merged))} separate water areas: keep one",
                    "waterway.geojson")
    merged = shapely.transform(merged, lambda xy: xy - np.asarray(origin))
    minx, miny, maxx, maxy = merged.bounds
    if max(maxx - minx, maxy - miny) < 1.0:
        raise _fail(where, "spans less than 1 m: it looks like longitude/latitude; project it to a local metric "
                           "frame (e.g. UTM) first", "waterway.geojson")
    if max(abs(minx), abs(miny), abs(maxx), abs(maxy)) > MAX_COORDINATE:
        raise _fail(where, f"reaches {max(abs(minx), abs(miny), abs(maxx), abs(maxy)):g} m from the origin, beyond "
                           f"the limit of {MAX_COORDINATE:g} m (set waterway.origin near the water)",
                    "waterway.geojson")

    def closed(r: Any) -> Ring:
        return tuple((float(x), float(y)) for x, y in np.asarray(r.coords))

    return closed(merged.exterior), tuple(closed(r) for r in merged.interiors)
