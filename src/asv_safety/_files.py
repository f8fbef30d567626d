"""Files: atomic writes, guarded reads of input files, and checks of output folders.

Atomic writes go to a temporary file beside the target, then a rename over it. Input files are
read only when they are regular files under a size limit, decoded as UTF-8; a FIFO or a device
is refused from its file type, never opened for reading (that could block forever). Output
folders are checked before any work starts, so that a bad ``--out`` costs nothing.
"""

from __future__ import annotations

import os
import re
import stat
import tempfile
from collections.abc import Iterable
from pathlib import Path

from .errors import ConfigError

__all__ = ["atomic_write_text", "check_output_dir", "irregular_kind", "publish", "read_text_file", "replace_section",
           "safe_file_name", "write_section"]

_UNSAFE = re.compile(r"[^A-Za-z0-9._-]")
_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def publish(tmp: str | Path, path: Path) -> None:
    """Rename a finished temporary file over ``path`` with ordinary permissions.

    ``mkstemp`` creates files readable by the owner only; the result keeps the
    mode of the file it replaces, or gets ``0o644``.
    """
    mode = path.stat().st_mode & 0o777 if path.exists() else 0o644
    os.chmod(tmp, mode)
    os.replace(tmp, path)


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write ``text`` to a temporary file beside ``path``, then rename it over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        publish(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _kind(mode: int) -> str:
    return next((name for test, name in _KINDS if test(mode)), "not a regular file")


def irregular_kind(path: str | Path) -> str | None:
    """What stands at ``path`` when it is neither absent nor a regular file (a broken link counts)."""
    if not os.path.lexists(path):
        return None
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return "a broken symbolic link"
    return None if stat.S_ISREG(mode) else _kind(mode)


def read_text_file(path: str | Path, what: str, limit: int) -> str:
    """The UTF-8 text of a regular file of at most ``limit`` bytes (a leading BOM dropped).

    Raises
    ------
    ConfigError
        One line naming the file: missing, unreadable, a directory, a FIFO, a device, too
        large, binary or UTF-16, or not valid UTF-8.
    """
    shown = repr(str(path))
    try:
        info = os.stat(path)
        if not stat.S_ISREG(info.st_mode):
            raise ConfigError(f"cannot read {what} {shown}: it is {_kind(info.st_mode)}, not a regular file")
        if info.st_size > limit:
            raise ConfigError(f"cannot read {what} {shown}: {info.st_size} bytes, over the limit of {limit} bytes")
        # O_NONBLOCK: should the path have been swapped for a FIFO since the stat, open() does not block
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0))
        try:
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                raise ConfigError(f"cannot read {what} {shown}: not a regular file")
            chunks, size = [], 0
            while size <= limit and (chunk := os.read(fd, limit + 1 - size)):
                chunks.append(chunk)
                size += len(chunk)
        finally:
            os.close(fd)
    except ConfigError:
        raise
    except (OSError, ValueError) as exc:  # ValueError: a NUL byte in the path
        raise ConfigError(f"cannot read {what} {shown}: {getattr(exc, 'strerror', None) or exc}") from None
    data = b"".join(chunks)
    if len(data) > limit:
        raise ConfigError(f"cannot read {what} {shown}: over the limit of {limit} bytes")
    if b"\x00" in data:
        raise ConfigError(f"cannot read {what} {shown}: it holds NUL bytes (binary, or UTF-16), not UTF-8 text")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"cannot read {what} {shown}: not UTF-8 text (byte {exc.start})") from None
    return text.removeprefix("\ufeff")


def safe_file_name(label: str, max_length: int = 100) -> str:
    """A file name made from a label: never a path, never hidden, never empty.

    Every character other than an ASCII letter, a digit, ``.``, ``_`` or ``-`` becomes ``_``;
    so do leading dots (no ``..``, no hidden folder); the result is cut to ``max_length``
    characters, and an empty result is ``"scenario"``. ``"../../x"`` becomes ``"___.._x"``.
    """
    name = _UNSAFE.sub("_", label)
    stripped = name.lstrip(".")
    name = "_" * (len(name) - len(stripped)) + stripped
    return name[:max_length] or "scenario"


def check_output_dir(path: str | Path, option: str = "--out", files: Iterable[str] = ()) -> Path:
    """Refuse an output folder that is a file, or that cannot be created or written.

    Nothing is created: the folder itself, or its nearest existing ancestor, must be a
    directory in which a file can be made (tried with a temporary file, removed at once).
    Each of ``files`` (the names the command writes or reads there) must be a regular file
    where it exists: a directory, a FIFO or a device in its place would make the work fail at
    its end, or a read of it block.

    Raises
    ------
    ConfigError
        One line naming ``option`` and the path.
    """
    p = Path(path)
    shown = repr(str(p))
    try:
        if os.path.lexists(p) and not p.exists():
            raise ConfigError(f"{option} {shown} is a broken symbolic link", field=option)
        if p.exists() and not p.is_dir():
            raise ConfigError(f"{option} {shown} exists and is not a directory", field=option)
        probe = p.absolute()
        while not probe.exists():
            probe = probe.parent
        if not probe.is_dir():
            raise ConfigError(f"{option} {shown}: {str(probe)!r} is not a directory", field=option)
        fd, tmp = tempfile.mkstemp(dir=probe, prefix=".asv-safety-probe-")
        os.close(fd)
        os.unlink(tmp)
        for name in files if probe == p.absolute() else ():  # only an existing folder holds them
            kind = irregular_kind(p / name)
            if kind is not None:
                raise ConfigError(f"{option} {shown}: {name} is {kind}, not a regular file", field=option)
    except ConfigError:
        raise
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{option} {shown} is not writable: {getattr(exc, 'strerror', None) or exc}",
                          field=option) from None
    return p


def replace_section(text: str, section: str) -> str:
    """``text`` (markdown) with the ``## `` section that ``section``'s first line heads replaced by
    ``section``, up to the next ``## `` heading (appended when the page has no such section).
    """
    heading = section.splitlines()[0]
    start = text.find(heading)
    if start < 0:
        return text.rstrip("\n") + "\n\n" + section
    end = text.find("\n## ", start + len(heading))
    rest = "" if end < 0 else text[end + 1:]
    return text[:start] + section + ("\n" + rest if rest else "")


def write_section(path: str | Path, section: str) -> None:
    """Replace (or append) ``section`` in the markdown page at ``path`` (:func:`replace_section`), atomically."""
    page = Path(path)
    atomic_write_text(page, replace_section(page.read_text(encoding="utf-8"), section))
