"""Atomic writes: write under a temporary name in the destination folder, rename when complete.

An interrupted or failed command leaves no file that looks complete under the final name; the
temporary name starts with a dot and ends in `.partial` so it is never mistaken for data.
"""

from __future__ import annotations

import os
import shutil
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from geodt.core.errors import NotAFileError, WriteError
from geodt.core.signals import deferred_signals, deliver_pending


def temporary_sibling(path: Path) -> Path:
    """A unique hidden name next to `path`."""
    return path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.partial")


def _remove(path: Path) -> None:
    # Best effort: a failure to clean up must not hide the error that made it necessary.
    try:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, ignore_errors=True)
        elif path.exists() or path.is_symlink():
            path.unlink()
    except OSError:
        pass


def write_error(path: Path, exc: OSError) -> WriteError:
    """The one-line error for an OSError met while writing `path` (the errno's text when the
    library gave one: 'Permission denied', 'No space left on device')."""
    why = os.strerror(exc.errno) if exc.errno else (str(exc).split("\n")[0][:200] or
                                                    type(exc).__name__)
    return WriteError(path, None, f"cannot write ({why}); nothing was written")


def make_parent(path: Path) -> None:
    """Create the folder `path` is to be written in; NotAFileError when a file stands where a
    folder is needed, WriteError when it cannot be created."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise NotAFileError(path.parent, None, "not a folder; cannot write "
                            f"{path.name} in it") from None
    except OSError as exc:
        raise write_error(path, exc) from None


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path to write (a file or a folder); move it to `path` on success.

    On any exception, KeyboardInterrupt included, the temporary is removed and `path` is left as
    it was; an OSError (a read-only folder, a full disk) becomes a WriteError naming `path`.
    Ctrl-C and SIGTERM are deferred meanwhile (`core.signals`): writers act on them between
    chunks, and one that arrived is acted on before the rename, so that it leaves nothing.
    """
    final = Path(path)
    make_parent(final)
    tmp = temporary_sibling(final)
    with deferred_signals():
        try:
            yield tmp
            deliver_pending()
            _replace(tmp, final)
        except OSError as exc:
            _remove(tmp)
            raise write_error(final, exc) from exc
        except BaseException:
            _remove(tmp)
            raise


def _replace(tmp: Path, final: Path) -> None:
    if final.is_dir() and not tmp.is_dir():
        raise NotAFileError(final, None, "is a folder; give a file name to write")
    if tmp.is_dir() and final.exists():
        # A folder cannot replace an existing one in one rename: move the old one aside first.
        old = temporary_sibling(final)
        os.replace(final, old)
        os.replace(tmp, final)
        _remove(old)
    else:
        os.replace(tmp, final)


def write_text_atomic(path: str | os.PathLike, text: str, newline: str | None = None) -> None:
    """Write a small text file atomically; `newline` as in `open` (None: the platform's)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, newline=newline)


def check_folder_path(path: str | os.PathLike) -> None:
    """Refuse early a folder path that cannot be created or written into: it, or the nearest of
    its parents that exists, is a file (a command checks this before long work, not after)."""
    for candidate in (Path(path), *Path(path).parents):
        if candidate.exists():
            if not candidate.is_dir():
                raise NotAFileError(candidate, None, "is a file; expected a folder")
            return
