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
    for name in ("summary.json", "trajectory.csv", "steps.csv", "trajectory.png"):
        assert (out / name).stat().st_size > 0
    s = json.loads((out / "summary.json").read_text())
    assert s["reached_goal"] and s["mode"] == "mpc-cbf"
    cols = read_trajectory_csv(out / "trajectory.csv")
    from asv_safety import load_scenario

    h = load_scenario(CONFIGS / "paper.toml").barrier_set().values(np.column_stack([cols["x"], cols["y"]]), cols["psi"])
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


def test_version(capsys):
    import asv_safety

    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"asv-safety {asv_safety.__version__}"


def test_run_t_max_set_and_line(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["run", str(CONFIGS / "paper.toml"), "--mode", "mpc", "--t-max", "1.0", "--set",
                 "controller.horizon=6", "--set", "obstacle[0].radius=0.5", "--out", str(out), "--no-plot"]) == 0
    line = capsys.readouterr().out.strip()
    assert line.startswith("paper / mpc: TIMEOUT safe=True reached_goal=False stalled=False fallbacks=0 slack_steps=0")
    assert "clearance_obstacle=" in line and "m clearance_border=" in line
    s = json.loads((out / "summary.json").read_text())
    assert s["steps"] == 5 and s["t_max"] == 1.0
    assert s["scenario_data"]["controller"]["horizon"] == 6 and s["scenario_data"]["obstacle"][0]["radius"] == 0.5


@pytest.mark.parametrize(("setting", "needle"), [
    ("controller.horizn=20", "unknown key 'horizn' (did you mean 'horizon'?)"),
    ("controler.horizon=20", "unknown table 'controler' (did you mean 'controller'?)"),
    ("controller.horizon=2.5", "controller.horizon must be an integer"),
    ("obstacle[2].radius=nan", "obstacle[2].radius must be finite"),
    ("obstacle[7].radius=1", "obstacle[0] to obstacle[3]"),
    ("controller.horizon", "must read TABLE.KEY=VALUE"),
])
def test_bad_settings_exit_2_with_one_line(setting, needle, tmp_path, capsys):
    assert main(["run", str(CONFIGS / "paper.toml"), "--set", setting, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and needle in err, err
    assert not (tmp_path / "o").exists()


def test_nan_radius_in_a_file_names_the_obstacle(tmp_path, capsys):
    text = GOOD.replace("center = [11.0, 3.8]\nradius = 0.4", "center = [11.0, 3.8]\nradius = nan")
    p = tmp_path / "nan.toml"
    p.write_text(text)
    assert main(["run", str(p), "--no-plot", "--out", str(tmp_path / "o")]) == 2
    assert "obstacle[1].radius must be finite, got nan" in capsys.readouterr().err


def test_run_from_a_saved_run_repeats_it_exactly(tmp_path, capsys):
    first = tmp_path / "first"
    assert main(["run", str(CONFIGS / "paper.toml"), "--mode", "filter", "--seed", "3", "--t-max", "1.6",
                 "--out", str(first), "--no-plot"]) == 0
    assert main(["run", "--from", str(first), "--no-plot"]) == 0
    again = tmp_path / "first-rerun"
    a, b = read_trajectory_csv(first / "trajectory.csv"), read_trajectory_csv(again / "trajectory.csv")
    for col in ("x", "y", "psi", "u", "v", "r", "x_hat", "wy_hat", "f1", "f2", "f3", "gx"):
        np.testing.assert_array_equal(a[col], b[col])
    s = json.loads((again / "summary.json").read_text())
    assert s["seed"] == 3 and s["mode"] == "filter" and s["t_max"] == 1.6
    capsys.readouterr()
    assert main(["run"]) == 2 and "--from DIR" in capsys.readouterr().err
    assert main(["run", "--from", str(tmp_path / "none")]) == 2
    assert "cannot read the run summary" in capsys.readouterr().err


def test_run_animate_writes_a_movie(tmp_path, capsys):
    from asv_safety.animation import default_animation_name

    out = tmp_path / "anim"
    assert main(["run", str(CONFIGS / "paper.toml"), "--mode", "mpc", "--t-max", "0.8", "--out", str(out),
                 "--animate", "--no-plot"]) == 0
    name = default_animation_name()
    assert (out / name).stat().st_size > 1000
    assert capsys.readouterr().out.strip().endswith(name)


def test_compare_jobs_progress_and_variants(tmp_path, capsys):
    out = tmp_path / "cmp"
    modes = "mpc-cbf,mpc-cbf:controller.flow_model=none"
    assert main(["compare", str(CONFIGS / "paper.toml"), "--modes", modes, "--t-max", "0.6", "--jobs", "2",
                 "--out", str(out), "--no-plot"]) == 0
    captured = capsys.readouterr()
    lines = captured.out.strip().splitlines()
    assert lines[0].lstrip().startswith("mpc-cbf: TIMEOUT")
    assert "mpc-cbf:controller.flow_model=none: TIMEOUT" in lines[1]
    assert "2/2" in captured.err  # the progress bar
    md = (out / "comparison.md").read_text()
    assert "| mpc-cbf:controller.flow_model=none | timeout |" in md and "min_clearance_obstacle" in md
    assert (out / "mpc-cbf_controller.flow_model_none" / "summary.json").exists()


def test_warnings_are_one_line_each_without_source(tmp_path, capsys, monkeypatch):
    import logging
    import warnings

    import asv_safety.simulation as sim

    real = sim.simulate

    def noisy(*args, **kwargs):
        warnings.warn("first line\nsecond line", UserWarning, stacklevel=1)
        logging.getLogger("asv_safety.control.base").warning("filter: fell back to brake (infeasible: test)")
        warnings.warn("filter: fell back to brake (infeasible: test)", __import__("asv_safety").FallbackWarning,
                      stacklevel=1)
        return real(*args, **kwargs)

    monkeypatch.setattr(sim, "simulate", noisy)
    assert main(["run", str(CONFIGS / "paper.toml"), "--mode", "mpc", "--t-max", "0.4", "--out",
                 str(tmp_path / "o"), "--no-plot"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["asv-safety: warning: UserWarning: first line second line",
                   "asv-safety: warning: filter: fell back to brake (infeasible: test)"]
    assert not logging.getLogger("asv_safety").handlers[1:]  # the command's handler is gone afterwards


def test_ctrl_c_inside_a_solver_still_stops_the_command():
    """IPOPT catches an interrupt that lands inside it and carries on; the CLI's handler interrupts again."""
    import signal
    import threading
    import time

    import casadi as ca

    from asv_safety.cli import _interruptible

    x = ca.SX.sym("x", 60)
    g = ca.vertcat(*[x[i] ** 2 + x[i + 1] ** 2 for i in range(59)])
    nlp = ca.nlpsol("s", "ipopt", {"x": x, "f": ca.sumsqr(ca.sin(x) + x**2), "g": g},
                    {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes"})
    before = signal.signal(signal.SIGINT, signal.default_int_handler)  # a background job (make, nohup) ignores it
    try:
        threading.Timer(0.5, signal.raise_signal, args=(signal.SIGINT,)).start()
        t0 = time.time()
        # nearly all of this loop's time is inside IPOPT, which catches the interrupt and carries on: it
        # must surface when that solve returns, not by the luck of a repeat landing between two solves
        with pytest.raises(KeyboardInterrupt), _interruptible():
            while time.time() - t0 < 60.0:
                nlp(x0=np.ones(60), lbg=1, ubg=4)
        assert time.time() - t0 < 10.0, "the interrupt was lost"
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the handler is put back
    finally:
        signal.signal(signal.SIGINT, before)
