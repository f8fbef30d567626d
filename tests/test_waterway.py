"""Polygon waterways: signed distance against shapely, half-planes, GeoJSON, validation, centre line."""

from __future__ import annotations

import json

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString, Point, Polygon

from asv_safety import ConfigError, load_scenario
from asv_safety.centerline import Centerline
from asv_safety.waterway import Waterway, WaterwayConfig

from .conftest import CONFIGS

# an L-shaped reach (one concave corner of the water at (10, 4), convex ones elsewhere) with an
# island and a pier
BANKS = [[0, 0], [14, 0], [14, 14], [10, 14], [10, 4], [0, 4], [0, 0]]
HOLES = [[[2, 1.5], [4, 1.5], [4, 2.5], [2, 2.5], [2, 1.5]],
         [[11, 8], [13, 8], [12.5, 10], [11, 8]]]


@pytest.fixture(scope="module")
def water():
    return WaterwayConfig(polygon=BANKS, holes=HOLES).geometry()


def _reference(points):
    """Signed distance by shapely: distance to the boundary, positive where the polygon contains the point."""
    poly = Polygon(BANKS, HOLES)
    d = shapely.distance(poly.boundary, shapely.points(points))
    return np.where(shapely.contains_xy(poly, points[:, 0], points[:, 1]), d, -d)


def _around_corners(rng, n_per):
    corners = np.array([p for ring in [BANKS, *HOLES] for p in ring[:-1]], dtype=float)
    return (corners[:, None, :] + rng.uniform(-0.6, 0.6, (len(corners), n_per, 2))).reshape(-1, 2)


def test_signed_distance_matches_shapely_everywhere(water):
    rng = np.random.default_rng(0)
    pts = np.vstack([
        rng.uniform([-3, -3], [17, 17], (3000, 2)),  # inside, outside, far away
        _around_corners(rng, 60),  # near convex and concave corners, of the banks and of the holes
        rng.uniform([2, 1.5], [4, 2.5], (200, 2)),  # inside the island
    ])
    sd = water.signed_distance(pts)
    np.testing.assert_allclose(sd, _reference(pts), rtol=0, atol=1e-9)
    assert (sd > 0).sum() > 500 and (sd < 0).sum() > 500
    assert np.all(water.contains(pts) == (sd > 0))
    assert water.signed_distance(pts.reshape(10, -1, 2)).shape == (10, len(pts) // 10)


def test_line_half_planes_are_exact_on_their_segment(water):
    rng = np.random.default_rng(1)
    for i in rng.choice(water.n_segments, 8, replace=False):
        a, b, n = water.a[i], water.b[i], water.normals[i]
        length = np.linalg.norm(b - a)
        # points just inside the water, facing the middle of segment i
        pts = a + np.outer(rng.uniform(0.3, 0.7, 20), b - a) + np.outer(rng.uniform(0.01, 0.1, 20), n)
        planes = water.nearest_half_planes(pts, k=1)
        assert planes.shape == (20, 1, 3)
        np.testing.assert_allclose(planes[:, 0, :2], np.tile(n, (20, 1)), atol=1e-12)
        value = np.einsum("kj,kj->k", planes[:, 0, :2], pts) + planes[:, 0, 2]
        np.testing.assert_allclose(value, water.signed_distance(pts), atol=1e-12)
        # the line passes through both ends of the segment, and n is a unit normal into the water
        nn, c = planes[0, 0, :2], planes[0, 0, 2]
        assert abs(nn @ a + c) < 1e-12 and abs(nn @ b + c) < 1e-12 and abs(np.linalg.norm(nn) - 1) < 1e-12
        assert water.contains(a + 0.5 * (b - a) + 1e-3 * nn) and length > 0


def test_k_nearest_half_planes_are_sorted_and_separating_planes_bound_the_distance(water):
    rng = np.random.default_rng(2)
    pts = rng.uniform([0, 0], [14, 14], (300, 2))
    pts = pts[water.contains(pts)]
    planes = water.nearest_half_planes(pts, k=4, kind="separating")
    segs = [LineString([a, b]) for a, b in zip(water.a, water.b, strict=True)]
    for p, pl in zip(pts[:40], planes[:40], strict=True):
        d = sorted(Point(p).distance(s) for s in segs)[:4]
        # at the point itself each separating plane gives its segment's distance, nearest first
        np.testing.assert_allclose(pl[:, :2] @ p + pl[:, 2], d, atol=1e-9)
    # the nearest one is the signed distance, and every plane is a lower bound of its segment's distance
    np.testing.assert_allclose(np.einsum("kj,kj->k", planes[:, 0, :2], pts) + planes[:, 0, 2],
                               water.signed_distance(pts), atol=1e-9)
    x = rng.uniform([-2, -2], [16, 16], (200, 2))
    nearest = water.nearest_half_planes(pts[:1], k=water.n_segments, kind="separating")[0]
    order = np.lexsort((-(np.einsum("sj,j->s", water.normals, pts[0]) - np.einsum("sj,sj->s", water.normals,
                                                                                   water.a)),
                        [Point(pts[0]).distance(s) for s in segs]))
    for (nx_, ny_, c), j in zip(nearest, order, strict=True):
        assert np.all(x @ [nx_, ny_] + c <= shapely.distance(segs[j], shapely.points(x)) + 1e-9)


def test_gradient_is_the_unit_normal_of_the_nearest_segment_or_vertex(water):
    p = np.array([[5.0, 3.0], [10.5, 3.5], [12.0, 1.0]])  # under the top bank; near the concave corner; open water
    g = water.gradient(p)
    np.testing.assert_allclose(np.linalg.norm(g, axis=1), 1.0)
    np.testing.assert_allclose(g[0], [0.0, -1.0], atol=1e-12)  # the bank y = 4 is nearest
    np.testing.assert_allclose(g[1], (p[1] - [10, 4]) / np.linalg.norm(p[1] - [10, 4]))  # the corner itself
    eps = 1e-6
    for q, gq in zip(p, g, strict=True):
        fd = [(water.signed_distance(q + e) - water.signed_distance(q - e)) / (2 * eps) for e in np.eye(2) * eps]
        np.testing.assert_allclose(gq, fd, atol=1e-6)


def test_geojson_round_trip(tmp_path, water):
    path = tmp_path / "reach.geojson"
    shift = np.array([512000.0, 5400000.0])  # a UTM-like frame, brought back with the origin
    feature = {"type": "Feature", "properties": {"name": "reach"},
               "geometry": {"type": "Polygon",
                            "coordinates": [(np.array(r) + shift).tolist() for r in [BANKS, *HOLES]]}}
    path.write_text(json.dumps({"type": "FeatureCollection", "features": [feature]}))
    cfg = WaterwayConfig(geojson=str(path), origin=tuple(shift))
    back = cfg.geometry()
    assert back.polygon.normalize().equals_exact(water.polygon.normalize(), 1e-9)
    assert len(cfg.interiors) == 2
    pts = np.random.default_rng(3).uniform(-1, 15, (500, 2))
    np.testing.assert_allclose(back.signed_distance(pts), water.signed_distance(pts), atol=1e-9)
    # the same file as a MultiPolygon of one part, named relative to a scenario file
    multi = {"type": "MultiPolygon", "coordinates": [[(np.array(r)).tolist() for r in [BANKS, *HOLES]]]}
    (tmp_path / "multi.geojson").write_text(json.dumps(multi))
    (tmp_path / "s.toml").write_text('[start]\npose = [1.0, 3.0, 0.0]\n[goal]\npose = [12.0, 12.0, 1.57]\n'
                                     '[waterway]\ngeojson = "multi.geojson"\n')
    sc = load_scenario(tmp_path / "s.toml")
    assert sc.water().polygon.normalize().equals_exact(water.polygon.normalize(), 1e-9)


@pytest.mark.parametrize("table, match", [
    ({"polygon": [[0, 0], [4, 4], [4, 0], [0, 4], [0, 0]]}, r"waterway.polygon is not a simple ring.* near \[2, 2\]"),
    ({"polygon": [[0, 0], [4, 0], [4, 4], [0, 4]]}, r"waterway.polygon is an open ring: its last point \[0.0, 4.0\]"),
    ({"polygon": [[0, 0], [4, 0], [0, 0]]}, r"waterway.polygon needs at least 3 corners"),
    ({"polygon": [[0, 0], [4, 0], [4, "x"], [0, 0]]}, r"waterway.polygon\[2\]\[1\] must be a number"),
    ({"polygon": [[0, 0], [4, 0], [8, 0], [0, 0]]}, "waterway.polygon is not a simple ring"),
    ({"polygon": BANKS, "holes": [[[20, 1], [21, 1], [21, 2], [20, 1]]]}, r"waterway.holes\[0\] is not inside"),
    ({"polygon": BANKS, "holes": [HOLES[0], [[3, 2], [5, 2], [5, 3], [3, 2]]]}, r"holes\[1\] overlaps or touches"),
    ({"polygon": BANKS, "geojson": "x.geojson"}, "exactly one of 'polygon' and 'geojson'"),
    ({}, "exactly one of 'polygon' and 'geojson'"),
    ({"polygon": BANKS, "origin": [1.0, 0.0]}, "waterway.origin applies to a geojson file only"),
])
def test_bad_polygons_are_refused_in_one_line(table, match):
    with pytest.raises(ConfigError, match=match) as err:
        WaterwayConfig(**table)
    assert "\n" not in str(err.value)


def test_bad_geojson_files_are_refused_in_one_line(tmp_path):
    cases = {
        "lonlat.geojson": ({"type": "Polygon", "crs": {"type": "name", "properties": {"name": "EPSG:4326"}},
                            "coordinates": [BANKS]}, "longitude/latitude"),
        "tiny.geojson": ({"type": "Polygon", "coordinates": [[[7.1, 50.1], [7.2, 50.1], [7.2, 50.2], [7.1, 50.1]]]},
                         "spans less than 1 m"),
        "line.geojson": ({"type": "LineString", "coordinates": BANKS}, "must be a Polygon or a MultiPolygon"),
        "two.geojson": ({"type": "MultiPolygon", "coordinates": [[BANKS], [[[30, 0], [31, 0], [31, 1], [30, 0]]]]},
                        "holds 2 separate water areas"),
        "open.geojson": ({"type": "Polygon", "coordinates": [BANKS[:-1]]}, "exterior ring is an open ring"),
    }
    for name, (data, match) in cases.items():
        (tmp_path / name).write_text(json.dumps(data))
        with pytest.raises(ConfigError, match=match) as err:
            WaterwayConfig(geojson=str(tmp_path / name))
        assert "\n" not in str(err.value) and err.value.field == "waterway.geojson"
    with pytest.raises(ConfigError, match="cannot be read"):
        WaterwayConfig(geojson=str(tmp_path / "missing.geojson"))


def test_computed_centre_line_of_a_straight_reach():
    water = Waterway([[0, -3], [40, -3], [40, 3], [0, 3], [0, -3]])
    line = water.centerline()
    inner = line.vertices[(line.vertices[:, 0] > 3) & (line.vertices[:, 0] < 37)]
    assert len(inner) > 10 and np.abs(inner[:, 1]).max() < 0.05
    assert line.vertices[0, 0] < line.vertices[-1, 0]  # from the end nearest the first bank point
    p = np.array([[20.0, 0.0], [20.0, 1.5], [-5.0, -1.5], [45.0, 0.0]])  # beyond the ends too
    np.testing.assert_allclose(water.half_width(p), 3.0, atol=0.05)
    np.testing.assert_allclose(water.channel_angle(p), 0.0, atol=0.02)


def test_computed_centre_line_follows_the_bend():
    bend = load_scenario(CONFIGS / "bend.toml").water()
    line = bend.centerline()
    x = np.linspace(0, 80, 801)
    true = LineString(np.column_stack([x, 8 * np.sin(np.pi * x / 40)]))  # how the reach was drawn
    inner = line.vertices[(line.vertices[:, 0] > 8) & (line.vertices[:, 0] < 72)]
    assert shapely.distance(shapely.points(inner), true).max() < 0.1
    width = 4 + 0.8 * np.sin(np.pi * inner[:, 0] / 20)
    np.testing.assert_allclose(bend.half_width(inner + 1e-3), width, rtol=0.06)
    tangent = np.arctan(8 * np.pi / 40 * np.cos(np.pi * inner[:, 0] / 40))
    np.testing.assert_allclose(bend.channel_angle(inner), tangent, atol=0.05)


def test_given_centre_line_and_its_side_aware_half_width():
    line = Centerline([[0, 0], [10, 0], [20, 5]], left=[2, 2, 3], right=[1, 1, 1])
    seg, tau, foot, offset = line.project(np.array([[5.0, 1.0], [5.0, -0.5], [-3.0, 0.5]]))
    np.testing.assert_allclose(offset, [1.0, -0.5, 0.5])
    np.testing.assert_allclose(foot[2], [-3.0, 0.0])  # beyond the first end: on its extension
    np.testing.assert_allclose(line.half_width(np.array([[5.0, 1.0], [5.0, -0.5]])), [2.0, 1.0])
    t = line.tangent(np.array([10.0, -0.1]))  # at the kink: the mean of both segments' directions
    np.testing.assert_allclose(t, np.array([1 + 2 / 5**0.5, 1 / 5**0.5]) / np.linalg.norm([1 + 2 / 5**0.5,
                                                                                           1 / 5**0.5]))
