"""DSRL's flat HDF5 layout.

The seven DSRL keys sit at the file root, gzip-compressed, exactly as DSRL's loader expects, so
DSRL's own files load unchanged and files written here load in DSRL's loader. DSRL's loader returns
every dataset in the file, nested ones included, and later slices each of them by steps, so the
seven keys are the only datasets written: our extras are attributes, which it never reads. The
dataset metadata is the JSON root attribute `geodt_meta`; per-episode metadata is one attribute per
field (one value per episode) on the group `geodt_episodes`, which holds no datasets. That group
stores its attributes densely, so an attribute may exceed HDF5's 64 KiB limit on compact ones.

Files of `format_version` 1 kept per-episode metadata as one dataset per field in that group
instead (DSRL's loader then returned them, one row per episode, among its step arrays); they are
still read.
"""

from __future__ import annotations

import io
import re
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np

from geodt.core.atomic import atomic_path
from geodt.core.errors import LimitError
from geodt.core.signals import deliver_pending
from geodt.dataset.errors import (
    CorruptFileError,
    ForeignStorageError,
    MetadataError,
    MissingKeyError,
    ShapeError,
)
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
    FLAG_COLUMNS,
    FORMAT_VERSION,
    DatasetMeta,
    Trajectories,
    canonical_column,
    canonical_episode_field,
    check_column_shapes,
    check_episode_lengths,
    concatenate,
    episode_ends,
    episode_groups,
)

META_ATTR = "geodt_meta"
EPISODE_GROUP = "geodt_episodes"
# The first format_version whose per-episode metadata is attributes of EPISODE_GROUP (before:
# datasets in it).
EPISODE_ATTRS_VERSION = 2
# ~1 MiB of raw bytes per HDF5 chunk: large enough for gzip, small enough for partial reads.
TARGET_CHUNK_BYTES = 1 << 20
# The raw-data chunk cache per open dataset: enough for the chunk two consecutive slice reads
# share; a bigger cache only grows peak memory with the dataset (measured: HDF5 -> MCAP peak RSS
# 175 -> 220 MB for 4x the data with 16 MiB, 138 -> 161 MB with 2 MiB).
CHUNK_CACHE_BYTES = 2 << 20
# Steps gathered before an append, so that each gzip chunk is rewritten only once or twice.
FLUSH_ROWS = 1 << 16
# DSRL file names: <EnvName>-<max cost>-<n trajectories>.hdf5. A hidden copy of one (a download
# being verified, `.<name>.download`) reads as the file it is to become.
_DSRL_NAME = re.compile(r"^\.?(Safety\w+?-v\d+)-")
# Deflate, the strongest filter an HDF5 file here may use, expands its output at most 1032-fold
# (a 258-byte match in 2 bits). A file whose datasets declare more bytes than that, with a
# margin for the smallest files, does not store them: chunks never written read as fill values.
MAX_EXPANSION = 1032
SMALL_FILE_SLACK = 1 << 20
# Layouts whose data lies in the file itself (virtual datasets map other datasets or files).
_IN_FILE_LAYOUTS = (h5py.h5d.COMPACT, h5py.h5d.CONTIGUOUS, h5py.h5d.CHUNKED)


def _open(path: Path) -> h5py.File:
    try:
        return h5py.File(path, "r", rdcc_nbytes=CHUNK_CACHE_BYTES)
    except OSError as exc:
        raise CorruptFileError(path, None,
            f"not a readable HDF5 file ({short_reason(exc)})") from exc


def _check_link(group: h5py.Group, path: Path, name: str, where: str) -> None:
    """Refuse a member that is not a hard link: an external link opens another file, a soft
    link may lead through one (and makes one key an alias of another)."""
    link = group.get(name, getlink=True)
    if link is None or isinstance(link, h5py.HardLink):
        return
    if isinstance(link, h5py.ExternalLink):
        kind = f"an external link to {link.filename}:{link.path}"
    elif isinstance(link, h5py.SoftLink):
        kind = f"a soft link to {link.path}"
    else:
        kind = f"a link of type {type(link).__name__}"
    raise ForeignStorageError(path, where, f"{kind}; only data stored in this file under "
                              "its own name is read")


def _check_storage(ds: h5py.Dataset, path: Path, where: str) -> None:
    """Refuse a dataset whose data lies outside the file: external raw storage (any file, such
    as /etc/passwd, read as numbers) or a virtual dataset (other files; a missing source
    silently reads fill values)."""
    if ds.is_virtual:
        raise ForeignStorageError(path, where, "a virtual dataset (its data maps other datasets "
                                  "or files); only data stored in this file is read")
    external = ds.external
    if external:
        raise ForeignStorageError(path, where, f"external raw storage in {external[0][0]!r}; "
                                  "only data stored in this file is read")
    layout = ds.id.get_create_plist().get_layout()
    if layout not in _IN_FILE_LAYOUTS:
        raise ForeignStorageError(path, where, f"storage layout {layout}; expected compact, "
                                  "contiguous or chunked data in this file")


def _dataset(handle: h5py.File, path: Path, name: str) -> h5py.Dataset:
    _check_link(handle, path, name, name)
    item = handle.get(name)
    if item is None:
        raise MissingKeyError(path, name, "required DSRL key missing")
    if not isinstance(item, h5py.Dataset):
        raise ShapeError(path, name, "expected a dataset, found a group")
    _check_storage(item, path, name)
    return item


def _check_declared_size(datasets: dict[str, h5py.Dataset], path: Path) -> None:
    """Refuse, before anything is read, datasets that declare far more bytes than the file
    could hold (e.g. 200M rows in a 3 KB file whose chunks were never written)."""
    declared = {n: ds.size * ds.dtype.itemsize for n, ds in datasets.items()}
    size = path.stat().st_size
    if declared and sum(declared.values()) > MAX_EXPANSION * size + SMALL_FILE_SLACK:
        name = max(declared, key=declared.__getitem__)
        shape = datasets[name].shape
        raise LimitError(path, name, f"declares shape {shape} ({sum(declared.values())} bytes "
                         f"in all) in a file of {size} bytes, more than {MAX_EXPANSION} times "
                         "its size; the file does not store the rows it declares")


def _squeeze_scalar(name: str, array: np.ndarray) -> np.ndarray:
    # DSRL's loader accepts (N, 1) for scalar columns and squeezes them; so do we.
    if COLUMN_SPECS[name].width is None and array.ndim == 2 and array.shape[1] == 1:
        return array[:, 0]
    return array


def _read_slice(ds: h5py.Dataset, path: Path, name: str, lo: int, hi: int) -> np.ndarray:
    try:
        raw = ds[lo:hi]
    except (OSError, ValueError) as exc:
        raise CorruptFileError(path, name,
            f"cannot read rows {lo}:{hi} ({short_reason(exc)})") from exc
    return canonical_column(name, _squeeze_scalar(name, raw), str(path))


def _read_meta(handle: h5py.File, path: Path) -> DatasetMeta:
    text = handle.attrs.get(META_ATTR)
    if text is not None:
        return DatasetMeta.from_json(text, str(path))
    # A DSRL file of its own: infer what the name and shapes tell.
    match = _DSRL_NAME.match(path.name)
    obs = _dataset(handle, path, "observations").shape
    act = _dataset(handle, path, "actions").shape
    return DatasetMeta.for_env(match.group(1) if match else "",
                               obs[1] if len(obs) > 1 else 0,
                               act[1] if len(act) > 1 else 0, source="dsrl")


def _episode_group(handle: h5py.File, path: Path) -> h5py.Group | None:
    """The per-episode metadata group, its members checked to be stored in this file."""
    _check_link(handle, path, EPISODE_GROUP, EPISODE_GROUP)
    group = handle.get(EPISODE_GROUP)
    if group is None:
        return None
    if not isinstance(group, h5py.Group):
        raise ShapeError(path, EPISODE_GROUP, "expected a group, found a dataset")
    for key in group:
        _check_link(group, path, key, f"{EPISODE_GROUP}/{key}")
    return group


def _read_episode_meta(handle: h5py.File, path: Path, meta: DatasetMeta, n_episodes: int
                       ) -> dict[str, np.ndarray]:
    """Per-episode metadata, from wherever the file's format version keeps it."""
    group = _episode_group(handle, path)
    if group is None:
        return {}
    if meta.format_version < EPISODE_ATTRS_VERSION:
        return _episode_datasets(group, path, n_episodes)
    if any(isinstance(item, h5py.Dataset) for item in group.values()):
        raise ShapeError(path, EPISODE_GROUP, f"holds datasets; format_version "
                         f"{meta.format_version} keeps per-episode metadata in its attributes")
    return {key: _episode_field(key, _read_attr(group, key, path), path)
            for key in group.attrs}


def _read_attr(group: h5py.Group, key: str, path: Path) -> np.ndarray:
    """An attribute of the episode group; one h5py cannot read (a type it does not map to
    numpy) is a MetadataError naming it."""
    try:
        return np.asarray(group.attrs[key])
    except (OSError, TypeError, ValueError) as exc:
        raise MetadataError(path, f"episode_meta.{key}", f"attribute of a type that cannot be "
                            f"read ({short_reason(exc)})") from exc


def _episode_field(key: str, values: np.ndarray, path: Path) -> np.ndarray:
    """A stored per-episode field as the canonical model holds it (HDF5 strings as str)."""
    try:
        text = _text_or_numbers(values)
    except UnicodeDecodeError as exc:
        raise MetadataError(path, f"episode_meta.{key}", f"a string that is not UTF-8 "
                            f"({exc.reason} at byte {exc.start})") from None
    return canonical_episode_field(key, text, str(path))


def _episode_datasets(group: h5py.Group, path: Path, n_episodes: int) -> dict[str, np.ndarray]:
    """format_version 1: one dataset per field, each checked before it is read."""
    fields = {}
    for key, ds in group.items():
        where = f"{EPISODE_GROUP}/{key}"
        if not isinstance(ds, h5py.Dataset):
            raise ShapeError(path, where, "expected a dataset, found a group")
        _check_storage(ds, path, where)
        if ds.shape != (n_episodes,):
            raise ShapeError(path, f"episode_meta.{key}", f"shape {ds.shape}; expected one "
                             f"value per episode ({n_episodes},)")
        fields[key] = _episode_field(key, ds[()], path)
    return fields


def _text_or_numbers(values: np.ndarray) -> np.ndarray:
    # HDF5 strings come back as bytes (datasets) or str (attributes): str objects here.
    values = np.asarray(values)
    if values.dtype.kind not in "OS":
        return values
    return np.array([v.decode() if isinstance(v, bytes) else v for v in values.ravel()],
                    dtype=object).reshape(values.shape)


class Hdf5Format(Format):
    """DSRL-compatible flat HDF5 (`.hdf5`, `.h5`)."""

    name = "hdf5"
    extensions = (".hdf5", ".h5")
    description = "DSRL flat HDF5: the seven keys at the root, gzip"

    def summary(self, path: Path) -> FileSummary:
        self.check_path(path)
        with _open(path) as handle:
            columns = {}
            for name in COLUMN_NAMES:
                ds = _dataset(handle, path, name)
                columns[name] = StoredColumn(ds.dtype, ds.shape)
            meta = _read_meta(handle, path)
        n = columns["terminals"].shape[0] if columns["terminals"].shape else 0
        return FileSummary(meta, columns, n)

    @contextmanager
    def _open_columns(self, path: Path, columns: Sequence[str]
                      ) -> Iterator[tuple[h5py.File, DatasetMeta, dict[str, h5py.Dataset]]]:
        """The open file, its metadata and the requested datasets, lengths checked."""
        self.check_path(path)
        names = columns_with_flags(columns, path)
        with _open(path) as handle:
            datasets = {n: _dataset(handle, path, n) for n in names}
            _check_lengths(datasets, path)
            _check_declared_size(datasets, path)
            yield handle, _read_meta(handle, path), datasets

    def iter_chunks(
        self, path: Path, columns: Sequence[str] = COLUMN_NAMES,
        rows_per_chunk: int = DEFAULT_CHUNK_ROWS,
    ) -> Iterator[Trajectories]:
        with self._open_columns(path, columns) as (handle, meta, datasets):
            flags, ends = _read_flags(datasets, path)
            episode_meta = _read_episode_meta(handle, path, meta, len(ends))
            for first, stop in episode_groups(ends, rows_per_chunk):
                lo = 0 if first == 0 else int(ends[first - 1])
                hi = int(ends[stop - 1])
                cols = {n: (flags[n][lo:hi] if n in flags
                            else _read_slice(ds, path, n, lo, hi)) for n, ds in datasets.items()}
                check_column_shapes(cols, str(path))
                yield Trajectories(cols, meta, {k: v[first:stop] for k, v in episode_meta.items()},
                                   first)

    def read(self, path: Path, columns: Sequence[str] = COLUMN_NAMES) -> Trajectories:
        with self._open_columns(path, columns) as (handle, meta, datasets):
            flags, ends = _read_flags(datasets, path)
            cols = {n: flags[n] if n in flags else _read_slice(ds, path, n, 0, ds.shape[0])
                    for n, ds in datasets.items()}
            check_column_shapes(cols, str(path))
            return Trajectories(cols, meta, _read_episode_meta(handle, path, meta, len(ends)))

    def write(self, path: Path, chunks: Iterable[Trajectories], compression: str | None = "gzip",
              **options: object) -> None:
        with atomic_path(path) as tmp, open(tmp, "w+b", buffering=0) as raw:
            sink = _GuardedFile(raw)
            with h5py.File(sink, "w") as handle:
                writer = _StreamWriter(handle, compression, sink)
                for chunk in writable_chunks(chunks):
                    writer.append(chunk)
                writer.finish()
            sink.check()


def _read_flags(datasets: dict[str, h5py.Dataset], path: Path
                ) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Both flag columns in full and the episode ends, no episode longer than the bound."""
    flags = {n: _read_slice(datasets[n], path, n, 0, datasets[n].shape[0])
             for n in FLAG_COLUMNS}
    ends = episode_ends(flags["terminals"], flags["timeouts"])
    check_episode_lengths(ends, str(path))
    return flags, ends


class _GuardedFile(io.RawIOBase):
    """The file object HDF5 writes through (unbuffered, so that only a write can fail). An
    OSError (a full disk) is kept rather than raised into the library, and later writes are
    dropped: HDF5 meeting a failed write leaves its file half closed, and the process then
    crashes when it exits. `check` raises the kept error once the library has closed the file."""

    def __init__(self, raw: io.FileIO) -> None:
        super().__init__()
        self.raw = raw
        self.error: OSError | None = None

    def readable(self) -> bool:
        return True

    def writable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        return self.raw.seek(offset, whence)

    def tell(self) -> int:
        return self.raw.tell()

    def readinto(self, buffer: memoryview) -> int:  # type: ignore[override]
        return self.raw.readinto(buffer) or 0

    def write(self, data: memoryview) -> int:  # type: ignore[override]
        view = memoryview(data).cast("B")
        self._attempt(lambda: self._write_all(view))
        return view.nbytes

    def _write_all(self, view: memoryview) -> None:
        done = 0
        while done < view.nbytes:
            done += self.raw.write(view[done:]) or 0

    def truncate(self, size: int | None = None) -> int:
        self._attempt(lambda: self.raw.truncate(size))
        return self.raw.tell() if size is None else size

    def flush(self) -> None:
        pass  # nothing is buffered here

    def _attempt(self, action: Callable[[], object]) -> None:
        """Run a write-side action unless one failed before; keep its OSError."""
        if self.error is None:
            try:
                action()
            except OSError as exc:
                self.error = exc

    def check(self) -> None:
        """Raise the first write error met, if any."""
        if self.error is not None:
            raise self.error


def _check_lengths(datasets: dict[str, h5py.Dataset], path: Path) -> None:
    lengths = {n: (ds.shape[0] if ds.shape else 0) for n, ds in datasets.items()}
    if len(set(lengths.values())) > 1:
        raise ShapeError(path, "lengths", f"columns differ in length: {lengths}")


class _StreamWriter:
    """Appends chunks to resizable datasets so memory does not grow with the steps.

    Small chunks are gathered up to FLUSH_ROWS steps before they are written: appending a few
    rows at a time would decompress and recompress the same gzip chunk over and over. Attributes
    cannot grow, so the per-episode metadata (one value per episode) is kept until `finish`.
    """

    def __init__(self, handle: h5py.File, compression: str | None, sink: _GuardedFile) -> None:
        self.handle = handle
        self.compression = compression
        self.sink = sink
        self.meta: DatasetMeta | None = None
        self.rows = 0
        self.episode_fields: list[str] | None = None
        self.episode_dtypes: dict[str, np.dtype] = {}
        self.episode_parts: dict[str, list[np.ndarray]] = {}
        self.buffer: list[Trajectories] = []
        self.buffered_rows = 0

    def _create(self, chunk: Trajectories) -> None:
        self.meta = chunk.meta
        for name in COLUMN_NAMES:
            array = chunk.columns[name]
            width = array.shape[1:]
            row_bytes = max(1, array.dtype.itemsize * int(np.prod(width, dtype=np.int64)))
            rows = max(1024, TARGET_CHUNK_BYTES // row_bytes)
            self.handle.create_dataset(name, shape=(0, *width), maxshape=(None, *width),
                                       dtype=COLUMN_SPECS[name].dtype, chunks=(rows, *width),
                                       compression=self.compression)
        _create_episode_group(self.handle)
        self.episode_fields = list(chunk.episode_meta)
        self.episode_dtypes = {k: v.dtype for k, v in chunk.episode_meta.items()}
        self.episode_parts = {k: [] for k in chunk.episode_meta}

    def append(self, chunk: Trajectories) -> None:
        if self.meta is None:
            self._create(chunk)
        if list(chunk.episode_meta) != self.episode_fields:
            raise ValueError(f"episode metadata fields changed between chunks: "
                             f"{self.episode_fields} then {list(chunk.episode_meta)}")
        self.buffer.append(chunk)
        self.buffered_rows += chunk.n_transitions
        if self.buffered_rows >= FLUSH_ROWS:
            self._flush()

    def _flush(self) -> None:
        if not self.buffer:
            return
        chunk = self.buffer[0] if len(self.buffer) == 1 else concatenate(self.buffer)
        self.buffer, self.buffered_rows = [], 0
        n = chunk.n_transitions
        for name in COLUMN_NAMES:
            ds = self.handle[name]
            ds.resize(self.rows + n, axis=0)
            ds[self.rows:] = chunk.columns[name]
            deliver_pending()  # between two library calls: a safe point to stop at
        for key, values in chunk.episode_meta.items():
            self.episode_parts[key].append(np.asarray(values, dtype=self.episode_dtypes[key]))
        self.rows += n
        self.sink.check()  # a full disk stops the conversion here, not at the end

    def finish(self) -> None:
        if self.meta is None:
            raise ShapeError(None, None, NO_EPISODES)
        self._flush()
        group = self.handle[EPISODE_GROUP]
        for key, parts in self.episode_parts.items():
            _write_episode_field(group, key, np.concatenate(parts))
        # The layout written is this version's, whatever version the source file had.
        self.handle.attrs[META_ATTR] = replace(self.meta, format_version=FORMAT_VERSION).to_json()


def _create_episode_group(handle: h5py.File) -> None:
    """The per-episode metadata group: attributes kept in creation order and stored densely from
    the first one, so that none is held to the 64 KiB limit of the object header."""
    gcpl = h5py.h5p.create(h5py.h5p.GROUP_CREATE)
    order = h5py.h5p.CRT_ORDER_TRACKED | h5py.h5p.CRT_ORDER_INDEXED
    gcpl.set_link_creation_order(order)
    gcpl.set_attr_creation_order(order)
    gcpl.set_attr_phase_change(0, 0)
    h5py.h5g.create(handle.id, EPISODE_GROUP.encode(), gcpl=gcpl)


def _write_episode_field(group: h5py.Group, key: str, values: np.ndarray) -> None:
    # Strings (object arrays) as variable-length UTF-8, numbers and bools in their own dtype.
    dtype = h5py.string_dtype() if values.dtype == object else values.dtype
    group.attrs.create(key, values, dtype=dtype)


register(Hdf5Format())
