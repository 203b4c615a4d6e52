"""`geodt dataset validate`: errors versus warnings, per file.

Errors make a file unusable or wrong (missing keys, unequal lengths, wrong dims, metadata of the
wrong type or with dims that disagree with the data, no steps at all, non-finite values, an open
last episode, episodes longer than the time limit, timeouts away from the time limit,
`next_observations` that disagree with the next step, negative costs). Warnings flag what loads but
deserves a look (stored dtypes that get cast, non-binary step costs on a Bullet task, actions
outside the bounds, a step both terminal and timed out, an env id that is missing or unknown, so
the checks against the env are skipped).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import cast

import numpy as np

from geodt.core.errors import GeodtError
from geodt.dataset import io
from geodt.dataset.envs import binary_cost_task, task_facts
from geodt.dataset.formats import FileSummary
from geodt.dataset.model import BOOL, COLUMN_SPECS, FLOAT32, DatasetMeta, Trajectories

ERROR, WARNING = "error", "warning"


@dataclass
class Finding:
    """One problem found in a file."""

    level: str
    check: str
    key: str
    message: str
    count: int = 1
    first_index: int | None = None


@dataclass
class FileReport:
    """All findings for one file."""

    path: str
    format: str | None = None
    n_episodes: int = 0
    n_transitions: int = 0
    findings: list[Finding] = field(default_factory=list)

    @property
    def errors(self) -> list[Finding]:
        return [f for f in self.findings if f.level == ERROR]

    @property
    def warnings(self) -> list[Finding]:
        return [f for f in self.findings if f.level == WARNING]

    @property
    def ok(self) -> bool:
        return not self.errors

    def to_dict(self) -> dict:
        return {**asdict(self), "ok": self.ok}


def validate_files(paths: Sequence[str | Path]) -> list[FileReport]:
    """Validate every file; a file that cannot be read gets one error instead of a crash."""
    return [validate_file(p) for p in paths]


def validate_file(path: str | Path) -> FileReport:
    """Run every check on one file, streaming it in chunks of whole episodes."""
    report = FileReport(str(path))
    try:
        report.format = io.detect(path).name
        summary = io.summary(path)
        report.findings += list(_layout_findings(summary))
        limits = _Limits.from_meta(summary.meta)
        tail_open = False
        for chunk in io.iter_chunks(path):
            report.findings += list(_chunk_findings(chunk, limits, report.n_transitions))
            report.n_episodes += chunk.n_episodes
            report.n_transitions += chunk.n_transitions
            tail_open = not (chunk.columns["terminals"][-1] or chunk.columns["timeouts"][-1])
        if tail_open:
            report.findings.append(Finding(
                ERROR, "open-episode", "terminals|timeouts",
                "the last step ends no episode (neither terminal nor timeout)",
                first_index=report.n_transitions - 1))
        if report.n_transitions == 0:
            report.findings.append(Finding(ERROR, "empty", "", "the file holds no steps"))
    except GeodtError as exc:
        # A folder's part (or a linked file) is named: the report already names the dataset.
        where = f"{exc.path}: " if exc.path not in (None, str(path)) else ""
        report.findings.append(Finding(ERROR, type(exc).__name__, exc.key or "",
                                       where + exc.reason))
    report.findings = _merge(report.findings)
    return report


@dataclass
class _Limits:
    meta: DatasetMeta
    max_steps: int | None
    obs_dim: int | None
    act_dim: int | None
    binary_costs: bool

    @classmethod
    def from_meta(cls, meta: DatasetMeta) -> _Limits:
        facts = task_facts(meta.env_id)
        max_steps = meta.max_episode_steps or (facts.max_episode_steps if facts else None)
        return cls(meta, max_steps, facts.obs_dim if facts else None,
                   facts.act_dim if facts else None, binary_cost_task(meta.env_id))


def _layout_findings(summary: FileSummary) -> Iterator[Finding]:
    yield from _metadata_findings(summary)
    facts = task_facts(summary.meta.env_id)
    for name, stored in summary.columns.items():
        want = COLUMN_SPECS[name].dtype
        if stored.dtype != want:
            kind = "flags" if want == BOOL else "floats"
            yield Finding(WARNING, "dtype", name,
                          f"stored as {stored.dtype}; read as {want} ({kind})")
        if COLUMN_SPECS[name].width is None and len(stored.shape) == 2:
            yield Finding(WARNING, "shape", name, f"stored as {stored.shape}; squeezed to 1-D")
    if facts is None:
        return
    for name, dim in (("observations", facts.obs_dim), ("next_observations", facts.obs_dim),
                      ("actions", facts.act_dim)):
        got = summary.columns[name].shape[1:]
        if got != (dim,):
            yield Finding(ERROR, "dims", name,
                          f"per-step shape {got}; {summary.meta.env_id} has ({dim},)")


def _metadata_findings(summary: FileSummary) -> Iterator[Finding]:
    """The dataset metadata against the stored columns, and an env id the checks can use."""
    meta = summary.meta
    for key, column in (("obs_dim", "observations"), ("act_dim", "actions")):
        stored = summary.columns[column].shape[1:]
        recorded = getattr(meta, key)
        if recorded and stored != (recorded,):
            yield Finding(ERROR, "metadata", f"metadata.{key}",
                          f"{recorded}, but {column} are stored with shape {stored}")
    if task_facts(meta.env_id) is None:
        what = "no env id" if not meta.env_id else f"env id {meta.env_id!r} is not a known task"
        yield Finding(WARNING, "env-id", "metadata.env_id",
                      f"{what}; the checks against the env's spaces and time limit are skipped")


def _finding(level: str, check: str, key: str, message: str, mask: np.ndarray,
             offset: int) -> Iterator[Finding]:
    """One finding counting the steps `mask` marks, if any, with the first one's global index."""
    hits = np.flatnonzero(mask)
    if len(hits):
        yield Finding(level, check, key, message, len(hits), int(hits[0]) + offset)


def _chunk_findings(chunk: Trajectories, limits: _Limits, offset: int) -> Iterator[Finding]:
    """Findings in one chunk; `offset` is the global index of its first step."""
    cols = chunk.columns
    for name, values in cols.items():
        if values.dtype == FLOAT32:
            bad = ~np.isfinite(values)
            yield from _finding(ERROR, "finite", name, "non-finite values (NaN or inf)",
                                bad.reshape(len(values), -1).any(axis=1), offset)
    yield from _episode_findings(chunk, limits, offset)
    yield from _value_findings(cols, limits, offset)


def _episode_findings(chunk: Trajectories, limits: _Limits, offset: int) -> Iterator[Finding]:
    cols, lengths = chunk.columns, chunk.lengths
    t = chunk.step_in_episode()
    if limits.max_steps:
        too_long = np.zeros(chunk.n_transitions, bool)
        too_long[chunk.starts[lengths > limits.max_steps]] = True
        yield from _finding(ERROR, "episode-length", "terminals|timeouts",
                            f"episodes longer than the time limit {limits.max_steps}",
                            too_long, offset)
        early = cols["timeouts"] & (t != limits.max_steps - 1)
        yield from _finding(ERROR, "timeout-position", "timeouts",
                            f"timeouts away from the time limit (step {limits.max_steps - 1})",
                            early, offset)
    both = cols["terminals"] & cols["timeouts"]
    yield from _finding(WARNING, "terminal-and-timeout", "terminals|timeouts",
                        "steps both terminal and timed out", both, offset)
    inside = np.ones(chunk.n_transitions - 1, bool) if chunk.n_transitions else np.zeros(0, bool)
    inside[chunk.ends[:-1] - 1] = False
    inside &= ~(cols["terminals"][:-1] | cols["timeouts"][:-1])
    if "next_observations" in cols and chunk.n_transitions > 1:
        differs = (cols["next_observations"][:-1] != cols["observations"][1:]).any(axis=1)
        yield from _finding(ERROR, "next-observation", "next_observations",
                            "next_observations[t] != observations[t+1] inside an episode",
                            differs & inside, offset)


def _value_findings(cols: dict[str, np.ndarray], limits: _Limits,
                    offset: int) -> Iterator[Finding]:
    costs = cols["costs"]
    yield from _finding(ERROR, "negative-cost", "costs", "negative costs", costs < 0, offset)
    if limits.binary_costs:
        yield from _finding(WARNING, "non-binary-cost", "costs",
                            f"step costs other than 0 or 1 on {limits.meta.env_id}",
                            (costs != 0) & (costs != 1) & (costs >= 0), offset)
    actions = cols["actions"]
    # `any` over the rows of a 2-D array is an array (the stubs cannot tell it from a scalar).
    outside = cast(np.ndarray, ((actions < limits.meta.action_low)
                                | (actions > limits.meta.action_high)).any(axis=1))
    yield from _finding(WARNING, "action-bounds", "actions",
                        f"actions outside [{limits.meta.action_low}, {limits.meta.action_high}]",
                        outside, offset)


def _merge(findings: list[Finding]) -> list[Finding]:
    """One finding per (level, check, key): counts add up, the first index is kept."""
    merged: dict[tuple[str, str, str], Finding] = {}
    for f in findings:
        key = (f.level, f.check, f.key)
        if key in merged:
            merged[key].count += f.count
        else:
            merged[key] = f
    return list(merged.values())
