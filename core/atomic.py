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

from geodt.core.errors import GeodtError, NotAFileError, WriteError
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


# What the file system allows where it does not say (os.pathconf is POSIX only): Linux's and
# most file systems' limits, in bytes.
NAME_MAX, PATH_MAX = 255, 4096
SHOWN_NAME = 40  # characters of a refused name an error line repeats
# Bytes a temporary sibling's name adds to the name it stands for (`temporary_sibling`).
TEMPORARY_EXTRA = len(temporary_sibling(Path("x")).name) - 1


def _byte_length(text: str) -> int:
    try:
        return len(os.fsencode(text))
    except UnicodeError:  # a lone surrogate: counted as the file system would have to store it
        return len(text.encode("utf-8", "surrogatepass"))


def _system_limit(path: Path, name: str, default: int) -> int:
    """`os.pathconf(name)` of the nearest existing folder at or above `path`, else `default`."""
    for candidate in (path, *path.parents):
        try:
            if candidate.exists():
                return int(os.pathconf(candidate, name))
        except (OSError, ValueError, AttributeError):
            continue
    return default


def _shown(name: str) -> str:
    return repr(name if len(name) <= SHOWN_NAME else f"{name[:SHOWN_NAME]}...")


def check_name_lengths(path: str | os.PathLike, option: str | None = None,
                       written: bool = True, suffix: str = "",
                       error: type[GeodtError] = WriteError) -> None:
    """Refuse, before any work, an output path the file system cannot hold: a name (one
    component) longer than its NAME_MAX bytes, or the whole as long as PATH_MAX. `written`: the
    last name is written atomically, so its temporary sibling (`TEMPORARY_EXTRA` bytes longer)
    must fit too; `suffix`: the writer also writes `<last name><suffix>` beside it (a sidecar).
    The error (`error`, WriteError by default) names `option`."""
    path = Path(path)
    extra = (TEMPORARY_EXTRA if written else 0) + _byte_length(suffix)
    name_max = _system_limit(path, "PC_NAME_MAX", NAME_MAX)
    parts = path.parts
    for index, part in enumerate(parts):
        limit = name_max - (extra if index == len(parts) - 1 else 0)
        size = _byte_length(part)
        if part != path.anchor and size > limit:
            why = f" ({name_max} less the {extra} that its temporary or sidecar names add)" \
                if limit < name_max else ""
            raise error(None, option, f"the name {_shown(part)} is {size} bytes; at most "
                        f"{limit}{why} fit in a name here")
    path_max = _system_limit(path, "PC_PATH_MAX", PATH_MAX)
    size = _byte_length(str(path))
    if size + extra >= path_max:
        raise error(None, option, f"the path is {size} bytes; it must be shorter than "
                    f"{path_max - extra} bytes here")


def check_folder_path(path: str | os.PathLike) -> None:
    """Refuse early a folder path that cannot be created or written into: it, or the nearest of
    its parents that exists, is a file (a command checks this before long work, not after)."""
    for candidate in (Path(path), *Path(path).parents):
        if candidate.exists():
            if not candidate.is_dir():
                raise NotAFileError(candidate, None, "is a file; expected a folder")
            return
