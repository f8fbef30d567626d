r"""Compiled CasADi functions: C generated once per structure, cached on disk, loaded once per process.

:func:`compiled` turns a :class:`casadi.Function` into an equivalent Function loaded from a shared
library. The library is built from the C source CasADi generates for the function
(:class:`casadi.CodeGenerator`), with the system C compiler, and loaded with :func:`casadi.external`.
NLP solvers on compiled functions, keyed by their constants, are :mod:`~asv_safety.control.nlp_codegen`'s.

Where the libraries live and when they are rebuilt
---------------------------------------------------
A library is named by the SHA-256 of everything that determines its machine code: the generated C
source (which spells out the whole expression graph, its constants and its sparsity patterns), the
CasADi version, the compiler (its command and the identity of its executable) and the flags. Two
controllers with the same problem structure therefore share one library, whatever their parameter
values (those are inputs of the function, not constants in it). The libraries are kept in
``$ASV_SAFETY_CACHE/compiled`` if ``ASV_SAFETY_CACHE`` is set, otherwise in
``$XDG_CACHE_HOME/asv_safety/compiled`` or ``~/.cache/asv_safety/compiled``; the directory may be
deleted at any time and is never pruned.

Several processes may build the same function at once: a build holds an advisory lock on
``<library>.lock`` (POSIX ``flock``), so one process compiles and the others wait and load its
result, and the compiler writes into a private temporary directory beside the library, which is
renamed into place only when the compiler succeeded. A library under its final name is therefore
always complete; a half-written or failed build is never loaded.

Bit-for-bit agreement
---------------------
The default flags are ``-O2 -fPIC -shared -ffp-contract=off``: no fused multiply-add contraction
and no fast-math, so the compiled code performs the same IEEE operations in the same order as
CasADi's virtual machine. On x86-64 with GCC 12 the compiled vessel step and an N = 30 ``mapaccum``
rollout agree with the interpreted functions bit for bit (``tests/test_codegen.py``).

Switches and failures
---------------------
``ASV_SAFETY_COMPILE=0`` (or ``false``/``no``/``off``) selects the interpreted functions everywhere
(the NLP solvers of :mod:`~asv_safety.control.nlp_codegen` too); an explicit ``enabled=``
argument overrides it. Without a C
compiler the interpreted function is returned (logged at INFO level). A failing compiler, a
compiler timeout, an unwritable cache or an unloadable library never raises: it is logged as a
WARNING on the ``asv_safety`` logger and the interpreted function is returned, which gives the
same results.

The loaded functions carry no derivative information: differentiate (``jacobian``, ``forward``)
before compiling, and compile the derivative functions you need.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import casadi as ca

from ..errors import AsvSafetyError, ConfigError

try:  # POSIX advisory locks; without them concurrent builds are still safe (atomic rename), only redundant
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

__all__ = [
    "COMPILE_ENV",
    "CACHE_ENV",
    "DEFAULT_FLAGS",
    "MEMO",
    "CompileError",
    "FunctionMemo",
    "build_key",
    "cache_directory",
    "compile_enabled",
    "compiled",
    "compiler_command",
    "build_and_load",
    "find_compiler",
    "generate_source",
]

logger = logging.getLogger(__name__)

COMPILE_ENV = "ASV_SAFETY_COMPILE"
"""Environment variable: ``0``/``false``/``no``/``off`` disables compilation."""
CACHE_ENV = "ASV_SAFETY_CACHE"
"""Environment variable: the cache's root directory."""
DEFAULT_FLAGS: tuple[str, ...] = ("-O2", "-fPIC", "-shared", "-ffp-contract=off")
"""Compiler flags; ``-ffp-contract=off`` keeps the VM's rounding (no fused multiply-add)."""
# Linked after the source. ``-z defs`` turns an unresolved symbol (a graph that calls an
# already-compiled external function) into a link error instead of a crash at the first call.
_LINK: tuple[str, ...] = ("-lm", "-Wl,-z,defs") if sys.platform.startswith("linux") else ("-lm",)
_FALSE, _TRUE = ("0", "false", "no", "off"), ("", "1", "true", "yes", "on")


class CompileError(AsvSafetyError):
    """The C compiler failed, or the library it produced does not match the function."""


class FunctionMemo:
    """In-process memo of loaded compiled functions, keyed by :func:`build_key`.

    This is the module's only mutable state (its one instance is :data:`MEMO`): a cache of loaded
    :class:`casadi.Function` objects, which are immutable, so sharing them is safe; it also counts
    the compiler runs, which tests and benchmarks read. It is thread-safe; :meth:`clear` empties it
    (tests use a fresh instance, passed as ``compiled(..., memo=FunctionMemo())``).
    """

    def __init__(self) -> None:
        self._loaded: dict[str, ca.Function] = {}
        self._lock = threading.Lock()
        self.compiler_runs = 0
        """Number of times this memo's builds invoked the C compiler."""

    def get(self, key: str) -> ca.Function | None:
        """The function loaded under ``key``, or None."""
        with self._lock:
            return self._loaded.get(key)

    def put(self, key: str, fn: ca.Function) -> ca.Function:
        """Remember ``fn`` under ``key``; returns the function now stored (the first one wins)."""
        with self._lock:
            return self._loaded.setdefault(key, fn)

    def count_compile(self) -> None:
        """Record one compiler run."""
        with self._lock:
            self.compiler_runs += 1

    def clear(self) -> None:
        """Forget every loaded function and reset the compiler count."""
        with self._lock:
            self._loaded.clear()
            self.compiler_runs = 0

    def __len__(self) -> int:
        with self._lock:
            return len(self._loaded)


MEMO = FunctionMemo()
"""The process-wide memo used by :func:`compiled` by default."""


def compile_enabled(variable: str = COMPILE_ENV) -> bool:
    """Whether an environment switch allows compilation (unset: yes).

    Parameters
    ----------
    variable : str
        Its name: ``ASV_SAFETY_COMPILE`` by default (``ASV_SAFETY_COMPILE_NLP`` for the NLP solvers).

    Raises
    ------
    ConfigError
        If the variable holds anything but ``0/1``, ``true/false``, ``yes/no``, ``on/off``.
    """
    value = os.environ.get(variable, "").strip().lower()
    if value in _FALSE:
        return False
    if value in _TRUE:
        return True
    raise ConfigError(f"{variable} must be 0 or 1 (or true/false, yes/no, on/off), got {value!r}",
                      field=variable)


def cache_directory() -> Path:
    """The directory of the compiled libraries: ``<cache root>/compiled``.

    The root is ``$ASV_SAFETY_CACHE``, else ``$XDG_CACHE_HOME/asv_safety``, else
    ``~/.cache/asv_safety``.
    """
    root = os.environ.get(CACHE_ENV)
    if root:
        return Path(root).expanduser() / "compiled"
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
    return base / "asv_safety" / "compiled"


def find_compiler() -> tuple[str, ...] | None:
    """The C compiler command: ``$CC`` (split like a shell would), else ``cc``, ``gcc`` or ``clang``.

    Returns None when none of them is on ``PATH``.
    """
    cc = os.environ.get("CC", "").strip()
    candidates = [tuple(shlex.split(cc))] if cc else [("cc",), ("gcc",), ("clang",)]
    for command in candidates:
        path = shutil.which(command[0])
        if path is not None:
            return (path, *command[1:])
    return None


def compiler_command(compiler: str | Sequence[str] | None) -> tuple[str, ...] | None:
    """``compiler`` as a command (a string is split like a shell would), or :func:`find_compiler` for None."""
    if compiler is None:
        return find_compiler()
    return tuple(shlex.split(compiler) if isinstance(compiler, str) else compiler)


def generate_source(fn: ca.Function) -> str:
    """The C source CasADi generates for ``fn`` (one translation unit, no header)."""
    gen = ca.CodeGenerator(fn.name(), {"with_header": False})
    gen.add(fn)
    return gen.dump()


def _compiler_identity(command: Sequence[str]) -> str:
    """The command plus the resolved executable's size and modification time (an upgrade changes it)."""
    exe = shutil.which(command[0]) or command[0]
    try:
        st = Path(exe).resolve().stat()
        stamp = f"{Path(exe).resolve()}:{st.st_size}:{st.st_mtime_ns}"
    except OSError:
        stamp = exe
    return "\x1f".join([*command, stamp])


def build_key(source: str, command: Sequence[str], flags: Sequence[str]) -> str:
    """SHA-256 (hex) of the C source, the CasADi version, the compiler's identity and the flags."""
    h = hashlib.sha256()
    for part in (ca.__version__, _compiler_identity(command), "\x1f".join([*flags, *_LINK]), source):
        h.update(part.encode())
        h.update(b"\x00")
    return h.hexdigest()


def compiled(fn: ca.Function, *, enabled: bool | None = None, compiler: str | Sequence[str] | None = None,
             flags: Sequence[str] = DEFAULT_FLAGS, cache_dir: str | Path | None = None,
             timeout: float = 900.0, memo: FunctionMemo = MEMO) -> ca.Function:
    """An equivalent Function loaded from a compiled, cached shared library, or ``fn`` itself.

    Parameters
    ----------
    fn : casadi.Function
        Any function CasADi can generate C code for (SX or MX; ``map``/``mapaccum`` are fine).
    enabled : bool, optional
        Compile or not; None (the default) follows ``$ASV_SAFETY_COMPILE`` (unset: compile).
    compiler : str or sequence of str, optional
        The compiler command (a string is split like a shell would); default :func:`find_compiler`.
    flags : sequence of str
        Compiler flags, :data:`DEFAULT_FLAGS` by default; ``-lm`` (and ``-Wl,-z,defs`` on Linux)
        are appended at link time.
    cache_dir : path, optional
        Where the libraries are kept; default :func:`cache_directory`.
    timeout : float
        Seconds the compiler may run before the build is abandoned (then: interpreted).
    memo : FunctionMemo
        In-process memo; :data:`MEMO` by default.

    Returns
    -------
    casadi.Function
        The loaded external function (same name, inputs, outputs and sparsity as ``fn``) when
        compilation is enabled and succeeds; otherwise ``fn`` itself.

    Notes
    -----
    Cost: generating the C source is always paid (it is the cache key; about 20 ms for the vessel
    step, 1 s for a fully expanded 30-step SX horizon). A memo hit then costs nothing more; a disk
    hit one ``dlopen``; a miss one compiler run.
    """
    if not isinstance(fn, ca.Function):
        raise ConfigError(f"compiled() needs a casadi.Function, got {type(fn).__name__}")
    if not (compile_enabled() if enabled is None else enabled):
        logger.debug("compilation disabled; %s stays interpreted", fn.name())
        return fn
    command = compiler_command(compiler)
    if not command:
        logger.info("no C compiler found (set CC); %s stays interpreted", fn.name())
        return fn
    try:
        source = generate_source(fn)
        key = build_key(source, command, flags)
        hit = memo.get(key)
        if hit is not None:
            return hit
        directory = Path(cache_dir) if cache_dir is not None else cache_directory()
        loaded = build_and_load(lambda lib: _load(fn, lib), source, directory / f"{fn.name()}-{key[:32]}.so",
                                command, flags, timeout, memo)
    except (OSError, RuntimeError, subprocess.SubprocessError, CompileError) as exc:
        logger.warning("compiling CasADi function %s failed, using the interpreted function: %s", fn.name(), exc)
        return fn
    return memo.put(key, loaded)


def build_and_load(load: Callable[[Path], ca.Function], source: str | Callable[[], str], lib: Path,
                   command: Sequence[str], flags: Sequence[str], timeout: float, memo: FunctionMemo) -> ca.Function:
    """``load(lib)``, compiling ``source`` (a string, or a callable giving it) into ``lib`` first when the
    library is missing, under ``lib``'s lock; a cached library that does not load is rebuilt once, a
    fresh one that does not load is removed (so the next process does not try it again) and the error
    raised.
    """
    lib.parent.mkdir(parents=True, exist_ok=True)
    with _exclusive(lib.with_name(lib.name + ".lock")):
        fresh = not lib.exists()
        if fresh:
            _compile(source() if callable(source) else source, lib, command, flags, timeout)
            memo.count_compile()
        try:
            return load(lib)
        except (RuntimeError, CompileError) as exc:
            if fresh:
                lib.unlink(missing_ok=True)
                raise
            logger.warning("cached library %s is unusable (%s); rebuilding it", lib, exc)
            lib.unlink()
            _compile(source() if callable(source) else source, lib, command, flags, timeout)
            memo.count_compile()
            return load(lib)


@contextmanager
def _exclusive(lock: Path) -> Iterator[None]:
    """Hold an exclusive advisory lock on ``lock`` (a no-op where ``fcntl`` does not exist)."""
    if fcntl is None:  # pragma: no cover - Windows
        yield
        return
    with open(lock, "a") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


def _compile(source: str, lib: Path, command: Sequence[str], flags: Sequence[str], timeout: float) -> None:
    """Compile ``source`` in a private directory beside ``lib``, then rename the library onto ``lib``."""
    work = Path(tempfile.mkdtemp(prefix=f".{lib.stem}.", suffix=".build", dir=lib.parent))
    try:
        c_file, out = work / f"{lib.stem}.c", work / lib.name
        c_file.write_text(source, encoding="utf-8")
        argv = [*command, *flags, str(c_file), "-o", str(out), *_LINK]
        proc = subprocess.run(argv, capture_output=True, text=True, timeout=timeout, check=False)
        if proc.returncode != 0 or not out.is_file():
            tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
            raise CompileError(f"{shlex.join(argv[:1])} exited with {proc.returncode}: {' | '.join(tail)}")
        os.replace(out, lib)  # same directory, same file system: atomic
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _load(fn: ca.Function, lib: Path) -> ca.Function:
    """Load ``fn``'s symbols from ``lib`` and check the signature matches."""
    ext = ca.external(fn.name(), str(lib))
    same = (ext.n_in() == fn.n_in() and ext.n_out() == fn.n_out()
            and all(ext.sparsity_in(i) == fn.sparsity_in(i) for i in range(fn.n_in()))
            and all(ext.sparsity_out(i) == fn.sparsity_out(i) for i in range(fn.n_out())))
    if not same:
        raise CompileError(f"{lib} does not hold a function with the signature of {fn}")
    return ext
