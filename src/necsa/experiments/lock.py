"""One writer per run directory: the exclusive lock that ``necsa train``, ``--resume`` and ``necsa sweep`` take.

A run directory's ``.lock`` file is locked (``flock``, exclusive, not waiting) for as long as a
process writes the run, and holds a line naming that process (pid, host, command, start time).
A second process that tries to write the same run directory is refused at once with that line, so
two writers never mix their files. The lock goes with the process: a killed run leaves no stale lock.
A run refused before it wrote anything (bad settings found once the env is made) leaves no directory.
"""

from __future__ import annotations

import contextlib
import os
import socket
import stat
import sys
import time
from collections.abc import Iterator
from pathlib import Path

__all__ = ["LOCK_FILE", "RunBusy", "run_lock"]

LOCK_FILE = ".lock"


class RunBusy(ValueError):
    """Another process is writing this run directory."""


def _open_lock(path: Path):
    """Open (or create) the lock file for reading and writing, never through a link: a ``.lock`` that
    is a symbolic link, a hard link to another file or not a regular file is refused, since the
    lock rewrites the file it holds."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0), 0o666)
    except OSError as e:
        if path.is_symlink():
            raise ValueError(f"{path} is a symbolic link (to {os.readlink(path)}), not this package's lock: "
                             "remove it (nothing was written)") from None  # fmt: skip
        raise ValueError(f"cannot open the run's lock {path}: {e.strerror}") from None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode) or st.st_nlink > 1:
        os.close(fd)
        what = "not a regular file" if not stat.S_ISREG(st.st_mode) else f"a hard link ({st.st_nlink} names)"
        raise ValueError(f"{path} is {what}, not this package's lock: remove it (nothing was written)")
    return os.fdopen(fd, "r+")


@contextlib.contextmanager
def run_lock(run_dir: str | os.PathLike) -> Iterator[Path]:
    """Hold the run directory's lock for the ``with`` block (creating the directory if needed).

    Raises :class:`RunBusy` naming the holder if another process has it.
    """
    import fcntl

    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise ValueError(f"--out {run_dir} is a file: give a new or an empty directory")
    created = not run_dir.exists()
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / LOCK_FILE
    f = _open_lock(path)
    try:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "another process"
            raise RunBusy(
                f"{run_dir} is being written by {holder}: wait for it to end or stop it "
                "(two processes writing one run directory would mix their files)"
            ) from None
        f.seek(0)
        f.truncate()
        command = " ".join(os.path.basename(a) if i == 0 else a for i, a in enumerate(sys.argv))
        command = command if len(command) <= 120 else command[:117] + "..."
        f.write(f"pid {os.getpid()} on {socket.gethostname()} ({command}) since {time.strftime('%Y-%m-%d %H:%M:%S')}\n")
        f.flush()
        try:
            yield run_dir
        except BaseException:
            if created and {p.name for p in run_dir.iterdir()} <= {LOCK_FILE}:  # a run refused before it began
                path.unlink(missing_ok=True)
                run_dir.rmdir()
            raise
    finally:
        f.close()  # releases the lock
