r"""The straight channel of ``[[border]]`` banks that the channel families draw in.

A border ``a x + b y + c >= 0`` with ``b > 0`` bounds the water from below (a lower bank), one
with ``b < 0`` from above (an upper bank); a border with ``b = 0`` (an end wall) bounds neither.
The channel runs along ``x``, from the start's abscissa to the goal's.

Two measures of room appear. The *hull clearance* of a point from a bank is its distance from
the bank's line minus the hull radius :math:`r_a` (the margin every barrier keeps). The *clear
gap* between an obstacle of radius :math:`r` and a bank, or between two obstacles, is the
width of free water between their edges, without the hull:

.. math::

    g_{bank} = d(c) - r, \qquad g_{12} = \lVert c_1 - c_2 \rVert - r_1 - r_2 ;

the hull passes a gap only if it is wider than :math:`2 r_a` (1.28 m for CyberShip II), and the
route planner, which keeps ``route.clearance`` on both sides, only if it is wider than about
:math:`2 (r_a + clearance)`. A negative clear gap means that the obstacle reaches into the bank.
"""

from __future__ import annotations

import math

import numpy as np

from ..barriers import Border
from ..scenario import Scenario

__all__ = ["LOWER", "UPPER", "band", "bank_gap", "channel_direction", "misfit", "side_borders", "signed_distance"]

LOWER, UPPER = "lower", "upper"
"""The two banks of a straight channel."""
MIN_LENGTH = 10.0
"""Least distance (m) along the channel from start to goal for the channel families."""


def side_borders(sc: Scenario, side: str) -> list[Border]:
    """The borders that bound the water from below (``"lower"``) or from above (``"upper"``)."""
    sign = 1.0 if side == LOWER else -1.0
    return [b for b in sc.borders if sign * b.b > 1e-12]


def signed_distance(border: Border, p: np.ndarray) -> np.ndarray:
    """Distance of ``p`` (shape (..., 2)) from the border's line, positive on the water's side (m)."""
    p = np.asarray(p, dtype=float)
    return (border.a * p[..., 0] + border.b * p[..., 1] + border.c) / math.hypot(border.a, border.b)


def band(sc: Scenario, x: float, margin: float) -> tuple[float, float]:
    """Lowest and highest ``y`` at abscissa ``x`` that keep ``margin`` (m) from every bank."""
    lo, hi = -math.inf, math.inf
    for b in sc.borders:
        if abs(b.b) < 1e-12:
            continue
        bound = (-b.a * x - b.c + margin * math.hypot(b.a, b.b)) / b.b  # b y >= -a x - c + margin |n|
        if b.b > 0:
            lo = max(lo, bound)
        else:
            hi = min(hi, bound)
    return lo, hi


def bank_gap(sc: Scenario, center: np.ndarray, radius: float, side: str) -> float:
    """Clear gap (m) between a circle and the nearest bank on ``side`` (``inf`` without one)."""
    return min((float(signed_distance(b, center)) - radius for b in side_borders(sc, side)), default=math.inf)


def channel_direction(sc: Scenario) -> float:
    """Heading (rad) along the channel towards the goal: 0 or pi."""
    return 0.0 if sc.goal.pose[0] >= sc.start.pose[0] else math.pi


def misfit(sc: Scenario) -> str | None:
    """Why ``sc`` is not a straight channel of borders along ``x`` (``None`` when it is)."""
    if sc.waterway is not None:
        return f"{sc.name!r} has a [waterway] (polygon banks take the family bend)"
    if not side_borders(sc, LOWER) or not side_borders(sc, UPPER):
        return f"{sc.name!r} lacks a [[border]] bank below and one above (a channel along x)"
    if abs(sc.goal.pose[0] - sc.start.pose[0]) < MIN_LENGTH:
        return f"{sc.name!r} has its start and goal less than {MIN_LENGTH:g} m apart along x"
    return None
