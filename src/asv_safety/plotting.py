"""Figures drawn from :class:`~asv_safety.result.Result` objects only.

Figures are made with :class:`matplotlib.figure.Figure`, never pyplot, so the library
neither switches the user's backend nor keeps figures alive in pyplot's registry.
Every figure colours a mode with :data:`MODE_COLORS` and marks steps with
:data:`STEP_MARKERS`, so one colour means one mode everywhere.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.patches import Circle, PathPatch, Polygon
from matplotlib.path import Path as MplPath

from ._files import publish
from .hull import vessel_hull

if TYPE_CHECKING:
    from .result import Result
    from .scenario import Scenario

__all__ = ["MODE_COLORS", "STEP_MARKERS", "bow_polygon", "channel_extent", "color_of", "draw_channel", "draw_hull",
           "draw_waterway", "hull_polygon", "plot_comparison", "plot_speed_thrust", "plot_trajectory", "save_figure"]

MODE_COLORS = {"mpc": "tab:gray", "mpc-cbf": "tab:red", "rmpc-hard": "tab:purple", "rmpc-cbf": "tab:green",
               "filter": "tab:blue"}
"""The colour of each mode, in every figure."""
_EXTRA_COLORS = ("tab:orange", "tab:brown", "tab:pink", "tab:olive", "tab:cyan")

STEP_MARKERS = {
    "modified": {"marker": "o", "color": "tab:cyan", "ms": 3, "ls": "none", "label": "filter modified the input"},
    "slack": {"marker": "D", "color": "gold", "ms": 5, "ls": "none", "mec": "black", "mew": 0.5,
              "label": "slack used"},
    "fallback": {"marker": "X", "color": "black", "ms": 7, "ls": "none", "label": "fallback"},
}
"""How steps are marked on a path (:meth:`~asv_safety.result.Result.step_flags`): the filter changed
the input, a constraint slack was used, a fallback was applied."""

FLOW_ARROW_M_PER_N = 0.6
"""Flow arrows are drawn this many metres long per newton (the quiver key states it)."""


def color_of(result: Result, index: int = 0) -> str:
    """The mode's colour; a run labelled differently from its mode (a variant) gets another one."""
    if not result.label or result.label == result.mode:
        return MODE_COLORS.get(result.mode, _EXTRA_COLORS[index % len(_EXTRA_COLORS)])
    return _EXTRA_COLORS[index % len(_EXTRA_COLORS)]


def channel_extent(scenario: Scenario, results: Sequence[Result] = ()) -> tuple[float, float, float, float]:
    """The view ``(x0, x1, y0, y1)``: start, goal, obstacles, every path, the waterway's banks and the
    horizontal borders.
    """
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
                 arrows: bool = True) -> Any:
    """Borders, the waterway, obstacles with their hull-inflated safety circles, flow arrows with a key
    in newtons (none on land).

    Returns
    -------
    matplotlib.quiver.Quiver or None
        The flow arrows (``None`` without them).
    """
    x0, x1, y0, y1 = extent if extent is not None else channel_extent(scenario)
    r_a = vessel_hull(scenario.vessel).radius  # the hull's reach across its heading (its circle, or one of its circles)
    draw_waterway(ax, scenario)
    xs = np.linspace(x0, x1, 200)
    for j, b in enumerate(scenario.borders):
        n = np.hypot(b.a, b.b)
        if abs(b.b) > 1e-12:
            ax.plot(xs, -(b.a * xs + b.c) / b.b, color="saddlebrown", lw=2.5, label="bank" if j == 0 else None)
            ax.plot(xs, -(b.a * xs + b.c - r_a * n) / b.b, color="saddlebrown", lw=0.8, ls="--",
                    label="bank - hull radius" if j == 0 else None)
        else:
            ax.axvline(-b.c / b.a, color="saddlebrown", lw=2.5)
    for i, o in enumerate(scenario.obstacles):
        ax.add_patch(Circle(o.center, o.radius, color="orange", zorder=3, label="obstacle" if i == 0 else None))
        ax.add_patch(Circle(o.center, o.radius + r_a, fill=False, color="darkorange", ls="--", zorder=3,
                            label="obstacle + hull radius" if i == 0 else None))
    quiver = None
    if arrows and scenario.flow.field != "none":
        nx = int(np.clip((x1 - x0) / 0.8, 8, 40))
        gx, gy = np.meshgrid(np.linspace(x0, x1, nx), np.linspace(y0, y1, max(3, int((y1 - y0) / 0.8))))
        grid = np.stack([gx, gy], axis=-1)
        w = scenario.flow_field()(grid)
        if scenario.water() is not None:  # no arrows on land
            w[~scenario.water().contains(grid)] = np.nan
        quiver = ax.quiver(gx, gy, w[..., 0], w[..., 1], color="tab:blue", alpha=0.35, width=0.0015, zorder=1,
                           angles="xy", scale_units="xy", scale=1.0 / FLOW_ARROW_M_PER_N)
        ax.quiverkey(quiver, 0.92, 1.02, 1.0, "flow 1 N", labelpos="W", coordinates="axes", fontproperties={"size": 8})
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("x (north, m)")
    ax.set_ylabel("y (east, m)")
    return quiver


def hull_polygon(x: float, y: float, psi: float, length: float, beam: float) -> np.ndarray:
    """Corners of the hull rectangle (``length`` x ``beam``) at pose ``(x, y, psi)``, shape (4, 2)."""
    c, s = np.cos(psi), np.sin(psi)
    local = np.array([[0.5, 0.5], [0.5, -0.5], [-0.5, -0.5], [-0.5, 0.5]]) * [length, beam]
    return local @ np.array([[c, s], [-s, c]]) + [x, y]


def bow_polygon(x: float, y: float, psi: float, length: float, beam: float) -> np.ndarray:
    """A triangle in the front of the hull pointing along the heading, shape (3, 2)."""
    c, s = np.cos(psi), np.sin(psi)
    local = np.array([[0.5 * length, 0.0], [0.2 * length, 0.4 * beam], [0.2 * length, -0.4 * beam]])
    return local @ np.array([[c, s], [-s, c]]) + [x, y]


def draw_hull(ax: Axes, pose: Sequence[float], length: float, beam: float, color: str, alpha: float = 0.8
              ) -> tuple[Polygon, Polygon]:
    """The hull rectangle and a bow triangle (its heading) at ``pose = (x, y, psi)``."""
    x, y, psi = (float(v) for v in pose[:3])
    body = Polygon(hull_polygon(x, y, psi, length, beam), closed=True, fill=False, ec=color, lw=1.0, alpha=alpha,
                   zorder=4)
    tip = Polygon(bow_polygon(x, y, psi, length, beam), closed=True, color=color, alpha=alpha, zorder=4)
    ax.add_patch(body)
    ax.add_patch(tip)
    return body, tip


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
    margin = water.polygon.buffer(-vessel_hull(scenario.vessel).radius)
    margin_rings = [r for part in getattr(margin, "geoms", [margin]) for r in [part.exterior, *part.interiors]]
    for k, ring in enumerate(margin_rings):
        xy = np.asarray(ring.coords)
        ax.plot(xy[:, 0], xy[:, 1], color="saddlebrown", lw=0.8, ls="--",
                label="bank - hull margin" if k == 0 else None)
    line = water.centerline().vertices
    ax.plot(line[:, 0], line[:, 1], color="tab:blue", lw=0.8, ls="-.", alpha=0.6, label="centre line")


def save_figure(fig: Figure, path: str | Path, dpi: int = 130) -> None:
    """Save atomically (temporary file, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=path.suffix)
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=dpi, bbox_inches="tight")
        publish(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)


def _tick_step(t_final: float) -> float:
    return 5.0 if t_final <= 45.0 else 10.0


def _draw_run(ax: Axes, result: Result, color: str) -> None:
    """True and estimated paths, hulls and time labels at regular times, step markers."""
    ax.plot(result.x[:, 0], result.x[:, 1], color=color, lw=2, label=f"{result.name} (true)", zorder=5)
    ax.plot(result.x_hat[:, 0], result.x_hat[:, 1], color=color, lw=0.9, ls="--", alpha=0.8,
            label=f"{result.name} (estimated)", zorder=5)
    v = result.scenario.vessel
    every = _tick_step(float(result.t[-1]))
    for k in np.flatnonzero(np.isclose(np.mod(result.t + 1e-9, every), 0.0, atol=1e-6)):
        draw_hull(ax, result.x[k], v.length, v.beam, color)
        ax.annotate(f"{result.t[k]:g} s", result.x[k, :2], xytext=(0, 7), textcoords="offset points", fontsize=7,
                    ha="center", color="black", zorder=6)
    for name, mask in result.step_flags().items():
        k = np.flatnonzero(mask)
        if k.size:
            ax.plot(result.x[k, 0], result.x[k, 1], zorder=6, **STEP_MARKERS[name])


def _draw_traffic(ax: Axes, result: Result) -> None:
    """Every traffic vessel's track, and its hull at the times our hull is drawn."""
    P = result.traffic_poses()
    every = _tick_step(float(result.t[-1]))
    ticks = np.flatnonzero(np.isclose(np.mod(result.t + 1e-9, every), 0.0, atol=1e-6))
    for j, tv in enumerate(result.scenario.traffic):
        ax.plot(P[:, j, 0], P[:, j, 1], color="dimgray", lw=1.0, ls="-.", label=f"{tv.name} (traffic)", zorder=4)
        for k in ticks:
            draw_hull(ax, P[k, j, 0:3], tv.length, tv.beam, "dimgray", alpha=0.6)


def _draw_clearance(ax: Axes, results: Sequence[Result], split: bool) -> None:
    """Least hull clearance (m) over time: to obstacles and to banks (``split``), or to anything."""
    for i, r in enumerate(results):
        c = np.asarray(r.clearance)
        color = color_of(r, i)
        if split:
            if r.is_obstacle.any():
                ax.plot(r.t, c[:, r.is_obstacle].min(axis=1), color=color, lw=1.5, label="to obstacles")
            if (~r.is_obstacle).any():
                ax.plot(r.t, c[:, ~r.is_obstacle].min(axis=1), color=color, lw=1.2, ls=":", label="to banks")
            if r.traffic_clearance.size:
                ax.plot(r.t, r.traffic_clearance.min(axis=1), color=color, lw=1.2, ls="-.", label="to traffic")
        elif c.size:
            ax.plot(r.t, c.min(axis=1), color=color, lw=1.3, label=r.name)
    ax.axhline(0.0, color="black", lw=0.8)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("least clearance (m)")
    ax.grid(alpha=0.3)


def _map_size(ext: tuple[float, float, float, float], width: float) -> float:
    return width * (ext[3] - ext[2]) / (ext[1] - ext[0])


def plot_trajectory(result: Result, path: str | Path | None = None) -> Figure:
    """Channel, flow, the planned route, the true and estimated paths with hulls, time labels and
    step markers, and the least clearance over time.
    """
    sc = result.scenario
    ext = channel_extent(sc, [result])
    width = max(7.0, min(18.0, 0.55 * (ext[1] - ext[0])))
    map_h = _map_size(ext, width)
    fig = Figure(figsize=(width, map_h + 4.2), layout="constrained")
    ax, axc = fig.subplots(2, 1, height_ratios=[max(map_h, 1.5), 2.0])
    color = color_of(result)
    draw_channel(ax, sc, ext)
    if result.route is not None:
        wp = result.route.waypoints
        ax.plot(wp[:, 0], wp[:, 1], color="gray", ls=":", lw=1.2, marker=".", label="planned route")
    _draw_run(ax, result, color)
    _draw_traffic(ax, result)
    ax.plot(*sc.start.pose[:2], "ks", label="start")
    ax.plot(*sc.goal.pose[:2], "k*", ms=12, label="goal")
    ax.set_title(result.title(), fontsize=10)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.25), ncol=5, fontsize=8)
    _draw_clearance(axc, [result], split=True)
    for name, mask in result.step_flags().items():
        k = np.flatnonzero(mask)
        if k.size and name != "modified":
            axc.plot(result.t[k], np.asarray(result.clearance)[k].min(axis=1), **STEP_MARKERS[name])
    axc.legend(fontsize=8, loc="upper right")
    if path is not None:
        save_figure(fig, path)
    return fig


def _tightest(results: Sequence[Result]) -> tuple[np.ndarray, Result, int]:
    """Where the least clearance over every run occurs: position, run and instant."""
    best, where = np.inf, (results[0].x[0, :2], results[0], 0)
    for r in results:
        c = np.asarray(r.clearance)
        if c.size:
            k = int(np.argmin(c.min(axis=1)))
            if c[k].min() < best:
                best, where = c[k].min(), (r.x[k, :2], r, k)
    return where


def plot_comparison(results: Sequence[Result], path: str | Path | None = None, zoom: float = 1.6) -> Figure:
    """The true trajectories on the channel; below, a zoom on the tightest passage and the least
    clearance of each run over time.
    """
    sc = results[0].scenario
    ext = channel_extent(sc, results)
    width = max(9.0, min(18.0, 0.6 * (ext[1] - ext[0])))
    map_h = _map_size(ext, width)
    fig = Figure(figsize=(width, map_h + 5.0), layout="constrained")
    axes = fig.subplot_mosaic([["map", "map"], ["zoom", "clearance"]], height_ratios=[max(map_h, 1.5), 3.2])
    ax, inset, axc = axes["map"], axes["zoom"], axes["clearance"]
    draw_channel(ax, sc, ext)
    for i, r in enumerate(results):
        ax.plot(r.x[:, 0], r.x[:, 1], color=color_of(r, i), lw=1.8, label=r.name)
        k = np.flatnonzero(r.step_flags()["fallback"])
        if k.size:
            ax.plot(r.x[k, 0], r.x[k, 1], **{**STEP_MARKERS["fallback"], "label": None})
    ax.plot(*sc.start.pose[:2], "ks", label="start")
    ax.plot(*sc.goal.pose[:2], "k*", ms=12, label="goal")
    c, r_min, k_min = _tightest(results)
    zoom_ext = (c[0] - zoom, c[0] + zoom, c[1] - 0.6 * zoom, c[1] + 0.6 * zoom)
    draw_channel(inset, sc, zoom_ext, arrows=False)
    for i, r in enumerate(results):
        inset.plot(r.x[:, 0], r.x[:, 1], color=color_of(r, i), lw=1.5)
        k = int(np.argmin(np.abs(r.t - r_min.t[k_min])))
        draw_hull(inset, r.x[k], sc.vessel.length, sc.vessel.beam, color_of(r, i))
    inset.set_title(f"tightest passage: {r_min.name} at t = {r_min.t[k_min]:.1f} s "
                    f"(hulls of every run at that time)", fontsize=9)
    ax.indicate_inset((zoom_ext[0], zoom_ext[2], 2 * zoom, 1.2 * zoom), edgecolor="black")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.22), ncol=7, fontsize=8)
    ax.set_title(f"{sc.name}: true trajectories", fontsize=10)
    _draw_clearance(axc, results, split=False)
    axc.legend(fontsize=8)
    if path is not None:
        save_figure(fig, path)
    return fig


def plot_speed_thrust(results: Sequence[Result], path: str | Path | None = None) -> Figure:
    """Speed over time and the three thrusts over time for each mode (the paper's Fig. 6)."""
    fig = Figure(figsize=(10, 9), layout="constrained")
    axes = fig.subplots(4, 1, sharex=True)
    for i, r in enumerate(results):
        col = color_of(r, i)
        axes[0].plot(r.t, np.hypot(r.x[:, 3], r.x[:, 4]), color=col, label=r.name)
        for j in range(3):
            axes[j + 1].step(r.t[: r.steps], r.F[:, j], where="post", color=col, lw=1.0)
    axes[0].set_ylabel("speed (m/s)")
    for j in range(3):
        axes[j + 1].set_ylabel(f"f{j + 1} (N)")
    axes[-1].set_xlabel("t (s)")
    axes[0].legend(ncol=6, fontsize=8)
    for a in axes:
        a.grid(alpha=0.3)
    if path is not None:
        save_figure(fig, path)
    return fig
