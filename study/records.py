"""What a study records beside each piece: a lock, the current attempt and the done marker.

For a piece named NAME in folder F:

- `F/NAME.done.json`: written last, atomically, once the piece succeeded: the hash of what made
  it (configuration and inputs), the command, the time taken, its outputs (with sizes and
  sha256 content hashes) and what each piece it needs was when it ran (`made_from`);
- `F/NAME.attempt.json`: the attempt under way or the last one: its hash, process, start and,
  once over, its exit status;
- `F/.NAME.lock`: held (`flock`) by the process that runs the piece and by the command it
  started, so a piece runs once at a time; the kernel releases it when they die;
- `F/NAME.log`: the output of every attempt, appended.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import socket
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

from geodt.core.atomic import write_text_atomic

RECORD_SCHEMA = "geodt-study-piece/1"


@dataclass(frozen=True)
class RecordPaths:
    """Where a piece's records live."""

    folder: Path
    name: str

    @property
    def done(self) -> Path:
        """The done marker."""
        return self.folder / f"{self.name}.done.json"

    @property
    def attempt(self) -> Path:
        """The record of the attempt under way or the last one."""
        return self.folder / f"{self.name}.attempt.json"

    @property
    def lock(self) -> Path:
        """The lock file (never replaced or removed)."""
        return self.folder / f".{self.name}.lock"

    @property
    def log(self) -> Path:
        """The output of every attempt."""
        return self.folder / f"{self.name}.log"


def read_json(path: Path) -> dict[str, Any] | None:
    """A record, or None when it is missing or unreadable (an unreadable one counts as none:
    records are written atomically, so this is a file someone else damaged)."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError, RecursionError):
        return None
    return data if isinstance(data, dict) else None


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write a record atomically, with its schema."""
    write_text_atomic(path, json.dumps({"schema": RECORD_SCHEMA, **data}, indent=1))


def attempt_record(piece_hash: str, command: str, number: int) -> dict[str, Any]:
    """The record of an attempt that starts now."""
    return {"hash": piece_hash, "command": command, "attempt": number,
            "host": socket.gethostname(), "pid": os.getpid(), "started": time.time()}


def is_running(paths: RecordPaths) -> bool:
    """Whether some process holds the piece's lock now (probed without waiting)."""
    try:
        fd = os.open(paths.lock, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except OSError:
        return True
    finally:
        os.close(fd)
    return False


@contextmanager
def held_lock(paths: RecordPaths) -> Any:
    """Hold the piece's lock (waiting for another holder to finish); yields the open file,
    whose descriptor a started command inherits so that it holds the lock too."""
    paths.folder.mkdir(parents=True, exist_ok=True)
    handle: BinaryIO = paths.lock.open("ab")  # never replaced or removed: one inode for all
    try:
        fcntl.flock(handle.fileno(), fcntl.LOCK_EX)
        yield handle
    finally:
        handle.close()


HASH_CHUNK = 1 << 20  # bytes read at a time while hashing an output


def outputs_intact(record: dict[str, Any]) -> bool:
    """Whether every output a done marker lists is still there with its recorded size and
    content hash (a folder: there). A marker without content hashes is never intact."""
    hashes = record.get("sha256")
    if not isinstance(hashes, dict):
        return False
    for name, size in (record.get("outputs") or {}).items():
        path = Path(name)
        try:
            if size is None:
                if not path.is_dir():
                    return False
            elif path.stat().st_size != size or content_hash(path) != hashes.get(name):
                return False
        except OSError:
            return False
    return True


def content_hash(path: Path) -> str:
    """sha256 of a file's bytes."""
    sha = hashlib.sha256()
    with path.open("rb") as handle:
        while chunk := handle.read(HASH_CHUNK):
            sha.update(chunk)
    return sha.hexdigest()


def describe_outputs(paths: list[Path]) -> dict[str, int | None]:
    """Output path -> size in bytes (None for a folder), for the done marker."""
    return {str(p): (None if p.is_dir() else p.stat().st_size) for p in paths}


def hash_outputs(paths: list[Path]) -> dict[str, str | None]:
    """Output path -> sha256 of its bytes (None for a folder), for the done marker."""
    return {str(p): (None if p.is_dir() else content_hash(p)) for p in paths}
