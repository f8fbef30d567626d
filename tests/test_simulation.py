"""Closed loop: plant, recorded files, metrics."""

from __future__ import annotations

import json

import numpy as np
import pytest

from asv_safety import CyberShipII, Plant, simulate
from asv_safety.io import CSV_COLUMNS, read_trajectory_csv, write_run


@pytest.fixture(scope="module")
def short_run(paper):
    return simulate(paper, mode="mpc-cbf", t_max=8.0)


def test_csv_rows_reintegrate_to_the_next_row(short_run, tmp_path, paper):
    write_run(short_run, tmp_path)
    cols = read_trajectory_csv(tmp_path / "trajectory.csv")
    assert list(cols)[:23] == CSV_COLUMNS  # the fixed columns first; more follow them
    X = np.column_stack([cols[c] for c in ("x", "y", "psi", "u", "v", "r")])
    F = np.column_stack([cols[c] for c in ("f1", "f2", "f3")])
    G = np.column_stack([cols["gx"], cols["gy"]])
    plant = Plant(CyberShipII(paper.vessel), paper.flow_field(), paper.controller.dt, paper.simulation.substeps)
    for k in range(len(X) - 1):
        np.testing.assert_allclose(plant.step(X[k], F[k], G[k]), X[k + 1], atol=1e-6, rtol=0)
    assert np.all(np.isnan(F[-1])) and np.isnan(cols["solve_ms"][-1])
    # the flow column is the field at the true position
    np.testing.assert_allclose(np.column_stack([cols["wx"], cols["wy"]]), paper.flow_field()(X[:, :2]), atol=1e-12)


def test_summary_matches_trajectory(short_run, tmp_path, paper):
    write_run(short_run, tmp_path, plot=False)
    s = json.loads((tmp_path / "summary.json").read_text())
    cols = read_trajectory_csv(tmp_path / "trajectory.csv")
    h = paper.barrier_set().values(np.column_stack([cols["x"], cols["y"]]), cols["psi"])  # the hull at its heading
    assert s["min_h_obstacle"] == pytest.approx(h[:, :4].min(), abs=1e-12)
    assert s["min_h_border"] == pytest.approx(h[:, 4:].min(), abs=1e-12)
    assert s["safe"] == bool(h.min() >= 0)
    assert s["steps"] == len(cols["t"]) - 1
    assert s["solve_ms_median"] == pytest.approx(np.nanmedian(cols["solve_ms"]))
    for key in ("scenario", "mode", "reached_goal", "time_to_goal", "safe", "min_h_obstacle", "min_h_border",
                "steps", "solve_ms_median", "solve_ms_p95", "slack_max", "fallbacks"):
        assert key in s


def test_controller_never_sees_a_different_plant(paper):
    heavy = Plant(CyberShipII(paper.vessel.replace(m=28.0)), paper.flow_field(), 0.2, 4)
    res = simulate(paper, mode="mpc", t_max=2.0, plant=heavy)
    nominal = simulate(paper, mode="mpc", t_max=2.0)
    assert not np.allclose(res.x[-1], nominal.x[-1])
    np.testing.assert_allclose(res.x[0], nominal.x[0])


def test_seed_reproducibility(paper):
    a = simulate(paper, mode="mpc", t_max=1.0, seed=3)
    b = simulate(paper, mode="mpc", t_max=1.0, seed=3)
    np.testing.assert_array_equal(a.x, b.x)
    assert a.seed == 3
