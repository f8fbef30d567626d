"""What a run reports: clearances in metres, the outcome word, the files, and the round trip."""

from __future__ import annotations

import csv
import json
import math
import warnings

import casadi as ca
import numpy as np
import pytest
from shapely.geometry import LineString, Point

import asv_safety
from asv_safety import BarrierSet, Border, CircleObstacle, FallbackWarning, Result, make_controller, simulate
from asv_safety.compare import write_comparison
from asv_safety.io import (
    CSV_COLUMNS,
    STEP_COLUMNS,
    STEPS_CSV_COLUMNS,
    read_steps_csv,
    read_trajectory_csv,
    resolved_scenario_data,
)
from asv_safety.result import summary_line, summary_title
from asv_safety.scenario import scenario_from_dict, scenario_to_dict

from .conftest import CONFIGS


@pytest.fixture(scope="module")
def filter_run(paper):
    return simulate(paper, mode="filter", t_max=3.0)


@pytest.fixture(scope="module")
def fallback_run(paper):
    """An mpc-cbf run whose NLP answers NaN on a few calls: a run with fallbacks."""
    ctrl = make_controller(paper, "mpc-cbf")
    real, calls = ctrl.problem.solver, {"n": 0}

    def solver(**kwargs):
        calls["n"] += 1
        sol = real(**kwargs)
        return {**sol, "x": ca.DM.nan(sol["x"].shape[0], 1)} if 6 <= calls["n"] <= 9 else sol

    solver.stats = real.stats
    ctrl.problem.solver = solver
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FallbackWarning)
        return simulate(paper, controller=ctrl, t_max=2.0)


@pytest.fixture(scope="module")
def parked():
    """A vessel that cannot move (thrust bounds of 1 mN, no flow): safe, never leaves its start."""
    from asv_safety import load_scenario

    return load_scenario(CONFIGS / "paper.toml", ["controller.u_min=[-0.001, -0.001, -0.001]",
                                                  "controller.u_max=[0.001, 0.001, 0.001]", "flow.field='none'",
                                                  "flow.bound=0", "controller.fallback='ladder'",
                                                  "estimator.enabled=false"])


def test_clearances_are_metres_from_the_hull_to_each_shape():
    r_a = 0.5
    bs = BarrierSet([CircleObstacle((3.0, 1.0), 0.4)], [Border(0.0, 1.0, 0.0), Border(1.0, -1.0, 4.0)], r_a)
    rng = np.random.default_rng(0)
    pts, psi = rng.uniform(-2, 6, (20, 2)), rng.uniform(-3, 3, 20)
    got = bs.clearances(pts, psi)
    assert got.shape == (20, 3)
    circle = Point(3.0, 1.0).buffer(0.4, 512)
    for p, row in zip(pts, got, strict=True):
        # independent references: shapely's distance to the disc and to the lines, signed by the safe side
        d_obs = Point(p).distance(circle) if Point(p).distance(circle) > 0 else np.hypot(*(p - [3, 1])) - 0.4
        assert row[0] == pytest.approx(d_obs - r_a, abs=1e-4)
        assert row[1] == pytest.approx(np.sign(p[1]) * LineString([(-100, 0), (100, 0)]).distance(Point(p)) - r_a)
        side = np.sign(p[0] - p[1] + 4.0)
        line = LineString([(-100, -96), (100, 104)])
        assert row[2] == pytest.approx(side * line.distance(Point(p)) - r_a, abs=1e-9)
    assert bs.clearances(np.zeros((4, 2))).shape == (4, 3)


def test_summary_and_csv_carry_clearances_beside_the_barrier_values(filter_run, tmp_path, paper):
    s = filter_run.save(tmp_path, plot=False)
    cols = read_trajectory_csv(tmp_path / "trajectory.csv")
    header = list(cols)
    assert header[:23] == CSV_COLUMNS  # the first 23 columns unchanged, in place
    assert header[23:23 + len(STEP_COLUMNS)] == STEP_COLUMNS
    assert header[23 + len(STEP_COLUMNS):] == [f"h_{n}" for n in paper.barrier_set().names]
    P = np.column_stack([cols["x"], cols["y"]])
    c = paper.barrier_set().clearances(P, cols["psi"])  # the hull at its heading
    np.testing.assert_allclose(cols["clearance_obstacle"], c[:, :4].min(axis=1), atol=1e-12)
    np.testing.assert_allclose(cols["clearance_border"], c[:, 4:].min(axis=1), atol=1e-12)
    np.testing.assert_allclose(cols["h_obstacle[2]"], paper.barrier_set().values(P, cols["psi"])[:, 2], atol=1e-12)
    assert s["min_clearance_obstacle"] == pytest.approx(c[:, :4].min())
    assert s["min_clearance_border"] == pytest.approx(c[:, 4:].min())
    assert np.isfinite(cols["modified"][:-1]).all() and np.isnan(cols["modified"][-1])  # the filter has a nominal
    steps = read_steps_csv(tmp_path / "steps.csv")
    assert list(steps) == STEPS_CSV_COLUMNS
    np.testing.assert_array_equal(steps["t"], cols["t"][:-1])  # one row per step, the last instant has none
    assert set(steps["status"]) <= {"optimal", "optimal_inaccurate"}
    assert (steps["fallback"] == "").all() and (steps["fallback_cause"] == "").all()
    written = json.loads((tmp_path / "summary.json").read_text())
    assert written["version"] == asv_safety.__version__
    assert written["min_clearance_border"] == pytest.approx(s["min_clearance_border"])


def test_fallback_columns_and_counts(fallback_run, tmp_path):
    s = fallback_run.summary()
    assert s["fallbacks"] > 0 and s["outcome"] == "timeout"
    fallback_run.save(tmp_path, plot=False)
    cols = read_trajectory_csv(tmp_path / "trajectory.csv")
    steps = read_steps_csv(tmp_path / "steps.csv")
    assert len(steps["t"]) == s["steps"] == len(cols["t"]) - 1
    rungs = steps["fallback"]
    assert int(np.sum(rungs != "")) == s["fallbacks"]
    assert dict(zip(*np.unique(rungs[rungs != ""], return_counts=True), strict=True)) == s["fallback_kinds"]
    assert set(steps["fallback_cause"][rungs != ""]) == {"solver_error"}
    assert (steps["fallback_detail"][rungs != ""] != "").all() and (steps["fallback_detail"][rungs == ""] == "").all()
    assert dict(zip(*np.unique(steps["status"], return_counts=True), strict=True)) == s["statuses"]
    assert np.isnan(cols["modified"]).all()  # mpc-cbf has no nominal input
    assert f"fallbacks={s['fallbacks']} " in summary_line(s)


def test_every_trajectory_cell_is_a_number_for_an_outside_reader(fallback_run, tmp_path):
    """A reader that knows nothing of the project: ``csv.DictReader`` and ``float()`` on every non-empty cell."""
    assert fallback_run.summary()["fallbacks"] > 0  # the run has fallback steps to write
    fallback_run.save(tmp_path, plot=False)
    with open(tmp_path / "trajectory.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == len(fallback_run.t) and list(rows[0])[:23] == CSV_COLUMNS
    values = [float(v) for row in rows for v in row.values() if v != ""]  # raises on any word
    assert len(values) > 23 * len(rows) and all(math.isfinite(v) for v in values)
    assert all(row["f1"] == "" and row["solve_ms"] == "" for row in rows[-1:])  # per-step cells empty last
    assert float(rows[0]["x"]) == fallback_run.x[0, 0] and float(rows[3]["f2"]) == fallback_run.F[3, 1]  # repr


def test_a_run_that_never_leaves_the_start_is_not_a_success(parked, tmp_path):
    r = simulate(parked, mode="mpc", t_max=22.0)
    s = r.summary()
    assert s["safe"] and not s["reached_goal"] and s["stalled"]
    assert s["outcome"] == "stalled"
    assert summary_line(s).startswith("STALLED ")
    assert "STALLED" in summary_title(s) and "safe=True" not in summary_title(s)
    write_comparison([r], tmp_path, plot=False)
    row = (tmp_path / "comparison.md").read_text().splitlines()[-1]
    assert "| mpc | stalled | yes | **no** | **yes** |" in row



def test_a_short_run_that_never_moves_is_stalled_too(parked, paper):
    """Shorter than the window, the whole run is judged, at the same rate (0.25 m per 20 s)."""
    short = simulate(parked, mode="mpc", t_max=2.0)
    s = short.summary()
    assert s["outcome"] == "stalled" and s["stall_window"] == pytest.approx(2.0)
    assert short.headline().startswith("STALLED safe=True reached_goal=False stalled=True ")
    assert "STALLED: safe, no progress over the last 2 s" in summary_title(s)
    moving = simulate(paper, mode="mpc", t_max=2.0)  # from rest, the paper's vessel makes ~0.3 m in 2 s
    assert moving.progress(0, moving.steps) > 0.1 and moving.outcome == "timeout"


def test_success_reads_success():
    s = {"outcome": "success", "safe": True, "reached_goal": True, "stalled": False, "fallbacks": 0,
         "slack_steps": 0, "min_clearance_obstacle": 0.2, "min_clearance_border": None, "time_to_goal": 61.0,
         "min_h_obstacle": 0.5, "min_h_border": None, "solve_ms_median": 4.0}
    line = summary_line(s)
    assert line.startswith("success ") and "clearance_obstacle=0.200m" in line and "clearance_border=- " in line


@pytest.mark.parametrize("which", ["filter_run", "fallback_run"])
def test_save_load_round_trip(which, request, tmp_path):
    r = request.getfixturevalue(which)
    r.save(tmp_path, plot=False)
    back = Result.load(tmp_path)
    for name in ("t", "x", "x_hat", "w_hat", "w", "gust", "F", "solve_ms", "h", "clearance", "is_obstacle"):
        np.testing.assert_array_equal(getattr(back, name), getattr(r, name), err_msg=name)
    if r.P is not None:
        np.testing.assert_array_equal(back.P, r.P)
    np.testing.assert_array_equal(back.route.waypoints, r.route.waypoints)
    assert back.summary() == r.summary()
    assert scenario_to_dict(back.scenario) == resolved_scenario_data(r)  # the scenario as it ran
    assert back.mode == r.mode and back.seed == r.seed and back.t_max == r.t_max
    assert [i.status for i in back.infos] == [i.status for i in r.infos]
    assert [i.fallback for i in back.infos] == [i.fallback for i in r.infos]  # rung, cause and detail
    k = next(i for i, info in enumerate(r.infos) if info.plan_x is not None)
    np.testing.assert_array_equal(back.infos[k].plan_x, r.infos[k].plan_x)
    np.testing.assert_array_equal(back.infos[k].plan_u, r.infos[k].plan_u)


def test_summary_json_holds_the_resolved_scenario(filter_run, tmp_path, paper):
    filter_run.save(tmp_path, plot=False)
    data = json.loads((tmp_path / "summary.json").read_text())["scenario_data"]
    sc = scenario_from_dict(data)
    assert sc.simulation.t_max == 3.0 and sc.controller.mode == "filter" and sc.simulation.seed == 0
    assert sc.replace(simulation=paper.simulation) == paper


def test_dataframe_is_the_csv_table(filter_run, tmp_path):
    df = filter_run.to_dataframe()
    filter_run.save(tmp_path, plot=False)
    cols = read_trajectory_csv(tmp_path / "trajectory.csv")
    steps = read_steps_csv(tmp_path / "steps.csv")
    assert list(df.columns) == list(cols) + STEPS_CSV_COLUMNS[1:]  # the numbers, then the step words
    assert len(df) == len(filter_run.t)
    np.testing.assert_array_equal(df["x_hat"].to_numpy(), cols["x_hat"])
    np.testing.assert_array_equal(df["status"].to_numpy().astype(str), np.append(steps["status"], ""))


def test_reprs_are_short(filter_run, paper):
    assert len(repr(filter_run)) < 250 and "outcome='timeout'" in repr(filter_run)
    assert len(repr(filter_run.infos[0])) < 200
    assert repr(make_controller(paper, "mpc")).startswith("MpcController(mode='mpc'")


def test_the_file_writers_are_exported_without_their_import_cost(filter_run, tmp_path):
    import subprocess
    import sys

    from asv_safety import plot_trajectory, write_run

    summary = write_run(filter_run, tmp_path, plot=False)
    assert summary["steps"] == filter_run.steps and (tmp_path / "summary.json").exists()
    plot_trajectory(filter_run, tmp_path / "t.png")
    assert (tmp_path / "t.png").stat().st_size > 0
    code = "import sys, asv_safety; print('matplotlib' in sys.modules, 'pandas' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.split() == \
        ["False", "False"]
