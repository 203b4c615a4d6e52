"""Exclusive locks between geodt processes: a manifest's read-modify-write, a download.

A lock is `flock` on a hidden file beside the path it guards, `.<name>.lock`, there only while it
is held. The holder removes the lock file before it lets go, and a process that gets the lock of
a file no longer under that name tries again, so two processes never both hold it.
"""

from __future__ import annotations

import fcntl
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from geodt.core.atomic import make_parent, write_error
from geodt.core.errors import LockError

# How long a command waits for another one's manifest update (each takes milliseconds).
LOCK_TIMEOUT_S = 60.0
_LOCK_POLL_S = 0.02


def lock_path(path: Path) -> Path:
    """The lock file that guards `path`: `.<name>.lock` beside it."""
    return path.with_name(f".{path.name}.lock")


@contextmanager
def file_lock(path: Path, timeout: float | None = None, held_by: str = "another process"
              ) -> Iterator[None]:
    """Hold the lock that guards `path`, waiting up to `timeout` seconds (default
    LOCK_TIMEOUT_S) for another process to let go; LockError naming `path` after that."""
    timeout = LOCK_TIMEOUT_S if timeout is None else timeout
    lock = lock_path(path)
    make_parent(path)
    deadline = time.monotonic() + timeout
    while True:
        fd = _open_lock(lock, path)
        if _try_lock(fd) and _still_named(fd, lock):
            break
        os.close(fd)
        if time.monotonic() >= deadline:
            waited = f" (waited {timeout:g} s)" if timeout > 0 else ""
            raise LockError(path, None, f"locked by {held_by}{waited}: {lock}; try again, or "
                            "remove the lock file if no geodt command is running")
        time.sleep(_LOCK_POLL_S)
    try:
        yield
    finally:
        lock.unlink(missing_ok=True)
        os.close(fd)


def _open_lock(lock: Path, path: Path) -> int:
    try:
        return os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as exc:
        raise write_error(path, exc) from None


def _try_lock(fd: int) -> bool:
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


def _still_named(fd: int, lock: Path) -> bool:
    """Whether the locked file is still the one under the lock's name (its holder removes it
    before letting go)."""
    try:
        return os.stat(lock).st_ino == os.fstat(fd).st_ino
    except FileNotFoundError:
        return False
