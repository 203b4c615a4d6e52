"""Running one piece: hold its lock, run its command, record it.

`execute` is what every launcher runs, in this process, in a pool thread or in a Ray worker:

1. take the piece's lock (waiting while another process runs it; if that one finished it with
   the plan's hash, there is nothing left to do);
2. for a stale piece (only under `--force`), remove what it made before;
3. add the run-time flags (`--resume` for an interrupted collection or training run) and write
   the attempt record;
4. run `python -m geodt ARGS` with its output appended to the piece's log (and echoed when asked);
   the command inherits the lock, so a piece whose launcher was killed stays locked until its
   command ends too;
5. on exit status 0, record the outputs and write the done marker, last.
"""

from __future__ import annotations

import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import yaml
from geodt.core.errors import GeodtError
from geodt.study.plan import STALE, Piece, record_names
from geodt.study.records import (
    attempt_record,
    describe_outputs,
    held_lock,
    outputs_intact,
    read_json,
    write_json,
)

FOLLOW_INTERVAL_S = 0.1  # how often an echoed log is read while its command runs
INTERRUPT_GRACE_S = 10.0  # how long a command has to stop by itself after Ctrl-C


@dataclass(frozen=True)
class RunContext:
    """How pieces run: from which folder, with which extra environment, echoed or not."""

    cwd: str
    env: dict[str, str] = field(default_factory=dict)
    echo: bool = False
    threads: int | None = None  # BLAS/torch threads per command when several run at once


@dataclass
class PieceResult:
    """How a piece ended: made, found made by another process, or failed (with why)."""

    piece_id: str
    ok: bool
    seconds: float = 0.0
    exit: int = 0
    message: str = ""
    skipped: bool = False
    log: str = ""


def execute(piece: Piece, ctx: RunContext) -> PieceResult:
    """Run one piece and record it (see the module docstring); never raises for a failure of
    the piece itself: the result says what went wrong."""
    _enter(ctx)
    log = str(piece.records.log)
    try:
        with held_lock(piece.records) as lock:
            marker = read_json(piece.records.done)
            if marker and marker.get("hash") == piece.hash and outputs_intact(marker):
                return PieceResult(piece.id, True, skipped=True, log=log)
            return _attempt(piece, ctx, lock)
    except GeodtError as exc:
        return PieceResult(piece.id, False, exit=2, message=exc.one_line(), log=log)
    except Exception as exc:  # this piece failed (a file it could not write...); others go on
        return PieceResult(piece.id, False, exit=1, message=f"{type(exc).__name__}: {exc}",
                           log=log)


def _enter(ctx: RunContext) -> None:
    """Take the launcher's folder and environment (a Ray worker starts elsewhere)."""
    if os.getcwd() != ctx.cwd:
        os.chdir(ctx.cwd)
    os.environ.update({k: v for k, v in ctx.env.items() if os.environ.get(k) != v})


def _attempt(piece: Piece, ctx: RunContext, lock: IO[bytes]) -> PieceResult:
    if piece.state == STALE:
        clear(piece)
    previous = read_json(piece.records.attempt)
    number = previous.get("attempt", 0) + 1 if previous and \
        previous.get("hash") == piece.hash else 1
    args = run_args(piece)
    record = attempt_record(str(piece.hash), _command(args, piece), number)
    write_json(piece.records.attempt, record)
    started = time.time()
    if args:
        code, message = run_command(args, piece.records.log, lock, ctx)
    else:
        code, message = run_in_process(piece, ctx)
    seconds = time.time() - started
    outputs: list[Path] = []
    info: dict[str, Any] = {}
    if code == 0:
        try:
            outputs, info = finish(piece)
        except GeodtError as exc:
            code, message = 2, exc.one_line()
    write_json(piece.records.attempt, {**record, "exit": code, "seconds": seconds})
    if code != 0:
        return PieceResult(piece.id, False, seconds, code, message, log=str(piece.records.log))
    write_json(piece.records.done, {
        "kind": piece.kind, "key": piece.key, "hash": piece.hash, "config": piece.config,
        "inputs": piece.inputs, "command": record["command"], "attempts": number,
        "seconds": seconds, "units": piece.units, "finished": time.time(),
        "outputs": describe_outputs(outputs), "info": info})
    return PieceResult(piece.id, True, seconds, log=str(piece.records.log))


def _command(args: list[str], piece: Piece) -> str:
    return "geodt " + shlex.join(args) if args else piece.command


def clear(piece: Piece) -> None:
    """Remove what a stale piece made (`--force`), keeping its lock and log."""
    folder = piece.records.folder
    keep = {piece.records.lock.name, piece.records.log.name}
    if piece.kind in ("train", "collect") and folder.is_dir():
        for path in folder.iterdir():
            if path.name not in keep:
                shutil.rmtree(path) if path.is_dir() and not path.is_symlink() else path.unlink()
        return
    made = {"eval": ["eval.json"], "sweep": ["sweep.json", "sweep-*.png"]}.get(piece.kind, [])
    for pattern in made:
        for path in folder.glob(pattern):
            path.unlink()
    for path in (piece.records.done, piece.records.attempt):
        path.unlink(missing_ok=True)


def run_args(piece: Piece) -> list[str]:
    """The piece's arguments with what this attempt needs: `--resume` where work is there."""
    folder = piece.records.folder
    if piece.kind == "collect" and (folder / "runs").is_dir():
        return [*piece.args, "--resume"]
    if piece.kind == "train":
        if (folder / "last.pt").exists():
            return [*piece.args, "--resume"]
        _remove_unresumable(piece)
    return list(piece.args)


def _remove_unresumable(piece: Piece) -> None:
    """A run of this piece that stopped before its first checkpoint leaves logs only: they go,
    so that the run starts again in its folder."""
    from geodt.train.trainer import RUN_FILES

    folder = piece.records.folder
    for name in RUN_FILES:
        path = folder / name
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists() and path.name not in record_names(piece):
            path.unlink()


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
    try:
        _follow(log_path, start, process, ctx.echo)
    except KeyboardInterrupt:
        stop(process)
        raise
    code = process.returncode
    return code, "" if code == 0 else last_error(log_path, start)


def stop(process: subprocess.Popen) -> None:
    """After Ctrl-C: a command in the same terminal got it too and stops by itself; one that did
    not (a Ray task cancelled) is sent SIGINT after a grace period. Either way it stops as
    Ctrl-C stops it: finished work is committed, partial files are not."""
    try:
        process.wait(timeout=INTERRUPT_GRACE_S)
    except subprocess.TimeoutExpired:
        process.send_signal(signal.SIGINT)
        process.wait()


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
    from geodt.study.data import make_data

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


def finish(piece: Piece) -> tuple[list[Path], dict[str, Any]]:
    """The outputs a finished piece made (checked), and what later pieces read from its
    record (a produced dataset's manifest entry)."""
    folder = piece.records.folder
    if piece.kind in ("collect", "fetch"):
        from geodt.dataset.manifest import load_manifest

        manifest = load_manifest(piece.extra["manifest"], verify=False)
        entry = manifest.entry(piece.extra["dataset"])
        return [entry.resolved_path(), Path(piece.extra["manifest"])], \
            {"entry": entry.to_dict()}
    if piece.kind == "data":
        singles = sorted(Path(piece.extra["singles"]).glob("*.yaml")) \
            if piece.extra["references"] else []
        return [Path(piece.extra["manifest"]), *singles], {}
    if piece.kind == "train":
        check_run_config(piece)
        return [folder / name for name in ("best.pt", "last.pt", "config.yaml")], {}
    names = {"eval": ["eval.json"], "sweep": ["sweep.json"],
             "report": ["report.md", "report.tex"]}[piece.kind]
    return [folder / n for n in names if (folder / n).exists()], {}


def check_run_config(piece: Piece) -> None:
    """The configuration the run saved must be the one the plan resolved."""
    saved = yaml.safe_load((piece.records.folder / "config.yaml").read_text())
    if saved != piece.config["run"]:
        from geodt.study.spec import StudyError

        raise StudyError(piece.records.folder / "config.yaml", None, "the run's resolved "
                         "configuration differs from the study's plan")
