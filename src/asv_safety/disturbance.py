r"""Flow force fields and the quantized disturbance set.

A flow field maps an earth-frame position to an earth-frame force
:math:`w = [w_x, w_y]` (N). The paper's field is

.. math::

    w_x = \sin(x + y), \qquad w_y = \sin(x - y),

i.e. magnitude :math:`\sqrt{\sin^2(x+y) + \sin^2(x-y)}` and angle
:math:`\beta = \operatorname{atan2}(\sin(x-y), \sin(x+y))`. Fields are written
once against an :class:`~asv_safety._ops.Ops` namespace, so the plant (NumPy)
and any symbolic consumer (CasADi) evaluate the same expression.

The river field (:class:`RiverFlow`) follows the centre line of a waterway, strongest
mid-channel:

.. math::

    w(p) = f_{max}\, \phi\!\left(\frac{d(p)}{b(p)}\right) t(p), \qquad \phi(s) = \max(0, 1 - s^2),

with :math:`t` the unit tangent of the centre line at its point nearest :math:`p`,
:math:`d` the distance from it and :math:`b` the channel's half-width there. It is
evaluated with NumPy only (the plant); it has no CasADi form.

The robust controllers reason about the box
:math:`\mathcal W = [w_{min}, w_{max}]` (one interval per component), quantized into
``levels`` values per axis (``linspace``, endpoints included), as in the paper. The box
lives in the earth frame, or in the channel frame (along and across the centre line's
tangent): :meth:`DisturbanceSet.rotation` turns box coordinates into earth coordinates at a
position, and :meth:`DisturbanceSet.earth_cover` is the earth-frame box the robust controllers
take, which holds the set at every position along the centre line.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Protocol

import numpy as np

from . import _checks as check
from ._ops import NUMPY, Ops
from .centerline import Centerline
from .errors import AsvSafetyError, ConfigError
from .limits import MAX_COORDINATE, MAX_LEVELS, MAX_RING_POINTS

__all__ = [
    "FLOW_FIELDS",
    "FlowConfig",
    "FlowField",
    "PaperFlow",
    "RiverFlow",
    "UniformFlow",
    "NoFlow",
    "DisturbanceSet",
    "make_flow_field",
]


class FlowField(Protocol):
    """Earth-frame flow force as a function of position."""

    def expr(self, position: Any, ops: Ops) -> Any:
        """Return ``[w_x, w_y]`` at ``position`` (shape (..., 2)) in namespace ``ops``."""

    def __call__(self, position: Any) -> np.ndarray:
        """NumPy evaluation: ``position`` shape (..., 2) -> force shape (..., 2)."""


@dataclass(frozen=True)
class PaperFlow:
    """The paper's field ``w = scale [sin(x + y), sin(x - y)] + offset``."""

    scale: float = 1.0
    """Multiplier on the force (1 reproduces the paper; peak |w_i| = scale)."""
    offset: tuple[float, float] = (0.0, 0.0)
    """A constant earth-frame force added everywhere (N); zero in the paper."""

    def expr(self, position: Any, ops: Ops) -> Any:
        """``[w_x, w_y]`` at ``position`` in namespace ``ops``."""
        px, py = ops.get(position, 0), ops.get(position, 1)
        return ops.stack([self.scale * ops.sin(px + py) + self.offset[0],
                          self.scale * ops.sin(px - py) + self.offset[1]])

    def __call__(self, position: Any) -> np.ndarray:
        """NumPy evaluation: shape (..., 2) -> (..., 2)."""
        return self.expr(np.asarray(position, dtype=float), NUMPY)


@dataclass(frozen=True)
class UniformFlow:
    """A constant earth-frame force ``value``."""

    value: tuple[float, float] = (0.0, 0.0)

    def expr(self, position: Any, ops: Ops) -> Any:
        """The constant force, broadcast over ``position``."""
        px = ops.get(position, 0)
        return ops.stack([self.value[0] + 0.0 * px, self.value[1] + 0.0 * px])

    def __call__(self, position: Any) -> np.ndarray:
        """NumPy evaluation: shape (..., 2) -> (..., 2)."""
        return self.expr(np.asarray(position, dtype=float), NUMPY)


@dataclass(frozen=True)
class NoFlow(UniformFlow):
    """No flow at all."""

    value: tuple[float, float] = field(default=(0.0, 0.0), init=False)


@dataclass(frozen=True)
class RiverFlow:
    """A current along a centre line, strongest mid-channel (NumPy only: no CasADi form).

    Parameters
    ----------
    centerline : Centerline
        With the channel's half-widths (a waterway's centre line).
    max_force : float
        Force mid-channel (N), along the centre line from its first point to its last;
        negative flows the other way.
    profile : str
        ``"parabolic"``: ``1 - s^2`` of the relative distance ``s = d / half_width``, clipped at 0.
    """

    centerline: Centerline
    max_force: float = 1.0
    profile: str = "parabolic"

    def expr(self, position: Any, ops: Ops) -> Any:
        """``[w_x, w_y]`` at ``position``; NumPy only.

        Raises
        ------
        AsvSafetyError
            For any namespace but NumPy: the nearest-point projection has no symbolic form.
        """
        if ops is not NUMPY:
            raise AsvSafetyError("the river flow field has no CasADi expression (evaluate it with NumPy)")
        tangent, d, width = self.centerline.frame(np.asarray(position, dtype=float))
        s = d / np.maximum(width, 1e-9)
        return self.max_force * np.maximum(0.0, 1.0 - s**2)[..., None] * tangent

    def __call__(self, position: Any) -> np.ndarray:
        """NumPy evaluation: shape (..., 2) -> (..., 2)."""
        return self.expr(position, NUMPY)


FLOW_FIELDS = ("paper", "uniform", "river", "none")
"""Names of the flow fields of ``[flow] field``."""
PROFILES = ("parabolic",)
"""Cross-channel profiles of the river field."""
BOUND_FRAMES = ("earth", "channel")
"""Frames of the disturbance box."""


@dataclass(frozen=True)
class FlowConfig:
    """``[flow]``: the true flow field and the controllers' uncertainty set."""

    field: str = "paper"
    """``"paper"``, ``"uniform"``, ``"river"`` (needs a ``[waterway]``) or ``"none"``."""
    bound: Any = math.sqrt(2.0)
    """Half-width of the disturbance box per component (N): one number for both, or a pair
    (``[x, y]`` in the earth frame, ``[along, across]`` in the channel frame)."""
    bound_frame: str = "earth"
    """``"earth"`` or ``"channel"`` (the box turns with the centre line's tangent)."""
    levels: int = 20
    """Quantization levels per component (``N_w``)."""
    value: tuple[float, float] = (0.0, 0.0)
    """The constant force of a ``uniform`` field, or the constant offset added to the ``paper`` field (N)."""
    scale: float = 1.0
    """Multiplier on the ``paper`` field."""
    max_force: float = 1.0
    """The ``river`` field's force mid-channel (N), along the centre line (negative: the other way)."""
    profile: str = "parabolic"
    """The ``river`` field's cross-channel profile: ``"parabolic"`` (``1 - s^2``, clipped at 0)."""
    centerline: Any = None
    """``[[x, y], ...]`` (m): the centre line of the river and of the channel frame, from one end of
    the reach to the other; computed from the ``[waterway]`` polygon when not given."""
    gust_sigma: float = 0.0
    """Plant only: a random earth-frame force, constant over each control period, of this standard
    deviation (N), drawn from the run's generator and recorded (``gx, gy``); 0 for none."""

    def __post_init__(self) -> None:
        check.set_field(self, "field", check.choice("flow.field", self.field, FLOW_FIELDS))
        if isinstance(self.bound, (list, tuple, np.ndarray)):
            bound = check.vector("flow.bound", self.bound, 2)
            if min(bound) < 0.0:
                raise ConfigError(f"flow.bound must be >= 0, got {list(bound)}", field="flow.bound")
            check.set_field(self, "bound", bound)
        else:
            check.set_field(self, "bound", check.nonnegative("flow.bound", self.bound))
        check.set_field(self, "bound_frame", check.choice("flow.bound_frame", self.bound_frame, BOUND_FRAMES))
        check.set_field(self, "levels", check.integer("flow.levels", self.levels, 2, MAX_LEVELS))
        check.set_field(self, "value", check.vector("flow.value", self.value, 2))
        check.set_field(self, "scale", check.number("flow.scale", self.scale))
        check.set_field(self, "max_force", check.number("flow.max_force", self.max_force))
        check.set_field(self, "profile", check.choice("flow.profile", self.profile, PROFILES))
        if self.centerline is not None:
            check.set_field(self, "centerline", check.points("flow.centerline", self.centerline, minimum=2,
                                                             maximum=MAX_COORDINATE, limit=MAX_RING_POINTS))
        check.set_field(self, "gust_sigma", check.nonnegative("flow.gust_sigma", self.gust_sigma))

    @property
    def half_widths(self) -> tuple[float, float]:
        """``bound`` as a pair (N)."""
        b = self.bound
        return (b, b) if isinstance(b, float) else b

    def flow_field(self, channel: Centerline | None = None) -> FlowField:
        """The true flow field of the plant (``channel``: the waterway's centre line, for ``river``)."""
        return make_flow_field(self, channel)

    def disturbance_set(self, channel: Centerline | None = None) -> DisturbanceSet:
        """The controllers' quantized uncertainty box ``[-bound, bound]`` (``channel``: for the channel frame)."""
        return DisturbanceSet.symmetric(self.half_widths, self.levels, frame=self.bound_frame, channel=channel)


def make_flow_field(config: FlowConfig, channel: Centerline | None = None) -> FlowField:
    """The flow field a :class:`FlowConfig` describes.

    Raises
    ------
    ConfigError
        For ``river`` without a centre line that knows the channel's half-widths.
    """
    if config.field == "paper":
        return PaperFlow(scale=config.scale, offset=config.value)
    if config.field == "uniform":
        return UniformFlow(value=config.value)
    if config.field == "river":
        if channel is None or channel.left is None:
            raise ConfigError("flow.field = 'river' needs a [waterway] (its banks give the channel's width)",
                              field="flow.field")
        return RiverFlow(channel, config.max_force, config.profile)
    return NoFlow()


COVER_STEP = math.radians(0.5)
"""Sampling step (rad) of the tangent angles for :meth:`DisturbanceSet.earth_cover`."""


@dataclass(frozen=True)
class DisturbanceSet:
    r"""The box :math:`[lower, upper] \subset \mathbb R^2` and its quantization.

    Parameters
    ----------
    lower, upper : tuple of float, length 2
        Box bounds per component (N), in the box's frame.
    levels : int
        Quantization levels per component, ``N_w >= 2`` (endpoints included).
    frame : str
        ``"earth"`` (components ``x, y``) or ``"channel"`` (components along and across the
        centre line's tangent at the vessel: the earth-frame set at ``p`` is
        ``R(p) [lower, upper]``, :meth:`rotation`).
    channel : Centerline, optional
        The centre line giving the channel frame (required for ``"channel"``).
    """

    lower: tuple[float, float] = (-math.sqrt(2.0), -math.sqrt(2.0))
    upper: tuple[float, float] = (math.sqrt(2.0), math.sqrt(2.0))
    levels: int = 20
    frame: str = "earth"
    channel: Centerline | None = dataclasses.field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        lo = check.vector("disturbance lower bound", self.lower, 2)
        hi = check.vector("disturbance upper bound", self.upper, 2)
        if any(a > b for a, b in zip(lo, hi, strict=True)):
            raise ConfigError(f"disturbance lower bound {lo} exceeds upper bound {hi}")
        check.set_field(self, "levels", check.integer("disturbance levels", self.levels, 2, MAX_LEVELS))
        check.set_field(self, "lower", lo)
        check.set_field(self, "upper", hi)
        check.set_field(self, "frame", check.choice("flow.bound_frame", self.frame, BOUND_FRAMES))
        if self.frame == "channel" and self.channel is None:
            raise ConfigError("flow.bound_frame = 'channel' needs a centre line ([waterway] or flow.centerline)",
                              field="flow.bound_frame")

    @classmethod
    def symmetric(cls, bound: float | tuple[float, float], levels: int = 20, center: tuple[float, float] = (0.0, 0.0),
                  frame: str = "earth", channel: Centerline | None = None) -> DisturbanceSet:
        """The box ``center +- bound`` (one number, or one per component; ``bound >= 0``)."""
        bx, by = (bound, bound) if np.ndim(bound) == 0 else bound  # type: ignore[misc]
        return cls(
            lower=(center[0] - bx, center[1] - by),
            upper=(center[0] + bx, center[1] + by),
            levels=levels,
            frame=frame,
            channel=channel,
        )

    def rotation(self, position: Any) -> np.ndarray:
        """The rotation from the box frame to the earth frame at ``position``; ``(..., 2) -> (..., 2, 2)``.

        The identity in the earth frame; in the channel frame, the columns are the centre line's
        unit tangent and its left normal at the point nearest ``position``.
        """
        p = np.asarray(position, dtype=float)
        if self.frame == "earth" or self.channel is None:
            return np.broadcast_to(np.eye(2), p.shape[:-1] + (2, 2)).copy()
        t = self.channel.tangent(p)
        return np.stack([t, np.stack([-t[..., 1], t[..., 0]], axis=-1)], axis=-1)

    @property
    def center(self) -> np.ndarray:
        """Centre of the box, shape (2,)."""
        return 0.5 * (np.array(self.lower) + np.array(self.upper))

    @property
    def half_width(self) -> np.ndarray:
        """Half side lengths, shape (2,)."""
        return 0.5 * (np.array(self.upper) - np.array(self.lower))

    @cached_property
    def axis_levels(self) -> tuple[np.ndarray, np.ndarray]:
        """The quantized levels ``W_x`` and ``W_y``, each shape (levels,)."""
        return (
            np.linspace(self.lower[0], self.upper[0], self.levels),
            np.linspace(self.lower[1], self.upper[1], self.levels),
        )

    def grid(self) -> np.ndarray:
        """All quantized points ``W = W_x x W_y``, shape (levels**2, 2), x-major."""
        wx, wy = self.axis_levels
        gx, gy = np.meshgrid(wx, wy, indexing="ij")
        return np.column_stack([gx.ravel(), gy.ravel()])

    def vertices(self) -> np.ndarray:
        """The 4 corners of the box, shape (4, 2); all belong to :meth:`grid`."""
        (x0, y0), (x1, y1) = self.lower, self.upper
        return np.array([[x0, y0], [x0, y1], [x1, y0], [x1, y1]])

    def points(self, which: str) -> np.ndarray:
        """``"vertices"`` or ``"grid"`` points, shape (n, 2)."""
        if which == "vertices":
            return self.vertices()
        if which == "grid":
            return self.grid()
        raise ConfigError(f"disturbance points must be 'vertices' or 'grid', got {which!r}")

    def contains(self, w: Any, tol: float = 0.0) -> bool:
        """True when ``w`` (shape (2,)) lies in the box (with tolerance)."""
        w = np.asarray(w, dtype=float)
        return bool(np.all(w >= np.array(self.lower) - tol) and np.all(w <= np.array(self.upper) + tol))

    def earth_cover(self) -> DisturbanceSet:
        r"""An earth-frame box that holds this set wherever the vessel is: itself in the earth frame.

        In the channel frame, the earth-frame set at :math:`p` is :math:`R(\theta(p))\,\mathcal W`,
        with :math:`\theta` the centre line's tangent angle there. :math:`\theta` runs over the arcs
        between consecutive vertex tangents (the tangent is blended between them); the cover is the
        bounding box of the rotated corners over those arcs, sampled every :data:`COVER_STEP` rad,
        grown by the sampling's error (the corners move at most :math:`\lVert w\rVert\,\Delta\theta/2`
        between samples). The robust controllers' rows, terminal set and rollouts take the flow in
        the earth frame and one box for the whole plan, so they are given this cover.
        """
        if self.frame == "earth" or self.channel is None:
            return self
        t = self.channel.tangents
        a0 = np.arctan2(t[:-1, 1], t[:-1, 0])
        turn = np.arctan2(t[:-1, 0] * t[1:, 1] - t[:-1, 1] * t[1:, 0], np.einsum("ij,ij->i", t[:-1], t[1:]))
        n = int(np.ceil(np.max(np.abs(turn), initial=0.0) / COVER_STEP)) + 1
        theta = (a0[:, None] + turn[:, None] * np.linspace(0.0, 1.0, n)[None, :]).ravel()
        c, s = np.cos(theta), np.sin(theta)
        R = np.stack([np.stack([c, -s], axis=-1), np.stack([s, c], axis=-1)], axis=-2)  # (n, 2, 2)
        corners = np.einsum("nij,vj->nvi", R, self.vertices()).reshape(-1, 2)
        grow = float(np.max(np.linalg.norm(self.vertices(), axis=1))) * COVER_STEP / 2.0
        return DisturbanceSet(tuple(corners.min(axis=0) - grow), tuple(corners.max(axis=0) + grow), self.levels)
