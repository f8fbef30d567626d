"""Fuzzing (hypothesis): any scenario dictionary and any step input either is refused with a one-line error
naming a field, or runs within its stated bounds. Nothing else."""

from __future__ import annotations

import copy
import dataclasses
import math
import re
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from asv_safety import (
    ConfigError,
    DimensionError,
    FallbackCause,
    SolveStatus,
    StepInfo,
    make_controller,
    scenario_from_dict,
    simulate,
)
from asv_safety.errors import AsvSafetyWarning
from asv_safety.estimation import PerfectEstimator, PerfectSensors
from asv_safety.scenario import _ARRAYS, _TABLES

BASE = {
    "name": "fuzz",
    "start": {"pose": [0.0, 2.0, 0.0]},
    "goal": {"pose": [8.0, 3.0, 0.0]},
    "border": [{"a": 0.0, "b": 1.0, "c": 0.0}, {"a": 0.0, "b": -1.0, "c": 5.0}],
    "obstacle": [{"center": [4.0, 1.2], "radius": 0.4}],
    "controller": {"mode": "mpc", "horizon": 5},
    "estimator": {"enabled": False},
    "simulation": {"t_max": 0.6},
}
DEFAULTS = {(t, f.name): f.default for t, cls in _TABLES.items() for f in dataclasses.fields(cls)
            if f.init and f.default is not dataclasses.MISSING and f.default is not None}
DEFAULTS.update({("start", "pose"): (0.0, 2.0, 0.0), ("goal", "pose"): (8.0, 3.0, 0.0)})
KEYS = sorted(DEFAULTS, key=lambda k: (k[0] in ("start", "goal"), k)) + [
    (t, f.name) for t, cls in _TABLES.items() for f in dataclasses.fields(cls)
    if f.init and (t, f.name) not in DEFAULTS]
ITEM_KEYS = [(a, f.name) for a, cls in _ARRAYS.items() for f in dataclasses.fields(cls) if f.init]
FIELD = re.compile(r"\b(name|start|goal|vessel|border|obstacle|flow|controller|filter|estimator|route|simulation)\b")
WORDS = ["paper", "uniform", "none", "grid", "vertices", "tube", "nominal", "mpc", "mpc-cbf", "rmpc-cbf", "filter",
         "goal", "path", "ipopt", "sqpmethod", "auto", "twin-stern", "osqp", "qpsolvers:daqp", "82", "0.4", "nan", ""]

numbers = st.one_of(st.floats(-12.0, 12.0), st.floats(allow_nan=True, allow_infinity=True),
                    st.integers(-5, 300), st.integers(-(2**70), 2**70), st.sampled_from([0, 1e-12, 1e9, 1e10, 1e308]))
scalars = st.one_of(numbers, st.booleans(), st.sampled_from(WORDS), st.text(max_size=6), st.none(),
                    st.complex_numbers(max_magnitude=10.0))
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                       st.dictionaries(st.sampled_from(["x", "a", "m"]), inner,
                                                                       max_size=2)), max_leaves=8)


def _near(default):
    """Values of the default's own type, around it: most are valid, some just beyond a bound."""
    if isinstance(default, bool):
        return st.booleans()
    if isinstance(default, int):
        return st.integers(max(0, default - 3), 3 * default + 3)
    if isinstance(default, float):
        return st.floats(-0.5 * abs(default), 3.0 * abs(default) + 1.0)
    if isinstance(default, tuple):
        return st.tuples(*[_near(v) for v in default]).map(list)
    return st.sampled_from(WORDS)


@st.composite
def scenario_dicts(draw):
    data = copy.deepcopy(BASE)
    for _ in range(draw(st.integers(1, 2))):
        kind = draw(st.sampled_from(["key"] * 6 + ["item", "item", "obstacles", "unknown", "drop", "table"]))
        if kind == "key":
            table, key = draw(st.sampled_from(KEYS))
            data.setdefault(table, {})
            if isinstance(data[table], dict):
                near = (table, key) in DEFAULTS and draw(st.integers(0, 3)) > 0
                data[table][key] = draw(_near(DEFAULTS[(table, key)]) if near else values)
        elif kind == "item":
            array, key = draw(st.sampled_from(ITEM_KEYS))
            items = data.setdefault(array, [])
            if isinstance(items, list) and items and isinstance(items[0], dict):
                items[draw(st.integers(0, len(items) - 1))][key] = draw(values)
        elif kind == "unknown":
            data[draw(st.sampled_from(["start", "flow", "colour"]))] = {"colour": 1}
        elif kind == "drop":
            data.pop(draw(st.sampled_from(["start", "goal", "border", "name"])), None)
        elif kind == "table":
            data[draw(st.sampled_from(list(_TABLES) + list(_ARRAYS) + ["name"]))] = draw(values)
        else:
            data["obstacle"] = [{"center": [draw(st.floats(1.0, 7.0)), draw(st.floats(0.5, 4.5))],
                                 "radius": draw(st.floats(0.05, 0.6))} for _ in range(draw(st.integers(0, 4)))]
    return data


class _Coast:
    """The cheapest controller: no thrust, so only the scenario, the plant and the loop are exercised."""

    mode = "coast"

    def __init__(self, dt: float) -> None:
        self.dt = dt

    def step(self, x_hat, w_hat, position_cov=None, state_cov=None):
        return np.zeros(3), StepInfo(SolveStatus.OPTIMAL, 0.0)

    def reset(self) -> None:
        pass


def _refused_cleanly(exc: Exception) -> None:
    text = str(exc)
    assert "\n" not in text and len(text) < 400, text
    assert FIELD.search(text) or getattr(exc, "field", None), text


@settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=scenario_dicts(), build=st.integers(0, 4))
def test_any_scenario_dict_is_refused_naming_a_field_or_runs_within_its_bounds(data, build):
    try:
        sc = scenario_from_dict(data)
    except (ConfigError, DimensionError) as exc:
        _refused_cleanly(exc)
        event("refused")
        return
    event("valid")
    t_max = 3 * sc.controller.dt
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AsvSafetyWarning)
        try:
            res = simulate(sc, controller=_Coast(sc.controller.dt), estimator=PerfectEstimator(),
                           sensors=PerfectSensors(), t_max=t_max)
        except ConfigError as exc:  # a channel without any route is refused when the route is planned
            assert "no collision-free route" in str(exc)
            return
    assert res.steps <= math.floor(t_max / sc.controller.dt + 1e-9)
    assert res.t[-1] <= t_max + 1e-9
    assert np.all(np.isfinite(res.x)) and np.all(np.isfinite(res.h))
    if build == 0:  # one in five valid scenarios also builds the cheapest controller and takes a step
        event("controller built")
        # without the shielded fallback, which builds the filter's certificate (and refuses a flow box the
        # thrusters cannot hold at rest, a clean ConfigError tested elsewhere)
        ctrl = make_controller(sc.replace(controller=dataclasses.replace(sc.controller, fallback="ladder")), "mpc")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", AsvSafetyWarning)
            F, _ = ctrl.step(sc.x0, np.zeros(2))
        assert np.all(np.isfinite(F)) and np.all(F >= ctrl.u_min) and np.all(F <= ctrl.u_max)


@pytest.fixture(scope="module", params=["mpc", "filter"])
def controller(request):
    return make_controller(scenario_from_dict(BASE), request.param)


reals = st.one_of(st.floats(-3.0, 3.0), st.floats(allow_nan=True, allow_infinity=True), st.integers(-3, 3),
                  st.sampled_from([25.0, -1e6, 1e300, 4.5]))
entries = st.one_of(reals, reals, reals, st.booleans(), st.sampled_from(["1.0", "x", None]),
                    st.complex_numbers(max_magnitude=2.0))


def _arrays(n):
    exact = st.lists(reals, min_size=n, max_size=n)
    calm = st.lists(st.floats(-2.0, 2.0), min_size=n, max_size=n).map(lambda v: np.array(v) + [0, 2.0, 0, 0, 0, 0][:n])
    return st.one_of(calm, calm, calm, exact, exact.map(np.array), st.lists(entries, min_size=n - 1, max_size=n + 1),
                     exact.map(lambda v: np.ma.masked_array(v)), st.sampled_from(["0.0", 1.0, {"x": 1}]))


covariances = st.one_of(st.none(), st.none(), st.lists(st.lists(reals, min_size=2, max_size=2), min_size=2,
                                                       max_size=2),
                        st.floats(0.0, 0.5).map(lambda s: np.eye(2) * s), st.sampled_from([np.eye(3), "cov"]))


@settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(x=_arrays(6), w=_arrays(2), cov=covariances)
def test_any_step_input_is_refused_naming_it_or_gives_a_bounded_thrust(controller, x, w, cov):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AsvSafetyWarning)
        try:
            F, info = controller.step(x, w, cov)
        except (ConfigError, DimensionError) as exc:
            text = str(exc)
            assert "\n" not in text and re.match(r"(x_hat|w_hat|position_cov)\b", text), text
            event("refused")
            return
    event("fallback" if info.fallback is not None else "planned")
    assert F.shape == (3,) and np.all(np.isfinite(F))
    assert np.all(F >= controller.u_min) and np.all(F <= controller.u_max)
    x = np.asarray(x, dtype=float)
    if np.any(np.abs(x[3:5]) > 20.0) or np.any(np.abs(x[:2]) > 1e6) or np.any(np.abs(np.asarray(w)) > 80.0):
        assert info.fallback is not None and info.fallback.cause is FallbackCause.IMPLAUSIBLE_INPUT
