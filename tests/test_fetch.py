"""Resumable downloads against a local HTTP server (never the internet)."""

from __future__ import annotations

import hashlib
import http.server
import os
import re
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from dataset.envs import DSRL_RELEASES
from dataset.errors import FetchError, HashMismatchError
from dataset.fetch import (
    DEFAULT_BASE_URL,
    download,
    fetch_release,
    partial_path,
    release_url,
    verify_file,
)

SIZE = 200 * 1024
RELEASE = "OfflineCarRun-v0"


@dataclass
class ServerState:
    """What the handler serves and how it misbehaves; records every request it sees."""

    files: dict[str, bytes]
    ignore_range: bool = False
    cut_first_after: int | None = None  # close the first GET after this many body bytes
    requests: list[tuple[str, str | None]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)


class RangeHandler(http.server.BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    server: _Server

    def log_message(self, format: str, *args: object) -> None:
        pass  # keep pytest output quiet

    def do_GET(self) -> None:
        state = self.server.state
        range_header = self.headers.get("Range")
        with state.lock:
            first = not state.requests
            state.requests.append((self.path, range_header))
        data = state.files.get(self.path)
        if data is None:
            self._send_status(404, {"Content-Length": "0"})
            return
        cut = state.cut_first_after if first else None
        start = _range_start(range_header)
        if state.ignore_range or start is None:
            self._send_body(200, data, {}, cut)
        elif start >= len(data):
            self._send_status(416, {"Content-Range": f"bytes */{len(data)}", "Content-Length": "0"})
        else:
            content_range = f"bytes {start}-{len(data) - 1}/{len(data)}"
            self._send_body(206, data[start:], {"Content-Range": content_range}, cut)

    def _send_status(self, code: int, headers: dict[str, str]) -> None:
        self.send_response(code)
        for key, value in headers.items():
            self.send_header(key, value)
        self.end_headers()

    def _send_body(self, code: int, body: bytes, headers: dict[str, str], cut: int | None) -> None:
        self._send_status(code, {**headers, "Content-Length": str(len(body))})
        if cut is None:
            self.wfile.write(body)
            return
        # Announce the full length but send only part of it, then hang up: a dropped transfer.
        self.wfile.write(body[:cut])
        self.close_connection = True


def _range_start(header: str | None) -> int | None:
    match = re.fullmatch(r"bytes=(\d+)-", header or "")
    return int(match.group(1)) if match else None


class _Server(http.server.ThreadingHTTPServer):
    state: ServerState


@dataclass
class Served:
    state: ServerState
    base: str
    data: bytes

    @property
    def url(self) -> str:
        return self.base + "data.bin"


@pytest.fixture(autouse=True)
def _no_proxy(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("http_proxy", "HTTP_PROXY", "https_proxy", "HTTPS_PROXY", "all_proxy",
                 "ALL_PROXY"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.delenv("GEODT_DSRL_URL", raising=False)


@pytest.fixture
def served() -> Iterator[Served]:
    data = os.urandom(SIZE)
    files = {"/data.bin": data, "/" + DSRL_RELEASES[RELEASE].file_name: data}
    server = _Server(("127.0.0.1", 0), RangeHandler)
    server.daemon_threads = True
    server.state = ServerState(files=files)
    thread = threading.Thread(target=server.serve_forever, args=(0.05,), daemon=True)
    thread.start()
    try:
        yield Served(server.state, f"http://127.0.0.1:{server.server_address[1]}/", data)
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=5)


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


def test_unknown_release() -> None:
    with pytest.raises(FetchError, match="OfflineCarCircle-v0") as excinfo:
        release_url("OfflineNope-v0")
    assert excinfo.value.key == "OfflineNope-v0"


def test_fetch_release_skips_complete_file(served: Served, tmp_path: Path) -> None:
    first = fetch_release(RELEASE, tmp_path, base_url=served.base)
    assert first.path == tmp_path / DSRL_RELEASES[RELEASE].file_name
    assert first.path.read_bytes() == served.data
    count = len(served.state.requests)
    assert count == 1

    again = fetch_release(RELEASE, tmp_path, base_url=served.base)
    assert len(served.state.requests) == count
    assert (again.path, again.size, again.sha256) == (first.path, first.size, first.sha256)
    assert again.resumed_from == 0
