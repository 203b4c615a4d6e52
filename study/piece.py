"""A study's unit of work, `Piece`, the states it can be in, and its hash."""

from __future__ import annotations

import hashlib
import json
import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from geodt.study.records import RecordPaths, outputs_intact
from geodt.study.spec import StudyError

DONE, RUNNING, MISSING, STALE = "done", "running", "missing", "stale"


@dataclass
class Piece:
    """One unit of work: what makes it (`config`, `inputs`), what it needs (`deps`) and the
    `geodt` arguments that make it (`args`; empty for a piece run in-process)."""

    kind: str
    key: str
    records: RecordPaths
    config: dict[str, Any]
    inputs: dict[str, Any] | None
    deps: list[str] = field(default_factory=list)
    args: list[str] = field(default_factory=list)
    units: float = 1.0  # amount of work, for the time estimate (per kind: steps, episodes...)
    extra: dict[str, Any] = field(default_factory=dict)  # what running it needs besides args
    state: str = MISSING
    note: str = ""
    # Each dependency's `made_digest` as the plan found it (None: not done); the done marker
    # keeps it, and a later plan that finds another makes the piece stale.
    made_from: dict[str, str | None] = field(default_factory=dict)
    # The folders its records must stay in (the study's out folder and data root), symlinks
    # resolved when it was planned (`real_folder`).
    homes: tuple[Path, ...] = ()

    @property
    def id(self) -> str:
        """`<kind> <key>`, e.g. `train car/geodt/seed=0`."""
        return f"{self.kind} {self.key}"

    @property
    def hash(self) -> str | None:
        """sha256 of kind, configuration and inputs; None while an input is unknown."""
        if self.inputs is None:
            return None
        return digest({"kind": self.kind, "config": self.config, "inputs": self.inputs})

    @property
    def command(self) -> str:
        """The command line that makes it (without run-time flags such as `--resume`)."""
        return f"geodt {shlex.join(self.args)}" if self.args else \
            f"(in-process: {self.kind} {self.key})"


def digest(data: Any) -> str:
    """sha256 of data as canonical JSON (sorted keys, no spaces)."""
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def made_digest(marker: dict[str, Any]) -> str:
    """What a done marker says was made, as one hash: the piece's hash, its outputs' content
    hashes and when it finished (so a piece made again is another input, whatever its bytes)."""
    return digest({k: marker.get(k) for k in ("hash", "sha256", "finished")})


def marker_problem(piece: Piece, marker: dict[str, Any]) -> str | None:
    """Why a done marker does not make the piece done now (the note of a stale piece), or None:
    the plan's hash, every output with its recorded size and content hash, and every
    dependency as it was when the piece was made."""
    if marker.get("hash") != piece.hash:
        return f"made from other settings or inputs (hash {str(marker.get('hash'))[:8]})"
    if "sha256" not in marker:
        return "recorded without its outputs' content hashes (an earlier version)"
    if not outputs_intact(marker):
        return "its outputs changed since it was made"
    recorded = marker.get("made_from") or {}
    for dep in piece.deps:
        now = piece.made_from.get(dep)
        if now is None:
            return f"made from {dep}, which is not done now"
        if recorded.get(dep) != now:
            return f"made from {dep} as it was before it was made again or changed"
    return None


def real_folder(piece: Piece) -> Path:
    """The piece's folder with symlinks resolved now, or a StudyError naming the piece when
    that is outside its homes (a symlink that leads out of the study, swapped in at any time:
    checked when planned, before it runs and before a forced redo clears it)."""
    folder = piece.records.folder.resolve()
    if not any(folder.is_relative_to(home) for home in piece.homes):
        raise StudyError(piece.records.folder, piece.id, f"resolves to {folder}, outside the "
                         f"study's folders {', '.join(map(str, piece.homes))}")
    return folder


def record_names(piece: Piece) -> set[str]:
    """The names of the piece's own records in its folder."""
    r = piece.records
    return {p.name for p in (r.done, r.attempt, r.lock, r.log)}
