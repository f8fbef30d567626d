"""What stands in a folder the CLI writes or reads back: anything but a regular file where a file
belongs is one line, exit 2, before any work, and never a hang."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest

from asv_safety import ConfigError, Result
from asv_safety.campaign import read_episodes
from asv_safety.cli import main
from asv_safety.scenario import apply_overrides

from .conftest import CONFIGS, ROOT

FAST = ["--mode", "mpc", "--t-max", "0.4"]


def _one_line_exit_2(argv, capsys, needle):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert needle in err, err


def _no_hang(argv):
    """``argv`` in a subprocess (a FIFO nobody writes would block a read for ever)."""
    proc = subprocess.run([sys.executable, "-m", "asv_safety", *argv], capture_output=True, text=True,
                          timeout=120, cwd=ROOT)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    return proc.stderr


def test_run_refuses_a_folder_where_an_output_file_belongs(tmp_path, capsys):
    out = tmp_path / "run"
    (out / "summary.json").mkdir(parents=True)
    t0 = time.perf_counter()
    _one_line_exit_2(["run", str(CONFIGS / "paper.toml"), *FAST, "--out", str(out)], capsys,
                     "summary.json is a directory, not a regular file")
    assert time.perf_counter() - t0 < 5.0 and sorted(p.name for p in out.iterdir()) == ["summary.json"]


def test_compare_refuses_a_folder_where_its_table_belongs(tmp_path, capsys):
    out = tmp_path / "cmp"
    (out / "comparison.md").mkdir(parents=True)
    _one_line_exit_2(["compare", str(CONFIGS / "paper.toml"), "--modes", "mpc", "--t-max", "0.4", "--out", str(out)],
                     capsys, "comparison.md is a directory")
    assert sorted(p.name for p in out.iterdir()) == ["comparison.md"]


def test_a_campaign_with_a_fifo_for_its_episodes_neither_hangs_nor_runs(tmp_path):
    out = tmp_path / "camp"
    out.mkdir()
    os.mkfifo(out / "episodes.jsonl")
    err = _no_hang(["campaign", str(CONFIGS / "paper.toml"), *FAST, "--episodes", "1", "--no-progress",
                    "--resume", "--out", str(out)])
    assert "episodes.jsonl is a FIFO, not a regular file" in err
    assert sorted(p.name for p in out.iterdir()) == ["episodes.jsonl"]  # no manifest written
    with pytest.raises(ConfigError, match="it is a FIFO"):
        read_episodes(out / "episodes.jsonl")


def test_a_campaign_with_a_folder_for_its_aggregate_is_refused_before_running(tmp_path, capsys):
    out = tmp_path / "camp"
    (out / "aggregate.json").mkdir(parents=True)
    _one_line_exit_2(["campaign", str(CONFIGS / "paper.toml"), *FAST, "--episodes", "1", "--no-progress",
                      "--out", str(out)], capsys, "aggregate.json is a directory")
    assert sorted(p.name for p in out.iterdir()) == ["aggregate.json"]


def test_run_from_a_fifo_summary_is_one_line(tmp_path):
    saved = tmp_path / "saved"
    saved.mkdir()
    os.mkfifo(saved / "summary.json")
    assert "it is a FIFO" in _no_hang(["run", "--from", str(saved), "--no-plot"])


def test_run_from_a_summary_whose_scenario_is_not_a_table(tmp_path, capsys):
    saved = tmp_path / "saved"
    saved.mkdir()
    (saved / "summary.json").write_text(json.dumps({"scenario_data": "x"}))
    _one_line_exit_2(["run", "--from", str(saved), "--no-plot"], capsys, "scenario_data must be a table, got str")
    with pytest.raises(ConfigError, match="scenario_data must be a table"):
        Result.load(saved)


def test_result_load_refuses_a_fifo_for_its_arrays(tmp_path, capsys):
    saved = tmp_path / "saved"
    assert main(["run", str(CONFIGS / "paper.toml"), *FAST, "--no-plot", "--out", str(saved)]) == 0
    (saved / "result.npz").unlink()
    os.mkfifo(saved / "result.npz")
    code = ("import sys\nfrom asv_safety import ConfigError, Result\ntry:\n    Result.load(sys.argv[1])\n"
            "except ConfigError as exc:\n    print(exc)")
    proc = subprocess.run([sys.executable, "-c", code, str(saved)], capture_output=True, text=True, timeout=120)
    assert "result.npz': it is a FIFO" in proc.stdout, proc.stdout + proc.stderr


def test_a_setting_into_a_table_the_file_holds_as_a_value(tmp_path, capsys):
    text = (CONFIGS / "paper.toml").read_text().replace("[controller]\n", "[controller_old]\n")
    path = tmp_path / "scalar.toml"
    path.write_text('controller = 5\n' + text)
    _one_line_exit_2(["run", str(path), "--set", "controller.horizon=3", "--no-plot", "--out", str(tmp_path / "o")],
                     capsys, "setting 'controller.horizon=3': controller must be a table, got int")
    data = {"obstacle": [5], "start": {}, "goal": {}}
    with pytest.raises(ConfigError, match=r"obstacle\[0\] must be a table, got int"):
        apply_overrides(data, ["obstacle[0].radius=1"])
    with pytest.raises(ConfigError, match="a scenario must be a table"):
        apply_overrides("x", [])


def test_run_from_a_geojson_run_needs_no_file_and_ignores_its_edits(tmp_path, capsys):
    from .test_campaign_resume import _geojson_scenario

    path = _geojson_scenario(tmp_path, 5)
    first, again = tmp_path / "first", tmp_path / "again"
    assert main(["run", str(path), *FAST, "--no-plot", "--out", str(first)]) == 0
    _geojson_scenario(tmp_path, 3)  # the file changes after the run ...
    (tmp_path / "reach.geojson").unlink()  # ... and disappears
    assert main(["run", "--from", str(first), "--no-plot", "--out", str(again)]) == 0
    assert (first / "trajectory.csv").read_text().splitlines()[1:][-1].split(",")[:7] == \
        (again / "trajectory.csv").read_text().splitlines()[1:][-1].split(",")[:7]
    data = json.loads((first / "summary.json").read_text())["scenario_data"]["waterway"]
    assert "geojson" not in data and data["polygon"][2] == [30.0, 5.0]
