"""Download DSRL release files over HTTP(S), resumably and verified, with the standard library.

Bytes go into a stable hidden file next to the destination, `.{name}.download`. It is kept when a
transfer fails or is interrupted, so the next run asks the server only for the missing tail
(`Range: bytes=<size>-`). A transfer is moved onto the final name, in one `os.replace`, only once
it is verified: its size agrees with what the server announced and with the release's pinned
size, its sha256 with the pinned one, and its content passes the caller's check (for a DSRL
release: an HDF5 file that opens and reads whole). A complete transfer that fails verification
is removed (it would only fail again), and one that had resumed an earlier partial is started
over once, since the earlier bytes may be what is wrong. An existing file under the final name
is verified the same way before it is trusted, and replaced when it fails.

Why not `huggingface_hub`: see "Fetching DSRL files" in docs/data-formats.md.
"""

from __future__ import annotations

import http.client
import os
import re
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

from geodt.core.atomic import make_parent
from geodt.core.errors import GeodtError
from geodt.core.locks import file_lock
from geodt.dataset import io
from geodt.dataset.envs import DSRL_RELEASES
from geodt.dataset.errors import CorruptFileError, FetchError, HashMismatchError
from geodt.dataset.hashing import file_sha256
from geodt.dataset.io import DatasetInfo

# DSRL's public mirror: a Hugging Face dataset repository, read over its plain file URLs.
HUB_ENDPOINT = "https://huggingface.co"
HUB_ENDPOINT_ENV = "HF_ENDPOINT"  # the Hub's own variable for a mirror of the whole Hub
DSRL_REPO_PATH = "datasets/YYY-45/DSRL/resolve/main/"
DEFAULT_BASE_URL = f"{HUB_ENDPOINT}/{DSRL_REPO_PATH}"
BASE_URL_ENV = "GEODT_DSRL_URL"
URL_SCHEMES = ("http", "https")

Progress = Callable[[int, int | None], None]
# A check of a complete download's content: raises a DatasetError when it is not usable.
Check = Callable[[Path], DatasetInfo]

_CONTENT_RANGE = re.compile(r"^\s*bytes\s+(\d+)-(\d+)/(\d+|\*)\s*$")
_UNSATISFIED_RANGE = re.compile(r"^\s*bytes\s+\*/(\d+)\s*$")
HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
# A body with neither a pinned nor an announced size stops here (DSRL's files are under 2 GB).
MAX_UNANNOUNCED_BYTES = 16 << 30


@dataclass(frozen=True)
class DownloadResult:
    """A verified file: where it is, its size and sha256, where the run resumed, what the
    content check found, and why an existing file was replaced (None if none was).

    `resumed_from` is the number of bytes already on disk from an earlier run (0 for a fresh or
    restarted transfer, or when nothing was downloaded).
    """

    path: Path
    size: int
    sha256: str
    resumed_from: int
    info: DatasetInfo | None = None
    replaced: str | None = None


@dataclass(frozen=True)
class Expected:
    """What a download must be to be kept: the size and sha256 a release pins (None: not
    pinned), and a check of its content."""

    size: int | None = None
    sha256: str | None = None
    check: Check | None = None


def check_base_url(url: str, where: str) -> str:
    """`url` with a trailing slash once it is an http(s) URL with a host and a valid port, and no
    query, fragment, spaces or control characters; FetchError naming it and `where` (the option
    or variable it came from) otherwise."""
    if any(c.isspace() or ord(c) < 32 or ord(c) == 127 for c in url):
        raise FetchError(url, where, "holds spaces or control characters; expected a URL such "
                         "as https://host/path/")
    try:
        parts = urllib.parse.urlsplit(url)
        port = parts.port
    except ValueError as exc:
        raise FetchError(url, where, f"not a valid URL ({exc})") from None
    if parts.scheme not in URL_SCHEMES:  # urlsplit gives it in lower case
        found = f"scheme {parts.scheme!r}" if parts.scheme else "no scheme"
        raise FetchError(url, where, f"{found}; expected an http:// or https:// URL")
    if not parts.hostname:
        raise FetchError(url, where, "no host name; expected http(s)://host[:port]/path/")
    if port == 0:
        raise FetchError(url, where, "port 0; expected a port from 1 to 65535")
    if parts.query or parts.fragment or url.endswith(("?", "#")):
        raise FetchError(url, where, "has a ?query or #fragment; a base URL is a folder that "
                         "file names are appended to")
    return url if url.endswith("/") else url + "/"


def resolve_base_url(override: str | None = None) -> str:
    """The DSRL base URL: `override` (`--base-url`), else `$GEODT_DSRL_URL`, else the DSRL
    repository under `$HF_ENDPOINT` (a Hub mirror), else the public Hub; checked by
    `check_base_url`."""
    for value, where in ((override, "--base-url"), (os.environ.get(BASE_URL_ENV),
                                                    f"${BASE_URL_ENV}")):
        if value:
            return check_base_url(value, where)
    endpoint = os.environ.get(HUB_ENDPOINT_ENV)
    if endpoint:
        checked = check_base_url(endpoint, f"${HUB_ENDPOINT_ENV}")
        return check_base_url(checked + DSRL_REPO_PATH, f"${HUB_ENDPOINT_ENV}")
    return DEFAULT_BASE_URL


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
    expected: Expected | None = None,
) -> DownloadResult:
    """Download `url` to `dest`, resuming an earlier partial transfer when the server allows it,
    and move it onto `dest` only once it is verified (see the module docstring).

    `progress(done_bytes, total_bytes_or_None)` is called as bytes arrive. Raises FetchError on
    HTTP or network errors and on a short transfer (the partial file is kept for the next run),
    FetchError or HashMismatchError on a complete transfer that fails verification (removed).
    """
    dest, expected = Path(dest), expected or Expected()
    make_parent(dest)
    # Two fetches of one file would append to the same partial: the second one stops at once.
    with file_lock(dest, timeout=0, held_by="another download of this file"):
        return _download_locked(url, dest, progress, timeout, chunk_size, expected)


def _download_locked(url: str, dest: Path, progress: Progress | None, timeout: float,
                     chunk_size: int, expected: Expected) -> DownloadResult:
    partial = partial_path(dest)
    start, content_type = _transfer(url, partial, expected, progress, timeout, chunk_size)
    try:
        verified = _verify(url, partial, expected, content_type)
    except GeodtError:
        partial.unlink(missing_ok=True)
        if start > 0:  # the bytes of the earlier run may be what is wrong: once more, afresh
            return _download_locked(url, dest, progress, timeout, chunk_size, expected)
        raise
    os.replace(partial, dest)
    return replace(verified, path=dest, resumed_from=start)


def _transfer(url: str, partial: Path, expected: Expected, progress: Progress | None,
              timeout: float, chunk_size: int) -> tuple[int, str]:
    """Bring `partial` to the full length the server announces; (where this run started, the
    response's Content-Type). Keeps the partial file on a failed or short transfer."""
    offset = partial.stat().st_size if partial.is_file() else 0
    try:
        response = _open(url, offset, timeout)
    except _RangeNotSatisfiable as exc:
        if exc.total == offset:
            return offset, ""
        # The partial is longer than the remote file (or its size is unknown): start over.
        partial.unlink()
        offset = 0
        response = _open(url, 0, timeout)
    with response:
        start, total = _plan(url, response, offset)
        content_type = response.headers.get("Content-Type", "")
        _check_announced(url, total, content_type, expected)
        _receive(url, response, partial, start, (total, expected.size), progress, chunk_size)
    _check_size(url, partial, partial.stat().st_size, total)
    return start, content_type


class _RangeNotSatisfiable(Exception):
    """HTTP 416: the requested start is at or past the end; `total` is the remote size if known."""

    def __init__(self, total: int | None) -> None:
        super().__init__(total)
        self.total = total


def _open(url: str, offset: int, timeout: float) -> http.client.HTTPResponse:
    try:
        request = urllib.request.Request(url, headers={"User-Agent": "geodt-fetch"})
    except ValueError as exc:
        raise FetchError(url, None, f"not a valid URL ({exc})") from None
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


def _check_announced(url: str, total: int | None, content_type: str, expected: Expected) -> None:
    """Refuse, before a byte is written, a web page and a size that is not the release's."""
    if content_type.split(";")[0].strip().lower() == "text/html":
        raise FetchError(url, "Content-Type", "the server sent a web page (text/html), not the "
                         "file (an error or login page, or a wrong base URL?); nothing was kept")
    if expected.size is not None and total is not None and total != expected.size:
        raise FetchError(url, "size", f"the server announces {total} bytes; the release is "
                         f"{expected.size} bytes (another file, or another version?)")


def _receive(
    url: str,
    response: http.client.HTTPResponse,
    partial: Path,
    start: int,
    sizes: tuple[int | None, int | None],
    progress: Progress | None,
    chunk_size: int,
) -> None:
    """Write the body to `partial` (appending after `start` bytes); keep it on any failure.
    `sizes` is (the total the server announced, the release's pinned size): a body that runs
    past the pinned size, else past the announced total, else past MAX_UNANNOUNCED_BYTES, is
    stopped and removed."""
    done, (total, pinned) = start, sizes
    limit, what = _body_limit(total, pinned)
    if progress is not None:
        progress(done, total)
    with open(partial, "ab" if start > 0 else "wb") as handle:
        try:
            while chunk := response.read(chunk_size):
                handle.write(chunk)
                done += len(chunk)
                if done > limit:
                    break
                if progress is not None:
                    progress(done, total)
        except (OSError, http.client.HTTPException) as exc:
            if isinstance(exc, http.client.IncompleteRead):  # keep what did arrive
                handle.write(exc.partial)
                done += len(exc.partial)
            raise FetchError(url, None, f"transfer interrupted after {done} bytes: "
                             f"{type(exc).__name__}; run again to resume from {partial}"
                             ) from None
        finally:
            handle.flush()
            os.fsync(handle.fileno())
    if done > limit:
        partial.unlink()
        raise FetchError(url, "size", f"the server sent more than {what} ({limit} bytes); "
                         "nothing was kept")


def _body_limit(total: int | None, pinned: int | None) -> tuple[int, str]:
    """The most bytes a transfer may hold, and what sets it."""
    if pinned is not None:
        return pinned, "the release's size"
    if total is not None:
        return total, "it announced"
    return MAX_UNANNOUNCED_BYTES, "the cap for a file of unknown size"


def _check_size(url: str, partial: Path, size: int, total: int | None) -> None:
    if total is None or size == total:
        return
    if size > total:
        partial.unlink()
        raise FetchError(url, "size", f"expected {total} bytes, got {size}; partial removed")
    raise FetchError(url, "size", f"expected {total} bytes, got {size}; "
                     f"run again to resume from {partial}")


def _verify(url: str, path: Path, expected: Expected, content_type: str = "") -> DownloadResult:
    """Size and sha256 against the pins, then the content check; errors name `url`."""
    size = path.stat().st_size
    if expected.size is not None and size != expected.size:
        raise HashMismatchError(url, "size", f"expected {expected.size} bytes (the release's "
                                f"size), got {size}")
    digest = file_sha256(str(path))
    if expected.sha256 is not None and digest != expected.sha256.lower():
        raise HashMismatchError(url, "sha256", f"expected {expected.sha256.lower()} (the "
                                f"release's), got {digest}")
    info = None
    if expected.check is not None:
        try:
            info = expected.check(path)
        except GeodtError as exc:
            sent = f" (sent as {content_type})" if content_type else ""
            raise FetchError(url, exc.key, f"the file{sent} is not usable: {exc.reason}"
                             ) from None
    return DownloadResult(path=path, size=size, sha256=digest, resumed_from=0, info=info)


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


def check_dsrl_file(path: Path) -> DatasetInfo:
    """What a DSRL release must be: an HDF5 file (by its signature) that reads whole as a
    dataset; returns what `io.info` finds. CorruptFileError (or the reader's error) otherwise."""
    with open(path, "rb") as handle:
        head = handle.read(24)
    if not head.startswith(HDF5_SIGNATURE):
        raise CorruptFileError(path, None, f"not an HDF5 file (it starts with {head!r})")
    return io.info(path, "hdf5")


def release_expected(name: str, check: Check | None = check_dsrl_file) -> Expected:
    """What a download of the DSRL release `name` must be: its pinned size and sha256 (when
    the release table has them) and `check`."""
    release = DSRL_RELEASES[name]
    return Expected(size=release.size, sha256=release.sha256, check=check)


def fetch_release(
    name: str,
    out_dir: Path,
    base_url: str | None = None,
    progress: Progress | None = None,
    check: Check | None = check_dsrl_file,
) -> DownloadResult:
    """Download a DSRL release into `out_dir` under its published file name.

    A file already under that name is verified like a download (pinned size and sha256,
    `check`) and returned when it passes; one that fails is downloaded anew and replaced once
    the new download is verified (`replaced` says why).
    """
    url = release_url(name, base_url)
    dest = Path(out_dir) / DSRL_RELEASES[name].file_name
    expected = release_expected(name, check)
    replaced = None
    if dest.is_file():
        try:
            return replace(_verify(str(dest), dest, expected), path=dest)
        except GeodtError as exc:
            where = f" {exc.key}:" if exc.key else ""
            replaced = f"{dest} failed its check and was downloaded anew:{where} {exc.reason}"
    result = download(url, dest, progress=progress, expected=expected)
    return replace(result, replaced=replaced)
