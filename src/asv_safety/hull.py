r"""The own vessel's hull as seen by the barriers: one circle, or a chain of circles.

A hull of length :math:`l` and beam :math:`w` is covered by circles of radius
:math:`\rho` centred on its centre line, at body offsets :math:`o_c` ahead of the
reference point:

- ``"circle"`` (the paper's): one circle, :math:`o = 0`,
  :math:`\rho = \sqrt{l^2 + w^2} / 2`, which does not depend on the heading;
- ``"circles"``: :math:`n = 3` circles, :math:`o_c = (c - 1)\, l / 3`, each around a third of
  the hull, :math:`\rho = \sqrt{(l / 6)^2 + (w / 2)^2}`, the least radius whose circles
  cover the rectangle (each covers its third exactly at its corners).

A circle's centre is :math:`q_c = p + o_c\, e(\psi)`, :math:`e(\psi) = (\cos\psi, \sin\psi)`,
so it moves with the heading: :math:`\partial q_c / \partial \psi = o_c\, e'(\psi)`. For
CyberShip II (1.255 m by 0.29 m) the circle is 0.644 m and the circles are 0.255 m: a
1.5 m passage leaves 0.21 m for the circle and 0.99 m for the circles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from . import _checks as check
from .errors import ConfigError

__all__ = ["HULLS", "Hull", "vessel_hull"]

HULLS = ("circle", "circles")
"""The hull models a scenario may name (``vessel.hull``)."""


@dataclass(frozen=True)
class Hull:
    """Circles along the centre line that cover the hull.

    Parameters
    ----------
    offsets : tuple of float
        Body-frame offsets of the centres ahead of the reference point (m), at least one.
    radius : float
        Radius of every circle (m), >= 0 (0: a point).
    enclosing : float
        Radius of one circle around the reference point that covers the whole hull (m): what the
        uses that do not follow the heading keep (the OCP modes' traffic rows, a fleet member as
        the others' traffic, the goal's hold point, a call without headings). Each model covers
        the hull on its own; the circles' union and this circle need not contain each other.
    """

    offsets: tuple[float, ...]
    radius: float
    enclosing: float

    def __post_init__(self) -> None:
        offsets = tuple(check.number(f"hull.offsets[{i}]", o) for i, o in enumerate(self.offsets))
        if not offsets:
            raise ConfigError("hull.offsets needs at least one circle", field="hull.offsets")
        object.__setattr__(self, "offsets", offsets)
        check.set_field(self, "radius", check.nonnegative("hull.radius", self.radius))
        check.set_field(self, "enclosing", check.nonnegative("hull.enclosing", self.enclosing))

    @classmethod
    def of(cls, kind: str, length: float, beam: float) -> Hull:
        """The hull model ``kind`` (one of :data:`HULLS`) of a ``length`` by ``beam`` hull (m)."""
        check.choice("vessel.hull", kind, list(HULLS))
        enclosing = 0.5 * math.hypot(length, beam)
        if kind == "circle":
            return cls((0.0,), enclosing, enclosing)
        third = length / 3.0
        return cls((-third, 0.0, third), math.hypot(third / 2.0, beam / 2.0), enclosing)

    @property
    def n(self) -> int:
        """Number of circles."""
        return len(self.offsets)

    @property
    def rotation_invariant(self) -> bool:
        """Whether the hull is one circle at the reference point (its clearances ignore the heading)."""
        return self.n == 1 and self.offsets[0] == 0.0

    def centres(self, positions: Any, headings: Any) -> np.ndarray:
        r"""Circle centres :math:`q_c = p + o_c e(\psi)`; ``positions`` (..., 2), ``headings`` (...) -> (..., n, 2)."""
        p = np.asarray(positions, dtype=float)
        psi = np.asarray(headings, dtype=float)[..., None]
        e = np.stack((np.cos(psi), np.sin(psi)), axis=-1)  # (..., 1, 2)
        return p[..., None, :] + np.asarray(self.offsets)[:, None] * e

    def casadi_centres(self, pose: Any) -> list[Any]:
        r"""The centres :math:`q_c = p + o_c e(\psi)` of a CasADi ``pose`` (3,): one (2, 1) expression per
        circle; the reference point itself for a rotation-invariant hull (no heading enters).
        """
        if self.rotation_invariant:
            return [pose[0:2]]
        e = ca.vertcat(ca.cos(pose[2]), ca.sin(pose[2]))
        return [pose[0:2] + o * e for o in self.offsets]

    def levers(self, headings: Any) -> np.ndarray:
        r"""How each centre moves with the heading, :math:`\partial q_c / \partial \psi = o_c e'(\psi)`:
        ``headings`` (...) -> (..., n, 2).
        """
        psi = np.asarray(headings, dtype=float)[..., None]
        return np.asarray(self.offsets)[:, None] * np.stack((-np.sin(psi), np.cos(psi)), axis=-1)

    def centre_sensitivities(self, S: np.ndarray, headings: Any) -> np.ndarray:
        r"""Sensitivities of the centres, from a state's: :math:`S_{q_c} = S_p + o_c\, e'(\psi) S_\psi`.

        Parameters
        ----------
        S : ndarray, shape (K, n_x, n_s)
            Sensitivities of the states (rows ``x, y, psi`` first).
        headings : array_like, shape (K,)

        Returns
        -------
        ndarray, shape (K, n, 2, n_s)
        """
        return S[:, None, 0:2, :] + self.levers(headings)[..., None] * S[:, None, 2:3, :]


def vessel_hull(vessel: Any) -> Hull:
    """The hull model of a vessel's parameters (``hull``, ``length``, ``beam``: a ``VesselParams``)."""
    return Hull.of(vessel.hull, vessel.length, vessel.beam)
