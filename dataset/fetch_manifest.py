"""Fetching a public DSRL file straight into a manifest entry."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from geodt.core.atomic import check_folder_path
from geodt.dataset.envs import DSRL_RELEASES
from geodt.dataset.fetch import Progress, fetch_release, release_url
from geodt.dataset.manifest import DatasetEntry, entry_for_file, upsert_entry
from geodt.dataset.root import data_root


@dataclass(frozen=True)
class FetchPlan:
    """A fetch checked before anything is downloaded: the release, its URL and its folder."""

    name: str
    url: str
    folder: Path


def plan_fetch(name: str, out_dir: Path | None, base_url: str | None = None) -> FetchPlan:
    """Check the release name, the base URL and the folder (`out_dir`, else the data root)
    before any download: FetchError names an unknown release or a malformed URL, NotAFileError
    a file that stands where the folder would be."""
    url = release_url(name, base_url)
    folder = Path(out_dir) if out_dir is not None else data_root()
    check_folder_path(folder)
    return FetchPlan(name, url, folder)


def fetch_into_manifest(name: str, out_dir: Path | None, manifest_path: Path,
                        base_url: str | None = None, progress: Progress | None = None,
                        notify: Callable[[str], None] | None = None) -> DatasetEntry:
    """Download `name` (resuming a partial download), verify it and record it in
    `manifest_path`; `notify` hears why an existing file was replaced, if one was.

    The entry carries the file's size and sha256, which later loads verify, and DSRL's published
    reward range for the task.
    """
    plan = plan_fetch(name, out_dir, base_url)
    release = DSRL_RELEASES[name]
    result = fetch_release(name, plan.folder, base_url, progress)
    if result.replaced and notify is not None:
        notify(result.replaced)
    entry = entry_for_file(result.path, name, reward_range=(release.r_min, release.r_max),
                           described=result.info, file_size=result.size,
                           file_sha256=result.sha256, source=plan.url)
    upsert_entry(manifest_path, entry)
    return entry
