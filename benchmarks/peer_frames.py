"""Length-prefixed float32 arrays over a byte stream: how a served peer policy and its caller talk.

A frame is a 2-D float32 array: its shape as two little-endian uint32 (rows, columns), then its
rows x columns values in C order. The caller sends a batch of observations, the server answers a
batch of actions; the end of the stream before a frame's header ends the conversation.

Imported both by the peer scripts (in their venvs) and by geodt-side benchmarks: only the standard
library and numpy are used.
"""

from __future__ import annotations

import struct
from typing import BinaryIO

import numpy as np

HEADER = struct.Struct("<II")


def read_exact(stream: BinaryIO, size: int) -> bytes:
    """`size` bytes from `stream`, fewer only where it ended first."""
    chunks, left = [], size
    while left > 0:
        chunk = stream.read(left)
        if not chunk:
            break
        chunks.append(chunk)
        left -= len(chunk)
    return b"".join(chunks)


def write_array(stream: BinaryIO, array: np.ndarray) -> None:
    """Send one 2-D array as a float32 frame and flush."""
    values = np.ascontiguousarray(array, dtype=np.float32)
    if values.ndim != 2:
        raise ValueError(f"a frame holds a 2-D array, got shape {values.shape}")
    stream.write(HEADER.pack(*values.shape))
    stream.write(values.tobytes())
    stream.flush()


def read_array(stream: BinaryIO) -> np.ndarray | None:
    """The next frame's array, or None where the stream ended before its header; EOFError where
    it ended inside a frame."""
    header = read_exact(stream, HEADER.size)
    if not header:
        return None
    if len(header) < HEADER.size:
        raise EOFError("the stream ended inside a frame header")
    rows, columns = HEADER.unpack(header)
    body = read_exact(stream, 4 * rows * columns)
    if len(body) < 4 * rows * columns:
        raise EOFError(f"the stream ended inside a {rows} x {columns} frame")
    return np.frombuffer(body, dtype=np.float32).reshape(rows, columns)
