"""The paper's RMPC-CBF and RMPC-hard, and the side-by-side comparison."""

from __future__ import annotations

import csv
import dataclasses

import numpy as np
import pytest

from asv_safety import SolveStatus, load_scenario, make_controller, simulate
from asv_safety.cli import main
from asv_safety.compare import COMPARISON_COLUMNS

from .conftest import CONFIGS, no_budget

STATES = [np.array([0.0, 2.0, 0.0, 0.0, 0.0, 0.0]), np.array([3.0, 2.9, 0.3, 0.5, 0.0, 0.0]),
          np.array([10.0, 2.2, 0.1, 0.5, 0.05, 0.1])]


@pytest.fixture(scope="module")
def rmpc_pair(paper):
    out = {}
    for minmax in ("vertices", "grid"):
        sc = paper.replace(controller=dataclasses.replace(paper.controller, minmax=minmax, robust_prediction="nominal"))
        out[minmax] = make_controller(sc, "rmpc-cbf")
    return out


@pytest.mark.slow
@pytest.mark.parametrize("k", range(len(STATES)))
def test_grid_and_vertices_minmax_have_the_same_optimum(rmpc_pair, paper, k):
    x = STATES[k]
    w = paper.flow_field()(x[:2])
    res = {}
    for name, ctrl in rmpc_pair.items():
        ctrl.reset()
        res[name] = ctrl.problem.solve(x, w, ctrl.reference(x), np.zeros(3), x[2], warm=False)
        assert res[name].status is SolveStatus.OPTIMAL
    assert res["grid"].cost == pytest.approx(res["vertices"].cost, rel=1e-6)
    np.testing.assert_allclose(res["grid"].u[0], res["vertices"].u[0], atol=1e-4)


def test_epigraph_is_the_worst_stage_cost(rmpc_pair, paper):
    """tracking_k + t_k equals max_w L(x_k, u_k, w) at the optimum (independent NumPy evaluation)."""
    ctrl = rmpc_pair["vertices"]  # built without a budget
    x = STATES[1]
    w = paper.flow_field()(x[:2])
    ctrl.reset()
    ref = ctrl.reference(x)
    res = ctrl.problem.solve(x, w, ref, np.zeros(3), x[2], warm=False)
    _, U, t, _ = ctrl.problem.layout.split(ctrl.problem._z0)
    X = res.x
    Q, R = np.diag(paper.controller.Q), np.diag(paper.controller.R)
    grid = paper.disturbance_set().grid()
    model = ctrl.model
    for k in range(ctrl.N):
        e = X[k] - ref[k]
        worst = -np.inf
        for wp in grid:
            prev = (np.zeros(3) - model.thrust_equivalent(x[2], wp)) if k == 0 else \
                U[k - 1] - model.thrust_equivalent(X[k - 1, 2], wp)
            du = U[k] - model.thrust_equivalent(X[k, 2], wp) - prev
            worst = max(worst, e @ Q @ e + du @ R @ du)
        assert e @ Q @ e + t[k] == pytest.approx(worst, rel=1e-5, abs=1e-7)


def test_rmpc_hard_enforces_state_constraints(paper):
    ctrl = make_controller(no_budget(paper), "rmpc-hard")
    x = STATES[1]
    F, info = ctrl.step(x, paper.flow_field()(x[:2]))
    assert info.status is SolveStatus.OPTIMAL
    bs = paper.barrier_set()
    assert np.all(bs.values(info.plan_x[1:, :2]) >= -1e-6)
    # robust predictions (default): the constraints hold for every vertex prediction too
    model = ctrl.model
    for wv in paper.disturbance_set().vertices():
        Xv = [x]
        for k in range(ctrl.N):
            Xv.append(model.step(Xv[-1], info.plan_u[k], wv, ctrl.dt))
        assert np.all(bs.values(np.array(Xv)[1:, :2]) >= -1e-5)


@pytest.mark.slow
def test_closed_loop_rmpc_cbf_is_safe_on_a_short_run(paper):
    res = simulate(no_budget(paper), mode="rmpc-cbf", t_max=30.0)  # past the first two obstacles, estimator on
    assert res.x[-1, 0] > 12.0
    assert res.h.min() >= 0.0, res.summary()


@pytest.mark.slow
def test_compare_cli_writes_every_file(tmp_path):
    out = tmp_path / "cmp"
    code = main(["compare", str(CONFIGS / "paper.toml"), "--modes", "mpc,filter", "--t-max", "6", "--out", str(out)])
    assert code == 0
    for f in ("comparison.csv", "comparison.md", "trajectories.png", "speed_thrust.png"):
        assert (out / f).stat().st_size > 0
    for mode in ("mpc", "filter"):
        for f in ("summary.json", "trajectory.csv", "trajectory.png"):
            assert (out / mode / f).exists()
    rows = list(csv.DictReader((out / "comparison.csv").open()))
    assert [r["mode"] for r in rows] == ["mpc", "filter"]
    assert list(rows[0]) == COMPARISON_COLUMNS


def test_compare_cli_rejects_unknown_mode(capsys):
    assert main(["compare", str(CONFIGS / "paper.toml"), "--modes", "mpc,pid"]) == 2
    err = capsys.readouterr().err
    assert "unknown mode 'pid'" in err and len(err.strip().splitlines()) == 1


def test_every_mode_is_built_from_the_scenario(paper):
    sc = load_scenario(CONFIGS / "slalom.toml")
    for mode in ("mpc", "mpc-cbf", "rmpc-hard", "rmpc-cbf", "filter"):
        ctrl = make_controller(sc, mode)
        assert ctrl.mode == mode
        F, info = ctrl.step(sc.x0, np.zeros(2))
        assert F.shape == (3,) and np.all(np.abs(F) <= 8.0 + 1e-9)
