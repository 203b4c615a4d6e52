"""A study's unit of work, `Piece`, the states it can be in, and its hash."""

from __future__ import annotations

import hashlib
import json
import shlex
from dataclasses import dataclass, field
from typing import Any

from geodt.study.records import RecordPaths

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


def record_names(piece: Piece) -> set[str]:
    """The names of the piece's own records in its folder."""
    r = piece.records
    return {p.name for p in (r.done, r.attempt, r.lock, r.log)}
