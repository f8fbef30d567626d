"""An animation of a run: the hull moving through the channel, with the flow and the predicted plan.

A GIF is written with pillow (a dependency of matplotlib), an MP4 with ffmpeg when it is on
the ``PATH`` (raw frames piped to it). Like every figure of the library, the frames are drawn on a
:class:`matplotlib.figure.Figure`, never through pyplot, so this works headless.
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ._files import publish
from .errors import ConfigError
from .model import CyberShipII
from .plotting import bow_polygon, channel_extent, color_of, draw_channel, draw_hull, hull_polygon

if TYPE_CHECKING:
    from .result import Result

__all__ = ["animate", "default_animation_name", "mp4_available"]


def mp4_available() -> bool:
    """Ffmpeg is on the ``PATH`` (MP4 can be written)."""
    return shutil.which("ffmpeg") is not None


def default_animation_name() -> str:
    """``animation.mp4`` when ffmpeg is present, else ``animation.gif``."""
    return "animation.mp4" if mp4_available() else "animation.gif"


def _check_target(path: Path) -> None:
    suffix = path.suffix.lower()
    if suffix == ".mp4" and not mp4_available():
        raise ConfigError(f"{path}: writing MP4 needs ffmpeg on the PATH; ask for a .gif instead")
    if suffix not in (".gif", ".mp4"):
        raise ConfigError(f"{path}: an animation is a .gif or an .mp4 file, got {suffix or 'no suffix'!r}")


def _frames(n_instants: int, max_frames: int) -> np.ndarray:
    """Instants shown: every ``stride``-th, the last always included."""
    stride = max(1, math.ceil(n_instants / max_frames))
    ks = np.arange(0, n_instants, stride)
    return ks if ks[-1] == n_instants - 1 else np.append(ks, n_instants - 1)


def _write_gif(frames: list[np.ndarray], path: Path, fps: int) -> None:
    from PIL import Image

    images = [Image.fromarray(f[..., :3]) for f in frames]
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".gif")
    os.close(fd)
    try:
        images[0].save(tmp, save_all=True, append_images=images[1:], duration=int(round(1000 / fps)), loop=0)
        publish(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)


def _write_mp4(frames: list[np.ndarray], path: Path, fps: int) -> None:
    h, w = frames[0].shape[:2]
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".mp4")
    os.close(fd)
    # even sizes for yuv420p; raw RGBA frames on stdin
    cmd = [shutil.which("ffmpeg") or "ffmpeg", "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgba",
           "-s", f"{w}x{h}", "-r", str(fps), "-i", "-", "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2",
           "-pix_fmt", "yuv420p", "-vcodec", "libx264", tmp]
    try:
        proc = subprocess.run(cmd, input=b"".join(np.ascontiguousarray(f).tobytes() for f in frames),
                              capture_output=True, check=False)
        if proc.returncode != 0:
            raise ConfigError(f"ffmpeg could not write {path}: {proc.stderr.decode(errors='replace').strip()}")
        publish(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)


def animate(result: Result, path: str | Path, *, fps: int = 10, max_frames: int = 150, dpi: int = 80) -> Path:
    """Write an animation of ``result`` to ``path`` (``.gif`` or ``.mp4``).

    Each frame shows the channel and the flow arrows, the path so far, the hull rectangle at
    its true pose, and the plan the controller committed to at that step: ``StepInfo.plan_u``
    rolled out from the estimate under the flow estimate (``StepInfo.plan_x`` without inputs).
    The still parts are drawn once; each frame redraws only the moving ones.

    Parameters
    ----------
    result : Result
    path : str or Path
        ``.gif`` (pillow) or ``.mp4`` (needs ffmpeg).
    fps : int
        Frames per second of the file.
    max_frames : int
        At most this many frames: every ``ceil((K+1) / max_frames)``-th instant is shown.
    dpi : int

    Returns
    -------
    Path
        The file written.

    Raises
    ------
    ConfigError
        For another suffix, or an MP4 without ffmpeg.
    """
    path = Path(path)
    _check_target(path)
    fig, moving, update = _scene(result, dpi)
    canvas = FigureCanvasAgg(fig)
    for artist in moving:
        artist.set_animated(True)
    canvas.draw()
    background = canvas.copy_from_bbox(fig.bbox)
    frames = []
    for k in _frames(len(result.t), max_frames):
        canvas.restore_region(background)
        update(int(k))
        for artist in moving:
            fig.draw_artist(artist)
        frames.append(np.asarray(canvas.buffer_rgba()).copy())
    path.parent.mkdir(parents=True, exist_ok=True)
    (_write_gif if path.suffix.lower() == ".gif" else _write_mp4)(frames, path, fps)
    return path


def _scene(result: Result, dpi: int) -> tuple[Figure, list[Any], Any]:
    """The figure, its moving artists and the function that moves them to instant ``k``."""
    sc, v = result.scenario, result.scenario.vessel
    ext = channel_extent(sc, [result])
    width = max(7.0, min(14.0, 0.5 * (ext[1] - ext[0])))
    fig = Figure(figsize=(width, width * (ext[3] - ext[2]) / (ext[1] - ext[0]) + 1.8), dpi=dpi,
                 layout="constrained")
    ax = fig.subplots()
    draw_channel(ax, sc, ext)
    color = color_of(result)
    if result.route is not None:
        ax.plot(result.route.waypoints[:, 0], result.route.waypoints[:, 1], color="gray", ls=":", lw=1.0)
    ax.plot(*sc.goal.pose[:2], "k*", ms=12)
    (trail,) = ax.plot([], [], color=color, lw=2, label=f"{result.name} (true)")
    (plan,) = ax.plot([], [], color="black", lw=1.0, ls="--", marker=".", ms=3, label="predicted plan")
    body, bow = draw_hull(ax, result.x[0], v.length, v.beam, color, alpha=1.0)
    text = ax.text(0.01, 1.02, "", transform=ax.transAxes, fontsize=9)
    ax.legend(handles=[trail, plan], loc="upper center", bbox_to_anchor=(0.5, -0.18), ncol=2, fontsize=8)
    clearance = np.column_stack([np.asarray(result.clearance), result.traffic_clearance])
    predicted = _predictions(result)
    poses = result.traffic_poses()
    others = [draw_hull(ax, poses[0, j, 0:3], tv.length, tv.beam, "dimgray", alpha=0.9)
              for j, tv in enumerate(sc.traffic)]

    def update(k: int) -> None:
        x = result.x[k]
        trail.set_data(result.x[: k + 1, 0], result.x[: k + 1, 1])
        body.set_xy(hull_polygon(x[0], x[1], x[2], v.length, v.beam))
        bow.set_xy(bow_polygon(x[0], x[1], x[2], v.length, v.beam))
        for (t_body, t_bow), tv, q in zip(others, sc.traffic, poses[k], strict=True):
            t_body.set_xy(hull_polygon(q[0], q[1], q[2], tv.length, tv.beam))
            t_bow.set_xy(bow_polygon(q[0], q[1], q[2], tv.length, tv.beam))
        info = result.infos[k] if k < result.steps else None
        px = predicted(k)
        plan.set_data(([], []) if px is None else (px[:, 0], px[:, 1]))
        note = "" if info is None or info.fallback is None else f", fallback: {info.fallback.rung}"
        text.set_text(f"{sc.name} / {result.name}   t = {result.t[k]:5.1f} s   least clearance "
                      f"{np.min(clearance[k], initial=np.inf):.2f} m{note}")

    return fig, [trail, plan, body, bow, text, *[a for pair in others for a in pair]], update


def _predictions(result: Result) -> Any:
    """``k -> (M, 6)``: the committed input sequence of step ``k`` rolled out from the estimate with the
    flow estimate (for ``filter`` the certified plan), or the step's ``plan_x`` when it has no inputs.
    """
    model = CyberShipII(result.scenario.vessel)

    def predicted(k: int) -> np.ndarray | None:
        if k >= result.steps:
            return None
        info = result.infos[k]
        if info.plan_u is None or not len(info.plan_u):
            return info.plan_x
        xs = [result.x_hat[k]]
        for u in info.plan_u:
            xs.append(model.step(xs[-1], u, result.w_hat[k], result.dt))
        return np.array(xs)

    return predicted
