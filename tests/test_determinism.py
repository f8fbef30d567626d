"""A simulated run depends only on the scenario and the seed, and a slow first solve never stalls it."""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import os
import time

import casadi as ca
import numpy as np
import pytest

from asv_safety import FallbackCause, make_controller, simulate


def _spin(stop_at: float) -> None:
    x = 0.0
    while time.time() < stop_at:
        x += 1.0


@pytest.mark.parametrize("mode", ["filter", "rmpc-cbf"])
def test_same_trajectory_under_an_artificial_cpu_load(paper, mode):
    quiet = simulate(paper, mode=mode, t_max=4.0)
    ctx = mp.get_context("spawn")
    spinners = [ctx.Process(target=_spin, args=(time.time() + 600.0,), daemon=True)
                for _ in range(os.cpu_count() or 2)]
    for p in spinners:
        p.start()
    try:
        time.sleep(0.5)  # let them take the cores
        loaded = simulate(paper, mode=mode, t_max=4.0)
    finally:
        for p in spinners:
            p.terminate()
            p.join()
    np.testing.assert_array_equal(loaded.x, quiet.x)
    np.testing.assert_array_equal(loaded.F, quiet.F)
    assert loaded.summary()["fallbacks"] == quiet.summary()["fallbacks"]


def _cold_solves_overrun(ctrl, monkeypatch):
    """Every solve started without a warm start (no multipliers) reports that it hit its wall-clock limit."""
    real = ctrl.problem.solver
    calls = {"cold": 0}

    def solver(**kwargs):
        sol = real(**kwargs)
        solver.cold = "lam_g0" not in kwargs
        calls["cold"] += solver.cold
        return sol

    def stats():
        st = dict(real.stats())
        if solver.cold:
            st.update(return_status="Maximum_WallTime_Exceeded", success=False)
        return st

    solver.stats = stats
    solver.cold = False
    monkeypatch.setattr(ctrl.problem, "solver", solver)
    return calls


def test_an_overrunning_first_solve_does_not_stall_the_vessel(paper, monkeypatch):
    sc = paper.replace(controller=dataclasses.replace(paper.controller, realtime=True, time_budget=10.0))
    ctrl = make_controller(sc, "rmpc-cbf")
    calls = _cold_solves_overrun(ctrl, monkeypatch)
    x, w = sc.x0.copy(), np.zeros(2)
    causes = []
    for _ in range(15):
        F, info = ctrl.step(x, w)
        causes.append(info.fallback.cause if info.fallback else None)
        x = ctrl.model.step(x, F, w, sc.controller.dt)
    assert causes[0] is FallbackCause.DEADLINE  # the first, cold solve was cut short
    assert all(c is None for c in causes[1:])  # then it continues from the kept iterate
    assert calls["cold"] == 1
    assert x[0] > 0.3  # and the vessel moves


def test_kept_iterate_is_only_a_stand_in_for_a_first_solution(paper):
    ctrl = make_controller(paper, "mpc")
    p = ctrl.problem
    assert not p.has_warm_start
    ctrl.step(paper.x0, np.zeros(2))
    z_good = p._z0.copy()
    # a later failure keeps the last solution as the warm start, not the failed iterate
    real = p.solver

    def failing(**kwargs):
        sol = real(**kwargs)
        return {**sol, "x": sol["x"] + ca.DM.ones(sol["x"].shape)}

    failing.stats = lambda: {**real.stats(), "return_status": "Maximum_Iterations_Reached", "success": False}
    p.solver = failing
    ctrl.step(paper.x0, np.zeros(2))
    np.testing.assert_array_equal(p._z0, z_good)
