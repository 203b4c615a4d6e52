"""Seeded splits by trajectory, persisted as indices with a hash that detects edits."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from geodt.dataset.errors import HashMismatchError, ManifestError
from geodt.dataset.split import indices_hash, load_split, make_split, save_splits, split_file_for


def test_default_split_is_90_10_and_covers_every_episode() -> None:
    split = make_split("d", "h" * 64, 1000)
    assert (len(split.train), len(split.eval)) == (900, 100)
    assert sorted(split.train + split.eval) == list(range(1000))
    assert split == make_split("d", "h" * 64, 1000)
    assert split.eval != make_split("d", "h" * 64, 1000, seed=1).eval
    # the held-out count is rounded, not truncated: 10% of 17 episodes is 1.7, so 2
    assert len(make_split("d", "h" * 64, 17).eval) == 2


def test_small_datasets_keep_one_eval_episode() -> None:
    split = make_split("d", "h" * 64, 3)
    assert (len(split.train), len(split.eval)) == (2, 1)
    assert make_split("d", "h" * 64, 3, eval_fraction=0.0).eval == []


def test_persisted_next_to_manifest_and_verified(tmp_path: Path) -> None:
    manifest = tmp_path / "car.yaml"
    split = make_split("car-run", "a" * 64, 50, seed=3)
    written = save_splits(manifest, [split])
    assert written == tmp_path / "car.splits.json" == split_file_for(manifest)
    raw = json.loads(written.read_text())["splits"]["car-run"]
    assert raw["eval"] == split.eval and raw["sha256"] == indices_hash(split.train, split.eval)
    assert load_split(manifest, "car-run", "a" * 64) == split
    with pytest.raises(HashMismatchError, match="content_hash"):
        load_split(manifest, "car-run", "b" * 64)
    with pytest.raises(ManifestError, match="other"):
        load_split(manifest, "other")


def test_edited_indices_are_detected(tmp_path: Path) -> None:
    target = tmp_path / "x.hdf5"
    written = save_splits(target, [make_split("x", "a" * 64, 20)])
    assert written.name == "x.hdf5.split.json"
    body = json.loads(written.read_text())
    body["splits"]["x"]["eval"].append(body["splits"]["x"]["train"].pop())
    written.write_text(json.dumps(body))
    with pytest.raises(HashMismatchError, match="sha256"):
        load_split(target, "x")
