"""`geodt dataset stats`: the layout of the paper's Table 4.

One row per (robot, task): Domain, Task, Trajectories, Average Reward and Average Cost, each the
mean +/- standard deviation over trajectories of the undiscounted per-trajectory sum. The standard
deviation is the population one (ddof = 0, numpy's default) unless `ddof=1` is asked for. Only the
reward, cost and flag columns are read: no observation is loaded to compute a statistic.
"""

from __future__ import annotations

import csv
import io as _io
import json
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from dataset import io
from dataset.envs import ROBOTS, TASKS, parse_env_id
from dataset.model import SUMMARY_COLUMNS

OUTPUT_FORMATS = ("table", "markdown", "csv", "json", "latex")
HEADERS = ("Domain", "Task", "Trajectories", "Average Reward", "Average Cost")


@dataclass
class TaskStats:
    """Table 4 figures for one (robot, task)."""

    domain: str
    task: str
    trajectories: int
    transitions: int
    reward_mean: float
    reward_std: float
    cost_mean: float
    cost_std: float
    files: list[str]

    def cells(self) -> tuple[str, ...]:
        """The row as Table 4 prints it (one decimal)."""
        return (self.domain, self.task, str(self.trajectories),
                plus_minus(self.reward_mean, self.reward_std),
                plus_minus(self.cost_mean, self.cost_std))


def plus_minus(mean: float, std: float, decimals: int = 1) -> str:
    """`mean ± std`, with one decimal by default as Table 4 prints it."""
    return f"{mean:.{decimals}f} ± {std:.{decimals}f}"


def episode_returns(path: str | Path) -> tuple[str, np.ndarray, np.ndarray, int]:
    """(env id, per-episode reward sums, per-episode cost sums, transitions) of one file."""
    data = io.read(path, columns=SUMMARY_COLUMNS)
    return data.meta.env_id, data.episode_sums("rewards"), data.episode_sums("costs"), \
        data.n_transitions


def _group_key(env_id: str) -> tuple[str, str]:
    parsed = parse_env_id(env_id)
    if parsed is None:
        return env_id or "unknown", ""
    return parsed[0].capitalize(), parsed[1].capitalize()


def _order(key: tuple[str, str]) -> tuple[int, int, str, str]:
    robot, task = key[0].lower(), key[1].lower()
    return (ROBOTS.index(robot) if robot in ROBOTS else len(ROBOTS),
            TASKS.index(task) if task in TASKS else len(TASKS), *key)


def compute_stats(paths: Iterable[str | Path], ddof: int = 0) -> list[TaskStats]:
    """Table 4 rows over files; files of the same (robot, task) are pooled."""
    groups: dict[tuple[str, str], list] = {}
    for path in paths:
        env_id, rewards, costs, steps = episode_returns(path)
        groups.setdefault(_group_key(env_id), []).append((str(path), rewards, costs, steps))
    rows = []
    for key in sorted(groups, key=_order):
        members = groups[key]
        rewards = np.concatenate([m[1] for m in members])
        costs = np.concatenate([m[2] for m in members])
        rows.append(TaskStats(
            key[0], key[1], len(rewards), sum(m[3] for m in members),
            *mean_std(rewards, ddof), *mean_std(costs, ddof), [m[0] for m in members]))
    return rows


def mean_std(values: np.ndarray, ddof: int = 0) -> tuple[float, float]:
    """Mean and standard deviation (population by default); NaN where undefined."""
    if len(values) == 0:
        return float("nan"), float("nan")
    std = float(np.std(values, ddof=ddof)) if len(values) > ddof else float("nan")
    return float(np.mean(values)), std


def render(rows: Sequence[TaskStats], fmt: str) -> str:
    """The rows as text in one of OUTPUT_FORMATS (`table` is rendered by the CLI with rich)."""
    renderers = {"markdown": _markdown, "table": _markdown, "csv": _csv, "json": _json,
                 "latex": _latex}
    return renderers[fmt](rows)


def _markdown(rows: Sequence[TaskStats]) -> str:
    lines = ["| " + " | ".join(HEADERS) + " |", "|" + "---|" * len(HEADERS)]
    lines += ["| " + " | ".join(r.cells()).replace("±", "+/-") + " |" for r in rows]
    return "\n".join(lines)


def _csv(rows: Sequence[TaskStats]) -> str:
    out = _io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(["domain", "task", "trajectories", "transitions", "reward_mean",
                     "reward_std", "cost_mean", "cost_std"])
    for r in rows:
        writer.writerow([r.domain, r.task, r.trajectories, r.transitions, repr(r.reward_mean),
                         repr(r.reward_std), repr(r.cost_mean), repr(r.cost_std)])
    return out.getvalue().rstrip("\n")


def _json(rows: Sequence[TaskStats]) -> str:
    return json.dumps([asdict(r) for r in rows], indent=2)


def _latex(rows: Sequence[TaskStats]) -> str:
    lines = [r"\begin{tabular}{llrcc}", r"\toprule",
             " & ".join(HEADERS) + r" \\", r"\midrule"]
    for r in rows:
        cells = [c.replace("±", r"$\pm$") for c in r.cells()]
        lines.append(" & ".join(cells) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(lines)
