"""Download DSRL release files over HTTP(S), resumably, with the standard library only.

Bytes go into a stable hidden file next to the destination, `.{name}.download`. It is kept when a
transfer fails or is interrupted, so the next run asks the server only for the missing tail
(`Range: bytes=<size>-`). Only a transfer whose size matches what the server announced is moved
onto the final name, in one `os.replace`, so a file under the final name is always complete.
"""

from __future__ import annotations

import http.client
import os
import re
import urllib.error
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from dataset.envs import DSRL_RELEASES
from dataset.errors import FetchError, HashMismatchError
from dataset.hashing import file_sha256

DEFAULT_BASE_URL = "https://huggingface.co/datasets/YYY-45/DSRL/resolve/main/"
BASE_URL_ENV = "GEODT_DSRL_URL"

Progress = Callable[[int, int | None], None]

_CONTENT_RANGE = re.compile(r"^\s*bytes\s+(\d+)-(\d+)/(\d+|\*)\s*$")
_UNSATISFIED_RANGE = re.compile(r"^\s*bytes\s+\*/(\d+)\s*$")


@dataclass(frozen=True)
class DownloadResult:
    """A complete downloaded file: where it is, its size and sha256, and where the run resumed.

    `resumed_from` is the number of bytes already on disk from an earlier run (0 for a fresh or
    restarted transfer, or when nothing was downloaded).
    """

    path: Path
    size: int
    sha256: str
    resumed_from: int


def resolve_base_url(override: str | None = None) -> str:
    """The DSRL base URL: `override`, else `$GEODT_DSRL_URL`, else the public mirror."""
    base = override or os.environ.get(BASE_URL_ENV) or DEFAULT_BASE_URL
    return base if base.endswith("/") else base + "/"


def release_url(name: str, base_url: str | None = None) -> str:
    """The URL of a DSRL release (`OfflineCarRun-v0`) under `base_url` (see `resolve_base_url`)."""
    release = DSRL_RELEASES.get(name)
    if release is None:
        known = ", ".join(sorted(DSRL_RELEASES))
        raise FetchError(None, name, f"unknown DSRL release; known releases: {known}")
    return resolve_base_url(base_url) + release.file_name


def partial_path(dest: Path) -> Path:
    """The stable hidden file that holds the bytes of an unfinished download of `dest`."""
    return dest.with_name(f".{dest.name}.download")


def download(
    url: str,
    dest: Path,
    *,
    progress: Progress | None = None,
    timeout: float = 30.0,
    chunk_size: int = 1 << 20,
) -> DownloadResult:
    """Download `url` to `dest`, resuming an earlier partial transfer when the server allows it.

    `progress(done_bytes, total_bytes_or_None)` is called as bytes arrive. Raises FetchError on
    HTTP or network errors and on a short transfer; the partial file is kept for the next run.
    """
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    partial = partial_path(dest)
    offset = partial.stat().st_size if partial.is_file() else 0
    try:
        response = _open(url, offset, timeout)
    except _RangeNotSatisfiable as exc:
        if exc.total == offset:
            return _finish(partial, dest, offset, resumed_from=offset)
        # The partial is longer than the remote file (or its size is unknown): start over.
        partial.unlink()
        offset = 0
        response = _open(url, 0, timeout)
    with response:
        start, total = _plan(url, response, offset)
        _receive(url, response, partial, start, total, progress, chunk_size)
    size = partial.stat().st_size
    _check_size(url, partial, size, total)
    return _finish(partial, dest, size, resumed_from=start)


class _RangeNotSatisfiable(Exception):
    """HTTP 416: the requested start is at or past the end; `total` is the remote size if known."""

    def __init__(self, total: int | None) -> None:
        super().__init__(total)
        self.total = total


def _open(url: str, offset: int, timeout: float) -> http.client.HTTPResponse:
    request = urllib.request.Request(url, headers={"User-Agent": "geodt-fetch"})
    if offset > 0:
        request.add_header("Range", f"bytes={offset}-")
    try:
        return urllib.request.urlopen(request, timeout=timeout)
    except urllib.error.HTTPError as exc:
        exc.close()
        if exc.code == 416 and offset > 0:
            match = _UNSATISFIED_RANGE.match(exc.headers.get("Content-Range", ""))
            raise _RangeNotSatisfiable(int(match.group(1)) if match else None) from None
        raise FetchError(url, None, f"HTTP {exc.code} {exc.reason}") from None
    except urllib.error.URLError as exc:
        raise FetchError(url, None, f"cannot connect: {exc.reason}") from None
    except (OSError, ValueError, http.client.HTTPException) as exc:
        raise FetchError(url, None, f"request failed: {exc}") from None


def _plan(url: str, response: http.client.HTTPResponse, offset: int) -> tuple[int, int | None]:
    """(byte offset the body starts at, total size of the file or None) from the response."""
    status = response.status or 200
    if status == 206:
        match = _CONTENT_RANGE.match(response.headers.get("Content-Range", ""))
        if match is None:
            raise FetchError(url, "Content-Range", "206 response without a usable Content-Range")
        start = int(match.group(1))
        if start != offset:
            raise FetchError(url, "Content-Range", f"asked for bytes from {offset}, got {start}")
        if match.group(3) != "*":
            return start, int(match.group(3))
        return start, _content_length(response, plus=start)
    if status != 200:
        raise FetchError(url, None, f"unexpected HTTP status {status}")
    # 200 to a Range request means the server sends the whole file: start over.
    return 0, _content_length(response, plus=0)


def _content_length(response: http.client.HTTPResponse, plus: int) -> int | None:
    value = response.headers.get("Content-Length")
    return int(value) + plus if value is not None and value.strip().isdigit() else None


def _receive(
    url: str,
    response: http.client.HTTPResponse,
    partial: Path,
    start: int,
    total: int | None,
    progress: Progress | None,
    chunk_size: int,
) -> None:
    """Write the body to `partial` (appending after `start` bytes); keep it on any failure."""
    done = start
    if progress is not None:
        progress(done, total)
    with open(partial, "ab" if start > 0 else "wb") as handle:
        try:
            while chunk := response.read(chunk_size):
                handle.write(chunk)
                done += len(chunk)
                if progress is not None:
                    progress(done, total)
        except (OSError, http.client.HTTPException) as exc:
            raise FetchError(url, None, f"transfer interrupted after {done} bytes: {exc}; "
                             f"run again to resume from {partial}") from None
        finally:
            handle.flush()
            os.fsync(handle.fileno())


def _check_size(url: str, partial: Path, size: int, total: int | None) -> None:
    if total is None or size == total:
        return
    if size > total:
        partial.unlink()
        raise FetchError(url, "size", f"expected {total} bytes, got {size}; partial removed")
    raise FetchError(url, "size", f"expected {total} bytes, got {size}; "
                     f"run again to resume from {partial}")


def _finish(partial: Path, dest: Path, size: int, resumed_from: int) -> DownloadResult:
    digest = file_sha256(str(partial))
    os.replace(partial, dest)
    return DownloadResult(path=dest, size=size, sha256=digest, resumed_from=resumed_from)


def verify_file(path: Path, size: int, sha256: str) -> None:
    """Check a file's size, then (if the size is right) its sha256.

    Raises FetchError if the file is missing and HashMismatchError (key `size` or `sha256`) if it
    differs from what was expected.
    """
    path = Path(path)
    if not path.is_file():
        raise FetchError(path, None, "no such file" if not path.exists() else "not a regular file")
    actual_size = path.stat().st_size
    if actual_size != size:
        raise HashMismatchError(path, "size", f"expected {size} bytes, got {actual_size}")
    actual = file_sha256(str(path))
    if actual != sha256.lower():
        raise HashMismatchError(path, "sha256", f"expected {sha256}, got {actual}")


def fetch_release(
    name: str,
    out_dir: Path,
    base_url: str | None = None,
    progress: Progress | None = None,
) -> DownloadResult:
    """Download a DSRL release into `out_dir` under its published file name.

    A file already under that name is complete (downloads only ever appear there by an atomic
    rename), so it is not downloaded again; its size and sha256 are returned.
    """
    url = release_url(name, base_url)
    dest = Path(out_dir) / DSRL_RELEASES[name].file_name
    if dest.is_file():
        return DownloadResult(dest, dest.stat().st_size, file_sha256(str(dest)), resumed_from=0)
    return download(url, dest, progress=progress)
