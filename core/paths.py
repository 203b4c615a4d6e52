"""Paths read from files, kept inside the folder they must stay in.

A manifest names its datasets by paths relative to the data root; a hostile one could name
`/etc/shadow`, `../../secret` or a symlink that leads out of the root, and the toolkit would
then read, hash and describe that file. `inside_root` resolves such a path against its root and
refuses one whose real location (symlinks followed) leaves it.
"""

from __future__ import annotations

from pathlib import Path

from geodt.core.errors import GeodtError


class OutsideRootError(GeodtError):
    """A path read from a file leads out of the folder it must stay in."""


def is_inside(path: str | Path, root: str | Path) -> bool:
    """Whether `path`'s real location (symlinks followed) is `root`'s real location or below
    it; False when either cannot be resolved (a symlink loop)."""
    try:
        return Path(path).resolve().is_relative_to(Path(root).resolve())
    except (OSError, RuntimeError):  # RuntimeError: a symlink loop (Python < 3.13)
        return False


def inside_root(path: str | Path, root: str | Path, source: str | Path | None = None,
                key: str | None = None, root_name: str = "its root", hint: str = "",
                error: type[GeodtError] = OutsideRootError) -> Path:
    """`path` as read from `source` (at `key`), resolved against `root`: a relative path is
    joined to it, an absolute one kept. Returned as joined (so it reads as given) once its real
    location is inside `root` (`is_inside`); `error(source, key, reason)` otherwise, the reason
    naming the path, `root_name` and the root, then `hint`."""
    root = Path(root)
    joined = root / path  # an absolute `path` replaces `root`
    if not is_inside(joined, root):
        raise error(source, key, f"{str(path)!r} leads out of {root_name} {root} (symlinks "
                    "followed); expected a path inside it, relative to it or absolute under "
                    f"it{hint}")
    return joined
