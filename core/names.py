"""The one rule for names that become part of a path: dataset ids, robot and task names, study,
family and method names.

A name is letters, digits, '.', '_' and '-', starts with a letter or digit and is at most
`MAX_NAME_LENGTH` characters. So it holds no separator, is never absolute and is never `.` or
`..`: `folder / name` and `folder / f"{name}.yaml"` stay inside `folder`.
"""

from __future__ import annotations

import re
from typing import Any

MAX_NAME_LENGTH = 128
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")
NAME_RULE = (f"a name is letters, digits, '.', '_' and '-', starting with a letter or digit, "
             f"at most {MAX_NAME_LENGTH} characters")


def is_name(value: Any) -> bool:
    """Whether `value` is a string that follows the name rule."""
    return isinstance(value, str) and len(value) <= MAX_NAME_LENGTH and bool(NAME.fullmatch(value))


# `train.snapshot_every` keeps the checkpoint of step N as `step-N.pt` beside `last.pt`; the
# name `step-N` is how `geodt eval --checkpoint` and a study's `evaluation.checkpoints` ask for it.
SNAPSHOT = re.compile(r"step-([1-9][0-9]*)")


def snapshot_name(step: int) -> str:
    """The name of a run's kept checkpoint of `step` (its file is NAME.pt): `step-3000`."""
    return f"step-{step}"


def snapshot_step(name: str) -> int | None:
    """The step of a snapshot's name or file name (`step-3000`, `step-3000.pt`), else None."""
    match = SNAPSHOT.fullmatch(name.removesuffix(".pt"))
    return int(match.group(1)) if match else None
