"""Generators of crafted hostile inputs: files that point outside themselves, declare more than
they store, nest without end, or contradict themselves. Each writes with the storage library
directly (never through `dataset`), so it can make what our writers never would.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import h5py
import numpy as np
import pyarrow.parquet as pq
from mcap.writer import Writer

from geodt.dataset.formats.mcap import METADATA_NAME, record_crc

# The DSRL layout: the seven keys at the root of the file.
DSRL_KEYS = ("observations", "next_observations", "actions", "rewards", "costs", "terminals",
             "timeouts")


def dsrl_columns(lengths: tuple[int, ...] = (10, 6), obs: int = 3, act: int = 2,
                 seed: int = 0) -> dict[str, np.ndarray]:
    """Step columns of consecutive episodes of the given lengths, each ended by a timeout,
    `next_observations` consistent with the next step."""
    rng = np.random.default_rng(seed)
    n = sum(lengths)
    states = rng.normal(size=(n + 1, obs)).astype(np.float32)
    timeouts = np.zeros(n, bool)
    timeouts[np.cumsum(lengths) - 1] = True
    return {
        "observations": states[:-1], "next_observations": states[1:],
        "actions": rng.uniform(-1, 1, size=(n, act)).astype(np.float32),
        "rewards": rng.normal(size=n).astype(np.float32),
        "costs": np.zeros(n, np.float32),
        "terminals": np.zeros(n, bool), "timeouts": timeouts,
    }


def write_dsrl(path: Path, columns: dict[str, np.ndarray], skip: tuple[str, ...] = (),
               meta: str | None = None) -> Path:
    """A DSRL-layout HDF5 file written with h5py as DSRL's tools write it (gzip datasets);
    the keys in `skip` are left for the caller to add in some other way."""
    with h5py.File(path, "w") as handle:
        for name, values in columns.items():
            if name not in skip:
                handle.create_dataset(name, data=values, compression="gzip")
        if meta is not None:
            handle.attrs["geodt_meta"] = meta
    return path


# --- storage outside the file ------------------------------------------------------------------


def external_storage(path: Path, target: Path, columns: dict[str, np.ndarray],
                     key: str = "rewards") -> Path:
    """`key` stored as external raw data: its "values" are the bytes of `target`."""
    write_dsrl(path, columns, skip=(key,))
    n = len(columns[key])
    with h5py.File(path, "a") as handle:
        handle.create_dataset(key, shape=(n,), dtype="<f4", external=[(str(target), 0, 4 * n)])
    return path


def external_link(path: Path, other: Path, columns: dict[str, np.ndarray],
                  key: str = "rewards") -> Path:
    """`key` an external link to a dataset of `other` (written here with the right shape)."""
    with h5py.File(other, "w") as handle:
        handle.create_dataset("secret", data=columns[key])
    write_dsrl(path, columns, skip=(key,))
    with h5py.File(path, "a") as handle:
        handle[key] = h5py.ExternalLink(str(other), "/secret")
    return path


def soft_link(path: Path, columns: dict[str, np.ndarray], key: str = "rewards",
              to: str = "/costs") -> Path:
    """`key` a soft link to another path of the file."""
    write_dsrl(path, columns, skip=(key,))
    with h5py.File(path, "a") as handle:
        handle[key] = h5py.SoftLink(to)
    return path


def virtual_dataset(path: Path, source: Path, columns: dict[str, np.ndarray],
                    key: str = "rewards", keep_source: bool = True) -> Path:
    """`key` a virtual dataset mapping a dataset of `source`; with `keep_source` False the
    source file is removed afterwards, so the mapped data reads as fill values."""
    with h5py.File(source, "w") as handle:
        handle.create_dataset("data", data=columns[key])
    write_dsrl(path, columns, skip=(key,))
    n = len(columns[key])
    layout = h5py.VirtualLayout(shape=(n,), dtype="<f4")
    layout[:] = h5py.VirtualSource(str(source), "data", shape=(n,))
    with h5py.File(path, "a") as handle:
        handle.create_virtual_dataset(key, layout, fillvalue=0)
    if not keep_source:
        source.unlink()
    return path


def episode_group_link(path: Path, other: Path, columns: dict[str, np.ndarray],
                       meta: str) -> Path:
    """The per-episode metadata group `geodt_episodes` an external link to a group of `other`."""
    with h5py.File(other, "w") as handle:
        handle.create_group("episodes").attrs["env_seed"] = np.arange(2)
    write_dsrl(path, columns, meta=meta)
    with h5py.File(path, "a") as handle:
        handle["geodt_episodes"] = h5py.ExternalLink(str(other), "/episodes")
    return path


def episode_member_link(path: Path, other: Path, columns: dict[str, np.ndarray],
                        meta: str) -> Path:
    """A member of `geodt_episodes` an external link (a version-1 per-episode field)."""
    with h5py.File(other, "w") as handle:
        handle.create_dataset("env_seed", data=np.arange(2))
    write_dsrl(path, columns, meta=meta)
    with h5py.File(path, "a") as handle:
        handle.create_group("geodt_episodes")["env_seed"] = h5py.ExternalLink(str(other),
                                                                             "/env_seed")
    return path


def episode_field_external(path: Path, target: Path, columns: dict[str, np.ndarray],
                           meta: str) -> Path:
    """A version-1 per-episode field dataset stored as external raw data in `target`."""
    write_dsrl(path, columns, meta=meta)
    with h5py.File(path, "a") as handle:
        handle.create_group("geodt_episodes").create_dataset(
            "env_seed", shape=(2,), dtype="<i8", external=[(str(target), 0, 16)])
    return path


# --- declared, not stored ----------------------------------------------------------------------


def unstored_rows(path: Path, rows: int, obs: int = 3, act: int = 2) -> Path:
    """A DSRL-layout file of a few KB whose datasets declare `rows` steps and store none: every
    chunk unwritten, so every read would return fill values."""
    widths = {"observations": (obs,), "next_observations": (obs,), "actions": (act,)}
    with h5py.File(path, "w") as handle:
        for name in DSRL_KEYS:
            width = widths.get(name, ())
            dtype = bool if name in ("terminals", "timeouts") else "<f4"
            handle.create_dataset(name, shape=(rows, *width), chunks=(1 << 16, *width),
                                  dtype=dtype, compression="gzip")
    return path


def zstd_bomb(size: int) -> bytes:
    """A genuine zstd frame declaring and holding `size` zero bytes, in RLE blocks of 128 KiB
    (4 bytes each: about 32 KB per GiB)."""
    block = 1 << 17
    out = [struct.pack("<IB", 0xFD2FB528, 0xE0), struct.pack("<Q", size)]  # single segment
    left = size
    while left:
        n = min(block, left)
        left -= n
        header = (n << 3) | (1 << 1) | (1 if not left else 0)  # RLE block, last flag
        out.append(header.to_bytes(3, "little") + b"\0")
    return b"".join(out)


# --- nesting and aliases -----------------------------------------------------------------------


def deep_json(depth: int) -> str:
    """A JSON object whose `extra` nests lists `depth` levels deep."""
    return '{"extra": {"x": ' + "[" * depth + "]" * depth + "}}"


def yaml_alias_bomb(levels: int = 9, width: int = 10) -> str:
    """The "billion laughs": each level a list of `width` aliases of the level before, so the
    last one stands for width**levels nodes in a few hundred bytes."""
    lines = ["a0: &a0 [" + ", ".join(["lol"] * width) + "]"]
    for i in range(1, levels + 1):
        lines.append(f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * width) + "]")
    return "\n".join(lines) + "\n"


# --- Parquet rewritten by hand ------------------------------------------------------------------


def rewrite_parquet(part: Path, info: dict | str | None = None, column: str | None = None,
                    row: int = 0, value: object = None) -> Path:
    """Rewrite a Parquet file with its schema metadata `geodt` replaced by `info` (an object or
    JSON text) and/or the value of `column` at `row` replaced (statistics and checksums kept, as
    our writer writes them)."""
    table = pq.read_table(part)
    metadata = dict(table.schema.metadata or {})
    if info is not None:
        metadata[b"geodt"] = (info if isinstance(info, str) else json.dumps(info)).encode()
    if column is not None:
        values = table.column(column).to_pylist()
        values[row] = value
        index = table.schema.get_field_index(column)
        table = table.set_column(index, table.schema.field(index),
                                 [values])  # type: ignore[arg-type]
    table = table.replace_schema_metadata(metadata)
    pq.write_table(table, part, write_page_checksum=True)
    return part


def schema_info(part: Path) -> dict:
    """The parsed `geodt` schema metadata of a Parquet file."""
    return json.loads(pq.read_schema(part).metadata[b"geodt"])


# --- MCAP records written by hand ----------------------------------------------------------------


def mcap_record(path: Path, **changes: str) -> Path:
    """An MCAP file of no episodes holding only a `geodt.dataset` record, its entries replaced
    by `changes` and its CRC made to match."""
    record = {"meta": json.dumps({"env_id": "SafetyBallRun-v0"}), "format_version": "1",
              "episode_meta_fields": "[]", "n_episodes": "0", "n_transitions": "0",
              "obs_dim": "7", "act_dim": "2", **changes}
    record["crc32"] = str(record_crc(record))
    with open(path, "wb") as handle:
        writer = Writer(handle)
        writer.start(profile="", library="hostile")
        writer.add_metadata(METADATA_NAME, record)
        writer.finish()
    return path
