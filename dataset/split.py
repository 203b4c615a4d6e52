"""Seeded train/eval splits by trajectory, persisted as episode indices with their own hash.

For a manifest `car.yaml` the splits live beside it in `car.splits.json`; for a single file
`X.hdf5` in `X.hdf5.split.json`. Each split records the dataset's content hash, the seed and the
fraction it was made with, the sorted episode indices of both parts, and `sha256`, the hash of the
canonical JSON of `{"eval": [...], "train": [...]}` (sorted keys, no spaces), so a later load can
tell that the indices are the ones that were written.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from geodt.core.atomic import write_text_atomic
from geodt.core.parsing import load_json
from geodt.dataset.errors import HashMismatchError, ManifestError

DEFAULT_EVAL_FRACTION = 0.1  # App. C.3: 90/10 train/eval by trajectory


@dataclass
class Split:
    """Episode indices of one dataset's train and eval parts."""

    dataset_id: str
    content_hash: str
    n_episodes: int
    seed: int
    eval_fraction: float
    train: list[int]
    eval: list[int]
    sha256: str = ""

    def __post_init__(self) -> None:
        if not self.sha256:
            self.sha256 = indices_hash(self.train, self.eval)


def indices_hash(train: list[int], eval_: list[int]) -> str:
    """sha256 of the canonical JSON of the two index lists."""
    text = json.dumps({"eval": eval_, "train": train}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def make_split(dataset_id: str, content_hash: str, n_episodes: int,
               eval_fraction: float = DEFAULT_EVAL_FRACTION, seed: int = 0) -> Split:
    """Shuffle the episodes with `seed` and hold out `eval_fraction` of them (at least one when
    there are two or more episodes)."""
    if not 0 <= eval_fraction < 1:
        raise ValueError(f"eval fraction {eval_fraction} must be in [0, 1)")
    order = np.random.default_rng(seed).permutation(n_episodes)
    n_eval = int(round(eval_fraction * n_episodes))
    if eval_fraction > 0 and n_episodes >= 2:
        n_eval = min(max(n_eval, 1), n_episodes - 1)
    return Split(dataset_id, content_hash, n_episodes, seed, eval_fraction,
                 sorted(order[n_eval:].tolist()), sorted(order[:n_eval].tolist()))


def split_file_for(target: str | Path) -> Path:
    """Where the splits of a manifest (`*.yaml`) or a single data file are kept."""
    target = Path(target)
    if target.suffix in (".yaml", ".yml"):
        return target.with_name(target.stem + ".splits.json")
    return target.with_name(target.name + ".split.json")


def save_splits(target: str | Path, splits: list[Split]) -> Path:
    """Write the splits of a manifest or a file atomically; returns the path written."""
    path = split_file_for(target)
    body = {"version": 1, "splits": {s.dataset_id: asdict(s) for s in splits}}
    write_text_atomic(path, json.dumps(body, indent=1) + "\n")
    return path


def load_split(target: str | Path, dataset_id: str, content_hash: str | None = None) -> Split:
    """Read one dataset's split, checking its index hash and (if given) the dataset's hash."""
    path = split_file_for(target)
    if not path.is_file():
        raise ManifestError(path, dataset_id, "no split file; run `geodt dataset split` first")
    try:
        text = path.read_text()
    except (OSError, ValueError) as exc:
        raise ManifestError(path, dataset_id, f"cannot be read ({exc})") from exc
    body = load_json(text, path, dataset_id, ManifestError)
    try:
        split = Split(**body["splits"][dataset_id])
    except (KeyError, TypeError) as exc:
        raise ManifestError(path, dataset_id, f"malformed or missing split ({exc})") from exc
    if indices_hash(split.train, split.eval) != split.sha256:
        raise HashMismatchError(path, f"{dataset_id}.sha256", "episode indices do not match "
                                "their recorded hash (the file was edited)")
    if content_hash is not None and split.content_hash != content_hash:
        raise HashMismatchError(path, f"{dataset_id}.content_hash",
                                f"split was made for dataset {split.content_hash[:12]}..., "
                                f"the manifest now records {content_hash[:12]}...; re-split if "
                                "the data changed")
    return split
