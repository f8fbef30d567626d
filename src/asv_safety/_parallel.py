"""Running library calls in joblib worker processes without their output reaching the terminal.

A worker process prints its warnings to the shared terminal (source line included), which
breaks a progress bar, and its ``asv_safety`` log records go nowhere. :func:`call_in_worker`
collects both as one-line messages and returns them with the value; the parent replays them
on its ``asv_safety`` logger (:func:`replay`), where the application decides how to show them.
In the parent's own process nothing is collected: warnings and records flow as usual.
"""

from __future__ import annotations

import logging
import os
import warnings
from collections.abc import Callable
from typing import Any

from .errors import FallbackWarning

__all__ = ["call_in_worker", "replay"]

logger = logging.getLogger("asv_safety")


class _Collect(logging.Handler):
    def __init__(self, sink: list[str]) -> None:
        super().__init__(logging.WARNING)
        self.sink = sink

    def emit(self, record: logging.LogRecord) -> None:
        self.sink.append(record.getMessage())


def call_in_worker(parent_pid: int, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> tuple[Any, list[str]]:
    """``fn(*args, **kwargs)`` and, when run outside the process ``parent_pid``, its messages.

    Returns
    -------
    value : Any
    messages : list of str
        The ``asv_safety`` warning records and the other warnings (``Category: message``),
        one line each; empty in the parent's process.
    """
    if os.getpid() == parent_pid:
        return fn(*args, **kwargs), []
    messages: list[str] = []
    handler = _Collect(messages)
    logger.addHandler(handler)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            warnings.simplefilter("ignore", FallbackWarning)  # every fallback is also a log record
            value = fn(*args, **kwargs)
    finally:
        logger.removeHandler(handler)
    return value, messages + [f"{w.category.__name__}: {w.message}" for w in caught]


def replay(messages: list[str], prefix: str = "") -> None:
    """Log a worker's messages on the ``asv_safety`` logger, one record each."""
    for message in messages:
        logger.warning("%s%s", prefix, message)
