"""Pooling results: the runs (training seeds) of one method on one task as one cell, and the mean
± spread of values over runs."""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable, Sequence

import numpy as np

from geodt.report.labels import family_order
from geodt.report.load import EvalRun, TaskResult

CellKey = tuple[str, str, str]  # (method label, robot, task)


def pool_groups(means: Sequence[float], stds: Sequence[float],
                counts: Sequence[int]) -> tuple[float, float]:
    """Mean and population std of the union of groups, from each group's mean, population std
    and size."""
    weights = np.asarray(counts, np.float64) / np.sum(counts)
    means_array = np.asarray(means, np.float64)
    mean = float(weights @ means_array)
    # total variance = weighted mean of the within-group variances + that of the squared offsets
    variance = weights @ (np.asarray(stds, np.float64) ** 2 + (means_array - mean) ** 2)
    return mean, math.sqrt(float(variance))


def pool(results: Sequence[TaskResult]) -> TaskResult:
    """Results of several runs on one task as one (training seeds pooled, all episodes weighing
    the same)."""
    counts = [r.episodes for r in results]
    reward = pool_groups([r.reward for r in results], [r.reward_std for r in results], counts)
    cost = pool_groups([r.cost for r in results], [r.cost_std for r in results], counts)
    return TaskResult(results[0].robot, results[0].task, *reward, *cost, episodes=sum(counts),
                      run_means=tuple(m for r in results for m in r.run_means),
                      normalization=results[0].normalization)  # one per task (load_runs)


def cells(runs: Iterable[EvalRun]) -> dict[CellKey, TaskResult]:
    """Pooled results per (method label, robot, task)."""
    groups: dict[CellKey, list[TaskResult]] = defaultdict(list)
    for run in runs:
        for result in run.results:
            groups[(run.label, result.robot, result.task)].append(result)
    return {key: pool(group) for key, group in groups.items()}


def multi_task_cells(runs: Iterable[EvalRun]) -> tuple[dict[CellKey, TaskResult],
                                                      list[EvalRun]]:
    """The cells of the multi-task tables and the runs they pool. Per method label and robot, a
    cell pools runs of one family and one n only: the runs trained on that robot's tasks alone
    when there are any (the paper's protocol), else the first mixed family, and of those the ones
    with the most tasks trained."""
    candidates: dict[tuple[str, str], list[tuple[EvalRun, TaskResult]]] = defaultdict(list)
    for run in runs:
        for result in run.results:
            candidates[(run.label, result.robot)].append((run, result))
    groups: dict[CellKey, list[TaskResult]] = defaultdict(list)
    used: dict[int, EvalRun] = {}
    for (label, robot), pairs in candidates.items():
        families = {run.family for run, _ in pairs}
        family = robot if robot in families else min(families, key=family_order)
        n = max(run.n for run, _ in pairs if run.family == family)
        for run, result in pairs:
            if (run.family, run.n) == (family, n):
                groups[(label, robot, result.task)].append(result)
                used[id(run)] = run
    return {key: pool(group) for key, group in groups.items()}, list(used.values())


def mean_and_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and population std of one or more values."""
    return float(np.mean(values)), float(np.std(values))


def mean_and_spread(values: Iterable[float | None]) -> tuple[float | None, float | None]:
    """Mean of the values given (None when there are none) and their population std (None
    for fewer than two): a cell's `mean ± std` over runs."""
    present = [v for v in values if v is not None]
    if not present:
        return None, None
    mean, std = mean_and_std(present)
    return mean, std if len(present) > 1 else None
