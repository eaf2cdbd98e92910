"""Writing files so that a crash never leaves a half-written one, and reading only regular files
(numpy only, used by every layer).

:func:`atomic_write` is the one writer of every file the package produces (memories, policies,
checkpoint files, configs, CSV rewrites, reports and their figures). It writes to a temporary file
in the same directory, flushes it to disk, then renames it over the target: a reader sees the old
file or the new one, never a mix. It also

- refuses a target that exists and is not a regular file (a directory, a device such as
  ``/dev/null``, a FIFO, a socket), since renaming over it would replace it by a file; a symbolic
  link to a regular file is followed, and the file it points to is what gets replaced;
- gives the new file the mode a plain ``open()`` would (``0o666`` less the umask), or the mode of
  the file it replaces;
- turns any failure of the write (disk full, no permission, a read-only filesystem), including one
  that a library wraps in its own exception (``torch.save`` raises ``RuntimeError``), into an
  ``OSError`` that names the file and the cause, with the temporary file removed and the target
  untouched.

:func:`open_regular` (with :func:`read_text`, :func:`read_bytes`) is how the package opens every file
it reads: only a regular file is opened, so a FIFO or a device planted where a run's file should be
is a one-line error, never a reader blocked forever or reading without end.
"""

from __future__ import annotations

import errno
import io
import os
import re
import stat
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

import numpy as np

__all__ = ["atomic_write", "atomic_savez", "check_reachable", "check_target", "is_leftover", "open_regular",
           "read_bytes", "read_text", "remove_leftovers", "synced_write"]  # fmt: skip

Data = bytes | str | Callable[[BinaryIO], None]


class _File(io.FileIO):
    """A file that remembers the first error of a write, so that a library's own wrapping of it
    (torch's ``RuntimeError``) can be traced back to the cause."""

    error: OSError | None = None

    def write(self, b) -> int:
        try:
            return super().write(b)
        except OSError as e:
            self.error = self.error or e
            raise


class _WriteError(OSError):
    """A write failure already described for the user (the file and the cause)."""


def _error(cause: OSError, message: str) -> OSError:
    """An ``OSError`` with ``cause``'s errno whose text is ``message`` alone (no ``[Errno N]`` prefix)."""
    e = _WriteError(message)
    e.errno = cause.errno  # (setting strerror or filename too would bring the prefix back)
    return e


def _kind(mode: int) -> str:
    for test, name in ((stat.S_ISDIR, "a directory"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISFIFO, "a FIFO"),
                       (stat.S_ISSOCK, "a socket")):  # fmt: skip
        if test(mode):
            return name
    return "not a regular file"


def check_target(path: str | os.PathLike) -> Path:
    """The file that writing ``path`` replaces: ``path`` itself, or the file a symbolic link points to.

    Raises ``ValueError`` if that exists and is not a regular file (nothing is written then).
    """
    path = Path(path)
    target = path.resolve() if path.is_symlink() else path
    try:
        mode = os.stat(target).st_mode
    except FileNotFoundError:
        return target
    except OSError as e:
        raise _error(e, f"cannot write {path}: {e.strerror}") from None
    if not stat.S_ISREG(mode):
        shown = path if target == path else f"{path} (a link to {target})"
        raise ValueError(f"{shown} is {_kind(mode)}, not a file: give the path of a file to write (nothing written)")
    return target


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _write_file(path: str | os.PathLike, data: Data, shown: Path) -> None:
    """Write ``data`` into the file at ``path`` and fsync it; any failure becomes an ``OSError`` naming ``shown``."""
    try:
        raw = _File(path, "wb")
    except OSError as e:
        raise _error(e, f"could not write {shown}: {e.strerror}") from None
    f = io.BufferedWriter(raw)
    try:
        if callable(data):
            data(f)
        else:
            f.write(data.encode() if isinstance(data, str) else data)
        f.flush()
        os.fsync(raw.fileno())
    except Exception as e:
        try:
            f.close()
        except OSError:  # the buffer's rest cannot be written either: the error below says why
            raw.close()
        cause = raw.error if raw.error is not None else e if isinstance(e, OSError) else None
        if cause is None:
            raise
        raise _error(cause, f"could not write {shown}: {cause.strerror or cause} (nothing was written)") from None
    except BaseException:
        raw.close()
        raise
    f.close()


def synced_write(path: str | os.PathLike, data: Data) -> None:
    """Write ``data`` (bytes, text, or a function writing to the open binary file) into a new file and
    fsync it (for files inside a directory that is itself renamed into place, as checkpoints are)."""
    path = check_target(path)
    _write_file(path, data, path)


def atomic_write(path: str | os.PathLike, data: Data) -> Path:
    """Replace ``path`` by ``data`` atomically (temporary file, fsync, rename); return the path.

    See the module docstring for what is refused and how failures are reported.
    """
    shown = Path(path)
    target = check_target(shown)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        mode = stat.S_IMODE(os.stat(target).st_mode) if target.exists() else 0o666 & ~_umask()
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    except OSError as e:
        raise _error(e, f"could not write {shown}: {e.strerror}") from None
    os.close(fd)
    try:
        os.chmod(tmp, mode)
        _write_file(tmp, data, shown)
        os.replace(tmp, target)
    except _WriteError:
        _remove(tmp)
        raise
    except OSError as e:
        _remove(tmp)
        raise _error(e, f"could not write {shown}: {e.strerror or e} (nothing was written)") from None
    except BaseException:
        _remove(tmp)
        raise
    return shown


def check_reachable(path: str | os.PathLike, flag: str) -> None:
    """Refuse, naming ``flag``, a path that a link makes unreachable: a loop of links on the way, or a
    link at the path itself whose target is missing (``mkdir`` would then say "File exists")."""
    p = os.fspath(path)
    try:
        os.stat(p)
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise ValueError(f"{flag} {p}: a loop of symbolic links on the way to it: remove the link or give "
                             f"another {flag}") from None  # fmt: skip
        if e.errno == errno.ENOENT and os.path.islink(p):
            raise ValueError(f"{flag} {p} is a symbolic link to {os.readlink(p)!r}, which does not exist: create "
                             f"the target, remove the link or give another {flag}") from None  # fmt: skip


_LEFTOVER = re.compile(r"\..+\.[a-z0-9_]{8}\.tmp")  # atomic_write's temporary file (tempfile.mkstemp's names)


def is_leftover(name: str) -> bool:
    """Whether a file name is one of :func:`atomic_write`'s temporary files (left by a writer killed mid-write)."""
    return _LEFTOVER.fullmatch(name) is not None


def remove_leftovers(directory: str | os.PathLike) -> list[str]:
    """Delete :func:`atomic_write`'s leftover temporary files (regular files only) in ``directory``.

    Call it only where no writer can be at work, under the directory's lock. Returns the names removed."""
    d = Path(directory)
    if not d.is_dir():
        return []
    removed = []
    for p in d.iterdir():
        if is_leftover(p.name) and stat.S_ISREG(p.lstat().st_mode):  # never a link, never a directory
            p.unlink()
            removed.append(p.name)
    return removed


def _remove(tmp: str) -> None:
    try:
        os.unlink(tmp)
    except OSError:
        pass


def atomic_savez(path: str | os.PathLike, arrays: dict[str, np.ndarray]) -> Path:
    """``numpy.savez`` of ``arrays`` (no pickle) into ``path``, atomically."""
    return atomic_write(path, lambda f: np.savez(f, **arrays))


# ----------------------------------------------------------------------------------------- reading
def open_regular(path: str | os.PathLike, mode: str = "r", newline: str | None = None):
    """Open ``path`` (``r``, ``rb``, or ``a`` to append, creating it) only if it is a regular file.

    A FIFO would block the reader forever, and a device (``/dev/zero``) would be read without end,
    so either is refused with a ``ValueError`` naming what the path is. The check is made on the
    opened file (``fstat``, the open itself not blocking), so a file swapped in between cannot slip
    past it. A symbolic link to a regular file is followed.
    """
    path = Path(path)
    flags = {"r": os.O_RDONLY, "rb": os.O_RDONLY, "a": os.O_WRONLY | os.O_APPEND | os.O_CREAT}[mode]
    try:
        fd = os.open(path, flags | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0), 0o666)
    except FileNotFoundError:
        raise
    except OSError as e:
        try:
            kind = _kind(os.stat(path).st_mode)
        except OSError:
            kind = None
        if kind is not None and kind != "not a regular file":
            raise ValueError(f"{path} is {kind}, not a file: remove it or give the path of a file") from None
        raise _error(e, f"cannot open {path}: {e.strerror}") from None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        os.close(fd)
        raise ValueError(f"{path} is {_kind(st.st_mode)}, not a file: remove it or give the path of a file")
    os.set_blocking(fd, True)
    if mode == "rb":
        return os.fdopen(fd, "rb")
    return os.fdopen(fd, mode, newline=newline, encoding="utf-8")


def read_text(path: str | os.PathLike) -> str:
    """The text of a regular file (:func:`open_regular`'s checks)."""
    with open_regular(path) as f:
        return f.read()


def read_bytes(path: str | os.PathLike) -> bytes:
    """The bytes of a regular file (:func:`open_regular`'s checks)."""
    with open_regular(path, "rb") as f:
        return f.read()
