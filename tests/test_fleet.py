"""Several vessels of ours: the [[fleet]] table, each member's view, and one loop stepping them together."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from asv_safety import ConfigError, simulate
from asv_safety.control import make_controller
from asv_safety.fleet import _Member, _observation, broadcast, simulate_fleet
from asv_safety.scenario import read_scenario_data, scenario_from_dict
from asv_safety.traffic import SharedPlan, TrafficObservation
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
    hull = sc.barrier_set().hull  # the three circles the file names, or each vessel's enclosing circle
    assert not hull.rotation_invariant

    def covers(x):
        axis = np.column_stack([np.cos(x[:, 2]), np.sin(x[:, 2])])
        return [([x[:, :2]], hull.enclosing), ([x[:, :2] + o * axis for o in hull.offsets], hull.radius)]

    gap = np.max([np.min([np.linalg.norm(a - b, axis=1) for a in qa for b in qb], axis=0) - ra - rb
                  for qa, ra in covers(fr.results[0].x) for qb, rb in covers(fr.results[1].x)], axis=0)
    assert np.allclose(fr.separation[:, 0], gap) and fr.safe == (gap.min() >= 0 and all(r.safe for r in fr.results))
    summary = fr.save(tmp_path, plot=False)
    assert (tmp_path / "own" / "trajectory.csv").is_file() and (tmp_path / "b" / "summary.json").is_file()
    on_disk = json.loads((tmp_path / "fleet.json").read_text())
    assert on_disk["min_separation"]["own|b"] == pytest.approx(summary["min_separation"]["own|b"]) == gap.min()


def _plan(age=0.0):
    points = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 1.0], [2.0, 1.0]])
    return SharedPlan(0.5, points, np.array([0.0, 0.1, 0.2, 0.2]), age)


def test_a_shared_plan_is_interpolated_aged_and_held_at_its_end():
    plan = _plan()
    c, s = plan.where(np.array([0.25, 0.75, 5.0]))
    assert np.allclose(c, [[0.5, 0.0], [1.5, 0.5], [2.0, 1.0]]) and np.allclose(s, [0.1, 0.2, 0.2])
    assert np.allclose(plan.aged(0.5).where(0.25)[0], plan.where(0.75)[0])
    # at the sample times (where every caller asks) each point has its own spread, not the next one's
    c, s = plan.where(np.array([0.0, 0.5, 1.0]))
    assert np.allclose(c, plan.points[:3]) and np.allclose(s, plan.spread[:3])
    a, step, most = plan.remaining(0.5)
    assert np.allclose(a, plan.points[1:3]) and np.allclose(a + step, plan.points[2:]) and most == 0.2
    for bad in ({"points": np.zeros((3, 3))}, {"spread": np.array([0.0, -0.1, 0.0, 0.0])}, {"age": -1.0},
                {"points": np.array([[0.0, np.nan]] * 4)}):
        with pytest.raises(ConfigError, match="plan"):
            SharedPlan(**{"dt": 0.5, "points": plan.points, "spread": plan.spread, "age": 0.0, **bad})


def test_the_forecast_follows_a_shared_plan_and_keeps_a_hold_clear_of_its_rest():
    plan = _plan(age=0.25)
    obs = _observation(None, [(np.zeros(2), np.array([1.0, 0.0]), 0.05, 0.0)], ["m"], 0.5, [plan])
    fc = TrafficModel(1, 0.6, margin=0.05, rate=0.05, departure=0.4).forecast(obs)
    r0, rdot = fc.growth()
    rng = np.random.default_rng(3)
    p, tau = rng.uniform(-1.0, 3.0, (50, 2)), rng.uniform(0.0, 3.0, 50)
    d, g = fc.distances(p, tau)
    c, s = plan.where(tau)
    assert np.allclose(d[:, 0], np.linalg.norm(p - c, axis=1) - r0[0] - s - rdot[0] * tau)
    e = 1e-6  # the gradient is the clearance's, by finite differences
    fd = np.column_stack([(fc.distances(p + e * u, tau)[0][:, 0] - d[:, 0]) / e for u in np.eye(2)])
    assert np.allclose(g[:, 0], fd, atol=1e-4)
    # a point held from tau on keeps clear of every later point of the plan, sampled densely
    for t0 in (0.0, 0.6, 2.0):
        held, _ = fc.hold_distances(p, t0)
        later = np.linspace(t0, 3.0, 3001)
        cl, _ = plan.where(later)
        brute = np.min(np.linalg.norm(p[:, None, :] - cl[None], axis=-1), axis=1) - r0[0] - 0.2 - rdot[0] * t0
        assert np.all(held[:, 0] <= brute + 1e-3) and np.all(held[:, 0] >= brute - 0.2 - 1e-9)
    with pytest.raises(ConfigError, match="plans"):
        TrafficModel(1, 0.6).forecast(dataclasses.replace(obs, plans=(plan, None)))


def test_a_planned_member_after_scripted_traffic_keeps_its_column_and_is_one_circle():
    plan = _plan()
    scripted = TrafficObservation(np.array([[10.0, 0.0]]), np.zeros((1, 2)), np.array([0.5]), np.zeros((1, 2)),
                                  ("boat",), np.zeros(1), np.array([True]), np.array([[3.0, 1.0]]))
    obs = _observation(scripted, [(np.zeros(2), np.zeros(2), 0.0, 0.0)], ["m"], 0.5, [plan])
    assert obs.plans == (None, plan)
    fc = TrafficModel(2, 0.6, circles=3).forecast(obs)
    assert fc.observation.plans == (None,) * 3 + (plan,) * 3
    # the member's three entries are its one circle at the plan's point; the boat's cover its hull
    assert np.allclose(fc.observation.position[3:], 0.0) and np.allclose(fc.observation.radius[3:], 0.5)
    assert np.ptp(fc.observation.position[:3, 0]) > 1.0
    d, _ = fc.distances(np.array([[2.0, 1.0]]), np.array([1.0]))
    r0, rdot = fc.growth()
    assert np.allclose(d[0, 3:], 0.0 - r0[3:] - 0.2 - rdot[3:] * 1.0)  # on the plan's point 1 s ahead


def test_a_filter_member_shares_a_plan_that_ends_at_rest_and_members_commit_in_turn(monkeypatch):
    seen, act = [], _Member.act

    def spy(self, t, k, horizon_t, traffic):
        seen.append((self.sc.name, k, None if traffic.plans is None else traffic.plans[0]))
        act(self, t, k, horizon_t, traffic)

    monkeypatch.setattr(_Member, "act", spy)
    simulate_fleet(fleet(B, mode="filter"), t_max=0.4)  # by default states only
    assert all(plan is None for _, _, plan in seen)
    seen.clear()
    sc = fleet(B, mode="filter", share_plans=True)
    simulate_fleet(sc, t_max=0.6)
    ages = {(who.endswith("b"), k): plan.age for who, k, plan in seen if plan is not None}
    # the second member sees the plan the first committed at this very step; the first, the second's of the last
    assert ages[(True, 1)] == 0.0 and ages[(False, 1)] == pytest.approx(sc.controller.dt)
    plan = next(p for who, k, p in seen if who.endswith("b") and k == 2)
    assert np.all(plan.spread >= 0.0) and plan.spread[0] == 0.0
    assert np.linalg.norm(plan.points[-1] - plan.points[-2]) < 0.02  # it ends at rest
