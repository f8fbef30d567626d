"""Several vessels of ours: the [[fleet]] table, each member's view, and one loop stepping them together."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from asv_safety import ConfigError, simulate
from asv_safety.control import make_controller
from asv_safety.fleet import _observation, broadcast, simulate_fleet
from asv_safety.scenario import read_scenario_data, scenario_from_dict
from asv_safety.traffic_forecast import TrafficModel

from .conftest import CONFIGS


def fleet(*members, **controller):
    data = read_scenario_data(CONFIGS / "paper.toml")
    data["obstacle"] = []
    data["fleet"] = list(members)
    data["controller"].update(controller)
    return scenario_from_dict(data)


B = {"name": "b", "start": {"pose": [20.0, 3.5, math.pi]}, "goal": {"pose": [0.0, 3.5, math.pi]}}


@pytest.mark.parametrize(("member", "field"), [
    ({"start": {"pose": [5.0, 9.0, 0.0]}, "goal": {"pose": [20.0, 2.0, 0.0]}}, "fleet[0]"),  # outside the channel
    ({"start": {"pose": [0.5, 2.0, 0.0]}, "goal": {"pose": [20.0, 2.0, 0.0]}}, "fleet[0].start"),  # on our start
    ({"start": {"pose": [5.0, 2.0, 0.0]}}, "fleet[0]"),  # no goal
    ({"start": {"pose": [5.0, 2.0, 0.0], "speed": 1}, "goal": {"pose": [20.0, 2.0, 0.0]}}, "fleet[0]"),
    ({"name": "own", "start": {"pose": [5.0, 2.0, 0.0]}, "goal": {"pose": [20.0, 2.0, 0.0]}}, "fleet[0].name"),
])
def test_bad_fleet_members_are_refused_naming_them(member, field):
    with pytest.raises(ConfigError) as err:
        fleet(member)
    assert err.value.field is not None and err.value.field.startswith(field), (err.value.field, str(err.value))


def test_each_member_sees_the_others_as_traffic_and_simulate_refuses_a_fleet():
    sc = fleet(B)
    assert [sc.member_name(i) for i in range(2)] == ["own", "b"]
    view = sc.for_member(1)
    assert view.start.pose == (20.0, 3.5, math.pi) and [tv.name for tv in view.traffic] == ["own"]
    assert make_controller(view, "mpc-cbf").traffic.count == 1
    with pytest.raises(ConfigError, match="simulate_fleet"):
        simulate(sc)


def test_broadcast_velocity_is_the_body_velocity_in_the_earth_frame():
    x = np.array([1.0, 2.0, 0.7, 0.4, -0.1, 0.2])
    p, v, sigma, heading = broadcast(x, np.diag([0.04, 0.01, 0, 0, 0, 0]))
    c, s = math.cos(0.7), math.sin(0.7)
    assert np.allclose(p, [1.0, 2.0]) and np.allclose(v, [c * 0.4 + s * 0.1, s * 0.4 - c * 0.1]) and sigma == 0.2
    assert heading == 0.7
    # in the others' observation a member at rest is not forecast to leave (it keeps clear itself when it does)
    obs = _observation(None, [(p, np.zeros(2), sigma, heading)], ["m"], 0.644)
    assert not obs.may_leave.any() and obs.heading[0] == 0.7
    assert np.allclose(TrafficModel(1, 0.644, departure=0.4).forecast(obs).sweep_velocity(), 0.0)


def test_a_fleet_runs_together_and_reports_every_pair(tmp_path):
    sc = fleet(B, mode="mpc-cbf")
    fr = simulate_fleet(sc, t_max=3.0)
    assert [len(r.t) for r in fr.results] == [16, 16]
    gap = np.linalg.norm(fr.results[0].x[:, :2] - fr.results[1].x[:, :2], axis=1) - 2 * sc.vessel.hull_radius
    assert np.allclose(fr.separation[:, 0], gap) and fr.safe == (gap.min() >= 0 and all(r.safe for r in fr.results))
    summary = fr.save(tmp_path, plot=False)
    assert (tmp_path / "own" / "trajectory.csv").is_file() and (tmp_path / "b" / "summary.json").is_file()
    on_disk = json.loads((tmp_path / "fleet.json").read_text())
    assert on_disk["min_separation"]["own|b"] == pytest.approx(summary["min_separation"]["own|b"]) == gap.min()
