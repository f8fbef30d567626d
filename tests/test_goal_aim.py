"""A goal too close to a bank for a certified hold: the filter aims inside the goal's tolerance.

The hold point of such a goal is moved away from the bank; when it lies beyond the tolerance, no
certified plan ends at the goal, and the filter steers to the point of the goal's region toward
the hold point (``factory.aimed_goal``). The goal itself, which the run is judged on, is unchanged.
"""

from __future__ import annotations

import numpy as np
import pytest

from asv_safety import make_controller, scenario_from_dict, simulate
from asv_safety.control.factory import AIM_FRACTION, aimed_goal
from asv_safety.errors import RobustnessWarning
from asv_safety.scenario_tables import goal_error

# the paper's channel and one circle; the goal 0.8 m from the lower bank leaves the half-diagonal 0.156 m, and
# the flow pushes toward that bank. Steering to the goal itself, the filter stops 0.9 m short of it for good.
BANK_GOAL = {
    "name": "bank-goal",
    "start": {"pose": [0.0, 3.0, 0.0]},
    "goal": {"pose": [10.0, 0.8, 0.0]},
    "border": [{"a": 0.0, "b": 1.0, "c": 0.0}, {"a": 0.0, "b": -1.0, "c": 5.0}],
    "flow": {"field": "uniform", "value": [0.6, -1.0], "bound": 1.4142135623730951, "levels": 20},
    "simulation": {"t_max": 45.0, "seed": 0},
}


@pytest.fixture(scope="module")
def bank_goal():
    return scenario_from_dict(BANK_GOAL)


def test_no_aim_while_the_hold_point_lies_within_the_tolerance(paper):
    goal = np.array(paper.goal.pose[:2])
    assert aimed_goal(paper, goal) is None
    inside = goal + np.array([0.0, 0.99 * paper.goal.tolerance])
    assert aimed_goal(paper, inside) is None


def test_the_aim_lies_on_the_way_to_the_hold_point_at_its_share_of_the_tolerance(paper):
    goal, tol = np.array(paper.goal.pose[:2]), paper.goal.tolerance
    hold = goal + np.array([0.3, 0.4]) * 2.0  # 1 m away, beyond the tolerance
    aim = aimed_goal(paper, hold)
    np.testing.assert_allclose(np.hypot(*(aim - goal)), AIM_FRACTION * tol, rtol=1e-12)
    np.testing.assert_allclose((aim - goal) / np.hypot(*(aim - goal)), [0.6, 0.8], rtol=1e-12)


def test_a_goal_too_close_to_the_bank_is_aimed_at_and_the_route_ends_there(bank_goal):
    assert bank_goal.vessel.hull == "circle"  # the scenario names no hull: the paper's circle
    ctrl = make_controller(bank_goal, "filter")
    goal = np.array(bank_goal.goal.pose[:2])
    aim = ctrl.stops.source.waypoints[-1]
    gap = np.hypot(*(aim - goal))
    np.testing.assert_allclose(gap, AIM_FRACTION * bank_goal.goal.tolerance, rtol=1e-9)
    assert aim[1] > goal[1]  # away from the lower bank
    # its own hold point is still beyond the aim: the plans pass through the goal's region
    assert np.hypot(*(ctrl.stops.goal_hold - goal)) > bank_goal.goal.tolerance


def test_the_filter_reaches_a_goal_beside_the_bank_safely(bank_goal):
    res = simulate(bank_goal, mode="filter")
    assert res.safe
    assert res.reached_goal, f"stopped {np.hypot(*(res.x[res.steps, :2] - bank_goal.goal.pose[:2])):.2f} m short"
    # arrival is judged at the scenario's goal, not at the aim
    assert goal_error(res.x[res.steps], bank_goal.x_goal) < bank_goal.goal.tolerance


def test_a_start_near_the_aim_steers_to_the_goal_and_says_so():
    data = {**BANK_GOAL, "start": {"pose": [10.0, 1.2, 0.0]}}  # 0.4 from the goal, 0.25 from the aim
    sc = scenario_from_dict(data)
    with pytest.warns(RobustnessWarning, match="steering to the goal itself"):
        ctrl = make_controller(sc, "filter")
    np.testing.assert_allclose(ctrl.stops.source.waypoints[-1], sc.goal.pose[:2])


def test_a_hold_point_that_is_not_a_point_is_an_error(paper):
    with pytest.raises(ValueError, match="two finite numbers"):
        aimed_goal(paper, np.array([1.0, 2.0, 3.0]))
    with pytest.raises(ValueError, match="two finite numbers"):
        aimed_goal(paper, np.array([np.nan, 2.0]))
