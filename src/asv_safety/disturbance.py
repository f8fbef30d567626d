r"""Flow force fields and the quantized disturbance set.

A flow field maps an earth-frame position to an earth-frame force
:math:`w = [w_x, w_y]` (N). The paper's field is

.. math::

    w_x = \sin(x + y), \qquad w_y = \sin(x - y),

i.e. magnitude :math:`\sqrt{\sin^2(x+y) + \sin^2(x-y)}` and angle
:math:`\beta = \operatorname{atan2}(\sin(x-y), \sin(x+y))`. Fields are written
once against an :class:`~asv_safety._ops.Ops` namespace, so the plant (NumPy)
and any symbolic consumer (CasADi) evaluate the same expression.

The robust controllers reason about the box
:math:`\mathcal W = [w_{min}, w_{max}]^2`, quantized into ``levels`` values per
axis (``linspace``, endpoints included), as in the paper.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Protocol

import numpy as np

from ._ops import NUMPY, Ops
from .errors import ConfigError

__all__ = [
    "FlowField",
    "PaperFlow",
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
        px, py = ops.get(position, 0), ops.get(position, 1)
        return ops.stack([self.scale * ops.sin(px + py) + self.offset[0],
                          self.scale * ops.sin(px - py) + self.offset[1]])

    def __call__(self, position: Any) -> np.ndarray:
        return self.expr(np.asarray(position, dtype=float), NUMPY)


@dataclass(frozen=True)
class UniformFlow:
    """A constant earth-frame force ``value``."""

    value: tuple[float, float] = (0.0, 0.0)

    def expr(self, position: Any, ops: Ops) -> Any:
        px = ops.get(position, 0)
        return ops.stack([self.value[0] + 0.0 * px, self.value[1] + 0.0 * px])

    def __call__(self, position: Any) -> np.ndarray:
        return self.expr(np.asarray(position, dtype=float), NUMPY)


@dataclass(frozen=True)
class NoFlow(UniformFlow):
    """No flow at all."""

    value: tuple[float, float] = field(default=(0.0, 0.0), init=False)


def make_flow_field(kind: str, *, value: tuple[float, float] = (0.0, 0.0), scale: float = 1.0) -> FlowField:
    """Build a flow field by name: ``"paper"``, ``"uniform"`` or ``"none"``."""
    if kind == "paper":
        return PaperFlow(scale=scale, offset=(float(value[0]), float(value[1])))
    if kind == "uniform":
        return UniformFlow(value=(float(value[0]), float(value[1])))
    if kind == "none":
        return NoFlow()
    raise ConfigError(f"flow.field must be 'paper', 'uniform' or 'none', got {kind!r}")


@dataclass(frozen=True)
class DisturbanceSet:
    r"""The box :math:`[lower, upper] \subset \mathbb R^2` and its quantization.

    Parameters
    ----------
    lower, upper : tuple of float, length 2
        Box bounds per component (N).
    levels : int
        Quantization levels per component, ``N_w >= 2`` (endpoints included).
    """

    lower: tuple[float, float] = (-math.sqrt(2.0), -math.sqrt(2.0))
    upper: tuple[float, float] = (math.sqrt(2.0), math.sqrt(2.0))
    levels: int = 20

    def __post_init__(self) -> None:
        lo = tuple(float(v) for v in self.lower)
        hi = tuple(float(v) for v in self.upper)
        if len(lo) != 2 or len(hi) != 2:
            raise ConfigError("disturbance bounds must have two components")
        if not all(math.isfinite(v) for v in lo + hi):
            raise ConfigError("disturbance bounds must be finite")
        if any(a > b for a, b in zip(lo, hi, strict=False)):
            raise ConfigError(f"disturbance lower bound {lo} exceeds upper bound {hi}")
        if isinstance(self.levels, bool) or not isinstance(self.levels, int) or self.levels < 2:
            raise ConfigError(f"flow.levels must be an integer >= 2, got {self.levels!r}")
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)

    @classmethod
    def symmetric(cls, bound: float, levels: int = 20, center: tuple[float, float] = (0.0, 0.0)) -> DisturbanceSet:
        """The box ``center +- bound`` in each component."""
        if not math.isfinite(bound) or bound < 0.0:
            raise ConfigError(f"flow.bound must be finite and >= 0, got {bound!r}")
        return cls(
            lower=(center[0] - bound, center[1] - bound),
            upper=(center[0] + bound, center[1] + bound),
            levels=levels,
        )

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
