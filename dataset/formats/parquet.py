"""Parquet: one row per step, readable by DuckDB, Polars or any Arrow reader with no code of ours.

Columns: `episode_id` (int64), `t` (int32, step within the episode), the vectors as fixed-size
lists of float32 (`observations`, `next_observations`, `actions`), `rewards`, `costs` (float32),
`terminals`, `timeouts` (bool), then one `ep_<field>` column per per-episode metadata field,
repeated on every step of the episode (run-length encoding makes that nearly free). The schema
metadata key `geodt` holds the dataset metadata and the list of episode fields; a JSON sidecar
(`<file>.json`, or `_geodt.json` inside a folder of parts) repeats it for people and tools.

A dataset is one `.parquet` file, or for large data a folder named `*.parquet` holding
`part-00000.parquet`, `part-00001.parquet`, ... in episode order (`rows_per_part`).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dataset.atomic import atomic_path, write_text_atomic
from dataset.errors import CorruptFileError, MetadataError, MissingKeyError, NotAFileError
from dataset.formats.base import (
    DEFAULT_CHUNK_ROWS,
    FileSummary,
    Format,
    StoredColumn,
    columns_with_flags,
    register,
    short_reason,
)
from dataset.model import (
    COLUMN_NAMES,
    COLUMN_SPECS,
    DatasetMeta,
    Trajectories,
    canonical_column,
    check_column_shapes,
    concatenate,
    episode_ends,
    starts_from_ends,
)

SCHEMA_KEY = b"geodt"
EPISODE_PREFIX = "ep_"
PART_GLOB = "part-*.parquet"
FOLDER_SIDECAR = "_geodt.json"
COMPRESSION = "zstd"
COMPRESSION_LEVEL = 1  # zstd level 1 keeps conversion fast; the gain from higher levels is small
ROW_GROUP_ROWS = 1 << 17


def _sidecar_path(path: Path) -> Path:
    return path / FOLDER_SIDECAR if path.is_dir() else path.with_name(path.name + ".json")


def _part_files(path: Path) -> list[Path]:
    if path.is_dir():
        parts = sorted(path.glob(PART_GLOB))
        if not parts:
            raise NotAFileError(path, None, f"folder holds no {PART_GLOB} files")
        return parts
    if not path.exists():
        raise NotAFileError(path, None, "no such file or folder")
    return [path]


def _open(part: Path) -> pq.ParquetFile:
    try:
        return pq.ParquetFile(part)
    except (pa.ArrowException, OSError) as exc:
        raise CorruptFileError(part, None,
            f"not a readable Parquet file ({short_reason(exc)})") from exc


def _schema_info(pf: pq.ParquetFile, part: Path) -> tuple[DatasetMeta, list[str]]:
    raw = (pf.schema_arrow.metadata or {}).get(SCHEMA_KEY)
    if raw is None:
        raise MissingKeyError(part, "schema metadata 'geodt'", "not a geodt Parquet dataset")
    try:
        info = json.loads(raw)
        return DatasetMeta.from_dict(info["meta"], str(part)), list(info["episode_fields"])
    except (ValueError, KeyError, TypeError) as exc:
        raise MetadataError(part, "schema metadata 'geodt'",
            f"malformed ({short_reason(exc)})") from exc


def _arrow_vector(array: np.ndarray) -> pa.Array:
    flat = pa.array(np.ascontiguousarray(array).reshape(-1))
    return pa.FixedSizeListArray.from_arrays(flat, array.shape[1])


def _to_numpy(name: str, column: pa.Array | pa.ChunkedArray, part: Path) -> np.ndarray:
    if isinstance(column, pa.ChunkedArray):
        column = column.combine_chunks()
    if pa.types.is_fixed_size_list(column.type):
        width = column.type.list_size
        values = column.flatten().to_numpy(zero_copy_only=False).reshape(-1, width)
    else:
        values = column.to_numpy(zero_copy_only=False)
    return canonical_column(name, values, str(part))


def _episode_values(column: pa.Array | pa.ChunkedArray) -> np.ndarray:
    values = column.to_numpy(zero_copy_only=False)
    return values.astype(object) if values.dtype.kind in "OUS" else values


class ParquetFormat(Format):
    """Parquet rows per step (`.parquet`, one file or a folder of parts)."""

    name = "parquet"
    extensions = (".parquet",)
    description = "Parquet, one row per step; a file or a folder of parts"

    def summary(self, path: Path) -> FileSummary:
        parts = _part_files(path)
        files = [_open(p) for p in parts]
        meta, _ = _schema_info(files[0], parts[0])
        schema = files[0].schema_arrow
        n = sum(f.metadata.num_rows for f in files)
        columns = {}
        for name in COLUMN_NAMES:
            if schema.get_field_index(name) < 0:
                raise MissingKeyError(parts[0], name, "required column missing")
            field = schema.field(name)
            width = (field.type.list_size,) if pa.types.is_fixed_size_list(field.type) else ()
            dtype = (field.type.value_type if width else field.type).to_pandas_dtype()
            columns[name] = StoredColumn(np.dtype(dtype), (n, *width))
        return FileSummary(meta, columns, n)

    def iter_chunks(
        self, path: Path, columns: Sequence[str] = COLUMN_NAMES,
        rows_per_chunk: int = DEFAULT_CHUNK_ROWS,
    ) -> Iterator[Trajectories]:
        pending: list[Trajectories] = []
        pending_rows = 0
        for block in self._complete_episodes(path, columns, rows_per_chunk):
            pending.append(block)
            pending_rows += block.n_transitions
            if pending_rows >= rows_per_chunk:
                yield _join(pending)
                pending, pending_rows = [], 0
        if pending:
            yield _join(pending)

    def _complete_episodes(
        self, path: Path, columns: Sequence[str], batch_rows: int
    ) -> Iterator[Trajectories]:
        """Blocks of whole episodes; a batch's unfinished last episode waits for the next one."""
        parts = _part_files(path)
        names = columns_with_flags(columns, path)
        meta, episode_fields = _schema_info(_open(parts[0]), parts[0])
        wanted = [*names, *[EPISODE_PREFIX + f for f in episode_fields]]
        carry: dict[str, np.ndarray] | None = None
        first_episode = 0
        for part in parts:
            for batch in _batches(_open(part), part, wanted, batch_rows):
                cols = {n: _to_numpy(n, batch.column(n), part) for n in names}
                eps = {f: _episode_values(batch.column(EPISODE_PREFIX + f)) for f in episode_fields}
                cols = {**cols, **{EPISODE_PREFIX + f: v for f, v in eps.items()}}
                if carry is not None:
                    cols = {k: np.concatenate([carry[k], cols[k]]) for k in cols}
                flagged = np.flatnonzero(cols["terminals"] | cols["timeouts"])
                cut = int(flagged[-1]) + 1 if len(flagged) else 0
                carry = {k: v[cut:] for k, v in cols.items()} if cut < len(cols["terminals"]) \
                    else None
                if cut:
                    block = _block({k: v[:cut] for k, v in cols.items()}, names, episode_fields,
                                   meta, first_episode, part)
                    first_episode += block.n_episodes
                    yield block
        if carry is not None:
            yield _block(carry, names, episode_fields, meta, first_episode, parts[-1])

    def write(self, path: Path, chunks: Iterable[Trajectories], rows_per_part: int | None = None,
              **options: object) -> None:
        with atomic_path(path) as tmp:
            if rows_per_part:
                tmp.mkdir()
                summary = _write_parts(tmp, chunks, rows_per_part)
                write_text_atomic(tmp / FOLDER_SIDECAR, json.dumps(summary, indent=1))
            else:
                summary = _write_file(tmp, chunks)
        if not rows_per_part:
            write_text_atomic(_sidecar_path(path), json.dumps(summary, indent=1))


def _batches(pf: pq.ParquetFile, part: Path, wanted: list[str],
             batch_rows: int) -> Iterator[pa.RecordBatch]:
    schema_names = set(pf.schema_arrow.names)
    missing = [c for c in wanted if c not in schema_names]
    if missing:
        raise MissingKeyError(part, missing[0], "required column missing")
    try:
        yield from pf.iter_batches(batch_size=batch_rows, columns=wanted)
    except (pa.ArrowException, OSError) as exc:
        raise CorruptFileError(part, None, f"cannot decode ({short_reason(exc)})") from exc


def _block(cols: dict[str, np.ndarray], names: list[str], episode_fields: list[str],
           meta: DatasetMeta, first_episode: int, part: Path) -> Trajectories:
    steps = {n: cols[n] for n in names}
    check_column_shapes(steps, str(part))
    starts = starts_from_ends(episode_ends(steps["terminals"], steps["timeouts"]))
    eps = {f: cols[EPISODE_PREFIX + f][starts] for f in episode_fields}
    return Trajectories(steps, meta, eps, first_episode)


def _join(blocks: list[Trajectories]) -> Trajectories:
    return blocks[0] if len(blocks) == 1 else concatenate(blocks)


def _table(chunk: Trajectories) -> pa.Table:
    arrays: dict[str, pa.Array] = {
        "episode_id": pa.array(chunk.episode_ids()),
        "t": pa.array(chunk.step_in_episode().astype(np.int32)),
    }
    for name in COLUMN_NAMES:
        values = chunk.columns[name]
        arrays[name] = _arrow_vector(values) if COLUMN_SPECS[name].width else pa.array(values)
    for key, values in chunk.episode_meta.items():
        per_step = np.repeat(values, chunk.lengths)
        arrays[EPISODE_PREFIX + key] = pa.array(per_step.tolist() if per_step.dtype == object
                                                else per_step)
    return pa.table(arrays)


def _schema_metadata(chunk: Trajectories) -> dict[bytes, bytes]:
    info = {"meta": chunk.meta.to_dict(), "episode_fields": list(chunk.episode_meta),
            "format": "geodt-parquet"}
    return {SCHEMA_KEY: json.dumps(info, sort_keys=True).encode()}


class _PartWriter:
    """One Parquet file written chunk by chunk."""

    def __init__(self, path: Path, first: Trajectories) -> None:
        table = _table(first)
        schema = table.schema.with_metadata(_schema_metadata(first))
        self.writer = pq.ParquetWriter(
            path, schema, compression=COMPRESSION, compression_level=COMPRESSION_LEVEL,
            use_dictionary=[EPISODE_PREFIX + k for k in first.episode_meta],
            write_statistics=["episode_id", "t"],
        )
        self.rows = 0
        self._write(table)

    def _write(self, table: pa.Table) -> None:
        self.writer.write_table(table.replace_schema_metadata(self.writer.schema.metadata),
                                row_group_size=ROW_GROUP_ROWS)
        self.rows += table.num_rows

    def append(self, chunk: Trajectories) -> None:
        self._write(_table(chunk))

    def close(self) -> None:
        self.writer.close()


def _summary(meta: DatasetMeta | None, rows: int, episodes: int, parts: list[str]) -> dict:
    return {"format": "geodt-parquet", "meta": meta.to_dict() if meta else None,
            "n_transitions": rows, "n_episodes": episodes, "parts": parts}


def _write_file(path: Path, chunks: Iterable[Trajectories]) -> dict:
    writer: _PartWriter | None = None
    episodes, meta = 0, None
    try:
        for chunk in chunks:
            if writer is None:
                writer, meta = _PartWriter(path, chunk), chunk.meta
            else:
                writer.append(chunk)
            episodes += chunk.n_episodes
    finally:
        if writer is not None:
            writer.close()
    if writer is None:
        raise ValueError("no episodes to write")
    return _summary(meta, writer.rows, episodes, [path.name])


def _write_parts(folder: Path, chunks: Iterable[Trajectories], rows_per_part: int) -> dict:
    writer: _PartWriter | None = None
    parts: list[str] = []
    rows = episodes = 0
    meta = None
    try:
        for starts_part, piece in _part_pieces(chunks, rows_per_part):
            meta = piece.meta
            if starts_part:
                if writer is not None:
                    writer.close()
                parts.append(f"part-{len(parts):05d}.parquet")
                writer = _PartWriter(folder / parts[-1], piece)
            else:
                assert writer is not None
                writer.append(piece)
            rows += piece.n_transitions
            episodes += piece.n_episodes
    finally:
        if writer is not None:
            writer.close()
    if not parts:
        raise ValueError("no episodes to write")
    return _summary(meta, rows, episodes, parts)


def _part_pieces(chunks: Iterable[Trajectories],
                 rows_per_part: int) -> Iterator[tuple[bool, Trajectories]]:
    """Whole-episode pieces of `chunks`, each flagged when it starts a new part. A part takes
    episodes while they fit in `rows_per_part` rows (at least one: a longer episode gets a part
    of its own), whatever the size of the chunks they come in."""
    filled: int | None = None  # rows in the current part
    for chunk in chunks:
        ends, first = chunk.ends, 0
        while first < chunk.n_episodes:
            base = int(ends[first - 1]) if first else 0
            room = 0 if filled is None else rows_per_part - filled
            stop = int(np.searchsorted(ends, base + room, side="right"))
            starts_part = stop <= first
            if starts_part:
                stop = max(first + 1, int(np.searchsorted(ends, base + rows_per_part,
                                                          side="right")))
                filled = 0
            piece = chunk.select_episodes(first, stop)
            filled = (filled or 0) + piece.n_transitions
            yield starts_part, piece
            first = stop


register(ParquetFormat())
