"""Injected faults never crash the loop; every bad input is a clear error."""

from __future__ import annotations

import dataclasses
import re
import warnings

import casadi as ca
import numpy as np
import pytest

from asv_safety import (
    BackendNotFound,
    ConfigError,
    DimensionError,
    FallbackCause,
    FallbackWarning,
    SolveStatus,
    make_controller,
    scenario_from_dict,
    simulate,
)
from asv_safety.control.qp import QpSolution
from asv_safety.scenario import _ARRAYS, _TABLES

from .conftest import ROOT


def _nan_nlp(ctrl, monkeypatch):
    real = ctrl.problem.solver

    def solver(**kwargs):
        sol = real(**kwargs)
        return {**sol, "x": ca.DM.nan(sol["x"].shape[0], 1)}

    solver.stats = real.stats
    monkeypatch.setattr(ctrl.problem, "solver", solver)


def test_nan_from_the_nlp_solver_is_a_solver_error_and_falls_back(paper, monkeypatch):
    ctrl = make_controller(paper, "mpc-cbf")
    ctrl.step(paper.x0, np.zeros(2))
    _nan_nlp(ctrl, monkeypatch)
    with pytest.warns(FallbackWarning, match="mpc-cbf: fell back to shield"):
        F, info = ctrl.step(paper.x0, np.zeros(2))
    assert info.status is SolveStatus.SOLVER_ERROR and info.fallback.rung == "shield"
    assert "shifted-plan through the certificate" in info.fallback.detail
    assert np.all(np.isfinite(F))


def test_nan_from_the_qp_backend_falls_back(paper, monkeypatch):
    ctrl = make_controller(paper, "filter")
    x = np.array([3.2, 2.0, 0.0, 0.4, 0.0, 0.0])  # heading for obstacle 0, 0.75 m of clearance
    ctrl.step(x, np.zeros(2))  # a certified plan exists
    real = ctrl.filter.backend.solve
    calls = []

    def nan_solve(problem, initvals=None):
        sol = real(problem, initvals)
        calls.append(1)
        return QpSolution(np.full_like(sol.x, np.nan), sol.z, sol.z_box, SolveStatus.OPTIMAL, "injected nan",
                          sol.solve_time, sol.backend)

    monkeypatch.setattr(ctrl.filter.backend, "solve", nan_solve)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FallbackWarning)
        F, info = ctrl.shield(x, np.zeros(2), [0.0, 8.0, 8.0])  # full ahead: the QP must act
    fr = ctrl.last_result
    assert calls and np.all(np.isfinite(F))
    # a NaN answer is never applied: the step applies a plan verified without it (the candidate), or the
    # last certified plan's continuation
    assert (fr.rung == "hard" and fr.qp is None) or info.fallback.rung == "backup"
    assert not np.allclose(F, [0.0, 8.0, 8.0])


@pytest.mark.parametrize("mode", ["mpc", "filter", "rmpc-cbf"])
def test_realtime_step_over_its_deadline_falls_back_with_the_cause_recorded(paper, mode):
    sc = paper.replace(controller=dataclasses.replace(paper.controller, time_budget=1e-6, realtime=True))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FallbackWarning)
        res = simulate(sc, mode=mode, t_max=1.0)
    s = res.summary()
    assert s["fallbacks"] == res.steps  # every step is late
    assert s["fallback_causes"] == {"deadline": res.steps}
    assert all(np.all(np.isfinite(F)) for F in res.F)
    assert all(i.fallback.cause is FallbackCause.DEADLINE for i in res.infos)
    assert s["deadline_misses"] == res.steps


@pytest.mark.parametrize("mode", ["mpc", "filter", "rmpc-cbf"])
def test_by_default_a_late_step_is_counted_not_discarded(paper, mode):
    sc = paper.replace(controller=dataclasses.replace(paper.controller, time_budget=1e-6))
    assert not sc.controller.realtime and sc.controller.wall_time_limit is None
    res = simulate(sc, mode=mode, t_max=0.6)
    s = res.summary()
    assert s["fallbacks"] == 0 and s["deadline_misses"] == res.steps == 3
    assert all(i.deadline_miss and i.fallback is None for i in res.infos)


def test_default_deadline_is_the_control_period(paper):
    assert paper.controller.deadline == paper.controller.dt
    ctrl = make_controller(paper, "filter")
    assert ctrl.deadline == paper.controller.dt and not ctrl.realtime


BASE = {"start": {"pose": [0.0, 2.0, 0.0]}, "goal": {"pose": [25.0, 3.0, 0.0]},
        "border": [{"a": 0.0, "b": 1.0, "c": 0.0}, {"a": 0.0, "b": -1.0, "c": 5.0}]}


@pytest.mark.parametrize("table, key, value, match", [
    ("estimator", "sigma_position", -0.1, "estimator.sigma_position must be positive"),
    ("estimator", "gnss_dropout", [5.0, 2.0], "gnss_dropout must be"),
    ("estimator", "kappa", -1.0, "kappa must be >= 0"),
    ("estimator", "enabled", "yes", "estimator.enabled must be true or false"),
    ("flow", "gust_sigma", -1.0, "gust_sigma must be >= 0"),
    ("flow", "bound", float("inf"), "flow.bound must be finite"),
    ("filter", "robust", "box", "filter.robust must be one of"),
    ("filter", "relinearize_tol", -1.0, "filter.relinearize_tol must be >= 0"),
    ("filter", "backend", "gurobi", "filter.backend must be"),
    ("filter", "iterations", 0, "filter.iterations must be >= 1"),
    ("filter", "backup_steps", 0, "filter.backup_steps must be"),
    ("filter", "nominal_Q", [1.0, -1.0, 1.0, 1.0, 1.0, 1.0], "filter.nominal_Q must be non-negative"),
    ("filter", "min_margin", -0.01, "filter.min_margin must be >= 0"),
    ("filter", "settle_time", -1.0, "filter.settle_time must be >= 0"),
    ("controller", "time_budget", 0.0, "time_budget must be positive"),
    ("controller", "cruise_speed", -0.5, "cruise_speed must be positive"),
    ("controller", "R", [0.1, -0.1, 0.01], "controller.R must be non-negative"),
    ("route", "clearance", -0.1, "route.clearance must be >= 0"),
    ("simulation", "substeps", 2, "simulation.substeps must be >= 4"),
    ("goal", "tolerance", 0.0, "goal.tolerance must be positive"),
    ("vessel", "thrust_matrix", [[1, 0], [0, 1]], "3x3"),
])
def test_each_field_is_checked(table, key, value, match):
    data = {**BASE, table: {**BASE.get(table, {}), key: value}}
    with pytest.raises(ConfigError, match=re.escape(match) if "[" not in match else match):
        scenario_from_dict(data)


def test_unknown_key_is_rejected_in_every_table():
    for table in _TABLES:
        data = {**BASE, table: {**BASE.get(table, {}), "no_such_key": 1}}
        with pytest.raises(ConfigError, match=rf"\[{table}\] unknown key 'no_such_key'"):
            scenario_from_dict(data)
    for array in _ARRAYS:
        data = {**BASE, array: [{"no_such_key": 1}]}
        with pytest.raises(ConfigError, match="unknown key 'no_such_key'"):
            scenario_from_dict(data)


def test_every_config_key_is_documented():
    """Meta-test: each dataclass field of every table appears in docs/scenarios.md."""
    doc = (ROOT / "docs" / "scenarios.md").read_text()
    missing = [f"[{t}] {f.name}" for t, cls in {**_TABLES, **_ARRAYS}.items()
               for f in dataclasses.fields(cls) if f.init and f"`{f.name}`" not in doc]
    assert not missing, missing


def test_api_bad_input(paper):
    with pytest.raises(ConfigError, match="needs a Scenario"):
        make_controller({"start": {}}, "mpc")
    ctrl = make_controller(paper, "filter")
    with pytest.raises(DimensionError):
        ctrl.step(np.zeros((2, 3)), np.zeros(2))
    with pytest.raises(ValueError, match="finite"):
        ctrl.step(paper.x0, np.array([np.inf, 0.0]))
    bad = paper.replace(filter=dataclasses.replace(paper.filter, backend="qpsolvers:nonexistent"))
    with pytest.raises(BackendNotFound, match="installed"):
        make_controller(bad, "filter")
