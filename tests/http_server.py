"""A local HTTP server for download tests (never the internet): it serves bytes held in memory,
honours or ignores Range, frames bodies three ways, cuts them short on request and records every
request it sees."""

from __future__ import annotations

import http.server
import os
import re
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

from geodt.dataset.envs import DSRL_RELEASES

SIZE = 200 * 1024
RELEASE = "OfflineCarRun-v0"


@dataclass
class ServerState:
    """What the handler serves and how it misbehaves; records every request it sees."""

    files: dict[str, bytes]
    ignore_range: bool = False
    cut_first_after: int | None = None  # close the first GET after this many body bytes
    framing: str = "length"  # "length", "close" (no Content-Length: ends when the server
    #                          closes) or "chunked" (Transfer-Encoding: chunked)
    content_type: str | None = None
    answer: tuple[int, dict[str, str]] | None = None  # every GET: this status and headers only
    range_shift: int = 0  # a 206's Content-Range starts this many bytes after the asked start
    star_total: bool = False  # a 206's Content-Range gives the total as `*`
    content_length: str | None = None  # with framing "close": this Content-Length header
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
        if state.answer is not None:
            self._send_status(*state.answer)
            return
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
            total = "*" if state.star_total else str(len(data))
            content_range = f"bytes {start + state.range_shift}-{len(data) - 1}/{total}"
            self._send_body(206, data[start:], {"Content-Range": content_range}, cut)

    def _send_status(self, code: int, headers: dict[str, str]) -> None:
        self.send_response(code)
        for key, value in headers.items():
            self.send_header(key, value)
        self.end_headers()

    def _send_body(self, code: int, body: bytes, headers: dict[str, str], cut: int | None) -> None:
        state = self.server.state
        if state.content_type is not None:
            headers = {**headers, "Content-Type": state.content_type}
        sent = body if cut is None else body[:cut]
        if state.framing == "chunked":
            self._send_status(code, {**headers, "Transfer-Encoding": "chunked"})
            for at in range(0, len(sent), 8192):
                piece = sent[at:at + 8192]
                self.wfile.write(b"%x\r\n%s\r\n" % (len(piece), piece))
            if cut is None:
                self.wfile.write(b"0\r\n\r\n")
            self.close_connection = cut is not None
            return
        if state.framing == "close":
            # No Content-Length: the body ends where the server closes the connection, so a
            # body cut short looks complete to the client.
            length = {} if state.content_length is None else {
                "Content-Length": state.content_length}
            self._send_status(code, {**headers, **length})
            self.wfile.write(sent)
            self.close_connection = True
            return
        # Announce the full length; with `cut`, send only part of it and hang up.
        self._send_status(code, {**headers, "Content-Length": str(len(body))})
        self.wfile.write(sent)
        self.close_connection = cut is not None


def _range_start(header: str | None) -> int | None:
    match = re.fullmatch(r"bytes=(\d+)-", header or "")
    return int(match.group(1)) if match else None


class _Server(http.server.ThreadingHTTPServer):
    state: ServerState

    def handle_error(self, request: object, client_address: object) -> None:
        pass  # a client that hangs up mid-body is what several tests do; print nothing


@dataclass
class Served:
    state: ServerState
    base: str
    data: bytes

    @property
    def url(self) -> str:
        return self.base + "data.bin"


@contextmanager
def local_server() -> Iterator[Served]:
    """A server on a free local port with SIZE random bytes at /data.bin and at RELEASE's file
    name; shut down on leaving."""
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
