"""Running one piece: hold its lock, run its command, record it.

`execute` is what every launcher runs, in this process, in a pool thread or in a Ray worker:

1. check that its folder, symlinks resolved, is still inside the study's folders, then take
   the piece's lock (waiting while another process runs it; if that one finished it as the plan
   has it, the same hash, outputs and dependencies, there is nothing left to do);
2. for a stale piece (only under `--force`), remove what it made before (its folder resolved
   and checked again);
3. add the run-time flags of its kind (`--resume` for an interrupted collection or training run)
   and write the attempt record;
4. run it as its kind runs (study/kinds.py): `python -m geodt ARGS` with its output appended to
   the piece's log (and echoed when asked), or in this process (study/commands.py); a command
   inherits the lock, so a piece whose launcher was killed stays locked until it ends too;
5. on exit status 0, record the outputs its kind names (sizes and sha256 content hashes) and
   what each dependency was (`Piece.made_from`), and write the done marker, last.
"""

from __future__ import annotations

import os
import shlex
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from geodt.core.errors import GeodtError
from geodt.study.commands import RunContext
from geodt.study.kinds import kind_of
from geodt.study.piece import STALE, Piece, marker_problem, real_folder
from geodt.study.records import (
    attempt_record,
    describe_outputs,
    hash_outputs,
    held_lock,
    read_json,
    write_json,
)

__all__ = ["PieceResult", "clear", "execute"]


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
        real_folder(piece)  # before its lock is made there
        with held_lock(piece.records) as lock:
            marker = read_json(piece.records.done)
            if marker and marker_problem(piece, marker) is None:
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
    kind = kind_of(piece)
    args = kind.run_args(piece)
    record = attempt_record(str(piece.hash), _command(args, piece), number)
    write_json(piece.records.attempt, record)
    started = time.time()
    code, message = kind.run(piece, args, ctx, lock)
    seconds = time.time() - started
    outputs: list[Path] = []
    info: dict[str, Any] = {}
    if code == 0:
        try:
            outputs, info = kind.outputs(piece)
        except GeodtError as exc:
            code, message = 2, exc.one_line()
    write_json(piece.records.attempt, {**record, "exit": code, "seconds": seconds})
    if code != 0:
        return PieceResult(piece.id, False, seconds, code, message, log=str(piece.records.log))
    write_json(piece.records.done, {
        "kind": piece.kind, "key": piece.key, "hash": piece.hash, "config": piece.config,
        "inputs": piece.inputs, "command": record["command"], "attempts": number,
        "seconds": seconds, "units": piece.units, "finished": time.time(),
        "outputs": describe_outputs(outputs), "sha256": hash_outputs(outputs),
        "made_from": piece.made_from, "info": info})
    return PieceResult(piece.id, True, seconds, log=str(piece.records.log))


def _command(args: list[str], piece: Piece) -> str:
    return "geodt " + shlex.join(args) if args else piece.command


def clear(piece: Piece) -> None:
    """Remove what a stale piece made (`--force`), keeping its lock and log. The folder is
    resolved again now and must still be inside the study's folders (`real_folder`); what is
    removed is found in that resolved folder, so a symlink swapped in later leads nowhere."""
    folder = real_folder(piece)
    keep = {piece.records.lock.name, piece.records.log.name}
    kind = kind_of(piece)
    if kind.own_folder and folder.is_dir():
        for path in folder.iterdir():
            if path.name not in keep:
                shutil.rmtree(path) if path.is_dir() and not path.is_symlink() else path.unlink()
        return
    for pattern in kind.made:
        for path in folder.glob(pattern):
            path.unlink()
    for name in (piece.records.done.name, piece.records.attempt.name):
        (folder / name).unlink(missing_ok=True)
