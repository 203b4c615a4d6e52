"""Format-independent content hash of a dataset.

Definition (version 1). For each of the seven step columns, in the order `observations,
next_observations, actions, rewards, costs, terminals, timeouts`, take the column in its canonical
dtype (float32 little-endian; flags as one byte 0/1), C order, all steps of the dataset in episode
order, and compute `h_col = sha256(bytes)`. The content hash is

    sha256("geodt-content-v1\\n" + "".join(f"{name} {dtype} {shape} {h_col}\\n" for each column))

where `dtype` is numpy's dtype string (`<f4`, `|b1`) and `shape` is the full shape as
`N` or `NxD`. Because each column is hashed as one byte stream, the hash can be computed chunk by
chunk while a file streams, and is the same whatever file format held the data. Metadata is not part
of the hash: two files with the same arrays and different notes have the same content hash.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable, Mapping

import numpy as np

from geodt.dataset.model import COLUMN_NAMES, COLUMN_SPECS, Trajectories

HASH_PREFIX = b"geodt-content-v1\n"


class ContentHasher:
    """Accumulates the content hash over chunks of whole or partial episodes, in order."""

    def __init__(self) -> None:
        self._digests = {name: hashlib.sha256() for name in COLUMN_NAMES}
        self._rows = 0
        self._widths: dict[str, tuple[int, ...]] = {}

    def update(self, columns: Mapping[str, np.ndarray]) -> None:
        """Add the next steps; `columns` must hold all seven columns in canonical dtype."""
        for name in COLUMN_NAMES:
            array = np.ascontiguousarray(columns[name], dtype=COLUMN_SPECS[name].dtype)
            self._widths.setdefault(name, array.shape[1:])
            self._digests[name].update(array.view(np.uint8).data)
        self._rows += len(columns[COLUMN_NAMES[0]])

    def hexdigest(self) -> str:
        """The 64-hex-digit content hash of everything added so far."""
        outer = hashlib.sha256(HASH_PREFIX)
        for name in COLUMN_NAMES:
            shape = "x".join(str(d) for d in (self._rows, *self._widths.get(name, ())))
            dtype = COLUMN_SPECS[name].dtype.str
            line = f"{name} {dtype} {shape} {self._digests[name].hexdigest()}\n"
            outer.update(line.encode())
        return outer.hexdigest()


def content_hash(chunks: Iterable[Trajectories] | Trajectories) -> str:
    """Content hash of a dataset given in memory or as an iterator of chunks."""
    hasher = ContentHasher()
    for chunk in [chunks] if isinstance(chunks, Trajectories) else chunks:
        hasher.update(chunk.columns)
    return hasher.hexdigest()


def file_sha256(path: str, block_size: int = 1 << 20) -> str:
    """sha256 of a file's bytes (used for downloaded files, whose bytes are what was fetched)."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(block_size):
            digest.update(block)
    return digest.hexdigest()
