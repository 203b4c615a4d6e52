"""Atomic writes (`core.atomic`): what is left in the destination folder after a write that
replaces a file or a folder, or one that cannot be made."""

from __future__ import annotations

from pathlib import Path

import pytest

from geodt.core.atomic import atomic_path, check_folder_path, write_text_atomic
from geodt.core.errors import NotAFileError


def test_a_folder_replaces_a_folder_and_leaves_nothing_beside_it(tmp_path: Path) -> None:
    final = tmp_path / "out"
    final.mkdir()
    (final / "old.txt").write_text("old")
    with atomic_path(final) as tmp:
        tmp.mkdir()
        (tmp / "new.txt").write_text("new")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # the old folder is gone too
    assert sorted(p.name for p in final.iterdir()) == ["new.txt"]


def test_a_file_is_not_written_over_a_folder(tmp_path: Path) -> None:
    final = tmp_path / "out"
    final.mkdir()
    (final / "kept.txt").write_text("kept")
    with pytest.raises(NotAFileError, match="is a folder; give a file name to write"):
        write_text_atomic(final, "text")
    assert (final / "kept.txt").read_text() == "kept"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_a_folder_path_under_a_file_is_refused_before_any_work(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("x")
    with pytest.raises(NotAFileError, match="is a file; expected a folder"):
        check_folder_path(tmp_path / "file" / "sub" / "run")
    check_folder_path(tmp_path / "new" / "run")  # a folder that can be made passes
    assert not (tmp_path / "new").exists()
