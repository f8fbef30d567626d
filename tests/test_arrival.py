"""The filter's nominal with its own weights for the arrival at the goal (``filter.arrival_Q``): when it
switches, that it then solves the arrival's problem, and a vessel it settles that otherwise circles its goal."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from asv_safety import ConfigError, make_controller, scenario_from_dict, simulate
from asv_safety.control import FilterConfig
from asv_safety.control.arrival import ArrivalProblem, ends_near
from asv_safety.planning import braking_distance
from asv_safety.scenario import apply_overrides, scenario_to_dict

ARRIVAL_Q = (50.0, 50.0, 50.0, 1.0, 1.0, 1.0)


@pytest.fixture(scope="module")
def arriving(paper):
    return make_controller(paper, "filter")  # the default arrival weights


def test_the_arrival_begins_where_the_reference_slows_down_for_the_goal(arriving):
    """The switch: the reference's last point within the route reference's braking distance of the goal."""
    nominal = arriving.nominal
    path = getattr(nominal.reference, "reference", nominal.reference)  # the route's, inside the give-way wrapper
    problem, route = nominal.problem, path.route
    assert problem.radius == pytest.approx(braking_distance(0.5))  # the paper's cruise speed
    reach = path.cruise_speed * path.dt * problem.cruise.layout.N  # at most, one horizon
    for s, expected in ((0.0, False), (route.length - problem.radius - reach - 0.1, False),
                        (route.length - problem.radius + 0.1, True)):
        p = route.point(s)
        path.reset()
        path.progress = s
        ref = path(np.array([p[0], p[1], 0.0, 0.5, 0.0, 0.0]))
        assert ends_near(ref, problem.goal, problem.radius) is expected, s
        assert np.all(ref[:, 3] < 0.5) == (s > route.length - problem.radius)  # where the profile slows down


def test_the_nominal_switches_to_the_arrival_problem_and_back_on_reset(paper, arriving):
    """Once the reference ends near the goal, the nominal answers like a problem built with the arrival
    weights alone (the same solve, to solver precision); the switch holds until a reset."""
    problem = arriving.nominal.problem
    assert isinstance(problem, ArrivalProblem) and not problem.arriving
    one_weighting = dataclasses.replace(paper.filter, nominal_Q=ARRIVAL_Q, arrival_Q=None)
    alone = make_controller(paper.replace(filter=one_weighting), "filter")
    goal = np.asarray(paper.x_goal, dtype=float)
    x = np.array([goal[0] - 0.4, goal[1] + 0.05, 0.05, 0.15, 0.0, 0.0])
    w = np.array([0.3, -0.2])
    ref = np.tile(goal, (problem.cruise.layout.N + 1, 1))
    ref[:, 3:] = 0.0
    args = (x, w, ref, np.zeros(3), float(x[2]))
    res = problem.solve(*args, warm=False)
    assert problem.arriving
    direct = alone.nominal.problem.solve(*args, warm=False)
    np.testing.assert_allclose(res.u, direct.u, atol=1e-6)
    assert res.cost == pytest.approx(direct.cost, rel=1e-6)
    moving = ref.copy()
    moving[-1, 3] = 0.1  # not at rest: the switch is one way until a reset
    problem.solve(x, w, moving, np.zeros(3), float(x[2]))
    assert problem.arriving
    problem.reset()
    assert not problem.arriving


def test_arrival_weights_settle_a_vessel_that_circles_its_goal(paper):
    """A following flow at the box's bound, the vessel 1.1 m before its goal at 0.41 m/s (a state of a
    campaign episode that then circled its goal until its time ran out): with the route's weights the
    nominal turns the vessel round and round; with the arrival's it reaches the goal, safe."""
    sets = ["start.pose=[23.9089, 2.7121, 0.0725]", "start.velocity=[0.4094, 0.0374, -0.1414]",
            "goal.pose=[25.0, 2.7212, 0.0]", 'flow.field="uniform"', "flow.value=[1.4079, 0.2872]",
            "estimator.enabled=false", "simulation.t_max=12.0"]
    sc = scenario_from_dict(apply_overrides(scenario_to_dict(paper), sets))
    runs = {}
    for q in (None, ARRIVAL_Q):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            run = sc.replace(filter=dataclasses.replace(sc.filter, arrival_Q=q))
            runs[q is not None] = simulate(run, mode="filter")
    assert not runs[False].reached_goal  # the case: without the arrival weights it circles
    assert abs(np.ptp(runs[False].x[:, 2])) > np.pi
    settled = runs[True]
    assert settled.reached_goal and settled.safe and np.all(settled.h >= 0.0)
    assert abs(np.ptp(settled.x[:, 2])) < 1.0


def test_arrival_q_must_be_six_non_negative_weights():
    with pytest.raises(ConfigError, match="filter.arrival_Q"):
        FilterConfig(arrival_Q=(1.0, 2.0))
    with pytest.raises(ConfigError, match="filter.arrival_Q"):
        FilterConfig(arrival_Q=(1.0, 1.0, -1.0, 1.0, 1.0, 1.0))
    assert FilterConfig().arrival_Q == ARRIVAL_Q  # the default
    assert FilterConfig(arrival_Q=None).arrival_Q is None
