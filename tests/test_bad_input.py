"""Every bad input of an adversarial user: one line naming the field, exit 2, no traceback, no hang."""

from __future__ import annotations

import dataclasses
import os
import re
import subprocess
import sys
import time
import warnings

import numpy as np
import pytest

from asv_safety import ConfigError, limits, load_scenario, scenario_from_dict, simulate
from asv_safety._files import check_output_dir, safe_file_name
from asv_safety.cli import main
from asv_safety.errors import RobustnessWarning

from .conftest import CONFIGS

GOOD = (CONFIGS / "paper.toml").read_text()
OBSTACLES = "".join(f"[[obstacle]]\ncenter = [{i * 1e-3}, 9.0]\nradius = 0.1\n" for i in range(10_000))

# name: ([(old, new), ...], needle); each replacement must change the file
CASES = {
    "centre as a string": ([("center = [5.0, 2.0]", 'center = "82"')], "obstacle[0].center must be a list of 2"),
    "radius as a string": ([("radius = 0.4", 'radius = "0.4"')], "obstacle[0].radius must be a number, got '0.4'"),
    "border of booleans": ([("a = 0.0\nb = 1.0", "a = false\nb = true")], "border[0].a must be a number, got False"),
    "thrust matrix of strings": ([('hull = "circles"\n', 'hull = "circles"\nthrust_matrix = [["0", "0", "1"], '
                                                  '["1", "0", "0"], ["0.5", "-0.1", "0.1"]]\n')],
                                 "vessel.thrust_matrix[0][0] must be a number, got '0'"),
    "table for a number": ([("[controller]\n", "[vessel.m]\nkg = 23.8\n\n[controller]\n")],
                           "vessel.m must be a number"),
    "table in a vector": ([("pose = [25.0, 3.0, 0.0]", "pose = [25.0, {y = 3.0}, 0.0]")],
                          "goal.pose[1] must be a number"),
    "name with a NUL": ([('name = "paper"', 'name = "pa\\u0000per"')], "name must be printable text"),
    "levels 200000": ([("levels = 20", "levels = 200000")], "flow.levels must be <= 1000"),
    "grid min-max too large": ([("levels = 20", "levels = 40"), ('cruise_speed = 0.5', 'cruise_speed = 0.5\n'
                                                                                      'minmax = "grid"')],
                               "flow.levels = 40 gives levels^2 x controller.horizon = 16000 grid rows, over the "
                               "limit of 10000"),
    "grid filter too large": ([("levels = 20", "levels = 300"), ("[estimator]", '[filter]\nrobust = "grid"\n\n'
                                                                              '[estimator]')],
                              "flow.levels = 300 gives levels^2 x (filter horizon + 1) x barriers = 5940000 terms "
                              "per step, over the limit of 5000000"),
    "radius 1e308": ([("radius = 0.4", "radius = 1e308")], "obstacle[0].radius must not exceed 100000"),
    "heading 1e300": ([("pose = [0.0, 2.0, 0.0]", "pose = [0.0, 2.0, 1e300]")], "start.pose[2] must not exceed 1e+09"),
    "heading 1000": ([("pose = [0.0, 2.0, 0.0]", "pose = [0.0, 2.0, 1000.0]")],
                     "start.pose[2] (heading) must not exceed 100 rad"),
    "horizon 500": ([("horizon = 10", "horizon = 500")], "controller.horizon must be <= 100, got 500"),
    "10000 obstacles": ([("[flow]", OBSTACLES + "\n[flow]")], "obstacle count 10004 exceeds the limit of 100"),
    "dt 1e-7": ([("dt = 0.2", "dt = 1e-7")], "controller.dt must lie in [0.001, 2] s"),
    "substeps 1e8": ([("seed = 0", "seed = 0\nsubsteps = 100000000")], "simulation.substeps must be <= 1000"),
    "plant work": ([("dt = 0.2", "dt = 0.01"), ("seed = 0", "seed = 0\nsubsteps = 1000")],
                   "simulation.substeps x t_max / dt = 9e+06 plant sub-steps exceeds the limit of 1000000"),
    "run length": ([("t_max = 90.0", "t_max = 1e6")], "control steps exceeds the limit of 50000"),
    "positive damping": ([('hull = "circles"\n', 'hull = "circles"\nXu = 50.0\n')], "vessel.Xu must be <= 0"),
    "undamped sway": ([('hull = "circles"\n', 'hull = "circles"\nYv = 0.0\nYvv = 0.0\n')],
                      "vessel.Yv, Yvv are all 0: the sway is undamped"),
    "stiff vessel": ([('hull = "circles"\n', 'hull = "circles"\nIz = 0.001\nNrd = 0.0\nxg = 0.0\n')],
                     "simulation.substeps = 4 is too few"),
    "goal equal to start": ([("pose = [25.0, 3.0, 0.0]", "pose = [0.0, 2.0, 0.0]")],
                            "goal.tolerance = 0.3 is not below the start's distance to the goal"),
    "tolerance 1e9": ([("tolerance = 0.3", "tolerance = 1e9")], "goal.tolerance must not exceed 100000"),
    "tolerance beyond the goal": ([("tolerance = 0.3", "tolerance = 30.0")], "goal.tolerance = 30 is not below"),
    "flow far beyond the thrust": ([("bound = 1.4142135623730951", "bound = 100.0")],
                                   "flow.bound gives a disturbance bound of 100 N, over 10 x the largest thrust"),
    "thrust bound 1e7": ([("u_max = [8.0, 8.0, 8.0]", "u_max = [8.0, 1e7, 8.0]")],
                         "controller.u_max must not exceed 1e+06 N"),
    "border far away": ([("c = 5.0", "c = 1e8")], "border[1].c puts the line 1e+08 m from the origin"),
    "number beyond 1e9": ([('hull = "circles"\n', 'hull = "circles"\nm = 1e12\n')],
                          "vessel.m must not exceed 1e+09 in magnitude"),
    "seed beyond 64 bits": ([("seed = 0", "seed = 99999999999999999999")], "simulation.seed must be <= "),
}


def _scenario(tmp_path, replacements):
    text = GOOD
    for old, new in replacements:
        assert old in text, old
        text = text.replace(old, new, 1)
    path = tmp_path / "bad.toml"
    path.write_text(text, encoding="utf-8")
    return path


def _one_line_exit_2(argv, capsys, needle):
    t0 = time.perf_counter()
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert needle in err, err
    assert time.perf_counter() - t0 < 30.0  # refused up front, no long computation
    return err


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_value_is_one_line_exit_2(case, tmp_path, capsys):
    replacements, needle = CASES[case]
    path = _scenario(tmp_path, replacements)
    _one_line_exit_2(["run", str(path), "--out", str(tmp_path / "out"), "--no-plot"], capsys, needle)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("case", ["undamped sway", "positive damping", "goal equal to start", "horizon 500"])
def test_the_same_checks_hold_from_python(case, tmp_path):
    with pytest.raises(ConfigError, match=re.escape(CASES[case][1])) as err:
        load_scenario(_scenario(tmp_path, CASES[case][0]))
    assert err.value.field.split(".")[0] in ("vessel", "goal", "controller")


# -- files that are not UTF-8 TOML -----------------------------------------------------------------------------
def _files(tmp_path):
    binary = tmp_path / "binary.toml"
    binary.write_bytes(bytes(range(256)) * 4)
    utf16 = tmp_path / "utf16.toml"
    utf16.write_bytes(GOOD.encode("utf-16"))
    latin = tmp_path / "latin1.toml"
    latin.write_bytes(GOOD.replace('name = "paper"', 'name = "Br\u00fccke"').encode("latin-1"))
    big = tmp_path / "big.toml"
    big.write_text(GOOD + "#" * limits.MAX_FILE_BYTES)
    deep = tmp_path / "deep.toml"
    deep.write_text("x = " + "[" * 5000 + "]" * 5000 + "\n")
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    folder = tmp_path / "folder.toml"
    folder.mkdir()
    return {"binary": (binary, "NUL bytes"), "UTF-16": (utf16, "NUL bytes (binary, or UTF-16)"),
            "Latin-1": (latin, "not UTF-8 text"), "over 1 MiB": (big, "over the limit of 1048576 bytes"),
            "deeply nested": (deep, "nested too deeply"), "FIFO": (fifo, "it is a FIFO, not a regular file"),
            "directory": (folder, "it is a directory"), "device": ("/dev/null", "it is a character device")}


@pytest.mark.parametrize("kind", ["binary", "UTF-16", "Latin-1", "over 1 MiB", "deeply nested", "FIFO", "directory",
                                  "device"])
def test_a_file_that_is_not_utf8_toml_is_one_line(kind, tmp_path, capsys):
    path, needle = _files(tmp_path)[kind]
    err = _one_line_exit_2(["run", str(path), "--no-plot", "--out", str(tmp_path / "out")], capsys, needle)
    assert str(path) in err, "the line names the file"
    assert not (tmp_path / "out").exists(), "refused before any output is written"


def test_a_fifo_never_hangs_and_there_is_no_traceback(tmp_path):
    fifo, needle = _files(tmp_path)["FIFO"]
    proc = subprocess.run([sys.executable, "-m", "asv_safety", "run", str(fifo), "--no-plot"],
                          capture_output=True, text=True, timeout=60)  # nobody ever writes to the FIFO
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and needle in proc.stderr


def test_utf8_with_a_byte_order_mark_is_read(tmp_path):
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + GOOD.encode("utf-8"))
    assert load_scenario(path) == load_scenario(CONFIGS / "paper.toml")


# -- output paths -------------------------------------------------------------------------------------------------
def test_out_naming_a_file_is_refused_before_the_simulation(tmp_path, capsys):
    target = tmp_path / "taken"
    target.write_text("keep me")
    t0 = time.perf_counter()
    _one_line_exit_2(["run", str(CONFIGS / "paper.toml"), "--out", str(target)], capsys,
                     "exists and is not a directory")
    assert time.perf_counter() - t0 < 5.0 and target.read_text() == "keep me"
    _one_line_exit_2(["run", str(CONFIGS / "paper.toml"), "--out", str(target / "sub")], capsys, "is not a directory")
    _one_line_exit_2(["compare", str(CONFIGS / "paper.toml"), "--out", str(target)], capsys, "--out")
    _one_line_exit_2(["campaign", str(CONFIGS / "paper.toml"), "--out", str(target)], capsys, "--out")


def test_out_that_cannot_be_written_is_refused(tmp_path, capsys):
    # procfs refuses new files even to root, which permission bits would not
    _one_line_exit_2(["run", str(CONFIGS / "paper.toml"), "--out", "/proc/asv-safety-out"], capsys, "not writable")
    if os.geteuid() != 0:
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        with pytest.raises(ConfigError, match="not writable"):
            check_output_dir(locked / "run")
    link = tmp_path / "dangling"
    link.symlink_to(tmp_path / "nowhere")
    with pytest.raises(ConfigError, match="broken symbolic link"):
        check_output_dir(link)
    assert check_output_dir(tmp_path / "a" / "b") == tmp_path / "a" / "b" and not (tmp_path / "a").exists()


@pytest.mark.parametrize("name, expected", [
    ("../../x", "___.._x"), ("/etc/passwd", "_etc_passwd"), ("..", "__"), (".hidden", "_hidden"),
    ("paper", "paper"), ("Br\u00fccke 2", "Br_cke_2"), ("a" * 150, "a" * 100), ("C:\\temp", "C__temp"),
])
def test_a_scenario_name_is_a_label_never_a_path(name, expected):
    assert safe_file_name(name) == expected
    assert os.sep not in expected and not expected.startswith(".")


def test_default_output_folder_stays_under_results(tmp_path, monkeypatch, capsys):
    text = GOOD.replace('name = "paper"', 'name = "../../escaped"').replace("t_max = 90.0", "t_max = 0.4")
    text = text.replace('mode = "filter"', 'mode = "mpc"')
    (tmp_path / "work").mkdir()
    path = tmp_path / "work" / "esc.toml"
    path.write_text(text)
    monkeypatch.chdir(tmp_path / "work")
    assert main(["run", str(path), "--no-plot"]) == 0
    assert "___.._escaped" in capsys.readouterr().out
    assert (tmp_path / "work" / "results" / "___.._escaped" / "summary.json").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["work"]  # nothing landed outside


# -- physical sanity that warns -----------------------------------------------------------------------------------
def _with_thrust(sc, u_min, u_max, bound):
    return sc.replace(controller=dataclasses.replace(sc.controller, u_min=u_min, u_max=u_max),
                      flow=dataclasses.replace(sc.flow, bound=bound))


def test_weak_thrusters_warn_that_the_robust_set_cannot_be_rejected(paper):
    with pytest.raises(ConfigError, match=r"flow.scale gives a peak force of 1 N, over 10 x the largest thrust"):
        _with_thrust(paper, (-0.01,) * 3, (0.01,) * 3, 0.0001)  # the paper's 1 N field against 0.01 N thrusters
    offset = paper.replace(flow=dataclasses.replace(paper.flow, value=(3.0, 0.0)))
    with pytest.raises(ConfigError, match=r"flow.value gives a peak force of 4 N, over 10 x the largest thrust"):
        _with_thrust(offset, (-0.01,) * 3, (0.01,) * 3, 0.0001)  # an offset larger than the field: its key
    weak = _with_thrust(paper, (-0.5,) * 3, (0.5,) * 3, paper.flow.bound)
    assert limits.robust_authority(weak) is not None
    # the certificate needs a plan that ends at rest: a box the thrusters cannot hold is refused, also as
    # the optimization modes' shielded fallback, with the way out
    with pytest.raises(ConfigError, match="flow.bound exceeds what the thrusters hold at rest at any heading"):
        simulate(weak, mode="filter", t_max=0.2)
    with pytest.raises(ConfigError, match='set controller.fallback = "ladder"'):
        simulate(weak, mode="rmpc-cbf", t_max=0.2)
    weak = weak.replace(controller=dataclasses.replace(weak.controller, fallback="ladder"))
    with pytest.warns(RobustnessWarning, match="the robust modes cannot reject the disturbance set"):
        simulate(weak, mode="rmpc-cbf", t_max=0.2)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RobustnessWarning)
        simulate(weak, mode="mpc", t_max=0.2)  # a non-robust mode does not use the bound
        for name in ("paper", "narrows", "slalom"):
            assert limits.robust_authority(load_scenario(CONFIGS / f"{name}.toml")) is None


def test_robust_authority_against_the_printed_thrust_matrix(paper):
    # paper matrix: f3 pushes surge, f1 sway; astern (180 deg) only u_min[2] = -2 N is available
    lo, hi = (-8.0, -8.0, -2.0), (8.0, 8.0, 8.0)
    limit = limits.ROBUST_MARGIN * 2.0 / np.sqrt(2.0)  # largest bound whose disc fits: rho = bound sqrt(2)
    assert limits.robust_authority(_with_thrust(paper, lo, hi, 0.99 * limit)) is None
    why = limits.robust_authority(_with_thrust(paper, lo, hi, 1.01 * limit))
    assert why is not None and "at 180 deg off the bow" in why and "only 2 N" in why


def test_scenarios_built_in_python_obey_the_limits():
    base = {"start": {"pose": [0.0, 2.0, 0.0]}, "goal": {"pose": [25.0, 3.0, 0.0]}}
    with pytest.raises(ConfigError, match=r"obstacle count 101 exceeds the limit of 100"):
        scenario_from_dict({**base, "obstacle": [{"center": [100.0 + i, 50.0], "radius": 0.1} for i in range(101)]})
    with pytest.raises(ConfigError, match=r"route.corner_points x obstacles = 1664 route corners exceeds the limit "
                                          r"of 800"):
        scenario_from_dict({**base, "route": {"corner_points": 64},
                            "obstacle": [{"center": [100.0 + i, 50.0], "radius": 0.1} for i in range(26)]})
    with pytest.raises(ConfigError, match=r"t_max / controller.dt"):
        simulate(load_scenario(CONFIGS / "paper.toml"), mode="mpc", t_max=1e5)


@pytest.mark.parametrize("argv", [["--t-max", "0.1"], ["--t-max", "1e-9"], ["--set", "simulation.t_max=0.05"]])
def test_a_run_shorter_than_one_control_period_is_refused(argv, tmp_path, capsys):
    assert main(["run", str(CONFIGS / "paper.toml"), "--mode", "mpc", *argv, "--no-plot",
                 "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "shorter than one control period (controller.dt = 0.2 s)" in err
    assert "t_max" in err and not (tmp_path / "o").exists()
