"""Fetching a public DSRL file straight into a manifest entry."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from dataset.envs import DSRL_RELEASES
from dataset.fetch import fetch_release, release_url
from dataset.manifest import DatasetEntry, data_root, entry_for_file, upsert_entry


def fetch_into_manifest(name: str, out_dir: Path | None, manifest_path: Path,
                        base_url: str | None = None,
                        progress: Callable[[int, int | None], None] | None = None
                        ) -> DatasetEntry:
    """Download `name` (resuming a partial download) and record it in `manifest_path`.

    The entry carries the file's size and sha256, which later loads verify, and DSRL's published
    reward range for the task.
    """
    url = release_url(name, base_url)  # refuses an unknown name
    release = DSRL_RELEASES[name]
    folder = out_dir or data_root()
    result = fetch_release(name, folder, base_url, progress)
    entry = entry_for_file(result.path, name, reward_range=(release.r_min, release.r_max),
                           file_size=result.size,
                           file_sha256=result.sha256, source=url)
    upsert_entry(manifest_path, entry)
    return entry
