"""Locks between geodt processes (`core.locks`): the lock file's life and the race its holder's
removal of it would open."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

import geodt.core.locks as locks
from geodt.core.errors import LockError
from geodt.core.locks import file_lock, lock_path


def test_a_lock_file_removed_before_it_was_locked_is_let_go(tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    """Between opening the lock file and locking it, its holder may remove it and let go: the
    lock then got is on a file no one else will open, so it is let go and the lock taken again
    on the file under the lock's name."""
    target = tmp_path / "m.yaml"
    lock = lock_path(target)
    real_open = locks._open_lock
    opened: list[int] = []

    def removed_after_the_first_open(lock_file: Path, path: Path) -> int:
        fd = real_open(lock_file, path)
        if not opened:
            os.unlink(lock_file)  # what a holder does before it lets go
        opened.append(fd)
        return fd

    monkeypatch.setattr(locks, "_open_lock", removed_after_the_first_open)
    with file_lock(target):
        assert len(opened) == 2
        assert os.stat(lock).st_ino == os.fstat(opened[-1]).st_ino
    assert not lock.exists()


def test_a_held_lock_times_out_naming_the_wait(tmp_path: Path) -> None:
    target = tmp_path / "m.yaml"
    with file_lock(target):
        with pytest.raises(LockError, match=r"locked by another process \(waited 0\.1 s\)"), \
                file_lock(target, timeout=0.1):
            pass
        with pytest.raises(LockError, match=r"locked by another process: "), \
                file_lock(target, timeout=0):
            pass


def test_a_timeout_of_zero_tries_once_and_does_not_wait(tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    target = tmp_path / "m.yaml"
    waits: list[float] = []
    with file_lock(target):
        monkeypatch.setattr(locks.time, "sleep", waits.append)
        with pytest.raises(LockError), file_lock(target, timeout=0):
            pass
    assert waits == []
