"""Figures and the animation: what a reader of the paper expects to find on them."""

from __future__ import annotations

import subprocess
import sys
import warnings

import numpy as np
import pytest
from matplotlib.colors import to_rgba
from matplotlib.patches import Polygon
from matplotlib.quiver import QuiverKey

from asv_safety import FallbackWarning, simulate
from asv_safety.animation import _frames, animate, mp4_available
from asv_safety.errors import ConfigError
from asv_safety.plotting import MODE_COLORS, hull_polygon, plot_comparison, plot_speed_thrust, plot_trajectory


@pytest.fixture(scope="module")
def runs(paper):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FallbackWarning)
        # the filter first changes the nominal's input at 17 s
        return [simulate(paper, mode="filter", t_max=21.0), simulate(paper, mode="mpc-cbf", t_max=11.0)]


def _lines(ax, needle):
    return [ln for ln in ax.get_lines() if needle in str(ln.get_label())]


def test_trajectory_figure_has_everything(runs):
    r = runs[0]
    fig = plot_trajectory(r)
    ax, axc = fig.axes
    true, est = _lines(ax, "(true)"), _lines(ax, "(estimated)")
    assert len(true) == 1 and len(est) == 1
    np.testing.assert_array_equal(est[0].get_xydata(), r.x_hat[:, :2])  # the estimated path, not the true one
    assert to_rgba(true[0].get_color()) == to_rgba(MODE_COLORS["filter"])
    keys = [a for a in ax.get_children() if isinstance(a, QuiverKey)]
    assert len(keys) == 1 and keys[0].text.get_text() == "flow 1 N"
    # a hull rectangle (length x beam) every 5 s, and a time label beside each
    hulls = [p for p in ax.patches if isinstance(p, Polygon) and len(p.get_xy()) == 5]
    assert len(hulls) == 5
    v = r.scenario.vessel
    np.testing.assert_allclose(hulls[1].get_xy()[:4], hull_polygon(*r.x[25, :3], v.length, v.beam))
    assert {t.get_text() for t in ax.texts} >= {"0 s", "5 s", "10 s", "15 s", "20 s"}
    modified = _lines(ax, "filter modified the input")
    assert len(modified) == 1 and len(modified[0].get_xdata()) == int(r.step_flags()["modified"].sum()) > 0
    assert axc.get_ylabel() == "least clearance (m)"
    panel = _lines(axc, "to obstacles")[0]
    np.testing.assert_allclose(panel.get_ydata(), r.clearance[:, r.is_obstacle].min(axis=1))
    assert r.summary()["outcome"].upper() in ax.get_title().upper()


def test_fallback_markers(paper):
    import casadi as ca

    from asv_safety import make_controller

    ctrl = make_controller(paper, "mpc")
    real, calls = ctrl.problem.solver, {"n": 0}

    def solver(**kwargs):
        calls["n"] += 1
        sol = real(**kwargs)
        return {**sol, "x": ca.DM.nan(sol["x"].shape[0], 1)} if calls["n"] in (4, 5) else sol

    solver.stats = real.stats
    ctrl.problem.solver = solver
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FallbackWarning)
        r = simulate(paper, controller=ctrl, t_max=1.0)
    fig = plot_trajectory(r)
    marks = _lines(fig.axes[0], "fallback")
    assert len(marks) == 1 and len(marks[0].get_xdata()) == r.summary()["fallbacks"] == 1


def test_one_colour_per_mode_in_every_figure(runs):
    cmp = plot_comparison(runs)
    speed = plot_speed_thrust(runs)
    for r in runs:
        want = to_rgba(MODE_COLORS[r.mode])
        assert to_rgba(_lines(plot_trajectory(r).axes[0], "(true)")[0].get_color()) == want
        assert to_rgba(_lines(cmp.axes[0], r.mode)[0].get_color()) == want
        assert to_rgba(_lines(speed.axes[0], r.mode)[0].get_color()) == want


def test_comparison_zoom_is_labelled_and_fills_the_figure(runs):
    fig = plot_comparison(runs)
    fig.canvas.draw()
    assert len(fig.axes) == 3
    ax, zoom, clear = fig.axes
    assert zoom.get_xlabel() and zoom.get_ylabel() and "tightest passage" in zoom.get_title()
    assert clear.get_ylabel() == "least clearance (m)" and clear.get_xlabel() == "t (s)"
    boxes = [a.get_position() for a in fig.axes]
    for b in boxes:  # every panel inside the figure, none on top of another
        assert 0.0 <= b.x0 < b.x1 <= 1.0 and 0.0 <= b.y0 < b.y1 <= 1.0
    assert boxes[1].y1 <= boxes[0].y0 and boxes[2].y1 <= boxes[0].y0 and boxes[1].x1 <= boxes[2].x0
    # the lower row spans the figure's width: no empty corner
    assert boxes[2].x1 - boxes[1].x0 > 0.8 * (boxes[0].x1 - boxes[0].x0)


def test_animation_gif_moves_the_hull(runs, tmp_path):
    from PIL import Image

    r = runs[1]
    out = r.animate(tmp_path / "run.gif", max_frames=12)
    with Image.open(out) as im:
        assert im.n_frames == len(_frames(len(r.t), 12))
        im.seek(0)
        first = np.asarray(im.convert("RGB")).copy()
        im.seek(im.n_frames - 1)
        last = np.asarray(im.convert("RGB")).copy()
    assert first.shape == last.shape and np.mean(first != last) > 0.001
    assert list(_frames(56, 12)) == [0, 5, 10, 15, 20, 25, 30, 35, 40, 45, 50, 55]


def test_animation_formats(runs, tmp_path):
    with pytest.raises(ConfigError, match="a .gif or an .mp4"):
        animate(runs[0], tmp_path / "run.avi")
    if not mp4_available():
        with pytest.raises(ConfigError, match="needs ffmpeg"):
            animate(runs[0], tmp_path / "run.mp4")
    else:
        out = animate(runs[0], tmp_path / "run.mp4", max_frames=5)
        assert out.stat().st_size > 1000


def test_figures_never_load_pyplot(tmp_path):
    from .conftest import ROOT

    code = ("import sys; from asv_safety import load_scenario, simulate; "
            f"r = simulate(load_scenario({str(ROOT / 'configs' / 'paper.toml')!r}), mode='mpc', t_max=0.4); "
            f"r.plot(); r.animate({str(tmp_path / 'probe.gif')!r}); print('matplotlib.pyplot' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
