"""Math namespaces that let one expression serve NumPy and CasADi.

The dynamics, the flow fields and the barriers are written once, as scalar
expressions over the components of their arguments, against one of the two
namespaces below. With :data:`NUMPY` they evaluate on arrays (batched over
leading axes); with :data:`CASADI` they build symbolic expressions from which
CasADi Functions and exact Jacobians are made.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np


@dataclass(frozen=True)
class Ops:
    """A minimal math namespace.

    Attributes
    ----------
    sin, cos, abs, sqrt, atan2, floor, fmin, fmax : callable
        Elementwise functions.
    stack : callable
        ``stack(list_of_scalars) -> vector``; for NumPy the components are
        stacked on the last axis so that batched inputs stay batched.
    get : callable
        ``get(vector, i) -> scalar``, the i-th component (last axis for NumPy).
    """

    sin: Callable[[Any], Any]
    cos: Callable[[Any], Any]
    abs: Callable[[Any], Any]
    sqrt: Callable[[Any], Any]
    atan2: Callable[[Any, Any], Any]
    floor: Callable[[Any], Any]
    fmin: Callable[[Any, Any], Any]
    fmax: Callable[[Any, Any], Any]
    stack: Callable[[list[Any]], Any]
    get: Callable[[Any, int], Any]


def _np_stack(items: list[Any]) -> np.ndarray:
    return np.stack(np.broadcast_arrays(*items), axis=-1)


NUMPY = Ops(
    sin=np.sin,
    cos=np.cos,
    abs=np.abs,
    sqrt=np.sqrt,
    atan2=np.arctan2,
    floor=np.floor,
    fmin=np.minimum,
    fmax=np.maximum,
    stack=_np_stack,
    get=lambda v, i: v[..., i],
)

CASADI = Ops(
    sin=ca.sin,
    cos=ca.cos,
    abs=ca.fabs,
    sqrt=ca.sqrt,
    atan2=ca.atan2,
    floor=ca.floor,
    fmin=ca.fmin,
    fmax=ca.fmax,
    stack=lambda items: ca.vertcat(*items),
    get=lambda v, i: v[i],
)
