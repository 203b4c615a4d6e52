"""Typed errors of the dataset layer (each names the file, the key and the reason, as every
`GeodtError` does)."""

from __future__ import annotations

from geodt.core.errors import GeodtError


class DatasetError(GeodtError):
    """Base class: something about a dataset file or manifest is not as expected."""


class UnknownFormatError(DatasetError):
    """The path's extension (or the requested format name) matches no registered format."""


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
