"""`geodt dataset fetch` against a local server: the manifest records size and sha256, and later
loads verify them."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from geodt.cli import app
from geodt.dataset import fetch
from geodt.dataset.envs import DSRL_RELEASES
from geodt.dataset.errors import HashMismatchError
from geodt.dataset.fetch_manifest import fetch_into_manifest
from geodt.dataset.manifest import load_manifest
from geodt.dataset.model import Trajectories
from tests.conftest import write_raw_hdf5
from tests.http_server import RELEASE, Served


@pytest.fixture
def release_bytes(tmp_path: Path, ball_run: Trajectories) -> bytes:
    """A small file in DSRL's own layout (no metadata of ours), as a mirror would serve it."""
    path = write_raw_hdf5(tmp_path / "made.hdf5", dict(ball_run.columns))
    return path.read_bytes()


def test_fetch_records_and_verifies(served: Served, release_bytes: bytes, tmp_path: Path,
                                    monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GEODT_DATA", str(tmp_path / "data"))
    name = "/" + DSRL_RELEASES[RELEASE].file_name
    served.state.files[name] = release_bytes
    manifest = tmp_path / "dsrl.yaml"
    entry = fetch_into_manifest(RELEASE, None, manifest, served.base)
    assert entry.path == DSRL_RELEASES[RELEASE].file_name
    assert entry.file_size == len(release_bytes)
    assert (entry.env_id, entry.episodes) == ("SafetyCarRun-v0", 3)
    assert entry.reward_range == [DSRL_RELEASES[RELEASE].r_min, DSRL_RELEASES[RELEASE].r_max]
    assert entry.source == served.base + name[1:]
    assert load_manifest(manifest).entry(RELEASE).file_sha256 == entry.file_sha256
    file = tmp_path / "data" / name[1:]
    data = bytearray(file.read_bytes())
    data[-1] ^= 0xFF
    file.write_bytes(bytes(data))
    with pytest.raises(HashMismatchError, match="file_sha256"):
        load_manifest(manifest)


def test_fetch_command(served: Served, release_bytes: bytes, tmp_path: Path) -> None:
    served.state.files["/" + DSRL_RELEASES[RELEASE].file_name] = release_bytes
    manifest = tmp_path / "m.yaml"
    result = CliRunner().invoke(app, ["dataset", "fetch", RELEASE, "--out", str(tmp_path),
                                      "--manifest", str(manifest), "--base-url", served.base])
    assert result.exit_code == 0, result.output
    assert load_manifest(manifest).entry(RELEASE).file_size == len(release_bytes)
    bad = CliRunner().invoke(app, ["dataset", "fetch", "OfflineNothing-v0", "--manifest",
                                   str(manifest)])
    assert bad.exit_code == 2 and "OfflineNothing-v0" in bad.stderr


def test_ctrl_c_during_a_fetch_says_the_partial_is_kept(served: Served, release_bytes: bytes,
                                                       tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    served.state.files["/" + DSRL_RELEASES[RELEASE].file_name] = release_bytes
    real_download = fetch.download

    def interrupted_midway(url: str, dest: Path, **kwargs: object) -> object:
        def stop(done: int, total: int | None) -> None:
            if done >= 1:
                raise KeyboardInterrupt
        return real_download(url, dest, **{**kwargs, "progress": stop, "chunk_size": 4096})

    monkeypatch.setattr(fetch, "download", interrupted_midway)
    args = ["dataset", "fetch", RELEASE, "--out", str(tmp_path), "--manifest",
            str(tmp_path / "m.yaml"), "--base-url", served.base]
    result = CliRunner().invoke(app, args)
    partial = fetch.partial_path(tmp_path / DSRL_RELEASES[RELEASE].file_name)
    assert result.exit_code == 130
    assert result.stderr.strip() == (f"interrupted: the bytes received so far are kept in "
                                     f"{partial}; the same command resumes the download")
    assert 0 < partial.stat().st_size < len(release_bytes)
    monkeypatch.setattr(fetch, "download", real_download)
    assert CliRunner().invoke(app, args).exit_code == 0
    assert (tmp_path / DSRL_RELEASES[RELEASE].file_name).read_bytes() == release_bytes
