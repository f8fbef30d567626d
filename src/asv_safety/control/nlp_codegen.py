r"""NLP solvers on compiled functions: ``nlpsol`` with its objective, constraints and derivatives in C.

:func:`compiled_nlpsol` is :func:`casadi.nlpsol` with the NLP's functions (the oracle ``nlp`` and
every function the solver asks of it: the objective's gradient, the constraints' Jacobian, the
Lagrangian's Hessian) generated as one C library, compiled and cached as
:mod:`~asv_safety.control.codegen` does it (the same directory, lock and atomic rename), and
loaded with ``nlpsol(name, solver, library, options)``. The answers are those of the interpreted
solver to the last bit (``-ffp-contract=off``; ``tests/test_codegen.py``).

Keys and cost
-------------
A function of :func:`~asv_safety.control.codegen.compiled` takes its parameters as inputs; an NLP
keeps its constants (the tracking weights, the bounds) in its graph. So its library is keyed by
the serialized graph, the solver, its options (as canonical JSON), the recipe (:data:`RECIPE`),
the CasADi version, the compiler and the flags, and each scenario's problem is a library of its
own: a ``filter`` builds two (its tracking and its arrival problem), 10 to 20 s each on two
cores, once per machine. The build is logged at INFO level on the ``asv_safety`` logger, with the
switch that skips it. A cache hit builds no interpreted solver and generates no C. There is no
in-process memo: a solver holds its own statistics, so each call returns a new one.

Switches and failures
---------------------
``ASV_SAFETY_COMPILE=0`` or ``ASV_SAFETY_COMPILE_NLP=0`` (``false``/``no``/``off``) returns the
interpreted solver; so does a missing compiler (logged at INFO level) and a failed build (a
WARNING).
"""

from __future__ import annotations

import json
import logging
import subprocess
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import casadi as ca

from .codegen import (
    MEMO,
    CompileError,
    FunctionMemo,
    build_and_load,
    build_key,
    cache_directory,
    compile_enabled,
    compiler_command,
)

logger = logging.getLogger(__name__)

__all__ = ["COMPILE_NLP_ENV", "NLP_FLAGS", "RECIPE", "compiled_nlpsol"]

COMPILE_NLP_ENV = "ASV_SAFETY_COMPILE_NLP"
"""Environment variable: ``0``/``false``/``no``/``off`` keeps the NLP solvers interpreted."""
NLP_FLAGS: tuple[str, ...] = ("-O1", "-fPIC", "-shared", "-ffp-contract=off")
"""Compiler flags: an NLP's megabytes of C built in 17 s at ``-O1`` against 41 s at ``-O2`` (one machine)."""
RECIPE = "nlp-oracle-and-solver-functions/1"
"""What the library holds and how it is generated; part of the key, changed with the recipe."""


def compiled_nlpsol(name: str, solver: str, nlp: dict[str, ca.SX], options: dict[str, Any], *,
                    enabled: bool | None = None, compiler: str | Sequence[str] | None = None,
                    flags: Sequence[str] = NLP_FLAGS, cache_dir: str | Path | None = None, timeout: float = 900.0,
                    memo: FunctionMemo = MEMO) -> ca.Function:
    """``casadi.nlpsol(name, solver, nlp, options)`` with its NLP's functions compiled and cached.

    Parameters
    ----------
    name, solver, nlp, options
        As for :func:`casadi.nlpsol`; ``nlp`` holds ``x``, ``p``, ``f`` and ``g`` (SX), ``options``
        only JSON values.
    enabled : bool, optional
        Compile or not; None follows ``$ASV_SAFETY_COMPILE`` and ``$ASV_SAFETY_COMPILE_NLP``.
    compiler, cache_dir, timeout
        As for :func:`~asv_safety.control.codegen.compiled`.
    flags : sequence of str
        :data:`NLP_FLAGS` by default.
    memo : FunctionMemo
        Counts the compiler runs (:data:`~asv_safety.control.codegen.MEMO` by default).

    Returns
    -------
    casadi.Function
        The solver, on the loaded library when compiling is enabled and succeeds, else interpreted.

    Raises
    ------
    ConfigError
        If a switch holds anything but ``0/1``, ``true/false``, ``yes/no``, ``on/off``.
    """
    if not (compile_enabled() and compile_enabled(COMPILE_NLP_ENV) if enabled is None else enabled):
        return ca.nlpsol(name, solver, nlp, options)
    command = compiler_command(compiler)
    if not command:
        logger.info("no C compiler found (set CC); the NLP %s stays interpreted", name)
        return ca.nlpsol(name, solver, nlp, options)
    oracle = ca.Function("nlp", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]], ["x", "p"], ["f", "g"])
    built: list[ca.Function] = []

    def source() -> str:  # the interpreted solver's functions, generated only when the library is missing
        logger.info("compiling the NLP %s (once per machine, 10 to 20 s; %s=0 skips it)", name, COMPILE_NLP_ENV)
        built.append(ca.nlpsol(name, solver, nlp, options))
        gen = ca.CodeGenerator("nlp_deps", {"with_header": False})
        gen.add(oracle)
        for dep in built[0].get_function():
            gen.add(built[0].get_function(dep))
        return gen.dump()

    try:
        key = build_key("\x1f".join([RECIPE, solver, json.dumps(options, sort_keys=True), oracle.serialize()]),
                        command, flags)
        directory = Path(cache_dir) if cache_dir is not None else cache_directory()
        return build_and_load(lambda lib: ca.nlpsol(name, solver, str(lib), options), source,
                              directory / f"nlp_{name}-{key[:32]}.so", command, flags, timeout, memo)
    except (OSError, RuntimeError, TypeError, subprocess.SubprocessError, CompileError) as exc:
        logger.warning("compiling the NLP %s failed, using the interpreted solver: %s", name, exc)
        return built[0] if built else ca.nlpsol(name, solver, nlp, options)
