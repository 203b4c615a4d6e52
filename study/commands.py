"""How a piece's work runs: `geodt ARGS` as a child process, or in this process (the data piece).

A command runs as `python -m geodt ARGS`, its output appended to the piece's log (and echoed when
asked); it inherits the piece's lock, so a piece whose launcher was killed stays locked until its
command ends too.
"""

from __future__ import annotations

import os
import shlex
import signal
import subprocess
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from geodt.core.errors import GeodtError
from geodt.study.data import make_data
from geodt.study.piece import Piece

FOLLOW_INTERVAL_S = 0.1  # how often an echoed log is read while its command runs
INTERRUPT_GRACE_S = 10.0  # how long a command has to stop by itself after Ctrl-C

# The commands running now, for the launcher's main thread to stop when it is interrupted: with
# several pieces at once the commands wait in worker threads, which never see the interrupt.
_LIVE: set[subprocess.Popen] = set()
_LIVE_LOCK = threading.Lock()


@dataclass(frozen=True)
class RunContext:
    """How pieces run: from which folder, with which extra environment, echoed or not."""

    cwd: str
    env: dict[str, str] = field(default_factory=dict)
    echo: bool = False
    threads: int | None = None  # BLAS/torch threads per command when several run at once


def child_env(ctx: RunContext) -> dict[str, str]:
    """The environment of a piece's command."""
    env = {**os.environ, **ctx.env, "PYTHONUNBUFFERED": "1"}
    if ctx.threads:
        for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
            env.setdefault(name, str(ctx.threads))
    return env


def run_command(args: list[str], log_path: Path, lock: IO[bytes],
                ctx: RunContext) -> tuple[int, str]:
    """Run `geodt ARGS` (as `python -m geodt`), its output appended to `log_path` and echoed when
    `ctx.echo`; returns the exit status and, on failure, the last error line."""
    header = f"\n$ geodt {shlex.join(args)}\n"
    with log_path.open("ab") as log:
        log.write(header.encode())
        log.flush()
        start = log.tell()
        process = subprocess.Popen([sys.executable, "-m", "geodt", *args], cwd=ctx.cwd,
                                   env=child_env(ctx), stdout=log, stderr=subprocess.STDOUT,
                                   stdin=subprocess.DEVNULL, pass_fds=(lock.fileno(),))
    if ctx.echo:
        print(header.strip(), flush=True)
    with _LIVE_LOCK:
        _LIVE.add(process)
    try:
        _follow(log_path, start, process, ctx.echo)
    except KeyboardInterrupt:
        stop(process)
        raise
    finally:
        with _LIVE_LOCK:
            _LIVE.discard(process)
    code = process.returncode
    return code, "" if code == 0 else last_error(log_path, start)


def stop(*processes: subprocess.Popen) -> None:
    """After Ctrl-C: a command in the same terminal got it too and stops by itself; one that did
    not (a Ray task cancelled, a launcher signalled by its pid) is sent SIGINT once one grace
    period, shared by all, has passed. Either way it stops as Ctrl-C stops it: finished work is
    committed, partial files are not."""
    deadline = time.monotonic() + INTERRUPT_GRACE_S
    for process in processes:
        try:
            process.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            process.send_signal(signal.SIGINT)
    for process in processes:
        process.wait()


def stop_running() -> None:
    """After an interrupt of the launcher: `stop` every command still running, as Ctrl-C in a
    terminal stops the whole process group."""
    with _LIVE_LOCK:
        running = list(_LIVE)
    stop(*running)


def _follow(path: Path, start: int, process: subprocess.Popen, echo: bool) -> None:
    """Wait for the command, printing what it appends to its log when `echo`."""
    if not echo:
        process.wait()
        return
    with path.open("rb") as handle:
        handle.seek(start)
        while True:
            ended = process.poll() is not None
            chunk = handle.read()
            if chunk:
                sys.stdout.write(chunk.decode(errors="replace"))
                sys.stdout.flush()
            if ended:
                return
            if not chunk:
                time.sleep(FOLLOW_INTERVAL_S)


def last_error(log_path: Path, start: int) -> str:
    """The last `error:` line a command logged, else its last line."""
    with log_path.open("rb") as handle:
        handle.seek(start)
        lines = [line.strip() for line in handle.read().decode(errors="replace").splitlines()
                 if line.strip()]
    errors = [line for line in lines if line.startswith("error:")]
    return (errors or lines or ["no output"])[-1]


def run_in_process(piece: Piece, ctx: RunContext) -> tuple[int, str]:
    """A piece without a command (data): its text goes to the log, and out when echoed."""
    lines: list[str] = []
    try:
        make_data(piece, lines.append)
        code, message = 0, ""
    except GeodtError as exc:
        code, message = 2, exc.one_line()
        lines.append(f"error: {message}")
    except Exception as exc:  # the piece fails, the study goes on; the log keeps the trace
        code, message = 1, f"{type(exc).__name__}: {exc}"
        lines.append(traceback.format_exc())
    text = "\n".join([f"\n# {piece.id}", *lines]) + "\n"
    with piece.records.log.open("a") as log:
        log.write(text)
    if ctx.echo:
        print(text.strip() if code == 0 else f"# {piece.id}\n{lines[-1]}", flush=True)
    return code, message


def run_geodt(piece: Piece, args: list[str], ctx: RunContext, lock: IO[bytes]) -> tuple[int, str]:
    """The runner of a piece with a command: `geodt ARGS` (see `run_command`)."""
    return run_command(args, piece.records.log, lock, ctx)


def run_data(piece: Piece, args: list[str], ctx: RunContext, lock: IO[bytes]) -> tuple[int, str]:
    """The runner of the data piece: in this process (see `run_in_process`)."""
    return run_in_process(piece, ctx)
