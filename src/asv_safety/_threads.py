"""One BLAS thread while a control step runs.

A control step's matrix products are small to medium (a few thousand rows by a few dozen
columns at most). OpenBLAS splits them across every core it finds, and on a machine whose cores
are busy (parallel campaign episodes, a simulator, the estimator of another vessel) its threads
wait for each other. Measured on 2 cores with two other processes running, 100 steps of
``configs/paper.toml``: the ``filter`` mode's median step took 47.6 ms with OpenBLAS's two
threads and 17.8 ms with this limit, the same trajectory to the digit. One thread is also one
order of operations, whatever the machine.
The limit is set for the step only (the caller's own numpy keeps its settings), and costs about
20 us per step.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, TypeVar

from threadpoolctl import ThreadpoolController

__all__ = ["BlasThreads", "one_blas_thread"]

F = TypeVar("F", bound=Callable[..., Any])


class BlasThreads:
    """The BLAS libraries loaded when it is made, and a context that runs them on one thread."""

    def __init__(self) -> None:
        self._pool = ThreadpoolController()

    def one(self) -> Any:
        """A context manager: one BLAS thread inside, the previous limits restored after."""
        return self._pool.limit(limits=1, user_api="blas")


def one_blas_thread(method: F) -> F:
    """Run ``method`` of an object with a ``_blas`` :class:`BlasThreads` on one BLAS thread."""

    @functools.wraps(method)
    def wrapped(self: Any, *args: Any, **kwargs: Any) -> Any:
        with self._blas.one():
            return method(self, *args, **kwargs)

    return wrapped  # type: ignore[return-value]
