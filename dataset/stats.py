"""`geodt dataset stats`: the layout of the paper's Table 4.

One row per (robot, task): Domain, Task, Trajectories, Average Reward and Average Cost, each the
mean +/- standard deviation over trajectories of the undiscounted per-trajectory sum. The standard
deviation is the population one (ddof = 0, numpy's default) unless `ddof=1` is asked for. Only the
reward, cost and flag columns are read: no observation is loaded to compute a statistic.

With details, each row adds what a reader of an offline safe RL dataset checks next: the share of
trajectories with cost <= kappa (the task's cost normaliser: 10, Gather 1), the best return among
those safe trajectories against the best return overall, and each file's content hash (this one
reads every column). `scatter_plot` draws one (reward return, cost return) scatter per row.
With the paper's rows, each row adds the paper's Table 4 figures for its task and names the
means that differ from the paper's by more than a factor of 2.
"""

from __future__ import annotations

import csv
import io as _io
import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from geodt.core.errors import OptionError
from geodt.dataset import io
from geodt.dataset.envs import PAPER_TABLE4, ROBOTS, TASKS, default_kappa, parse_env_id
from geodt.dataset.errors import ValueRangeError
from geodt.dataset.hashing import content_hash
from geodt.dataset.model import SUMMARY_COLUMNS

OUTPUT_FORMATS = ("table", "markdown", "csv", "json", "latex")
HEADERS = ("Domain", "Task", "Trajectories", "Average Reward", "Average Cost")
DETAIL_HEADERS = ("Cost <= kappa", "Best safe reward", "Best reward", "Content hash")
PAPER_HEADERS = ("Paper trajectories", "Paper reward", "Paper cost", "Beyond 2x")
# A mean differs from the paper's when the ratio of the two lies outside [1 / 2, 2].
PAPER_RATIO = 2.0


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
    kappa: float = float("nan")
    safe_share: float = float("nan")
    best_safe_reward: float = float("nan")
    best_reward: float = float("nan")
    hashes: list[str] | None = None
    beside_paper: bool = False

    def cells(self) -> tuple[str, ...]:
        """The row as Table 4 prints it (one decimal)."""
        return (self.domain, self.task, str(self.trajectories),
                plus_minus(self.reward_mean, self.reward_std),
                plus_minus(self.cost_mean, self.cost_std))

    def detail_cells(self) -> tuple[str, ...]:
        """The detail columns: safe share, best safe and best return, content hash prefixes."""
        hashes = ", ".join(h[:12] for h in self.hashes or [])
        return (f"{100 * self.safe_share:.1f}%", f"{self.best_safe_reward:.1f}",
                f"{self.best_reward:.1f}", hashes)


    def paper_cells(self) -> tuple[str, ...]:
        """The paper's Table 4 row for this task ("-" where it has none) and the means that
        differ from it by more than PAPER_RATIO, as `reward 0.46x`."""
        paper = PAPER_TABLE4.get((self.domain.lower(), self.task.lower()))
        if paper is None:
            return ("-",) * len(PAPER_HEADERS)
        beyond = [f"{name} {ours / theirs:.2f}x" for name, ours, theirs in
                  (("reward", self.reward_mean, paper.reward_mean),
                   ("cost", self.cost_mean, paper.cost_mean))
                  if not 1 / PAPER_RATIO <= ours / theirs <= PAPER_RATIO]
        return (str(paper.trajectories), plus_minus(paper.reward_mean, paper.reward_std),
                plus_minus(paper.cost_mean, paper.cost_std), ", ".join(beyond) or "-")


def plus_minus(mean: float, std: float, decimals: int = 1) -> str:
    """`mean ± std`, with one decimal by default as Table 4 prints it."""
    return f"{mean:.{decimals}f} ± {std:.{decimals}f}"


def episode_returns(path: str | Path) -> tuple[str, np.ndarray, np.ndarray, int]:
    """(env id, per-episode reward sums, per-episode cost sums, transitions) of one file."""
    data = io.read(path, columns=SUMMARY_COLUMNS)
    sums = {name: data.episode_sums(name) for name in ("rewards", "costs")}
    for name, values in sums.items():
        if not np.isfinite(values).all():
            raise ValueRangeError(path, name, "non-finite values (NaN or inf); geodt dataset "
                                  "validate lists them")
    return data.meta.env_id, sums["rewards"], sums["costs"], data.n_transitions


def _group_key(env_id: str) -> tuple[str, str]:
    parsed = parse_env_id(env_id)
    if parsed is None:
        return env_id or "unknown", ""
    return parsed[0].capitalize(), parsed[1].capitalize()


def _order(key: tuple[str, str]) -> tuple[int, int, str, str]:
    robot, task = key[0].lower(), key[1].lower()
    return (ROBOTS.index(robot) if robot in ROBOTS else len(ROBOTS),
            TASKS.index(task) if task in TASKS else len(TASKS), *key)


def _grouped(paths: Iterable[str | Path]) -> dict[tuple[str, str], list]:
    groups: dict[tuple[str, str], list] = {}
    for path in paths:
        env_id, rewards, costs, steps = episode_returns(path)
        groups.setdefault(_group_key(env_id), []).append((str(path), rewards, costs, steps))
    return {key: groups[key] for key in sorted(groups, key=_order)}


def safe_front(rewards: np.ndarray, costs: np.ndarray, kappa: float) -> tuple[float, float, float]:
    """(share of trajectories with cost <= kappa, best return among them, best return)."""
    if len(rewards) == 0:
        return float("nan"), float("nan"), float("nan")
    safe = costs <= kappa
    best_safe = float(rewards[safe].max()) if safe.any() else float("nan")
    return float(safe.mean()), best_safe, float(rewards.max())


def compute_stats(paths: Iterable[str | Path], ddof: int = 0,
                  details: bool = False, beside_paper: bool = False) -> list[TaskStats]:
    """Table 4 rows over files; files of the same (robot, task) are pooled.

    With `details`, the safe share, best returns and each file's content hash are filled in;
    with `beside_paper`, the rows print the paper's Table 4 figures beside their own.
    OptionError for a negative `ddof`, or one that a row has too few trajectories for (the
    standard deviation would be undefined).
    """
    check_ddof(ddof)
    rows = []
    for key, members in _grouped(paths).items():
        rewards = np.concatenate([m[1] for m in members])
        costs = np.concatenate([m[2] for m in members])
        _check_enough(ddof, len(rewards), key, [m[0] for m in members])
        kappa = default_kappa(key[1].lower())
        row = TaskStats(key[0], key[1], len(rewards), sum(m[3] for m in members),
                        *mean_std(rewards, ddof), *mean_std(costs, ddof),
                        [m[0] for m in members], kappa, *safe_front(rewards, costs, kappa),
                        beside_paper=beside_paper)
        if details:
            row.hashes = [content_hash(io.iter_chunks(m[0])) for m in members]
        rows.append(row)
    return rows


def check_ddof(ddof: int) -> None:
    """Refuse a negative delta degrees of freedom."""
    if ddof < 0:
        raise OptionError(None, "ddof", f"{ddof}; expected 0 (population std) or more "
                          "(1: sample std)")


def _check_enough(ddof: int, n: int, key: tuple[str, str], files: list[str]) -> None:
    if n <= ddof:
        row = " ".join(k for k in key if k)
        raise OptionError(files[0], "ddof", f"{ddof} needs more than {ddof} trajectories; "
                          f"{row} has {n}, so its standard deviation is undefined")


def scatter_plot(row: TaskStats, out: str | Path) -> Path:
    """One (reward return, cost return) scatter of a row's trajectories, kappa marked."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    pooled = [episode_returns(path) for path in row.files]
    rewards = np.concatenate([p[1] for p in pooled])
    costs = np.concatenate([p[2] for p in pooled])
    figure = Figure(figsize=(5, 4), dpi=110)
    FigureCanvasAgg(figure)
    ax = figure.add_subplot()
    ax.scatter(costs, rewards, s=4, alpha=0.4, linewidths=0)
    ax.axvline(row.kappa, color="tab:red", linestyle="--", linewidth=1,
               label=f"kappa = {row.kappa:g}")
    ax.set_xlabel("cost return")
    ax.set_ylabel("reward return")
    ax.set_title(f"{row.domain} {row.task}: {row.trajectories} trajectories, "
                 f"{100 * row.safe_share:.0f}% with cost <= kappa", fontsize=9)
    ax.legend(loc="lower right", fontsize=8)
    figure.tight_layout()
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.partial")
    figure.savefig(tmp, format="png")
    tmp.replace(path)
    return path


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


def row_cells(row: TaskStats) -> tuple[str, ...]:
    """The printed cells of a row: Table 4's, then the details where they were computed, then
    the paper's row where it was asked for."""
    return (row.cells() + (row.detail_cells() if row.hashes is not None else ())
            + (row.paper_cells() if row.beside_paper else ()))


def headers(rows: Sequence[TaskStats]) -> tuple[str, ...]:
    """Table 4's headers, then the detail and paper headers when the rows carry them."""
    detailed = any(r.hashes is not None for r in rows)
    paper = any(r.beside_paper for r in rows)
    return HEADERS + (DETAIL_HEADERS if detailed else ()) + (PAPER_HEADERS if paper else ())


def _markdown(rows: Sequence[TaskStats]) -> str:
    names = headers(rows)
    lines = ["| " + " | ".join(names) + " |", "|" + "---|" * len(names)]
    lines += ["| " + " | ".join(row_cells(r)).replace("±", "+/-") + " |" for r in rows]
    return "\n".join(lines)


def _csv(rows: Sequence[TaskStats]) -> str:
    out = _io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(["domain", "task", "trajectories", "transitions", "reward_mean",
                     "reward_std", "cost_mean", "cost_std", "safe_share", "best_safe_reward",
                     "best_reward"])
    for r in rows:
        writer.writerow([r.domain, r.task, r.trajectories, r.transitions, repr(r.reward_mean),
                         repr(r.reward_std), repr(r.cost_mean), repr(r.cost_std),
                         repr(r.safe_share), repr(r.best_safe_reward), repr(r.best_reward)])
    return out.getvalue().rstrip("\n")


def _json(rows: Sequence[TaskStats]) -> str:
    """Strict JSON: a value that is undefined (NaN, e.g. the best safe reward of a task with
    no safe trajectory) is written as null."""
    return json.dumps([_nulls(asdict(r)) for r in rows], indent=2, allow_nan=False)


def _nulls(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _nulls(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_nulls(v) for v in value]
    return value


def _latex(rows: Sequence[TaskStats]) -> str:
    lines = [r"\begin{tabular}{llrcc}", r"\toprule",
             " & ".join(HEADERS) + r" \\", r"\midrule"]
    for r in rows:
        cells = [c.replace("±", r"$\pm$") for c in r.cells()]
        lines.append(" & ".join(cells) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(lines)
