"""Parquet: one row per step, readable by DuckDB, Polars or any Arrow reader with no code of ours.

Columns: `episode_id` (int64), `t` (int32, step within the episode), the vectors as fixed-size
lists of float32 (`observations`, `next_observations`, `actions`), `rewards`, `costs` (float32),
`terminals`, `timeouts` (bool), then one `ep_<field>` column per per-episode metadata field,
repeated on every step of the episode (run-length encoding makes that nearly free). The schema
metadata key `geodt` holds the dataset metadata and the list of episode fields; a JSON sidecar
(`<file>.json`, or `_geodt.json` inside a folder of parts) repeats it for people and tools.

A dataset is one `.parquet` file, or for large data a folder named `*.parquet` holding
`part-00000.parquet`, `part-00001.parquet`, ... in episode order (`rows_per_part`). A folder's
sidecar is the record its parts are checked against on every read (names, rows, episodes). Every
page carries a CRC, verified on read.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from geodt.core.atomic import atomic_path, write_text_atomic
from geodt.core.errors import NotAFileError
from geodt.core.parsing import described, load_json, name_described
from geodt.core.signals import deliver_pending
from geodt.dataset.errors import CorruptFileError, MetadataError, MissingKeyError, ShapeError
from geodt.dataset.formats.base import (
    DEFAULT_CHUNK_ROWS,
    NO_EPISODES,
    FileSummary,
    Format,
    StoredColumn,
    columns_with_flags,
    register,
    short_reason,
    writable_chunks,
)
from geodt.dataset.model import (
    COLUMN_NAMES,
    COLUMN_SPECS,
    DatasetMeta,
    Trajectories,
    canonical_column,
    canonical_episode_field,
    check_column_shapes,
    check_episode_length,
    check_episode_lengths,
    episode_ends,
    regroup,
    starts_from_ends,
)

SCHEMA_KEY = b"geodt"
EPISODE_PREFIX = "ep_"
PART_GLOB = "part-*.parquet"
FOLDER_SIDECAR = "_geodt.json"
SIDECAR_COUNTS = ("n_transitions", "n_episodes")
COMPRESSION = "zstd"
COMPRESSION_LEVEL = 1  # zstd level 1 keeps conversion fast; the gain from higher levels is small
ROW_GROUP_ROWS = 1 << 17


def _dataset_parts(path: Path) -> tuple[list[Path], dict | None]:
    """The part files of a dataset in episode order, and its folder sidecar (None for a file).

    A folder's parts must be exactly those its sidecar lists: a part deleted, or one added by
    hand, is an error naming the folder and the part.
    """
    if path.is_dir():
        sidecar = _folder_sidecar(path)
        return _listed_parts(path, sidecar["parts"]), sidecar
    if not path.exists():
        raise NotAFileError(path, None, "no such file or folder")
    return [path], None


def _folder_sidecar(folder: Path) -> dict:
    side = folder / FOLDER_SIDECAR
    if not side.is_file():
        if not any(folder.glob(PART_GLOB)):
            raise NotAFileError(folder, None, f"folder holds no {PART_GLOB} files")
        # Every folder this code writes has one; without it a lost part would go unnoticed.
        raise MissingKeyError(folder, FOLDER_SIDECAR,
                              "sidecar missing; it lists the parts and counts the folder holds")
    try:
        text = side.read_text()
    except (OSError, ValueError) as exc:
        raise MetadataError(side, None, f"cannot be read ({short_reason(exc)})") from exc
    info = load_json(text, side, None, MetadataError)
    if not isinstance(info, dict):
        raise MetadataError(side, None, "expected a JSON object")
    _check_sidecar_keys(side, info)
    return info


def _check_sidecar_keys(side: Path, info: dict) -> None:
    for key in SIDECAR_COUNTS:
        if key not in info:
            raise MissingKeyError(side, key, "missing")
        if not isinstance(info[key], int) or isinstance(info[key], bool) or info[key] < 0:
            raise MetadataError(side, key, f"{described(info[key])}; expected a count")
    parts = info.get("parts")
    if parts is None:
        raise MissingKeyError(side, "parts", "missing")
    if not isinstance(parts, list) or not parts or not all(isinstance(p, str) for p in parts):
        raise MetadataError(side, "parts", "expected a non-empty list of file names")
    if len(set(parts)) != len(parts):
        raise MetadataError(side, "parts", "lists a part twice")


def _listed_parts(folder: Path, listed: list[str]) -> list[Path]:
    present = {p.name for p in folder.glob(PART_GLOB)}
    for name in listed:
        if name not in present:
            raise MissingKeyError(folder, name, f"part listed in {FOLDER_SIDECAR} is missing")
    extra = sorted(present - set(listed))
    if extra:
        raise CorruptFileError(folder, extra[0], f"part not listed in {FOLDER_SIDECAR} "
                               "(added by hand, or from another dataset?)")
    return [folder / name for name in listed]


def _open(part: Path) -> pq.ParquetFile:
    try:
        # Pages written without a checksum (files from before checksums) are not checked.
        return pq.ParquetFile(part, page_checksum_verification=True)
    except (pa.ArrowException, OSError) as exc:
        raise CorruptFileError(part, None,
            f"not a readable Parquet file ({short_reason(exc)})") from exc


def _footers(parts: list[Path]) -> list[tuple[pq.FileMetaData, pa.Schema]]:
    """Each part's footer, read one at a time so that no file stays open."""
    footers = []
    for part in parts:
        with _open(part) as pf:
            footers.append((pf.metadata, pf.schema_arrow))
    return footers


def _check_folder(parts: list[Path],
                  sidecar: dict | None) -> list[tuple[pq.FileMetaData, pa.Schema]]:
    """Each part's footer, once a folder's parts are checked against each other and its sidecar
    (the episode count is checked as the episodes stream)."""
    footers = _footers(parts)
    if sidecar is not None:
        _check_same_columns(parts, [schema for _, schema in footers])
        _check_same_info(parts, [schema for _, schema in footers])
        rows = sum(meta.num_rows for meta, _ in footers)
        _check_count(parts[0].parent, "n_transitions", sidecar, rows, "rows")
        _check_episode_order(parts, [meta for meta, _ in footers])
    return footers


def _check_count(folder: Path, key: str, sidecar: dict, found: int, what: str) -> None:
    if sidecar[key] != found:
        raise CorruptFileError(folder / FOLDER_SIDECAR, key,
                               f"records {sidecar[key]} {what}; the parts hold {found}")


def _check_same_columns(parts: list[Path], schemas: list[pa.Schema]) -> None:
    """A part from another dataset (other dims or dtypes) is refused by name."""
    for part, schema in zip(parts[1:], schemas[1:], strict=True):
        for name in COLUMN_NAMES:
            ours, first = _field_type(schema, name), _field_type(schemas[0], name)
            if first is not None and ours != first:
                stored = "missing" if ours is None else f"stored as {ours}"
                raise ShapeError(part, name, f"{stored}; {parts[0].name} stores {first}")


def _check_same_info(parts: list[Path], schemas: list[pa.Schema]) -> None:
    """Every part holds the dataset metadata and the episode fields of part 0."""
    meta, fields = _schema_json(schemas[0], parts[0])
    for part, schema in zip(parts[1:], schemas[1:], strict=True):
        ours, our_fields = _schema_json(schema, part)
        if our_fields != fields:
            raise MetadataError(part, "episode_fields", f"{our_fields}; {parts[0].name} has "
                                f"{fields}")
        differs = sorted(k for k in {*meta, *ours} if meta.get(k) != ours.get(k))
        if differs:
            key = differs[0]
            raise MetadataError(part, f"metadata.{key}", f"{name_described(ours.get(key))}; "
                                f"{parts[0].name} has {name_described(meta.get(key))} (parts of "
                                "one dataset share its metadata)")


def _field_type(schema: pa.Schema, name: str) -> pa.DataType | None:
    index = schema.get_field_index(name)
    return schema.field(index).type if index >= 0 else None


def _check_episode_order(parts: list[Path], metas: list[pq.FileMetaData]) -> None:
    """Each part's episode ids go on from the part before: a swapped part is refused."""
    previous: tuple[str, int] | None = None
    for part, meta in zip(parts, metas, strict=True):
        span = _episode_span(meta, part)
        if span is None:
            continue
        if previous is not None and span[0] != previous[1] + 1:
            raise CorruptFileError(part, "episode_id",
                f"starts at episode {span[0]}, but {previous[0]} ends at episode {previous[1]} "
                "(parts out of order, or from another dataset?)")
        previous = (part.name, span[1])


def _episode_span(meta: pq.FileMetaData, part: Path) -> tuple[int, int] | None:
    """First and last `episode_id` of a part, from the row group statistics."""
    if meta.num_rows == 0:
        return None
    paths = [meta.schema.column(i).path for i in range(meta.num_columns)]
    if "episode_id" not in paths:
        raise MissingKeyError(part, "episode_id", "required column missing")
    index = paths.index("episode_id")
    stats = [meta.row_group(r).column(index).statistics for r in range(meta.num_row_groups)]
    if not all(s is not None and s.has_min_max for s in stats):
        return None  # we always write them: a part without them is not ours to order
    return min(s.min for s in stats), max(s.max for s in stats)


SCHEMA_WHERE = "schema metadata 'geodt'"


def _schema_json(schema: pa.Schema, part: Path) -> tuple[dict, list[str]]:
    """The raw dataset metadata and the episode fields of a part's schema metadata."""
    raw = (schema.metadata or {}).get(SCHEMA_KEY)
    if raw is None:
        raise MissingKeyError(part, SCHEMA_WHERE, "not a geodt Parquet dataset")
    info = load_json(raw, part, SCHEMA_WHERE, MetadataError)
    if not isinstance(info, dict) or not isinstance(info.get("meta"), dict):
        raise MetadataError(part, SCHEMA_WHERE, "malformed (expected an object with 'meta')")
    fields = info.get("episode_fields")
    if not isinstance(fields, list) or not all(isinstance(f, str) for f in fields):
        raise MetadataError(part, f"{SCHEMA_WHERE}.episode_fields",
                            f"{fields!r}; expected a list of names")
    if len(set(fields)) != len(fields):
        twice = next(f for f in fields if fields.count(f) > 1)
        raise MetadataError(part, f"{SCHEMA_WHERE}.episode_fields",
                            f"lists {twice!r} twice; each field once")
    return info["meta"], fields


def _schema_info(schema: pa.Schema, part: Path) -> tuple[DatasetMeta, list[str]]:
    meta, fields = _schema_json(schema, part)
    return DatasetMeta.from_dict(meta, str(part)), fields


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


def _episode_values(column: pa.Array | pa.ChunkedArray, part: Path, name: str) -> np.ndarray:
    """A batch's `ep_<name>` column as numpy; nulls are refused (no other format has them, and
    numpy would read an integer column holding one as floats)."""
    if column.null_count:
        raise MetadataError(part, EPISODE_PREFIX + name, f"holds {column.null_count} nulls; a "
                            "per-episode field holds a value for every episode")
    values = column.to_numpy(zero_copy_only=False)
    return values.astype(object) if values.dtype.kind in "OUS" else values


def _is_episode_type(kind: pa.DataType) -> bool:
    """Arrow types a per-episode field may be stored as (read as bool, int64, float64, str)."""
    return (pa.types.is_boolean(kind) or pa.types.is_integer(kind)
            or pa.types.is_floating(kind) or pa.types.is_string(kind)
            or pa.types.is_large_string(kind))


def _check_episode_types(schema: pa.Schema, part: Path, fields: list[str]) -> None:
    """Refuse, before reading, an `ep_` column of a type no other format carries (lists,
    structs, timestamps, binary, decimals, ...), naming the part, the column and the type."""
    for name in fields:
        index = schema.get_field_index(EPISODE_PREFIX + name)
        kind = schema.field(index).type if index >= 0 else None
        if kind is not None and not _is_episode_type(kind):
            raise MetadataError(part, EPISODE_PREFIX + name, f"stored as {kind}; a per-episode "
                                "field is a bool, integer, float or string column")


class ParquetFormat(Format):
    """Parquet rows per step (`.parquet`, one file or a folder of parts)."""

    name = "parquet"
    extensions = (".parquet",)
    description = "Parquet, one row per step; a file or a folder of parts"

    def summary(self, path: Path) -> FileSummary:
        parts, sidecar = _dataset_parts(path)
        footers = _check_folder(parts, sidecar)
        schema = footers[0][1]
        meta, _ = _schema_info(schema, parts[0])
        n = sum(part_meta.num_rows for part_meta, _ in footers)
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
        blocks = self._complete_episodes(path, columns, rows_per_chunk)
        yield from regroup(blocks, rows_per_chunk)

    def _complete_episodes(
        self, path: Path, columns: Sequence[str], batch_rows: int
    ) -> Iterator[Trajectories]:
        """Blocks of whole episodes; a batch's unfinished last episode waits for the next one."""
        parts, sidecar = _dataset_parts(path)
        footers = _check_folder(parts, sidecar)
        names = columns_with_flags(columns, path)
        meta, episode_fields = _schema_info(footers[0][1], parts[0])
        wanted = [*names, *[EPISODE_PREFIX + f for f in episode_fields]]
        carry: dict[str, np.ndarray] | None = None
        first_episode = steps = 0
        for part, (_, schema) in zip(parts, footers, strict=True):
            _check_episode_types(schema, part, episode_fields)
            for batch in _batches(part, wanted, batch_rows):
                cols = {n: _to_numpy(n, batch.column(n), part) for n in names}
                eps = {f: _episode_values(batch.column(EPISODE_PREFIX + f), part, f)
                       for f in episode_fields}
                cols = {**cols, **{EPISODE_PREFIX + f: v for f, v in eps.items()}}
                if carry is not None:
                    cols = {k: np.concatenate([carry[k], cols[k]]) for k in cols}
                flagged = np.flatnonzero(cols["terminals"] | cols["timeouts"])
                cut = int(flagged[-1]) + 1 if len(flagged) else 0
                carry = {k: v[cut:] for k, v in cols.items()} if cut < len(cols["terminals"]) \
                    else None
                if cut:
                    block = _block({k: v[:cut] for k, v in cols.items()}, names, episode_fields,
                                   meta, (first_episode, steps), part)
                    first_episode += block.n_episodes
                    steps += block.n_transitions
                    yield block
                _check_carry(carry, steps, part)
        if carry is not None:
            block = _block(carry, names, episode_fields, meta, (first_episode, steps), parts[-1])
            first_episode += block.n_episodes
            yield block
        if sidecar is not None:
            _check_count(path, "n_episodes", sidecar, first_episode, "episodes")

    def write(self, path: Path, chunks: Iterable[Trajectories], rows_per_part: int | None = None,
              **options: object) -> None:
        chunks = writable_chunks(chunks)
        if rows_per_part:
            with atomic_path(path) as tmp:
                tmp.mkdir()
                totals, parts = _write_parts(tmp, chunks, rows_per_part)
                write_text_atomic(tmp / FOLDER_SIDECAR, totals.sidecar(parts))
            return
        side = path.with_name(path.name + ".json")
        wrote_side = False
        try:
            with atomic_path(path) as tmp:
                totals = _write_file(tmp, chunks)
                deliver_pending()  # a Ctrl-C during the data stops here, before the sidecar
                # Written before the file is renamed into place, so that a failure to write it
                # leaves no new file; it names the final file, not the temporary one.
                write_text_atomic(side, totals.sidecar([path.name]))
                wrote_side = True
        except BaseException:
            if wrote_side:  # the file did not land after all (a late Ctrl-C): nor does this
                side.unlink(missing_ok=True)
            raise


def _batches(part: Path, wanted: list[str], batch_rows: int) -> Iterator[pa.RecordBatch]:
    with _open(part) as pf:
        schema_names = set(pf.schema_arrow.names)
        missing = [c for c in wanted if c not in schema_names]
        if missing:
            raise MissingKeyError(part, missing[0], "required column missing")
        try:
            yield from pf.iter_batches(batch_size=batch_rows, columns=wanted)
        except (pa.ArrowException, OSError) as exc:
            # A page checksum mismatch surfaces here as an OSError from Arrow.
            raise CorruptFileError(part, None, f"cannot decode ({short_reason(exc)})") from exc


def _check_carry(carry: dict[str, np.ndarray] | None, steps: int, part: Path) -> None:
    """An unfinished episode waiting for the next batch may not outgrow MAX_EPISODE_STEPS: it
    is held in memory, and a file whose flags end no episode would be held whole."""
    if carry is not None:
        check_episode_length(str(part), steps, len(carry["terminals"]), unfinished=True)


def _block(cols: dict[str, np.ndarray], names: list[str], episode_fields: list[str],
           meta: DatasetMeta, first: tuple[int, int], part: Path) -> Trajectories:
    """Whole episodes as Trajectories; `first` is (first episode, first step) of the block."""
    steps = {n: cols[n] for n in names}
    check_column_shapes(steps, str(part))
    ends = episode_ends(steps["terminals"], steps["timeouts"])
    check_episode_lengths(ends, str(part), first[1])
    starts = starts_from_ends(ends)
    eps = {}
    for name in episode_fields:
        values = cols[EPISODE_PREFIX + name]
        _check_constant(values, starts, ends, part, name, first[0])
        eps[name] = canonical_episode_field(name, values[starts], str(part))
    return Trajectories(steps, meta, eps, first[0])


def _check_constant(values: np.ndarray, starts: np.ndarray, ends: np.ndarray, part: Path,
                    name: str, first_episode: int) -> None:
    """A per-episode field repeats one value on every step of its episode."""
    expected = np.repeat(values[starts], np.diff(ends, prepend=0))
    same = values == expected
    if values.dtype.kind == "f":
        same |= np.isnan(values) & np.isnan(expected)
    bad = np.flatnonzero(~np.asarray(same, dtype=bool))
    if len(bad):
        step = int(bad[0])
        episode = int(np.searchsorted(ends, step, side="right"))
        raise MetadataError(part, EPISODE_PREFIX + name,
                            f"varies inside episode {first_episode + episode}: "
                            f"{_plain(values[step])!r} at its step "
                            f"{step - int(starts[episode])}, {_plain(expected[step])!r} at its "
                            "first; a per-episode field holds one value per episode")


def _plain(value: object) -> object:
    """A numpy scalar as the Python value it holds (for messages)."""
    return value.item() if isinstance(value, np.generic) else value


def _table(chunk: Trajectories, first_episode: int) -> pa.Table:
    arrays: dict[str, pa.Array] = {
        "episode_id": pa.array(chunk.episode_ids() + (first_episode - chunk.first_episode)),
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


def _geodt_info(chunk: Trajectories) -> dict:
    """What the schema metadata holds; the sidecars repeat it with the counts and parts."""
    return {"format": "geodt-parquet", "meta": chunk.meta.to_dict(),
            "episode_fields": list(chunk.episode_meta)}


def _schema_metadata(chunk: Trajectories) -> dict[bytes, bytes]:
    return {SCHEMA_KEY: json.dumps(_geodt_info(chunk), sort_keys=True).encode()}


class _PartWriter:
    """One Parquet file written chunk by chunk."""

    def __init__(self, path: Path, first: Trajectories, first_episode: int) -> None:
        table = _table(first, first_episode)
        schema = table.schema.with_metadata(_schema_metadata(first))
        self.writer = pq.ParquetWriter(
            path, schema, compression=COMPRESSION, compression_level=COMPRESSION_LEVEL,
            use_dictionary=[EPISODE_PREFIX + k for k in first.episode_meta],
            write_statistics=["episode_id", "t"], write_page_checksum=True,
        )
        self.rows = 0
        self._write(table)

    def _write(self, table: pa.Table) -> None:
        self.writer.write_table(table.replace_schema_metadata(self.writer.schema.metadata),
                                row_group_size=ROW_GROUP_ROWS)
        self.rows += table.num_rows

    def append(self, chunk: Trajectories, first_episode: int) -> None:
        self._write(_table(chunk, first_episode))

    def close(self) -> None:
        self.writer.close()


class _Totals:
    """What has been written so far. Episode ids go on from the first chunk's `first_episode`
    whatever the later chunks say, so the parts of a folder always number on."""

    def __init__(self) -> None:
        self.info: dict | None = None
        self.rows = self.episodes = self.first_episode = 0

    def episode_id(self, chunk: Trajectories) -> int:
        """The id that the first episode of `chunk`, the next one written, takes."""
        return chunk.first_episode if self.info is None else self.first_episode + self.episodes

    def add(self, chunk: Trajectories) -> None:
        if self.info is None:
            self.info, self.first_episode = _geodt_info(chunk), chunk.first_episode
        self.rows += chunk.n_transitions
        self.episodes += chunk.n_episodes

    def sidecar(self, parts: list[str]) -> str:
        """The sidecar's JSON text: the schema metadata, the counts and the part names."""
        assert self.info is not None
        return json.dumps({**self.info, "n_transitions": self.rows,
                           "n_episodes": self.episodes, "parts": parts}, indent=1)


def _write_file(path: Path, chunks: Iterable[Trajectories]) -> _Totals:
    writer: _PartWriter | None = None
    totals = _Totals()
    try:
        for chunk in chunks:
            if writer is None:
                writer = _PartWriter(path, chunk, totals.episode_id(chunk))
            else:
                writer.append(chunk, totals.episode_id(chunk))
            totals.add(chunk)
    finally:
        if writer is not None:
            writer.close()
    if writer is None:
        raise ShapeError(None, None, NO_EPISODES)
    return totals


def _write_parts(folder: Path, chunks: Iterable[Trajectories],
                 rows_per_part: int) -> tuple[_Totals, list[str]]:
    writer: _PartWriter | None = None
    parts: list[str] = []
    totals = _Totals()
    try:
        for starts_part, piece in _part_pieces(chunks, rows_per_part):
            first = totals.episode_id(piece)
            if starts_part:
                if writer is not None:
                    writer.close()
                parts.append(f"part-{len(parts):05d}.parquet")
                writer = _PartWriter(folder / parts[-1], piece, first)
            else:
                assert writer is not None
                writer.append(piece, first)
            totals.add(piece)
    finally:
        if writer is not None:
            writer.close()
    if not parts:
        raise ShapeError(None, None, NO_EPISODES)
    return totals, parts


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
