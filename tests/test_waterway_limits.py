"""Waterways under the input boundary: limits, guarded files, clearances and the scenario as data."""

from __future__ import annotations

import os

import numpy as np
import pytest
import shapely
from shapely.geometry import Point

from asv_safety import ConfigError, limits, load_scenario, scenario_from_dict
from asv_safety.hull import vessel_hull
from asv_safety.scenario import scenario_to_dict
from asv_safety.waterway import WaterwayConfig

from .conftest import CONFIGS

CHANNEL = [[0, -4], [30, -4], [30, 4], [0, 4], [0, -4]]


def _data(**tables):
    data = {"start": {"pose": [1.5, 0.0, 0.0]}, "goal": {"pose": [28.0, 0.0, 0.0]},
            "waterway": {"polygon": CHANNEL}, "flow": {"field": "none"}}
    data.update(tables)
    return data


def test_clearances_include_the_waterway_as_the_distance_to_the_nearest_bank():
    sc = load_scenario(CONFIGS / "bend.toml")
    bs, water, hull = sc.barrier_set(), sc.water(), vessel_hull(sc.vessel)
    p = np.array([[10.0, 2.0], [30.0, 1.0], [60.0, -8.0], [60.0, 5.0]])
    got = bs.clearances(p, np.zeros(len(p)))
    assert got.shape == (len(p), len(bs)) and bs.names[-1] == "waterway"
    # reference: shapely's distance to the boundary, negative off the water, the least over the hull's circles
    ref = [min((1.0 if water.polygon.contains(Point(q)) else -1.0) * water.polygon.boundary.distance(Point(q))
               for q in hull.centres(c, 0.0)) - hull.radius for c in p]
    np.testing.assert_allclose(got[:, -1], ref, atol=1e-9)
    assert got[3, -1] < 0.0 < got[0, -1]  # (60, 5) is on land


def test_a_pair_of_bounds_is_held_to_the_flow_limits_and_the_robust_authority():
    sc = scenario_from_dict(_data(flow={"field": "none", "bound": [0.6, 0.2]}))
    assert sc.flow.half_widths == (0.6, 0.2)
    with pytest.raises(ConfigError, match=r"disturbance bound of 100 N") as err:
        scenario_from_dict(_data(flow={"field": "none", "bound": [0.1, 100.0]}))
    assert err.value.field == "flow.bound"
    # one bound b on both components is the pair (b, b); the disc the box fills has radius hypot(bx, by)
    # (the default thrusters give at least 8 N in every body direction, 80 % of it may go to the flow)
    for b in (4.4, 4.6):
        one = scenario_from_dict(_data(flow={"field": "none", "bound": b}))
        two = scenario_from_dict(_data(flow={"field": "none", "bound": [b, b]}))
        assert (limits.robust_authority(one) is None) == (limits.robust_authority(two) is None) == (b < 4.5)
    weak = scenario_from_dict(_data(flow={"field": "none", "bound": [0.1, 7.0]}))
    assert "flow.bound = [0.1, 7] N needs up to 7 N" in limits.robust_authority(weak)
    # a box narrow across: hypot(6.3, 0.1) < 6.4, where one bound of 6.3 on both would not do
    assert limits.robust_authority(scenario_from_dict(_data(flow={"field": "none", "bound": [6.3, 0.1]}))) is None
    assert limits.robust_authority(scenario_from_dict(_data(flow={"field": "none", "bound": 6.3}))) is not None


def test_river_force_is_held_to_the_thrust():
    with pytest.raises(ConfigError, match=r"flow.max_force gives a peak force of 500 N") as err:
        scenario_from_dict(_data(flow={"field": "river", "max_force": -500.0}))
    assert err.value.field == "flow.max_force"


def test_waterway_coordinates_and_centre_lines_obey_the_coordinate_limit(tmp_path):
    far = [[0, -4], [2e5, -4], [2e5, 4], [0, 4], [0, -4]]
    with pytest.raises(ConfigError, match=r"waterway.polygon\[1\]\[0\] must not exceed 100000"):
        WaterwayConfig(polygon=far)
    with pytest.raises(ConfigError, match=r"flow.centerline\[1\]\[0\] must not exceed 100000"):
        scenario_from_dict(_data(flow={"field": "none", "centerline": [[0, 0], [3e5, 0]]}))
    # projected GeoJSON coordinates are fine once the origin brings them near the water
    utm = [[x + 4.5e6, y + 5.6e6] for x, y in CHANNEL]
    path = tmp_path / "utm.geojson"
    path.write_text(f'{{"type": "Polygon", "coordinates": [{utm}]}}')
    assert WaterwayConfig(geojson=str(path), origin=(4.5e6, 5.6e6)).exterior[1] == (30.0, -4.0)
    with pytest.raises(ConfigError, match=r"beyond the limit of 100000 m \(set waterway.origin") as err:
        WaterwayConfig(geojson=str(path))
    assert err.value.field == "waterway.geojson"


def test_geojson_is_read_like_a_scenario_file(tmp_path):
    big = tmp_path / "big.geojson"
    with open(big, "wb") as fh:
        fh.truncate(limits.MAX_GEOJSON_BYTES + 1)  # sparse: the size is refused before any read
    cases = {str(tmp_path): "it is a directory", str(big): f"over the limit of {limits.MAX_GEOJSON_BYTES} bytes"}
    if hasattr(os, "mkfifo"):
        os.mkfifo(tmp_path / "pipe.geojson")
        cases[str(tmp_path / "pipe.geojson")] = "it is a FIFO"
    (tmp_path / "deep.geojson").write_text("[" * 100_000 + "]" * 100_000)
    cases[str(tmp_path / "deep.geojson")] = "is not valid JSON"
    for path, needle in cases.items():
        with pytest.raises(ConfigError, match=needle) as err:
            WaterwayConfig(geojson=path)
        assert "cannot be read" in str(err.value) or "JSON" in str(err.value)
        assert err.value.field == "waterway.geojson" and "\n" not in str(err.value)


def test_a_bank_of_many_concave_corners_is_refused_before_planning():
    # a saw-tooth bank: every tooth is land jutting into the water, its shrunk tips concave corners
    teeth = [[2.0 * i + d, -4.0 + 2.0 * (d == 1.0)] for i in range(300) for d in (0.0, 1.0)]
    ring = teeth + [[600.0, -4.0], [600.0, 4.0], [0.0, 4.0], [0.0, -4.0]]
    data = _data(waterway={"polygon": ring}, goal={"pose": [590.0, 2.0, 0.0]})
    with pytest.raises(ConfigError, match=r"waterway with its obstacles gives the route planner \d+ corners, over "
                                          r"the limit of 800") as err:
        scenario_from_dict(data)
    assert err.value.field == "waterway"
    few = _data(waterway={"polygon": teeth[:40] + [[40.0, -4.0], [40.0, 4.0], [0.0, 4.0], [0.0, -4.0]]},
                goal={"pose": [38.0, 2.0, 0.0]})
    assert 0 < limits.waterway_corners(scenario_from_dict(few)) <= limits.MAX_ROUTE_CORNERS


def test_waterway_scenarios_as_data_rebuild_exactly_without_derived_rings(tmp_path):
    for name in ("bend", "harbour"):
        sc = load_scenario(CONFIGS / f"{name}.toml")
        data = scenario_to_dict(sc)
        assert "exterior" not in data["waterway"] and "interiors" not in data["waterway"]
        assert scenario_from_dict(data) == sc
    path = tmp_path / "reach.geojson"
    path.write_text(shapely.to_geojson(shapely.Polygon(CHANNEL)))
    sc = scenario_from_dict(_data(waterway={"geojson": str(path)}))
    assert scenario_from_dict(scenario_to_dict(sc)) == sc
    assert "waterway" not in scenario_to_dict(load_scenario(CONFIGS / "paper.toml"))  # no table, no null
