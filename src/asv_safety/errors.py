"""Exception and warning tree of :mod:`asv_safety`.

Every error the library raises on purpose derives from :class:`AsvSafetyError`.
Errors caused by bad input also derive from the matching built-in class, so
that ``except ValueError`` keeps working for callers that do not know ours.
"""

from __future__ import annotations

__all__ = [
    "AsvSafetyError",
    "AsvSafetyWarning",
    "BackendNotFound",
    "ConfigError",
    "DimensionError",
    "FallbackWarning",
    "SolverError",
]


class AsvSafetyError(Exception):
    """Root of every exception raised by :mod:`asv_safety`."""


class ConfigError(AsvSafetyError, ValueError):
    """A scenario, a configuration value or an API argument is invalid."""


class DimensionError(AsvSafetyError, ValueError):
    """An array argument has the wrong shape."""


class BackendNotFound(AsvSafetyError, ImportError):
    """A requested solver backend is unknown or not installed."""


class SolverError(AsvSafetyError):
    """A solver crashed (as opposed to reporting an infeasible problem)."""


class AsvSafetyWarning(UserWarning):
    """Root of every warning issued by :mod:`asv_safety`."""


class FallbackWarning(AsvSafetyWarning):
    """A controller could not use its optimizer and applied a fallback action."""
