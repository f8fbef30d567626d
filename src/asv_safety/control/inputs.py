"""The boundary of the control step: every input checked, every implausible estimate caught.

``check_step_inputs`` refuses, with an error naming the argument, anything that is not an
array of real finite numbers of the right shape (strings, booleans, complex numbers, object
and masked arrays included) and a position covariance that is not symmetric positive
semi-definite. ``implausibility`` says when a checked estimate is finite but physically
absurd (the bounds of :mod:`~asv_safety.limits`); the control step then brakes instead of
handing it to an optimizer.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .. import limits
from ..errors import ConfigError, DimensionError
from ..model import NW, NX, VesselParams

__all__ = ["check_flow", "check_step_inputs", "implausibility", "real_array"]


def check_step_inputs(x_hat: Any, w_hat: Any, position_cov: Any = None, state_cov: Any = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Validate ``step`` arguments: real finite arrays of shapes (6,), (2,), (2, 2) and (6, 6).

    A covariance must also be symmetric positive semi-definite, up to a relative tolerance of
    ``1e-9`` (it is symmetrized). Returns ``x``, ``w`` and the state covariance (6, 6):
    ``state_cov``, or ``position_cov`` in its position block, or ``None``.

    Raises
    ------
    DimensionError
        On a wrong shape.
    ConfigError
        On a value that is not a real finite number, or a covariance that is not symmetric
        positive semi-definite (both are ``ValueError``).
    """
    x = real_array("x_hat", x_hat, (NX,))
    w = real_array("w_hat", w_hat, (NW,))
    if state_cov is not None:
        return x, w, _covariance("state_cov", state_cov, NX)
    if position_cov is None:
        return x, w, None
    cov = np.zeros((NX, NX))
    cov[:2, :2] = _covariance("position_cov", position_cov, 2)
    return x, w, cov


def check_flow(flow: Any) -> None:
    """Refuse a ``flow`` for ``step`` that is neither ``None`` nor a callable ``positions -> flows``.

    Raises
    ------
    ConfigError
        Naming the type that was given.
    """
    if flow is not None and not callable(flow):
        raise ConfigError(f"flow must be None or a callable positions (K, 2) -> flows (K, 2), got "
                          f"{type(flow).__name__}", field="flow")


def _covariance(name: str, value: Any, n: int) -> np.ndarray:
    """A symmetric positive semi-definite (n, n) matrix (symmetrized), or an error naming ``name``."""
    cov = real_array(name, value, (n, n))
    scale = max(1.0, float(np.max(np.abs(cov))))
    asym = float(np.max(np.abs(cov - cov.T)))
    if asym > 1e-9 * scale:
        i, j = np.unravel_index(int(np.argmax(np.abs(cov - cov.T))), cov.shape)
        raise ConfigError(f"{name} must be symmetric, got off-diagonal {cov[i, j]:g} and {cov[j, i]:g}", field=name)
    cov = 0.5 * (cov + cov.T)
    smallest = float(np.linalg.eigvalsh(cov)[0])
    if smallest < -1e-9 * scale:
        raise ConfigError(f"{name} must be positive semi-definite, got an eigenvalue of {smallest:.3g}", field=name)
    return cov


_KINDS = {"b": "booleans", "c": "complex numbers", "O": "Python objects", "U": "strings", "S": "bytes",
          "M": "dates", "m": "time spans", "V": "raw records"}


def real_array(name: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    """``value`` as a new float array of ``shape`` with finite entries, or an error naming ``name``.

    Integers and floats (NumPy's too) are accepted; strings, booleans, complex numbers, object
    arrays and masked arrays are refused, never converted.
    """
    if isinstance(value, np.ma.MaskedArray):
        raise ConfigError(f"{name} must be a plain array of real numbers, got a masked array (fill or drop the "
                          f"masked entries first)", field=name)
    if isinstance(value, (str, bytes)):
        raise ConfigError(f"{name} must be an array of real numbers of shape {shape}, got a string", field=name)
    if _holds_bool(value):  # NumPy would turn True into 1.0 inside a list of floats
        raise ConfigError(f"{name} must be an array of real numbers of shape {shape}, got booleans", field=name)
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be an array of real numbers of shape {shape}, got a ragged sequence",
                          field=name) from None
    if arr.dtype.kind not in "iuf":
        what = _KINDS.get(arr.dtype.kind, f"dtype {arr.dtype}")
        raise ConfigError(f"{name} must be an array of real numbers of shape {shape}, got {what}", field=name)
    if arr.shape != shape:
        raise DimensionError(f"{name} must have shape {shape}, got {arr.shape}")
    arr = np.array(arr, dtype=float)
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        where = tuple(int(i) for i in np.unravel_index(int(bad[0]), shape))
        raise ConfigError(f"{name}{list(where)} must be finite, got {float(arr[where])!r}", field=name)
    return arr


def _holds_bool(value: Any, depth: int = 0) -> bool:
    """A boolean anywhere in a (nested) list or tuple."""
    if isinstance(value, (bool, np.bool_)):
        return True
    if isinstance(value, (list, tuple)) and depth < 3:
        return any(_holds_bool(v, depth + 1) for v in value)
    return False


def implausibility(x: np.ndarray, w: np.ndarray, thrust: float, params: VesselParams, dt: float) -> str | None:
    """Why a checked estimate is beyond the plausibility bounds, or ``None``.

    Bounds (:mod:`~asv_safety.limits`): position components within
    :data:`~asv_safety.limits.MAX_POSITION`, heading within :data:`~asv_safety.limits.MAX_HEADING`,
    surge and sway speeds within :data:`~asv_safety.limits.MAX_SPEED`, yaw rate within
    :data:`~asv_safety.limits.MAX_YAW_RATE`; body velocities at which one RK4 step of the
    controller's period resolves the vessel's dynamics (``dt x stiffness`` below
    :data:`~asv_safety.limits.STIFFNESS_LIMIT`; for CyberShip II at 0.2 s, about 3.7 m/s in surge,
    3.4 times its top speed); each flow component within
    :data:`~asv_safety.limits.FLOW_THRUST_RATIO` times ``thrust``, the largest thrust bound (N).
    """
    bounds = (limits.MAX_POSITION, limits.MAX_POSITION, limits.MAX_HEADING, limits.MAX_SPEED, limits.MAX_SPEED,
              limits.MAX_YAW_RATE)
    for i, (value, bound) in enumerate(zip(x, bounds, strict=True)):
        if abs(value) > bound:
            return f"x_hat[{i}] = {value:.3g} is beyond the plausible {bound:g}"
    flow_bound = limits.FLOW_THRUST_RATIO * thrust
    for i, value in enumerate(w):
        if abs(value) > flow_bound:
            return f"w_hat[{i}] = {value:.3g} N is beyond the plausible {flow_bound:g} N"
    rate = limits.stiffness(params, x[3:])
    if rate * dt > limits.STIFFNESS_LIMIT:
        return (f"body velocity {np.round(x[3:], 3).tolist()} is beyond what the vessel can reach (its model "
                f"cannot be predicted over one {dt:g} s period from there)")
    return None
