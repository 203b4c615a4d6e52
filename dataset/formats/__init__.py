"""Storage formats behind one registry keyed by format name (`hdf5`, `parquet`, `mcap`)."""

from geodt.dataset.formats.base import (
    DEFAULT_CHUNK_ROWS,
    FileSummary,
    Format,
    StoredColumn,
    all_extensions,
    format_for_path,
    format_names,
    get_format,
    register,
)

__all__ = [
    "DEFAULT_CHUNK_ROWS", "FileSummary", "Format", "StoredColumn", "all_extensions",
    "format_for_path", "format_names", "get_format", "register",
]
