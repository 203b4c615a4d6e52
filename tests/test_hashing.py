"""The content hash follows its documented definition and ignores chunking and metadata."""

from __future__ import annotations

import hashlib
from dataclasses import replace

import numpy as np

from geodt.dataset.hashing import content_hash
from geodt.dataset.model import COLUMN_NAMES, Trajectories


def reference_hash(data: Trajectories) -> str:
    """The definition in dataset/hashing.py, written out long-hand."""
    lines = []
    for name in COLUMN_NAMES:
        array = np.ascontiguousarray(data.columns[name])
        shape = "x".join(map(str, array.shape))
        lines.append(f"{name} {array.dtype.str} {shape} "
                     f"{hashlib.sha256(array.tobytes()).hexdigest()}\n")
    return hashlib.sha256(b"geodt-content-v1\n" + "".join(lines).encode()).hexdigest()


def test_hash_matches_definition(ball_run: Trajectories) -> None:
    digest = content_hash(ball_run)
    assert len(digest) == 64 and int(digest, 16) >= 0
    assert digest == reference_hash(ball_run)


def test_hash_independent_of_chunking_and_metadata(ball_run: Trajectories) -> None:
    digest = content_hash(ball_run)
    assert content_hash(ball_run.chunks(1)) == digest
    assert content_hash(ball_run.chunks(250)) == digest
    renamed = Trajectories(ball_run.columns, replace(ball_run.meta, source="elsewhere"), {})
    assert content_hash(renamed) == digest


def test_hash_changes_with_one_value(ball_run: Trajectories) -> None:
    columns = {k: v.copy() for k, v in ball_run.columns.items()}
    columns["costs"][17] += 1
    assert content_hash(Trajectories(columns, ball_run.meta)) != content_hash(ball_run)
