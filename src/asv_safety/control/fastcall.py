r"""Hot-path calls of a CasADi Function on preallocated NumPy arrays, without DM objects.

A plain call ``fn(x, F, w)`` converts every argument to a ``DM``, allocates the outputs as ``DM`` and
the caller converts them back to NumPy; for a small compiled function that conversion is almost all
of the time (about 330 us against 3 us for the vessel step with its Jacobians).
:class:`FastFunction` binds one NumPy buffer per input and output to a
:class:`casadi.FunctionBuffer` (``Function.buffer``) once, and each call only copies the inputs in,
runs the function and hands the output arrays back. It works for every Function: compiled
(:func:`~asv_safety.control.codegen.compiled`) or interpreted.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from ..errors import DimensionError, SolverError

__all__ = ["FastFunction"]


def _shape(sp: ca.Sparsity) -> tuple[int, ...]:
    """The NumPy shape of an argument: ``(n,)`` for a column vector ``n x 1``, else ``(n, m)``."""
    n, m = sp.size1(), sp.size2()
    return (n,) if m == 1 else (n, m)


class _Input:
    """One input: its nonzero buffer and how a dense value lands in it."""

    def __init__(self, name: str, sp: ca.Sparsity) -> None:
        self.name = name
        self.shape = _shape(sp)
        self.buffer = np.zeros(sp.nnz())
        # Dense pattern: a column-major view of the buffer takes the value in place. Otherwise the
        # value's column-major entries at the pattern's positions are gathered.
        self.view = self.buffer.reshape(self.shape, order="F") if sp.is_dense() else None
        self.positions = None if sp.is_dense() else np.asarray(sp.find(), dtype=np.intp)
        self.accepts = {self.shape}
        if len(self.shape) == 1:
            self.accepts.add((self.shape[0], 1))
        if sp.numel() == 1:
            self.accepts.add(())

    def set(self, value: Any) -> None:
        if self.view is not None and type(value) is np.ndarray and value.shape == self.shape:
            self.view[...] = value  # the hot path: a float array of the right shape
            return
        shape = np.shape(value)
        if shape not in self.accepts:
            raise DimensionError(f"input {self.name} must have shape {self.shape}, got {shape}")
        if self.view is not None:
            self.view[...] = value if len(shape) == len(self.shape) else np.reshape(value, self.shape)
        else:
            self.buffer[:] = np.asarray(value, dtype=float).reshape(-1, order="F")[self.positions]


class _Output:
    """One output: its nonzero buffer and the dense array handed to the caller."""

    def __init__(self, sp: ca.Sparsity) -> None:
        shape = _shape(sp)
        self.buffer = np.zeros(sp.nnz())
        if sp.is_dense():
            self.dense = self.buffer.reshape(shape, order="F")  # a view: nothing to do after a call
            self.flat = None
            self.positions = None
        else:
            # Structural zeros stay zero: only the pattern's positions are written after each call.
            self.dense = np.zeros(shape, order="F")
            self.flat = self.dense.reshape(-1, order="F")  # a view of the Fortran-ordered array
            self.positions = np.asarray(sp.find(), dtype=np.intp)

    def densify(self) -> None:
        if self.flat is not None:
            self.flat[self.positions] = self.buffer


class FastFunction:
    r"""Call a :class:`casadi.Function` on NumPy arrays through ``Function.buffer``.

    Parameters
    ----------
    fn : casadi.Function
        Compiled or interpreted.
    copy : bool
        True (the default): each call returns fresh arrays. False: each call returns the same
        arrays, overwritten in place by the next call (no allocation at all); copy what you keep.

    Notes
    -----
    Shapes: an ``n x 1`` input or output is a 1-D array of shape ``(n,)`` (an input also accepts
    ``(n, 1)``), anything else ``(n, m)``; a ``1 x 1`` input also accepts a Python or NumPy
    scalar. Sparse outputs are returned dense, with their structural zeros; sparse inputs take a
    dense value and read its entries on the pattern. An instance owns its buffers: it is not
    thread-safe (give each thread its own).

    Examples
    --------
    >>> import casadi as ca
    >>> x = ca.SX.sym("x", 2)
    >>> f = FastFunction(ca.Function("f", [x], [2 * x, ca.sum1(x)]))
    >>> f([1.0, 2.0])
    (array([2., 4.]), array([3.]))
    """

    def __init__(self, fn: ca.Function, *, copy: bool = True) -> None:
        self.function = fn
        self.copy = bool(copy)
        self._inputs = [_Input(fn.name_in(i), fn.sparsity_in(i)) for i in range(fn.n_in())]
        self._outputs = [_Output(fn.sparsity_out(i)) for i in range(fn.n_out())]
        self._fb, self._evaluate = fn.buffer()
        self._code = self._fb.ret
        for i, arg in enumerate(self._inputs):
            self._fb.set_arg(i, memoryview(arg.buffer))
        for i, res in enumerate(self._outputs):
            self._fb.set_res(i, memoryview(res.buffer))
        self._results = tuple(res.dense for res in self._outputs)
        self._sparse = [res for res in self._outputs if res.flat is not None]

    @property
    def shapes_in(self) -> tuple[tuple[int, ...], ...]:
        """The shape each input takes."""
        return tuple(arg.shape for arg in self._inputs)

    @property
    def shapes_out(self) -> tuple[tuple[int, ...], ...]:
        """The shape of each returned array."""
        return tuple(res.shape for res in self._results)

    def __call__(self, *inputs: Any) -> tuple[np.ndarray, ...]:
        """Evaluate on ``inputs`` (one array-like per input, in order).

        Returns
        -------
        tuple of ndarray
            One dense array per output; reused between calls when ``copy=False``.

        Raises
        ------
        DimensionError
            Wrong number of inputs or a wrong shape.
        SolverError
            The function reported a failed evaluation (nonzero return code).
        """
        if len(inputs) != len(self._inputs):
            raise DimensionError(f"{self.function.name()} takes {len(self._inputs)} inputs, got {len(inputs)}")
        for arg, value in zip(self._inputs, inputs, strict=True):
            arg.set(value)
        self._evaluate()
        code = self._code()
        if code != 0:
            raise SolverError(f"evaluating {self.function.name()} failed (return code {code})")
        for res in self._sparse:
            res.densify()
        if self.copy:
            return tuple(a.copy() for a in self._results)
        return self._results

    def __repr__(self) -> str:
        return f"FastFunction({self.function}, copy={self.copy})"
