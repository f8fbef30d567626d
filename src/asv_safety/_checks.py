"""Field checks shared by every settings class.

One typing rule for every value, whether it comes from a TOML file or from
Python: a number is an ``int`` or a ``float`` (NumPy numeric scalars too), never
a string, a boolean or a complex number, finite and at most
:data:`MAX_MAGNITUDE` in magnitude (fields with a physical limit have a tighter
one); an integer is at most :data:`MAX_INTEGER`; a vector is a list, tuple or
1-D array of numbers of the stated length; a name is a non-empty printable
string. Each check takes the field's dotted key (``"controller.horizon"``) so
that every message names the field as the scenario file spells it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from .errors import ConfigError

__all__ = ["MAX_INTEGER", "MAX_MAGNITUDE", "boolean", "choice", "integer", "label", "nonnegative", "number",
           "positive", "set_field", "unit_rate", "vector"]

MAX_MAGNITUDE = 1e9
"""No scenario number exceeds this in magnitude: squares and products of such numbers stay far
from overflow (``1e308``), and no physical quantity of a surface vessel comes near it."""
MAX_INTEGER = 2**63 - 1
"""No scenario integer exceeds this (it fits a 64-bit signed integer, as NumPy needs)."""


def _fail(where: str, message: str) -> ConfigError:
    return ConfigError(f"{where} {message}", field=where)


def number(where: str, value: Any, *, maximum: float | None = None) -> float:
    """A finite real number (``int``/``float``, not ``bool``, not a string) of magnitude at most
    ``maximum`` (default :data:`MAX_MAGNITUDE`).
    """
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise _fail(where, f"must be a number, got {_short(value)}")
    try:
        v = float(value)
    except OverflowError:
        raise _fail(where, f"must be a finite number, got {_short(value)}") from None
    if not math.isfinite(v):
        raise _fail(where, f"must be finite, got {value!r}")
    limit = MAX_MAGNITUDE if maximum is None else maximum
    if abs(v) > limit:
        raise _fail(where, f"must not exceed {limit:g} in magnitude, got {v:g}")
    return v


def positive(where: str, value: Any, *, maximum: float | None = None) -> float:
    """A finite number > 0."""
    v = number(where, value, maximum=maximum)
    if v <= 0.0:
        raise _fail(where, f"must be positive, got {value!r}")
    return v


def nonnegative(where: str, value: Any, *, maximum: float | None = None) -> float:
    """A finite number >= 0."""
    v = number(where, value, maximum=maximum)
    if v < 0.0:
        raise _fail(where, f"must be >= 0, got {value!r}")
    return v


def unit_rate(where: str, value: Any) -> float:
    """A rate in ``(0, 1]`` (DCBF decay rates)."""
    v = number(where, value)
    if not 0.0 < v <= 1.0:
        raise _fail(where, f"must lie in (0, 1], got {v!r}")
    return v


def integer(where: str, value: Any, minimum: int, maximum: int | None = None) -> int:
    """An integer (not ``bool``) in ``[minimum, maximum]`` (``maximum`` default :data:`MAX_INTEGER`)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise _fail(where, f"must be an integer, got {_short(value)}")
    if value < minimum:
        raise _fail(where, f"must be >= {minimum}, got {_short(value)}")
    limit = MAX_INTEGER if maximum is None else maximum
    if value > limit:
        raise _fail(where, f"must be <= {limit}, got {_short(value)}")
    return int(value)


def boolean(where: str, value: Any) -> bool:
    """``true`` or ``false``."""
    if not isinstance(value, (bool, np.bool_)):
        raise _fail(where, f"must be true or false, got {_short(value)}")
    return bool(value)


def vector(where: str, value: Any, n: int, *, maximum: float | None = None) -> tuple[float, ...]:
    """A list of ``n`` numbers."""
    if isinstance(value, np.ndarray):
        if value.ndim != 1:
            raise _fail(where, f"must be a list of {n} numbers, got an array of shape {value.shape}")
        value = list(value)
    if not isinstance(value, (list, tuple)):
        raise _fail(where, f"must be a list of {n} numbers, got {_short(value)}")
    if len(value) != n:
        raise _fail(where, f"must have {n} components, got {len(value)}")
    return tuple(number(f"{where}[{i}]", v, maximum=maximum) for i, v in enumerate(value))


def points(where: str, value: Any, *, minimum: int = 1, maximum: float | None = None,
           limit: int | None = None) -> tuple[tuple[float, float], ...]:
    """A list of ``[x, y]`` pairs (at least ``minimum``, at most ``limit``)."""
    if not isinstance(value, (list, tuple, np.ndarray)):
        raise _fail(where, f"must be a list of [x, y] points, got {_short(value)}")
    if len(value) < minimum:
        raise _fail(where, f"must hold at least {minimum} points, got {len(value)}")
    if limit is not None and len(value) > limit:
        raise _fail(where, f"must hold at most {limit} points, got {len(value)}")
    return tuple(vector(f"{where}[{i}]", p, 2, maximum=maximum) for i, p in enumerate(value))  # type: ignore


def choice(where: str, value: Any, choices: Sequence[str]) -> str:
    """One of the listed strings."""
    if not isinstance(value, str) or value not in choices:
        hint = _did_you_mean(value, choices)
        raise _fail(where, f"must be one of {', '.join(repr(c) for c in choices)}, got {_short(value)}{hint}")
    return value


def label(where: str, value: Any, *, max_length: int = 200) -> str:
    """A non-empty printable string of at most ``max_length`` characters."""
    if not isinstance(value, str) or not value:
        raise _fail(where, f"must be a non-empty string, got {_short(value)}")
    if len(value) > max_length:
        raise _fail(where, f"must be at most {max_length} characters long, got {len(value)}")
    if not value.isprintable():
        raise _fail(where, f"must be printable text, got {_short(value)}")
    return value


def _short(value: Any, limit: int = 60) -> str:
    """``repr(value)`` cut to ``limit`` characters (a message stays one short line)."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def set_field(obj: Any, name: str, value: Any) -> None:
    """Assign a normalized value to a frozen dataclass field (inside ``__post_init__``)."""
    object.__setattr__(obj, name, value)


def _did_you_mean(value: Any, choices: Sequence[str]) -> str:
    import difflib

    if not isinstance(value, str):
        return ""
    close = difflib.get_close_matches(value, list(choices), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


ALLOWED_LISTING = 240
"""Longest list of allowed keys (characters) an unknown-key message spells out."""


def unknown_keys(prefix: str, given: Sequence[str], allowed: Sequence[str], *, noun: str = "key",
                 table: str = "") -> None:
    """Refuse keys that are not fields, suggesting the closest one.

    ``prefix`` starts the message (``"[controller]"``); ``table`` prefixes the field path.
    """
    unknown = sorted(str(k) for k in set(given) - set(allowed))
    if unknown:
        key = unknown[0] if len(unknown[0]) <= 60 else unknown[0][:57] + "..."
        hint = _did_you_mean(key, allowed)
        listing = ", ".join(sorted(allowed))
        if len(listing) > ALLOWED_LISTING:  # the message stays one readable line: the count, not the list
            listing = f"{len(allowed)} {noun}s, listed in docs/scenarios.md"
        raise ConfigError(f"{prefix} unknown {noun} {key!r}{hint} (allowed: {listing})",
                          field=f"{table}.{key}" if table else key)
