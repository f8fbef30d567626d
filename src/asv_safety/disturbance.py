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

from . import _checks as check
from ._ops import NUMPY, Ops
from .errors import ConfigError
from .limits import MAX_LEVELS

__all__ = [
    "FLOW_FIELDS",
    "FlowConfig",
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


FLOW_FIELDS = ("paper", "uniform", "none")
"""Names of the flow fields of ``[flow] field``."""


@dataclass(frozen=True)
class FlowConfig:
    """``[flow]``: the true flow field and the controllers' uncertainty set."""

    field: str = "paper"
    """``"paper"``, ``"uniform"`` or ``"none"``."""
    bound: float = math.sqrt(2.0)
    """Half-width of the disturbance box per component (N)."""
    levels: int = 20
    """Quantization levels per component (``N_w``)."""
    value: tuple[float, float] = (0.0, 0.0)
    """The constant force of a ``uniform`` field, or the constant offset added to the ``paper`` field (N)."""
    scale: float = 1.0
    """Multiplier on the ``paper`` field."""
    gust_sigma: float = 0.0
    """Plant only: a random earth-frame force, constant over each control period, of this standard
    deviation (N), drawn from the run's generator and recorded (``gx, gy``); 0 for none."""

    def __post_init__(self) -> None:
        check.set_field(self, "field", check.choice("flow.field", self.field, FLOW_FIELDS))
        check.set_field(self, "bound", check.nonnegative("flow.bound", self.bound))
        check.set_field(self, "levels", check.integer("flow.levels", self.levels, 2, MAX_LEVELS))
        check.set_field(self, "value", check.vector("flow.value", self.value, 2))
        check.set_field(self, "scale", check.number("flow.scale", self.scale))
        check.set_field(self, "gust_sigma", check.nonnegative("flow.gust_sigma", self.gust_sigma))

    def flow_field(self) -> FlowField:
        """The true flow field of the plant."""
        return make_flow_field(self)

    def disturbance_set(self) -> DisturbanceSet:
        """The controllers' quantized uncertainty box ``[-bound, bound]^2``."""
        return DisturbanceSet.symmetric(self.bound, self.levels)


def make_flow_field(config: FlowConfig) -> FlowField:
    """The flow field a :class:`FlowConfig` describes."""
    if config.field == "paper":
        return PaperFlow(scale=config.scale, offset=config.value)
    if config.field == "uniform":
        return UniformFlow(value=config.value)
    return NoFlow()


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
        lo = check.vector("disturbance lower bound", self.lower, 2)
        hi = check.vector("disturbance upper bound", self.upper, 2)
        if any(a > b for a, b in zip(lo, hi, strict=True)):
            raise ConfigError(f"disturbance lower bound {lo} exceeds upper bound {hi}")
        check.set_field(self, "levels", check.integer("disturbance levels", self.levels, 2, MAX_LEVELS))
        check.set_field(self, "lower", lo)
        check.set_field(self, "upper", hi)

    @classmethod
    def symmetric(cls, bound: float, levels: int = 20, center: tuple[float, float] = (0.0, 0.0)) -> DisturbanceSet:
        """The box ``center +- bound`` in each component (``bound >= 0``)."""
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
