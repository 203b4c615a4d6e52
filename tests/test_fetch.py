"""Resumable downloads against a local HTTP server (never the internet)."""

from __future__ import annotations

import dataclasses
import hashlib
import http.server
import os
import re
from pathlib import Path

import h5py
import pytest
from click.testing import Result
from typer.testing import CliRunner

from geodt.cli import app
from geodt.core.errors import LockError
from geodt.core.locks import file_lock
from geodt.dataset.envs import DSRL_RELEASES
from geodt.dataset.errors import FetchError, HashMismatchError
from geodt.dataset.fetch import (
    DEFAULT_BASE_URL,
    DSRL_REPO_PATH,
    Expected,
    download,
    fetch_release,
    partial_path,
    release_url,
    verify_file,
)
from geodt.dataset.manifest import load_manifest
from tests import hostile
from tests.conftest import one_error_line
from tests.http_server import RELEASE, SIZE, RangeHandler, Served


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def test_plain_download(served: Served, tmp_path: Path) -> None:
    dest = tmp_path / "sub" / "data.bin"
    seen: list[tuple[int, int | None]] = []
    result = download(served.url, dest, progress=lambda d, t: seen.append((d, t)),
                      chunk_size=64 * 1024)
    assert dest.read_bytes() == served.data
    assert (result.path, result.size, result.sha256) == (dest, SIZE, _sha(served.data))
    assert result.resumed_from == 0
    assert seen[0] == (0, SIZE) and seen[-1] == (SIZE, SIZE)
    assert not partial_path(dest).exists()
    assert served.state.requests == [("/data.bin", None)]


def test_interrupted_transfer_resumes(served: Served, tmp_path: Path) -> None:
    served.state.cut_first_after = 70_000
    dest = tmp_path / "data.bin"
    with pytest.raises(FetchError) as excinfo:
        download(served.url, dest, chunk_size=16 * 1024)
    assert "expected" in str(excinfo.value) and served.url in str(excinfo.value)
    partial = partial_path(dest)
    assert partial.name == ".data.bin.download"
    assert not dest.exists()
    kept = partial.stat().st_size
    assert 0 < kept < SIZE
    assert partial.read_bytes() == served.data[:kept]

    result = download(served.url, dest)
    assert served.state.requests[-1] == ("/data.bin", f"bytes={kept}-")
    assert result.resumed_from == kept > 0
    assert dest.read_bytes() == served.data
    assert (result.size, result.sha256) == (SIZE, _sha(served.data))
    assert not partial.exists()


def test_keyboard_interrupt_keeps_partial(served: Served, tmp_path: Path) -> None:
    dest = tmp_path / "data.bin"

    def stop_midway(done: int, total: int | None) -> None:
        if done >= 50_000:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        download(served.url, dest, progress=stop_midway, chunk_size=16 * 1024)
    kept = partial_path(dest).stat().st_size
    assert 0 < kept < SIZE and not dest.exists()
    assert download(served.url, dest).resumed_from == kept
    assert dest.read_bytes() == served.data


def test_a_body_of_unknown_size_stops_at_the_cap(served: Served, tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("geodt.dataset.fetch.MAX_UNANNOUNCED_BYTES", SIZE // 2)
    served.state.framing = "close"  # no Content-Length, and no pinned size
    dest = tmp_path / "data.bin"
    seen: list[int] = []
    with pytest.raises(FetchError, match="cap for a file of unknown size") as excinfo:
        download(served.url, dest, chunk_size=16 * 1024, progress=lambda d, t: seen.append(d))
    assert f"({SIZE // 2} bytes)" in str(excinfo.value)
    assert max(seen) <= SIZE // 2  # it stopped reading at the first chunk past the cap
    assert list(tmp_path.iterdir()) == []
    monkeypatch.setattr("geodt.dataset.fetch.MAX_UNANNOUNCED_BYTES", SIZE)
    assert download(served.url, dest).size == SIZE  # a body at the cap is kept


def test_a_second_download_of_one_file_stops_at_once(served: Served, tmp_path: Path) -> None:
    dest = tmp_path / "data.bin"
    partial_path(dest).write_bytes(served.data[:1000])
    # The lock held here stands for another process downloading the same file.
    with file_lock(dest), pytest.raises(LockError, match="another download of this file"
                                        ) as excinfo:
        download(served.url, dest)
    assert str(dest) in str(excinfo.value)
    assert served.state.requests == []
    assert partial_path(dest).read_bytes() == served.data[:1000]
    assert download(served.url, dest).resumed_from == 1000


def test_server_ignoring_range_starts_over(served: Served, tmp_path: Path) -> None:
    dest = tmp_path / "data.bin"
    partial_path(dest).write_bytes(b"stale bytes that are not a prefix")
    served.state.ignore_range = True
    result = download(served.url, dest)
    assert served.state.requests[-1][1] is not None  # a Range was asked for, and ignored
    assert result.resumed_from == 0
    assert dest.read_bytes() == served.data
    assert result.sha256 == _sha(served.data)


def test_complete_partial_and_416(served: Served, tmp_path: Path) -> None:
    dest = tmp_path / "data.bin"
    partial_path(dest).write_bytes(served.data)
    result = download(served.url, dest)
    assert served.state.requests[-1][1] == f"bytes={SIZE}-"
    assert dest.read_bytes() == served.data
    assert (result.size, result.resumed_from) == (SIZE, SIZE)


def test_longer_partial_and_416_start_over(served: Served, tmp_path: Path) -> None:
    dest = tmp_path / "data.bin"
    partial_path(dest).write_bytes(served.data + b"extra")
    result = download(served.url, dest)
    assert dest.read_bytes() == served.data
    assert result.resumed_from == 0


def test_404_names_url_and_leaves_nothing(served: Served, tmp_path: Path) -> None:
    url = served.base + "missing.bin"
    dest = tmp_path / "missing.bin"
    with pytest.raises(FetchError, match=re.escape(url)) as excinfo:
        download(url, dest)
    assert "404" in str(excinfo.value)
    assert not dest.exists()
    assert list(tmp_path.iterdir()) == []


def test_connection_refused(tmp_path: Path) -> None:
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), RangeHandler)
    port = server.server_address[1]
    server.server_close()
    with pytest.raises(FetchError, match="cannot connect"):
        download(f"http://127.0.0.1:{port}/x", tmp_path / "x", timeout=5)


def test_verify_file(tmp_path: Path) -> None:
    data = os.urandom(4096)
    path = tmp_path / "f.bin"
    path.write_bytes(data)
    verify_file(path, len(data), _sha(data))

    changed = bytearray(data)
    changed[1000] ^= 0xFF
    path.write_bytes(bytes(changed))
    with pytest.raises(HashMismatchError) as excinfo:
        verify_file(path, len(data), _sha(data))
    assert excinfo.value.key == "sha256" and excinfo.value.path == str(path)

    path.write_bytes(data[:-10])
    with pytest.raises(HashMismatchError) as excinfo:
        verify_file(path, len(data), _sha(data))
    assert excinfo.value.key == "size"
    assert f"expected {len(data)} bytes, got {len(data) - 10}" in str(excinfo.value)

    with pytest.raises(FetchError, match="no such file"):
        verify_file(tmp_path / "absent.bin", 1, _sha(b"x"))


def test_release_url(monkeypatch: pytest.MonkeyPatch) -> None:
    file_name = DSRL_RELEASES[RELEASE].file_name
    assert release_url(RELEASE) == DEFAULT_BASE_URL + file_name
    assert release_url(RELEASE, "http://mirror.test/dsrl") == "http://mirror.test/dsrl/" + file_name
    monkeypatch.setenv("GEODT_DSRL_URL", "http://env.test/d/")
    assert release_url(RELEASE) == "http://env.test/d/" + file_name
    assert release_url(RELEASE, "http://arg.test/") == "http://arg.test/" + file_name


def test_an_upper_case_scheme_is_a_url_and_an_empty_setting_is_none(
        monkeypatch: pytest.MonkeyPatch) -> None:
    file_name = DSRL_RELEASES[RELEASE].file_name
    assert release_url(RELEASE, "HTTPS://mirror.test/d") == "HTTPS://mirror.test/d/" + file_name
    monkeypatch.setenv("GEODT_DSRL_URL", "")
    assert release_url(RELEASE, "") == DEFAULT_BASE_URL + file_name


def test_a_pinned_sha256_is_compared_in_lower_case(served: Served, tmp_path: Path) -> None:
    pinned = _sha(served.data).upper()
    result = download(served.url, tmp_path / "data.bin",
                      expected=Expected(size=SIZE, sha256=pinned))
    assert result.sha256 == pinned.lower()
    verify_file(result.path, SIZE, pinned)


def test_a_range_answered_from_elsewhere_is_refused_and_the_partial_kept(
        served: Served, tmp_path: Path) -> None:
    dest = tmp_path / "data.bin"
    partial_path(dest).write_bytes(served.data[:1000])
    served.state.range_shift = 1
    with pytest.raises(FetchError, match="asked for bytes from 1000, got 1001"):
        download(served.url, dest)
    assert partial_path(dest).read_bytes() == served.data[:1000] and not dest.exists()


def test_a_range_of_unknown_total_takes_its_length_after_the_start(
        served: Served, tmp_path: Path) -> None:
    """`bytes 1000-N/*` with a Content-Length of the rest: the file is 1000 + that long."""
    dest = tmp_path / "data.bin"
    partial_path(dest).write_bytes(served.data[:1000])
    served.state.star_total = True
    result = download(served.url, dest)
    assert (result.resumed_from, result.size) == (1000, SIZE)
    assert dest.read_bytes() == served.data


def test_a_content_length_that_is_no_number_is_an_unknown_size(
        served: Served, tmp_path: Path) -> None:
    served.state.framing, served.state.content_length = "close", "many"
    result = download(served.url, tmp_path / "data.bin")
    assert result.size == SIZE and result.path.read_bytes() == served.data


def test_a_416_to_a_request_without_range_is_an_http_error(served: Served,
                                                           tmp_path: Path) -> None:
    served.state.answer = (416, {"Content-Range": "bytes */0", "Content-Length": "0"})
    with pytest.raises(FetchError, match="HTTP 416"):
        download(served.url, tmp_path / "data.bin")
    assert list(tmp_path.iterdir()) == []


def test_a_file_under_the_final_name_is_held_to_the_pinned_sha256(
        served: Served, release: bytes, tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    """With no content check, the pinned hash alone tells a same-size wrong file apart."""
    _pin(monkeypatch, size=len(release), sha256=_sha(release))
    dest = tmp_path / DSRL_RELEASES[RELEASE].file_name
    dest.write_bytes(bytes([release[0] ^ 0xFF]) + release[1:])
    assert dest.stat().st_size == len(release) and dest.read_bytes() != release  # only the hash
    result = fetch_release(RELEASE, tmp_path, base_url=served.base, check=None)
    assert result.replaced is not None and "sha256" in result.replaced
    assert dest.read_bytes() == release


def test_unknown_release() -> None:
    with pytest.raises(FetchError, match="OfflineCarCircle-v0") as excinfo:
        release_url("OfflineNope-v0")
    assert excinfo.value.key == "OfflineNope-v0"


def test_fetch_release_skips_complete_file(served: Served, release: bytes,
                                           tmp_path: Path) -> None:
    first = fetch_release(RELEASE, tmp_path, base_url=served.base)
    assert first.path == tmp_path / DSRL_RELEASES[RELEASE].file_name
    assert first.path.read_bytes() == release
    assert first.info is not None and first.info.n_episodes == 3 and first.replaced is None
    count = len(served.state.requests)
    assert count == 1

    again = fetch_release(RELEASE, tmp_path, base_url=served.base)
    assert len(served.state.requests) == count
    assert (again.path, again.size, again.sha256) == (first.path, first.size, first.sha256)
    assert again.resumed_from == 0 and again.replaced is None
    assert again.info is not None and again.info.content_hash == first.info.content_hash


# --- verification: nothing unverified reaches the final name ------------------------------------

RELEASE_PATH = "/" + DSRL_RELEASES[RELEASE].file_name
PAGE = (b"<!DOCTYPE html>\n<html><head><title>Sign in</title></head><body>"
        + b"<p>Please sign in to continue.</p>" * 200 + b"</body></html>\n")


def _release_bytes(tmp_path: Path, seed: int = 0) -> bytes:
    """A small DSRL-layout HDF5 file (three episodes), written with h5py as DSRL writes it."""
    path = hostile.write_dsrl(tmp_path / f"release-{seed}.hdf5",
                              hostile.dsrl_columns((300, 200, 100), seed=seed))
    data = path.read_bytes()
    path.unlink()
    return data


def _flip_in_a_chunk(data: bytes, tmp_path: Path) -> bytes:
    """`data` with one byte flipped inside the compressed data of `rewards` (same size)."""
    path = tmp_path / "flip.hdf5"
    path.write_bytes(data)
    with h5py.File(path, "r") as handle:
        chunk = handle["rewards"].id.get_chunk_info(0)
    changed = bytearray(data)
    changed[chunk.byte_offset + chunk.size // 2] ^= 0xFF
    path.unlink()
    return bytes(changed)


@pytest.fixture
def release(served: Served, tmp_path: Path) -> bytes:
    """The bytes the local mirror serves for RELEASE: a valid DSRL HDF5 file."""
    data = _release_bytes(tmp_path)
    served.state.files[RELEASE_PATH] = data
    return data


def _pin(monkeypatch: pytest.MonkeyPatch, size: int | None = None,
         sha256: str | None = None) -> None:
    """Give RELEASE a pinned size and sha256, as the release table does when it knows them."""
    monkeypatch.setitem(DSRL_RELEASES, RELEASE, dataclasses.replace(
        DSRL_RELEASES[RELEASE], size=size, sha256=sha256))


def _folder_holds(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


# Each form of a failed fetch: (what the server does, the error's type, fragments of its message).
BAD_DOWNLOADS = {
    "html-page": (dict(body=PAGE, content_type="text/html; charset=utf-8"), FetchError,
                  ["Content-Type", "web page (text/html)"]),
    "html-as-binary": (dict(body=PAGE, content_type="application/octet-stream"), FetchError,
                       ["sent as application/octet-stream", "not an HDF5 file",
                        "b'<!DOCTYPE html>"]),
    "html-without-length": (dict(body=PAGE, framing="close"), FetchError,
                            ["not an HDF5 file", "<!DOCTYPE html>"]),
    "cut-without-length": (dict(cut=0.5, framing="close"), FetchError,
                           ["not a readable HDF5 file", "truncated file"]),
    "damaged-chunk": (dict(flip=True), FetchError, ["rewards", "cannot read rows"]),
    "sha256-not-the-pinned": (dict(flip=True, pin_sha=True), HashMismatchError,
                              ["sha256", "(the release's)"]),
    "size-not-the-pinned": (dict(pin_size=-1), FetchError,
                            ["size", "the server announces", "the release is"]),
    "longer-than-pinned": (dict(pin_size=-1, framing="close"), FetchError,
                           ["more than the release's", "nothing was kept"]),
    "shorter-than-pinned": (dict(pin_size=+1, framing="close"), HashMismatchError,
                            ["size", "(the release's size)"]),
}


def _misbehave(served: Served, release: bytes, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
               how: dict) -> None:
    body = how.get("body", release)
    if how.get("flip"):
        body = _flip_in_a_chunk(release, tmp_path)
    if "cut" in how:
        body = body[:int(len(body) * how["cut"])]
    served.state.files[RELEASE_PATH] = body
    served.state.framing = how.get("framing", "length")
    served.state.content_type = how.get("content_type")
    if how.get("pin_sha") or "pin_size" in how:
        _pin(monkeypatch, size=len(release) + how["pin_size"] if "pin_size" in how else None,
             sha256=_sha(release) if how.get("pin_sha") else None)


@pytest.mark.parametrize("form", list(BAD_DOWNLOADS))
def test_a_failed_fetch_leaves_nothing_and_the_next_one_succeeds(
        form: str, served: Served, release: bytes, tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    how, error, fragments = BAD_DOWNLOADS[form]
    out = tmp_path / "data"
    _misbehave(served, release, tmp_path, monkeypatch, how)
    with pytest.raises(error) as excinfo:
        fetch_release(RELEASE, out, base_url=served.base)
    message = str(excinfo.value)
    assert excinfo.value.path == served.base + RELEASE_PATH[1:], message
    for fragment in fragments:
        assert fragment in message, (fragment, message)
    assert _folder_holds(out) == []  # neither the final name nor a partial file

    served.state.files[RELEASE_PATH] = release
    served.state.framing, served.state.content_type = "length", None
    monkeypatch.setitem(DSRL_RELEASES, RELEASE, dataclasses.replace(
        DSRL_RELEASES[RELEASE], size=len(release), sha256=_sha(release)))
    result = fetch_release(RELEASE, out, base_url=served.base)
    assert result.path.read_bytes() == release and result.sha256 == _sha(release)
    assert _folder_holds(out) == [DSRL_RELEASES[RELEASE].file_name]


def test_a_chunked_body_cut_short_is_kept_for_resuming(served: Served, release: bytes,
                                                       tmp_path: Path) -> None:
    served.state.framing, served.state.cut_first_after = "chunked", 20_000
    dest = tmp_path / DSRL_RELEASES[RELEASE].file_name
    with pytest.raises(FetchError, match="transfer interrupted after 20000 bytes"):
        fetch_release(RELEASE, tmp_path, base_url=served.base)
    assert not dest.exists()
    assert partial_path(dest).read_bytes() == release[:20000]  # every byte that arrived
    result = fetch_release(RELEASE, tmp_path, base_url=served.base)
    assert served.state.requests[-1] == (RELEASE_PATH, "bytes=20000-")
    assert result.resumed_from == 20000 and dest.read_bytes() == release


def test_a_stale_partial_is_started_over(served: Served, release: bytes,
                                         tmp_path: Path) -> None:
    dest = tmp_path / DSRL_RELEASES[RELEASE].file_name
    partial_path(dest).write_bytes(PAGE[:5000])  # an earlier run stored a page's first bytes
    result = fetch_release(RELEASE, tmp_path, base_url=served.base)
    # The server honoured the Range request; the joined file failed its check and was
    # downloaded once more from the start.
    assert served.state.requests == [(RELEASE_PATH, "bytes=5000-"), (RELEASE_PATH, None)]
    assert result.resumed_from == 0 and dest.read_bytes() == release
    assert not partial_path(dest).exists()


# Each form of a bad file under the final name: its bytes from the good release, and a pin.
BAD_FILES = {
    "html-page": (lambda good, tmp: PAGE, False),
    "empty": (lambda good, tmp: b"", False),
    "truncated": (lambda good, tmp: good[:len(good) // 2], False),
    "damaged-chunk": (_flip_in_a_chunk, False),
    "another-dsrl-file": (lambda good, tmp: _release_bytes(tmp, seed=1), True),
}


@pytest.mark.parametrize("form", list(BAD_FILES))
def test_a_bad_file_under_the_final_name_is_replaced(
        form: str, served: Served, release: bytes, tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    make, pinned = BAD_FILES[form]
    if pinned:
        _pin(monkeypatch, size=len(release), sha256=_sha(release))
    out = tmp_path / "data"
    out.mkdir()
    dest = out / DSRL_RELEASES[RELEASE].file_name
    dest.write_bytes(make(release, tmp_path))
    result = fetch_release(RELEASE, out, base_url=served.base)
    assert served.state.requests == [(RELEASE_PATH, None)]
    assert dest.read_bytes() == release and result.sha256 == _sha(release)
    assert result.replaced is not None and str(dest) in result.replaced
    assert "failed its check" in result.replaced
    assert _folder_holds(out) == [dest.name]
    # Now it is good, and trusted without a download.
    assert fetch_release(RELEASE, out, base_url=served.base).replaced is None
    assert len(served.state.requests) == 1


def test_a_bad_file_stays_until_a_good_one_replaces_it(served: Served, release: bytes,
                                                       tmp_path: Path) -> None:
    dest = tmp_path / DSRL_RELEASES[RELEASE].file_name
    dest.write_bytes(PAGE)
    served.state.files[RELEASE_PATH] = PAGE
    with pytest.raises(FetchError, match="not an HDF5 file"):
        fetch_release(RELEASE, tmp_path, base_url=served.base)
    assert dest.read_bytes() == PAGE and not partial_path(dest).exists()


def test_hf_endpoint_names_a_hub_mirror(served: Served, release: bytes, tmp_path: Path,
                                        monkeypatch: pytest.MonkeyPatch) -> None:
    mirrored = "/" + DSRL_REPO_PATH + DSRL_RELEASES[RELEASE].file_name
    served.state.files = {mirrored: release}
    monkeypatch.setenv("HF_ENDPOINT", served.base.rstrip("/"))
    assert release_url(RELEASE) == served.base.rstrip("/") + mirrored
    result = fetch_release(RELEASE, tmp_path)
    assert served.state.requests == [(mirrored, None)]
    assert result.path.read_bytes() == release
    monkeypatch.setenv("GEODT_DSRL_URL", "http://other.test/d/")  # the more specific one wins
    assert release_url(RELEASE) == "http://other.test/d/" + DSRL_RELEASES[RELEASE].file_name


BAD_BASE_URLS = {
    "ipv6-unclosed": ("http://[::1", "not a valid URL"),
    "ftp": ("ftp://mirror.test/dsrl/", "scheme 'ftp'; expected an http:// or https:// URL"),
    "no-scheme": ("mirror.test/dsrl", "no scheme"),
    "no-host": ("http:///dsrl/", "no host name"),
    "port-out-of-range": ("http://mirror.test:99999/", "not a valid URL (Port out of range"),
    "port-not-a-number": ("http://mirror.test:80a/", "not a valid URL"),
    "space": ("http://mirror.test/my files/", "spaces or control characters"),
    "query": ("http://mirror.test/d?x=1", "?query or #fragment"),
    "empty-query": ("http://mirror.test/d?", "?query or #fragment"),
    "delete-character": ("http://mirror.test/d\x7f/", "spaces or control characters"),
    "port-zero": ("http://mirror.test:0/", "port 0; expected a port from 1 to 65535"),
}


@pytest.mark.parametrize("form", list(BAD_BASE_URLS))
def test_a_malformed_base_url_is_named(form: str, monkeypatch: pytest.MonkeyPatch) -> None:
    url, reason = BAD_BASE_URLS[form]
    with pytest.raises(FetchError) as excinfo:
        release_url(RELEASE, url)
    assert (excinfo.value.path, excinfo.value.key) == (url, "--base-url")
    assert reason in excinfo.value.reason
    monkeypatch.setenv("GEODT_DSRL_URL", url)
    with pytest.raises(FetchError) as excinfo:
        release_url(RELEASE)
    assert (excinfo.value.path, excinfo.value.key) == (url, "$GEODT_DSRL_URL")
    monkeypatch.delenv("GEODT_DSRL_URL")
    monkeypatch.setenv("HF_ENDPOINT", url)
    with pytest.raises(FetchError) as excinfo:
        release_url(RELEASE)
    assert (excinfo.value.path, excinfo.value.key) == (url, "$HF_ENDPOINT")


# --- the command: one line naming the URL or the folder, nothing left behind -------------------


def _fetch(*args: object) -> Result:
    return CliRunner().invoke(app, ["dataset", "fetch", RELEASE, *map(str, args)])


def test_the_command_reports_a_bad_download_in_one_line(served: Served, tmp_path: Path) -> None:
    served.state.files[RELEASE_PATH] = PAGE
    manifest = tmp_path / "m.yaml"
    result = _fetch("--out", tmp_path / "data", "--manifest", manifest, "--base-url", served.base)
    one_error_line(result, served.base + RELEASE_PATH[1:], "not an HDF5 file")
    assert "Traceback" not in result.output and not manifest.exists()
    assert _folder_holds(tmp_path / "data") == []


def test_the_command_notes_a_replaced_file(served: Served, release: bytes,
                                           tmp_path: Path) -> None:
    dest = tmp_path / DSRL_RELEASES[RELEASE].file_name
    dest.write_bytes(PAGE)
    manifest = tmp_path / "m.yaml"
    result = _fetch("--out", tmp_path, "--manifest", manifest, "--base-url", served.base)
    assert result.exit_code == 0, result.output
    assert result.stderr.startswith(f"note: {dest} failed its check"), result.stderr
    assert dest.read_bytes() == release
    assert load_manifest(manifest).entry(RELEASE).file_sha256 == _sha(release)


def test_the_command_names_a_file_standing_where_the_folder_would_be(tmp_path: Path) -> None:
    (tmp_path / "afile").write_text("not a folder")
    one_error_line(_fetch("--out", tmp_path / "afile" / "sub", "--manifest", tmp_path / "m.yaml",
                          "--base-url", "http://127.0.0.1:9/"),
                   f"{tmp_path / 'afile'}: is a file; expected a folder")


@pytest.mark.parametrize("form", list(BAD_BASE_URLS))
def test_the_command_names_a_malformed_base_url(form: str, tmp_path: Path) -> None:
    url, reason = BAD_BASE_URLS[form]
    result = _fetch("--out", tmp_path, "--manifest", tmp_path / "m.yaml", "--base-url", url)
    one_error_line(result, f"error: {url}: --base-url: ", reason)
    assert _folder_holds(tmp_path) == []
