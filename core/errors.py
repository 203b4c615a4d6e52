"""Typed errors of every stage.

Every error names the file, the key (column, attribute, manifest field or setting) and the
reason, so the command line can print exactly one line and exit with status 2. Each stage
derives its own errors from `GeodtError` (the dataset layer's `DatasetError`, the study's
`StudyError`, ...); the ones here are raised by every stage.
"""

from __future__ import annotations

from pathlib import Path


class GeodtError(Exception):
    """Base class: a file, folder, setting or option is not as expected."""

    def __init__(self, path: str | Path | None, key: str | None, reason: str) -> None:
        self.path = None if path is None else str(path)
        self.key = key
        self.reason = reason
        super().__init__(self.one_line())

    def __reduce__(self) -> tuple:
        # Keeps the error intact when it crosses a process boundary (process pools, Ray).
        return type(self), (self.path, self.key, self.reason)

    def one_line(self) -> str:
        """The message as one line: `<file>: <key>: <reason>`."""
        parts = [p for p in (self.path, self.key) if p]
        return ": ".join([*parts, self.reason])


class LimitError(GeodtError):
    """A file declares more than can be read safely (rows it does not store, an episode longer
    than any task's, a chunk that decompresses past its bound, nesting too deep)."""


class NotAFileError(GeodtError):
    """The path does not exist or is not the kind of file or folder expected (a folder where a
    file is to be written, a file where a folder is)."""


class WriteError(GeodtError):
    """An output cannot be written (a read-only folder, a full disk); nothing partial is left."""


class OptionError(GeodtError):
    """An option's value does not fit the data (e.g. a `--ddof` at or above the trajectories)."""


class LockError(GeodtError):
    """A file stayed locked by another process for longer than a command waits."""


class RunFolderError(GeodtError):
    """A run folder or checkpoint is missing, damaged, or does not fit the requested run."""
