"""Examples are part of the test-suite (short horizons, headless)."""

from __future__ import annotations

import importlib.util

import numpy as np

from .conftest import ROOT


def _load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "examples" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_custom_loop_drives_the_controller():
    log = _load("custom_loop").main(["--mode", "mpc-cbf", "--t-max", "6"])
    assert len(log) == 30
    assert all(np.all(np.abs(row["F"]) <= 8.0 + 1e-9) for row in log)
    assert min(row["h_min"] for row in log) >= 0.0
    assert log[-1]["x"][0] > log[0]["x"][0] + 0.5  # it moved down the channel


def test_custom_loop_swaps_the_solver_with_one_word():
    """The same loop with the rmpc-cbf NLP solved by real-time iterations: bounded, safe, moving."""
    log = _load("custom_loop").main(["--mode", "rmpc-cbf", "--method", "rti", "--t-max", "4"])
    assert len(log) == 20
    assert all(np.all(np.abs(row["F"]) <= 8.0 + 1e-9) for row in log)
    assert min(row["h_min"] for row in log) >= 0.0
    assert log[-1]["x"][0] > log[0]["x"][0] + 0.2


def test_run_scenario_writes_files(tmp_path):
    summary = _load("run_scenario").main(["--mode", "mpc", "--t-max", "2", "--out", str(tmp_path)])
    assert summary["steps"] == 10
    assert (tmp_path / "trajectory.png").exists() and (tmp_path / "summary.json").exists()


def test_estimation_study_runs_reports_and_shows_progress(tmp_path, capsys):
    code = _load("estimation_study").main(["--seeds", "1", "--modes", "filter,mpc", "--t-max", "6",
                                           "--out", str(tmp_path)])
    captured = capsys.readouterr()
    assert (tmp_path / "errors.png").exists()
    assert "rms w_x (N)" in captured.out and "| filter | 0 | timeout |" in captured.out
    assert "| mpc | 0 |" in captured.out
    assert "2/2" in captured.err and "run" in captured.err  # a progress bar over the runs, on stderr
    assert code == 1  # 6 s is too short to reach the goal: the study says so with its exit status


def test_reproduce_paper_writes_its_table_but_not_the_tracked_docs(tmp_path):
    tracked = ROOT / "docs" / "results.md"
    before = tracked.read_bytes(), tracked.stat().st_mtime_ns
    modes = 'mpc,mpc-cbf:controller.flow_model=none,mpc:vessel.hull="circle"'
    rows = _load("reproduce_paper").main(["--modes", modes, "--t-max", "4", "--out", str(tmp_path / "cmp")])
    assert (tracked.read_bytes(), tracked.stat().st_mtime_ns) == before  # only --update-docs touches it
    text = (tmp_path / "cmp" / "results.md").read_text()
    assert set(rows) == {"mpc", "mpc-cbf-noflow", 'mpc:vessel.hull="circle"'}
    assert "| `mpc-cbf-noflow` | non-robust MPC-DCBF that does not know the flow" in text and "## Reading" in text
    assert '| `mpc:vessel.hull="circle"` |' in text  # a run with the paper's hull, beside the default's
    assert (tmp_path / "cmp" / "trajectories.png").exists() and (tmp_path / "cmp" / "mpc-cbf-noflow").is_dir()


def test_shielded_random_policy_counts_collisions(capsys):
    out = _load("shielded_random_policy").main(["--episodes", "2", "--t-max", "6"])
    assert out["shielded"]["collisions"] == 0 and out["shielded"]["episodes"] == 2
    assert out["shielded"]["least_clearance"] > 0.0
    assert "| random, shielded | 2 | 0 |" in capsys.readouterr().out


def test_flow_estimation_study_compares_the_models(capsys):
    table = _load("flow_estimation_study").main(["--seeds", "1", "--t-max", "14", "--fields", "uniform",
                                                 "--options", "random-walk,multi-rate"])
    assert set(table) == {("random-walk", "uniform"), ("multi-rate", "uniform")}
    assert "| multi-rate | uniform |" in capsys.readouterr().out
    # the bank identifies the steady cross-flow better than the fast random walk
    assert table["multi-rate", "uniform"]["rmse"] < 0.5 * table["random-walk", "uniform"]["rmse"]
