"""The fixed shapes a vessel must keep clear of: circular obstacles and straight channel borders."""

from __future__ import annotations

import math
from dataclasses import dataclass

from . import _checks as check
from .errors import ConfigError
from .limits import MAX_COORDINATE

__all__ = ["Border", "CircleObstacle"]


@dataclass(frozen=True)
class CircleObstacle:
    """A circular obstacle.

    Parameters
    ----------
    center : tuple of float, length 2
        Centre ``(o_x, o_y)`` (m).
    radius : float
        Radius ``r_i > 0`` (m).
    """

    center: tuple[float, float]
    radius: float

    def __post_init__(self) -> None:
        check.set_field(self, "center", check.vector("obstacle.center", self.center, 2, maximum=MAX_COORDINATE))
        check.set_field(self, "radius", check.positive("obstacle.radius", self.radius, maximum=MAX_COORDINATE))


@dataclass(frozen=True)
class Border:
    """A straight channel border ``a x + b y + c = 0``; the safe side is ``>= 0``."""

    a: float
    b: float
    c: float

    def __post_init__(self) -> None:
        for name in ("a", "b", "c"):
            check.set_field(self, name, check.number(f"border.{name}", getattr(self, name)))
        norm = math.hypot(self.a, self.b)
        if self.a == 0.0 and self.b == 0.0:
            raise ConfigError("border needs (a, b) != (0, 0)", field="border.a")
        if norm < 1e-9:
            raise ConfigError(f"border.a and b must have a norm of at least 1e-9 (scale the line), got {norm:g}",
                              field="border.a")
        if abs(self.c) / norm > MAX_COORDINATE:
            raise ConfigError(f"border.c puts the line {abs(self.c) / norm:g} m from the origin (|c| / |(a, b)|), "
                              f"beyond the limit of {MAX_COORDINATE:g} m", field="border.c")
