"""Figures drawn from :class:`~asv_safety.simulation.Result` objects only."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.patches import Circle, PathPatch
from matplotlib.path import Path as MplPath

from ._files import publish
from .simulation import Result

if TYPE_CHECKING:
    from .scenario import Scenario

__all__ = ["draw_channel", "draw_waterway", "plot_trajectory", "save_figure"]


def _extent(scenario: Scenario, results: Sequence[Result] = ()) -> tuple[float, float, float, float]:
    pts = [scenario.start.pose[:2], scenario.goal.pose[:2]] + [o.center for o in scenario.obstacles]
    for r in results:
        pts += list(r.x[:, :2])
    if scenario.waterway is not None:
        pts += list(scenario.waterway.exterior)
    arr = np.array(pts)
    (x0, y0), (x1, y1) = arr.min(axis=0) - 1.0, arr.max(axis=0) + 1.0
    # Horizontal borders bound the view in y.
    for b in scenario.borders:
        if b.a == 0.0:
            yb = -b.c / b.b
            y0, y1 = min(y0, yb - 0.5), max(y1, yb + 0.5)
    return x0, x1, y0, y1


def draw_channel(ax: Axes, scenario: Scenario, extent: tuple[float, float, float, float] | None = None,
                 arrows: bool = True) -> tuple[float, float, float, float]:
    """Borders, the waterway, obstacles with their hull-inflated safety circles, flow arrows."""
    x0, x1, y0, y1 = extent if extent is not None else _extent(scenario)
    r_a = scenario.vessel.hull_radius
    draw_waterway(ax, scenario)
    xs = np.linspace(x0, x1, 200)
    for j, b in enumerate(scenario.borders):
        n = np.hypot(b.a, b.b)
        if abs(b.b) > 1e-12:
            ax.plot(xs, -(b.a * xs + b.c) / b.b, color="saddlebrown", lw=2.5, label="border" if j == 0 else None)
            ax.plot(xs, -(b.a * xs + b.c - r_a * n) / b.b, color="saddlebrown", lw=0.8, ls="--",
                    label="border - hull margin" if j == 0 else None)
        else:
            ax.axvline(-b.c / b.a, color="saddlebrown", lw=2.5)
    for i, o in enumerate(scenario.obstacles):
        ax.add_patch(Circle(o.center, o.radius, color="orange", zorder=3, label="obstacle" if i == 0 else None))
        ax.add_patch(Circle(o.center, o.radius + r_a, fill=False, color="darkorange", ls="--", zorder=3,
                            label="safety circle (r + r_a)" if i == 0 else None))
    if arrows and scenario.flow.field != "none":
        gx, gy = np.meshgrid(np.linspace(x0, x1, 40), np.linspace(y0, y1, 9))
        field = scenario.flow_field()
        w = field(np.stack([gx, gy], axis=-1))
        if scenario.water() is not None:
            w[~scenario.water().contains(np.stack([gx, gy], axis=-1))] = np.nan
        ax.quiver(gx, gy, w[..., 0], w[..., 1], color="tab:blue", alpha=0.35, width=0.0015, zorder=1)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("x (north, m)")
    ax.set_ylabel("y (east, m)")
    return x0, x1, y0, y1


def draw_waterway(ax: Axes, scenario: Scenario) -> None:
    """The water polygon (banks and holes filled as land), its hull margin and the centre line.

    Nothing is drawn without a ``[waterway]``. The flow arrows of :func:`draw_channel` show
    the current.
    """
    water = scenario.water()
    if water is None:
        return
    rings = [water.polygon.exterior, *water.polygon.interiors]
    verts = np.concatenate([np.asarray(r.coords) for r in rings])
    codes = np.concatenate([[MplPath.MOVETO] + [MplPath.LINETO] * (len(r.coords) - 2) + [MplPath.CLOSEPOLY]
                            for r in rings])
    ax.add_patch(PathPatch(MplPath(verts, codes), facecolor="#e8f2fb", edgecolor="saddlebrown", lw=2.0, zorder=0,
                           label="water (banks, piers)"))
    margin = water.polygon.buffer(-scenario.vessel.hull_radius)
    margin_rings = [r for part in getattr(margin, "geoms", [margin]) for r in [part.exterior, *part.interiors]]
    for k, ring in enumerate(margin_rings):
        xy = np.asarray(ring.coords)
        ax.plot(xy[:, 0], xy[:, 1], color="saddlebrown", lw=0.8, ls="--",
                label="bank - hull margin" if k == 0 else None)
    line = water.centerline().vertices
    ax.plot(line[:, 0], line[:, 1], color="tab:blue", lw=0.8, ls="-.", alpha=0.6, label="centre line")


def save_figure(fig: Figure, path: str | Path, dpi: int = 130) -> None:
    """Save atomically (temporary file, then rename).

    Figures are made with :class:`matplotlib.figure.Figure`, not pyplot, so the library
    neither switches the user's backend nor keeps figures alive in pyplot's registry.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=path.suffix)
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=dpi, bbox_inches="tight")
        publish(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)


def plot_trajectory(result: Result, path: str | Path | None = None) -> Figure:
    """Channel, obstacles, flow, the planned route and the path taken."""
    sc = result.scenario
    ext = _extent(sc, [result])
    width = max(6.0, min(18.0, 0.55 * (ext[1] - ext[0])))
    fig = Figure(figsize=(width, max(3.0, width * (ext[3] - ext[2]) / (ext[1] - ext[0]) + 1.0)))
    ax = fig.subplots()
    draw_channel(ax, sc, ext)
    if result.route is not None:
        wp = result.route.waypoints
        ax.plot(wp[:, 0], wp[:, 1], color="gray", ls=":", lw=1.5, marker=".", label="planned route")
    ax.plot(result.x[:, 0], result.x[:, 1], color="tab:green", lw=2, label=f"{result.mode} (true)")
    ax.plot(*sc.start.pose[:2], "ks", label="start")
    ax.plot(*sc.goal.pose[:2], "k*", ms=12, label="goal")
    s = result.summary()
    ax.set_title(f"{sc.name} / {result.mode}: safe={s['safe']}, reached={s['reached_goal']}, "
                 f"min h_o={s['min_h_obstacle'] if s['min_h_obstacle'] is None else round(s['min_h_obstacle'], 3)}, "
                 f"min h_b={s['min_h_border'] if s['min_h_border'] is None else round(s['min_h_border'], 3)}")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.18), ncol=4, fontsize=8)
    if path is not None:
        save_figure(fig, path)
    return fig


_COLORS = {"mpc": "tab:gray", "mpc-cbf": "tab:red", "rmpc-hard": "tab:purple", "rmpc-cbf": "tab:green",
           "filter": "tab:blue"}


def _tightest(results: Sequence[Result]) -> np.ndarray:
    """Position of the smallest barrier value over every run (where the inset zooms in)."""
    best, where = np.inf, results[0].x[0, :2]
    for r in results:
        if r.h.size:
            k = int(np.argmin(np.min(r.h, axis=1)))
            if r.h[k].min() < best:
                best, where = r.h[k].min(), r.x[k, :2]
    return where


def plot_comparison(results: Sequence[Result], path: str | Path | None = None, zoom: float = 1.6) -> Figure:
    """Overlay of the true trajectories on the channel, with an inset on the tightest passage."""
    sc = results[0].scenario
    ext = _extent(sc, results)
    width = max(8.0, min(18.0, 0.6 * (ext[1] - ext[0])))
    fig = Figure(figsize=(width, max(3.5, width * (ext[3] - ext[2]) / (ext[1] - ext[0]) + 1.5)))
    ax = fig.subplots()
    draw_channel(ax, sc, ext)
    for r in results:
        ax.plot(r.x[:, 0], r.x[:, 1], color=_COLORS.get(r.mode), lw=1.8, label=r.mode)
    ax.plot(*sc.start.pose[:2], "ks")
    ax.plot(*sc.goal.pose[:2], "k*", ms=12)
    c = _tightest(results)
    inset = ax.inset_axes((0.62, 1.08, 0.36, 0.9))
    draw_channel(inset, sc, (c[0] - zoom, c[0] + zoom, c[1] - 0.6 * zoom, c[1] + 0.6 * zoom), arrows=False)
    for r in results:
        inset.plot(r.x[:, 0], r.x[:, 1], color=_COLORS.get(r.mode), lw=1.5)
    inset.set_title("tightest passage", fontsize=8)
    inset.tick_params(labelsize=7)
    inset.set_xlabel("")
    inset.set_ylabel("")
    ax.indicate_inset_zoom(inset, edgecolor="black")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.18), ncol=6, fontsize=8)
    ax.set_title(f"{sc.name}: true trajectories")
    if path is not None:
        save_figure(fig, path)
    return fig


def plot_speed_thrust(results: Sequence[Result], path: str | Path | None = None) -> Figure:
    """Speed over time and the three thrusts over time for each mode (the paper's Fig. 6)."""
    fig = Figure(figsize=(10, 9))
    axes = fig.subplots(4, 1, sharex=True)
    for r in results:
        col = _COLORS.get(r.mode)
        axes[0].plot(r.t, np.hypot(r.x[:, 3], r.x[:, 4]), color=col, label=r.mode)
        for j in range(3):
            axes[j + 1].step(r.t[: r.steps], r.F[:, j], where="post", color=col, lw=1.0)
    axes[0].set_ylabel("speed (m/s)")
    for j in range(3):
        axes[j + 1].set_ylabel(f"f{j + 1} (N)")
    axes[-1].set_xlabel("t (s)")
    axes[0].legend(ncol=5, fontsize=8)
    for a in axes:
        a.grid(alpha=0.3)
    if path is not None:
        save_figure(fig, path)
    return fig
