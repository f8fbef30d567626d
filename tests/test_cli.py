"""Command line: outputs, and exit 2 with one line for each bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from asv_safety.cli import main
from asv_safety.io import read_trajectory_csv

from .conftest import CONFIGS

GOOD = (CONFIGS / "paper.toml").read_text()


def _bad(tmp_path, old, new):
    text = GOOD.replace(old, new, 1)
    assert text != GOOD
    p = tmp_path / "bad.toml"
    p.write_text(text)
    return p


BAD_CASES = {
    "unknown key": ("[flow]\n", "[flow]\ncolour = 1\n", "unknown key 'colour'"),
    "start inside obstacle": ("pose = [0.0, 2.0, 0.0]", "pose = [5.0, 2.0, 0.0]", "start.pose"),
    "start outside channel": ("pose = [0.0, 2.0, 0.0]", "pose = [0.0, 5.5, 0.0]", "outside the channel"),
    "gamma outside (0, 1]": ("gamma_obstacle = 0.15", "gamma_obstacle = 1.5", "gamma_obstacle"),
    "gamma zero": ("gamma_border = 0.9", "gamma_border = 0.0", "gamma_border"),
    "inverted bounds": ("u_max = [8.0, 8.0, 8.0]", "u_max = [8.0, -9.0, 8.0]", "u_min[1]"),
    "NaN": ("dt = 0.2", "dt = nan", "controller.dt must be finite"),
    "unknown mode in file": ('mode = "filter"', 'mode = "pid"', "controller.mode"),
    "malformed TOML": ("[goal]", "[goal", "invalid TOML"),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_scenario_exits_2_with_one_line(case, tmp_path, capsys):
    old, new, needle = BAD_CASES[case]
    code = main(["run", str(_bad(tmp_path, old, new)), "--out", str(tmp_path / "out"), "--no-plot"])
    err = capsys.readouterr().err
    assert code == 2
    assert len(err.strip().splitlines()) == 1
    assert needle in err
    assert not (tmp_path / "out").exists()


def test_unreadable_file_and_unknown_mode(tmp_path, capsys):
    assert main(["run", str(tmp_path / "nope.toml")]) == 2
    err = capsys.readouterr().err
    assert "cannot read scenario" in err and len(err.strip().splitlines()) == 1
    assert main(["run", str(CONFIGS / "paper.toml"), "--mode", "pid"]) == 2
    err = capsys.readouterr().err
    assert "invalid choice: 'pid'" in err and len(err.strip().splitlines()) == 1


def test_module_entry_point_has_no_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "asv_safety", "run", str(tmp_path / "x.toml")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_run_paper_mpc_cbf_reaches_goal_and_writes_files(tmp_path):
    out = tmp_path / "paper"
    assert main(["run", str(CONFIGS / "paper.toml"), "--mode", "mpc-cbf", "--out", str(out)]) == 0
    for name in ("summary.json", "trajectory.csv", "trajectory.png"):
        assert (out / name).stat().st_size > 0
    s = json.loads((out / "summary.json").read_text())
    assert s["reached_goal"] and s["mode"] == "mpc-cbf"
    cols = read_trajectory_csv(out / "trajectory.csv")
    from asv_safety import load_scenario

    h = load_scenario(CONFIGS / "paper.toml").barrier_set().values(np.column_stack([cols["x"], cols["y"]]))
    assert s["min_h_obstacle"] == pytest.approx(h[:, :4].min(), abs=1e-12)
    assert s["min_h_border"] == pytest.approx(h[:, 4:].min(), abs=1e-12)


def test_run_line_without_obstacles(tmp_path, capsys):
    import re

    text = re.sub(r"\[\[obstacle\]\]\ncenter = \[[^\]]*\]\nradius = [0-9.]+\n\n", "", GOOD)
    assert "[[obstacle]]" not in text
    p = tmp_path / "open.toml"
    p.write_text(text.replace("t_max = 90.0", "t_max = 0.6"))
    assert main(["run", str(p), "--out", str(tmp_path / "out"), "--no-plot"]) == 0
    line = capsys.readouterr().out.strip()
    # a metric that does not apply reads "-", and floats are rounded for reading
    assert "min_h_obstacle=- " in line and "time_to_goal=- " in line
    assert re.search(r"min_h_border=\d+\.\d{4} ", line), line
