"""Typed errors of the dataset layer.

Every error names the file, the key (column, attribute or manifest field) and the reason, so the
command line can print exactly one line and exit with status 2.
"""

from __future__ import annotations

from pathlib import Path


class DatasetError(Exception):
    """Base class: something about a dataset file or manifest is not as expected."""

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


class UnknownFormatError(DatasetError):
    """The path's extension (or the requested format name) matches no registered format."""


class NotAFileError(DatasetError):
    """The path does not exist or is not the kind of file or folder the format expects."""


class CorruptFileError(DatasetError):
    """The file cannot be opened or decoded (truncated, wrong magic bytes, bad CRC...)."""


class MissingKeyError(DatasetError):
    """A required column or metadata key is absent."""


class ShapeError(DatasetError):
    """A column has the wrong shape or a length that disagrees with the other columns."""


class DTypeError(DatasetError):
    """A column has a dtype that cannot be read as the canonical one without losing meaning."""


class ValueRangeError(DatasetError):
    """A column holds values no statistic can be taken over (NaN or inf)."""


class MetadataError(DatasetError):
    """Dataset or episode metadata is malformed (unknown key, wrong type, bad JSON)."""


class ManifestError(DatasetError):
    """A manifest is malformed: unknown key, wrong type, missing file."""


class HashMismatchError(DatasetError):
    """A file's content or byte hash differs from the one recorded in its manifest."""


class FetchError(DatasetError):
    """A download failed or delivered something other than what was expected."""


class ForeignStorageError(DatasetError):
    """A dataset keeps its data outside its own file (external raw storage, an external or soft
    link, a virtual dataset): reading it would read another file."""


class LimitError(DatasetError):
    """A file declares more than can be read safely (rows it does not store, an episode longer
    than any task's, a chunk that decompresses past its bound, nesting too deep)."""


class WriteError(DatasetError):
    """An output cannot be written (a read-only folder, a full disk); nothing partial is left."""


class OptionError(DatasetError):
    """An option's value does not fit the data (e.g. a `--ddof` at or above the trajectories)."""


class LockError(DatasetError):
    """A file stayed locked by another process for longer than a command waits."""
