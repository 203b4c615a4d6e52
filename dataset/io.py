"""Reading, writing and converting datasets through the format registry.

Nothing outside `dataset/` opens an HDF5, Parquet or MCAP file: everything goes through here.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import geodt.dataset.formats.hdf5  # noqa: F401  (registers the format)
import geodt.dataset.formats.mcap  # noqa: F401
import geodt.dataset.formats.minari  # noqa: F401
import geodt.dataset.formats.parquet  # noqa: F401
from geodt.core.errors import GeodtError, WriteError
from geodt.dataset.errors import CorruptFileError
from geodt.dataset.formats import DEFAULT_CHUNK_ROWS, FileSummary, Format, format_for_path
from geodt.dataset.formats.base import short_reason
from geodt.dataset.hashing import ContentHasher
from geodt.dataset.model import COLUMN_NAMES, DatasetMeta, Trajectories


def detect(path: str | Path, fmt: str | None = None) -> Format:
    """The format of `path` (by extension unless `fmt` names one)."""
    return format_for_path(path, fmt)


# What a reader can raise on input it did not foresee (metadata of an odd type, say).
_UNFORESEEN = (TypeError, AttributeError, KeyError, IndexError, ValueError, UnicodeError)


@contextmanager
def naming(path: str | Path) -> Iterator[None]:
    """Give the dataset errors raised inside that name no file the path `path`."""
    try:
        yield
    except GeodtError as exc:
        if exc.path is not None:
            raise
        raise type(exc)(path, exc.key, exc.reason) from exc


@contextmanager
def reading(path: str | Path) -> Iterator[None]:
    """Make every error of reading `path` a GeodtError that names it: a reader's own errors
    get the path when they lack one, anything unforeseen becomes a CorruptFileError."""
    try:
        with naming(path):
            yield
    except _UNFORESEEN as exc:
        raise CorruptFileError(path, None, "cannot be read as a dataset "
                               f"({short_reason(exc)})") from exc


def _guarded(path: str | Path, chunks: Iterable[Trajectories]) -> Iterator[Trajectories]:
    with reading(path):
        yield from chunks


def summary(path: str | Path, fmt: str | None = None) -> FileSummary:
    """Metadata and stored layout of a file, without reading its arrays."""
    source = detect(path, fmt)
    with reading(path):
        return source.summary(Path(path))


def iter_chunks(path: str | Path, columns: Sequence[str] = COLUMN_NAMES,
                rows_per_chunk: int = DEFAULT_CHUNK_ROWS,
                fmt: str | None = None) -> Iterator[Trajectories]:
    """Stream a dataset as chunks of whole episodes."""
    source = detect(path, fmt)
    return _guarded(path, source.iter_chunks(Path(path), columns, rows_per_chunk))


def read(path: str | Path, columns: Sequence[str] = COLUMN_NAMES,
         fmt: str | None = None) -> Trajectories:
    """Load a dataset (or a projection of its columns) into memory."""
    source = detect(path, fmt)
    with reading(path):
        return source.read(Path(path), columns)


def write(path: str | Path, data: Trajectories | Iterable[Trajectories],
          fmt: str | None = None, **options: object) -> None:
    """Write a dataset atomically; `data` is one in-memory set or an iterable of chunks."""
    chunks = [data] if isinstance(data, Trajectories) else data
    target = detect(path, fmt)
    with naming(path):
        target.write(Path(path), chunks, **options)


def hashed(chunks: Iterable[Trajectories], hasher: ContentHasher) -> Iterator[Trajectories]:
    """Pass chunks through while adding them to a content hash."""
    for chunk in chunks:
        hasher.update(chunk.columns)
        yield chunk


def content_hash_of(path: str | Path, fmt: str | None = None) -> str:
    """Content hash of a file, streamed in chunks."""
    hasher = ContentHasher()
    for _ in hashed(iter_chunks(path, fmt=fmt), hasher):
        pass
    return hasher.hexdigest()


def check_apart(src: str | Path, dst: str | Path) -> None:
    """Refuse a destination that is the source, lies inside it (a folder of parts) or holds it:
    writing there would change or delete the source while it is read. Paths are compared
    resolved (links followed), and an existing destination by its file identity too."""
    source, target = Path(src).resolve(), Path(dst).resolve()
    if source == target or (target.exists() and source.exists()
                            and os.path.samefile(source, target)):
        raise WriteError(dst, None, "destination is the source file")
    if target.is_relative_to(source):
        raise WriteError(dst, None, f"destination is inside the source {src}; writing there "
                         "would change the source")
    if source.is_relative_to(target):
        raise WriteError(dst, None, f"destination holds the source {src}; replacing it would "
                         "delete the source")


@dataclass
class ConversionResult:
    """What `convert` did: formats, counts and the content hash that both files share."""

    source_format: str
    target_format: str
    n_episodes: int
    n_transitions: int
    content_hash: str
    raw_bytes: int


def convert(src: str | Path, dst: str | Path, to: str | None = None,
            rows_per_chunk: int = DEFAULT_CHUNK_ROWS, **options: object) -> ConversionResult:
    """Stream `src` into `dst` chunk by chunk (memory bounded by one chunk for Parquet/MCAP)."""
    source, target = detect(src), detect(dst, to)
    check_apart(src, dst)
    hasher = ContentHasher()
    counts = {"episodes": 0, "rows": 0, "bytes": 0}

    def counted(chunks: Iterable[Trajectories]) -> Iterator[Trajectories]:
        for chunk in chunks:
            counts["episodes"] += chunk.n_episodes
            counts["rows"] += chunk.n_transitions
            counts["bytes"] += sum(v.nbytes for v in chunk.columns.values())
            yield chunk

    chunks = iter_chunks(src, COLUMN_NAMES, rows_per_chunk, source.name)
    with naming(dst):
        target.write(Path(dst), counted(hashed(chunks, hasher)), **options)
    return ConversionResult(source.name, target.name, counts["episodes"], counts["rows"],
                            hasher.hexdigest(), counts["bytes"])


@dataclass
class DatasetInfo:
    """What `geodt dataset info` prints."""

    path: str
    format: str
    meta: DatasetMeta
    n_episodes: int
    n_transitions: int
    obs_dim: int
    act_dim: int
    content_hash: str
    episode_fields: list[str]
    return_range: tuple[float, float]  # min and max per-episode undiscounted return


def info(path: str | Path, fmt: str | None = None,
         rows_per_chunk: int = DEFAULT_CHUNK_ROWS) -> DatasetInfo:
    """Format, env, counts, dims and content hash of a dataset (streams the whole file once,
    `rows_per_chunk` rows at a time)."""
    source = detect(path, fmt)
    hasher = ContentHasher()
    episodes = rows = 0
    meta, fields = None, []
    obs_dim = act_dim = 0
    lowest, highest = math.inf, -math.inf
    for chunk in hashed(iter_chunks(path, rows_per_chunk=rows_per_chunk, fmt=source.name),
                        hasher):
        returns = chunk.episode_sums("rewards")
        lowest, highest = min(lowest, float(returns.min())), max(highest, float(returns.max()))
        meta, fields = chunk.meta, list(chunk.episode_meta)
        obs_dim = chunk.columns["observations"].shape[1]
        act_dim = chunk.columns["actions"].shape[1]
        episodes += chunk.n_episodes
        rows += chunk.n_transitions
    if meta is None:
        meta = summary(path, source.name).meta
    return DatasetInfo(str(path), source.name, meta, episodes, rows, obs_dim, act_dim,
                       hasher.hexdigest(), fields, (lowest, highest))
