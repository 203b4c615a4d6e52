"""TSRS and ITBS (eq. 22-24) of the multi-task runs, their scaling with n and the lambda sweep
(App. E.4)."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from geodt.evaluate import metrics
from geodt.report.labels import family_order, label_order
from geodt.report.load import EvalRun, TaskResult
from geodt.report.pooling import CellKey, cells, mean_and_spread


@dataclass(frozen=True)
class RunScore:
    """TSRS (None without references) and ITBS of one multi-task run, and its lambda sweep."""

    run: EvalRun
    tsrs: float | None
    itbs: float
    sweep: tuple[metrics.LambdaPoint, ...]
    missing: tuple[str, ...] = ()
    out_of_range: tuple[str, ...] = ()  # tasks whose dR or dC (eq. 23) is outside [-1, 1]


def _task_name(result: TaskResult) -> str:
    return f"{result.robot}-{result.task}"


def score_run(run: EvalRun, refs: dict[CellKey, TaskResult], lam: float) -> RunScore:
    """TSRS against the single-task references of the run's method label, and ITBS."""
    rewards = [r.reward for r in run.results]
    costs = [r.cost for r in run.results]
    found = [refs.get((run.label, r.robot, r.task)) for r in run.results]
    missing = tuple(_task_name(r) for r, ref in zip(run.results, found, strict=True)
                    if ref is None)
    if missing:
        sweep = tuple(metrics.lambda_sweep(rewards, costs))
        return RunScore(run, None, metrics.itbs(rewards, costs, lam), sweep, missing)
    ref_r = [ref.reward for ref in found if ref is not None]
    ref_c = [ref.cost for ref in found if ref is not None]
    score = metrics.tsrs(rewards, costs, ref_r, ref_c, lam)
    sweep = tuple(metrics.lambda_sweep(rewards, costs, ref_r, ref_c))
    out_of_range = tuple(
        _task_name(r) for r, unbounded in zip(run.results, np.logical_or(
            np.abs(metrics.relative_change(rewards, ref_r)) > 1,
            np.abs(metrics.relative_change(costs, ref_c)) > 1), strict=True) if unbounded)
    return RunScore(run, score, metrics.itbs(rewards, costs, lam), sweep, missing, out_of_range)


def score_runs(runs: Sequence[EvalRun], lam: float) -> list[RunScore]:
    """Scores of the multi-task runs evaluated on all their trained tasks."""
    refs = cells(r for r in runs if r.n == 1)
    return [score_run(r, refs, lam) for r in runs if r.n >= 2 and len(r.results) == r.n]


def _mean_or_none(values: Iterable[float | None]) -> float | None:
    return mean_and_spread(values)[0]


ScoreKey = tuple[str, str]  # (method label, robot family)


def _score_groups(scores: Sequence[RunScore]) -> dict[ScoreKey, dict[int, list[RunScore]]]:
    """The scored runs per method and family, then per n, in the tables' order."""
    groups: dict[ScoreKey, dict[int, list[RunScore]]] = defaultdict(lambda: defaultdict(list))
    for s in scores:
        groups[(s.run.label, s.run.family)][s.run.n].append(s)
    return {key: dict(sorted(by_n.items()))
            for key, by_n in sorted(groups.items(), key=_score_order)}


def scaling(scores: Sequence[RunScore]) -> dict[ScoreKey, dict[int, tuple[float | None, float]]]:
    """(TSRS, ITBS) per method, family and n, averaged over the runs (TSRS over those with it)."""
    return {key: {n: (_mean_or_none(s.tsrs for s in group),
                      float(np.mean([s.itbs for s in group])))
                  for n, group in by_n.items()}
            for key, by_n in _score_groups(scores).items()}


def scaling_spread(scores: Sequence[RunScore]) -> dict[ScoreKey, dict[int, tuple[
        float | None, float | None]]]:
    """The population std over the runs (training seeds) of TSRS and of ITBS, per method,
    family and n; None where fewer than two runs have the value."""
    return {key: {n: (mean_and_spread(s.tsrs for s in group)[1],
                      mean_and_spread(s.itbs for s in group)[1])
                  for n, group in by_n.items()}
            for key, by_n in _score_groups(scores).items()}


def _score_order(item: tuple[ScoreKey, Any]) -> tuple:
    (label, family), _ = item
    return (family_order(family), label_order(label))


def lambda_sweeps(scores: Sequence[RunScore]) -> dict[ScoreKey, tuple[int, list[
        metrics.LambdaPoint]]]:
    """Per method and family, the sweep at the family's largest n, averaged over runs."""
    top = {family: max(by_label.values()) for family, by_label in _largest_n(scores).items()}
    groups: dict[ScoreKey, list[RunScore]] = defaultdict(list)
    for s in scores:
        if s.run.n == top[s.run.family]:
            groups[(s.run.label, s.run.family)].append(s)
    return {key: (top[key[1]], _mean_sweep(group))
            for key, group in sorted(groups.items(), key=_score_order)}


def _largest_n(scores: Sequence[RunScore]) -> dict[str, dict[str, int]]:
    """Per robot family and method label, the most tasks of a scored run."""
    by_family: dict[str, dict[str, int]] = defaultdict(dict)
    for s in scores:
        labels = by_family[s.run.family]
        labels[s.run.label] = max(labels.get(s.run.label, 0), s.run.n)
    return by_family


def sweep_gaps(scores: Sequence[RunScore]) -> list[str]:
    """Notes on the methods that the lambda sweep leaves out: it compares the methods of a
    family at the family's largest n, and they have no run with that many tasks."""
    notes = []
    for family, labels in sorted(_largest_n(scores).items(),
                                 key=lambda item: family_order(item[0])):
        top = max(labels.values())
        for label in sorted((k for k, n in labels.items() if n < top), key=label_order):
            notes.append(f"Lambda sweep of {family} (n={top}): {label} has no run with {top} "
                         f"tasks (its largest is n={labels[label]}) and is left out.")
    return notes


def _mean_sweep(group: Sequence[RunScore]) -> list[metrics.LambdaPoint]:
    columns = zip(*(s.sweep for s in group), strict=True)
    return [metrics.LambdaPoint(points[0].lam, _mean_or_none(p.tsrs for p in points),
                                float(np.mean([p.itbs for p in points]))) for points in columns]
