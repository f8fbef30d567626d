"""Scenario files: the paper scenario as specified, strict validation."""

from __future__ import annotations

import math
import re

import pytest

from asv_safety import ConfigError, load_scenario, scenario_from_dict
from asv_safety.control import ControllerConfig

from .conftest import CONFIGS

BASE = {"start": {"pose": [0.0, 2.0, 0.0]}, "goal": {"pose": [25.0, 3.0, 0.0]},
        "border": [{"a": 0.0, "b": 1.0, "c": 0.0}, {"a": 0.0, "b": -1.0, "c": 5.0}],
        "obstacle": [{"center": [5.0, 2.0], "radius": 0.4}]}


def _with(**tables):
    data = {k: (v.copy() if isinstance(v, dict) else list(v)) for k, v in BASE.items()}
    for k, v in tables.items():
        data[k] = v
    return data


def test_paper_scenario_is_the_papers(paper):
    assert paper.name == "paper"
    assert paper.start.pose == (0.0, 2.0, 0.0) and paper.start.velocity == (0.0, 0.0, 0.0)
    assert paper.goal.pose == (25.0, 3.0, 0.0) and paper.goal.tolerance == 0.3
    assert [(b.a, b.b, b.c) for b in paper.borders] == [(0.0, 1.0, 0.0), (0.0, -1.0, 5.0)]
    assert [(o.center, o.radius) for o in paper.obstacles] == [
        ((5.0, 2.0), 0.4), ((11.0, 3.8), 0.4), ((16.0, 1.5), 0.4), ((21.0, 3.5), 0.4)]
    assert paper.flow.field == "paper" and paper.flow.bound == math.sqrt(2) and paper.flow.levels == 20
    c = paper.controller
    assert (c.dt, c.horizon, c.gamma_obstacle, c.gamma_border) == (0.2, 10, 0.15, 0.9)
    assert c.Q == (2, 2, 2, 1, 1, 1) and c.QT == (3, 3, 3, 1, 1, 1) and c.R == (0.1, 0.1, 0.01)
    assert c.u_min == (-8, -8, -8) and c.u_max == (8, 8, 8)
    assert paper.simulation.t_max == 90.0
    assert paper.vessel.hull_radius == pytest.approx(math.sqrt(0.29**2 + 1.255**2) / 2)


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.toml")), ids=lambda p: p.stem)
def test_every_shipped_config_loads(path):
    sc = load_scenario(path)
    assert sc.name == path.stem
    assert len(sc.borders) >= 2 or sc.waterway is not None


@pytest.mark.parametrize("data, match", [
    (_with(flow={"feld": "paper"}), r"\[flow\] unknown key 'feld'.*\(allowed: bound, bound_frame,"),
    # a long table gives the count and where the keys are listed: the message stays one short line
    (_with(estimator={"sigma_flw_rate": 0.1}), r"\[estimator\] unknown key 'sigma_flw_rate' \(did you mean "
     r"'sigma_flow_rate'\?\) \(allowed: 27 keys, listed in docs/scenarios.md\)$"),
    (_with(extra={"a": 1}), "unknown table or key 'extra'"),
    (_with(controller={"gamma_obstacle": 0.0}), r"gamma_obstacle must lie in \(0, 1\]"),
    (_with(controller={"gamma_border": 1.5}), r"gamma_border must lie in \(0, 1\]"),
    (_with(controller={"u_min": [-8, -8, 9]}), r"u_min\[2\] = 9.0 must be below"),
    (_with(controller={"dt": float("nan")}), "controller.dt must be finite"),
    (_with(controller={"horizon": 0}), "controller.horizon must be >= 1"),
    (_with(controller={"mode": "lqr"}), "controller.mode must be one of"),
    (_with(controller={"Q": [1, 2, 3]}), "controller.Q must have 6 components"),
    (_with(flow={"levels": 1}), "flow.levels must be >= 2"),
    (_with(obstacle=[{"center": [5.0, 2.0], "radius": -1.0}]), "radius must be positive"),
    (_with(border=[{"a": 0.0, "b": 0.0, "c": 1.0}]), r"\(a, b\) != \(0, 0\)"),
    (_with(start={"pose": [5.0, 2.1, 0.0]}), r"start.pose \[5.0, 2.1\] is inside obstacle\[0\]"),
    (_with(start={"pose": [0.0, 0.2, 0.0]}), r"start.pose .* outside the channel at border\[0\]"),
    (_with(goal={"pose": [25.0, 6.0, 0.0]}), "goal.pose .* outside the channel at border"),
    (_with(start={"pose": [0.0, "two", 0.0]}), r"start.pose\[1\] must be a number"),
    (_with(vessel={"m": 0.0}), "vessel.m must be positive"),
    (_with(simulation={"seed": -1}), "simulation.seed must be >= 0"),
    ({"goal": {"pose": [1.0, 1.0, 0.0]}}, r"missing required table \[start\]"),
])
def test_bad_input_is_a_config_error_naming_the_field(data, match):
    with pytest.raises(ConfigError, match=match):
        scenario_from_dict(data)


def test_config_error_is_a_value_error():
    with pytest.raises(ValueError):
        ControllerConfig(horizon=-3)


def test_unreadable_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="cannot read scenario"):
        load_scenario(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[start\npose = 1")
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_scenario(bad)


def test_python_built_scenario_equals_file(paper):
    again = scenario_from_dict({**BASE, "name": "x", "controller": {"mode": paper.controller.mode}})
    assert again.controller == paper.controller
    assert paper.with_mode("mpc").controller.mode == "mpc"


def test_overrides_are_toml_values_checked_like_the_file(paper):
    from asv_safety.scenario import apply_overrides, read_scenario_data, scenario_from_dict, scenario_to_dict

    data = read_scenario_data(CONFIGS / "paper.toml")
    new = apply_overrides(data, ["controller.horizon=12", "controller.mode=mpc", 'controller.reference="goal"',
                                 "obstacle[3].center=[20.0, 3.0]", "name=variant", "flow.value=[0.1, -0.2]"])
    assert data["controller"]["horizon"] == 10 and data["obstacle"][3]["center"] == [21.0, 3.5]  # a copy
    sc = scenario_from_dict(new)
    assert (sc.controller.horizon, sc.controller.mode, sc.controller.reference, sc.name) == (12, "mpc", "goal",
                                                                                            "variant")
    assert sc.obstacles[3].center == (20.0, 3.0) and sc.flow.value == (0.1, -0.2)
    # a table the file does not have is created
    assert apply_overrides({"start": {}}, ["route.clearance=0.2"])["route"] == {"clearance": 0.2}
    for bad, needle in [("controller[0].horizon=3", "not an array of tables"), ("obstacle.radius=1", "obstacle[0]"),
                        ("=3", "TABLE.KEY=VALUE"), ("vessel=3", "TABLE.KEY=VALUE")]:
        with pytest.raises(ConfigError, match=re.escape(needle)):
            apply_overrides(data, [bad])
    # the resolved scenario as data rebuilds every shipped scenario exactly
    for name in ("paper", "narrows", "slalom"):
        sc = load_scenario(CONFIGS / f"{name}.toml")
        assert scenario_from_dict(scenario_to_dict(sc)) == sc
