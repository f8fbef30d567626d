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
    "RobustnessWarning",
    "SolverError",
]


class AsvSafetyError(Exception):
    """Root of every exception raised by :mod:`asv_safety`."""


class ConfigError(AsvSafetyError, ValueError):
    """A scenario, a configuration value or an API argument is invalid.

    Parameters
    ----------
    message : str
        One line naming the field (``"obstacle[2].radius must be positive, got -1"``).
    field : str, optional
        The dotted path of the offending field (``"obstacle.radius"``), when there is one.
    """

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field

    def within(self, table: str, indexed: str) -> ConfigError:
        """The same error located in one element of an array of tables.

        ``ConfigError("obstacle.radius ...").within("obstacle", "obstacle[2]")`` reads
        ``"obstacle[2].radius ..."``.
        """
        text = str(self)
        if text.startswith(table + "."):
            text = indexed + text[len(table):]
        elif not text.startswith(indexed):
            text = f"{indexed}: {text}"
        field = self.field
        if field is not None and field.startswith(table + "."):
            field = indexed + field[len(table):]
        return ConfigError(text, field=field or indexed)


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


class RobustnessWarning(AsvSafetyWarning):
    """A robust mode runs on a scenario whose thrust cannot reject its disturbance set."""
