"""The report's figures (matplotlib, PNG): TSRS/ITBS against n and against lambda, and the
zero-shot budget sweeps."""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from geodt.core.atomic import atomic_path
from geodt.dataset.envs import ROBOTS
from geodt.evaluate import metrics
from geodt.report.labels import family_order, label_order
from geodt.report.load import TABLE_TASKS, SweepCurve, parse_sweep
from geodt.report.pooling import mean_and_std
from geodt.report.scores import ScoreKey


def _figure(rows: int) -> tuple[Any, Any]:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(10, 3.4 * rows), layout="constrained")
    FigureCanvasAgg(figure)
    return figure, figure.subplots(rows, 2, squeeze=False)


def _save(figure: Any, path: Path) -> Path:
    with atomic_path(path) as tmp:
        figure.savefig(tmp, format="png", dpi=110)
    return path


def _families(keys: Iterable[ScoreKey]) -> list[str]:
    return sorted({family for _, family in keys}, key=family_order)


def _colors(keys: Iterable[ScoreKey]) -> dict[str, str]:
    """One color per method label, the same in every panel."""
    labels = sorted({label for label, _ in keys}, key=label_order)
    return {label: f"C{i % 10}" for i, label in enumerate(labels)}


def _line(ax: Any, xs: Sequence[float], ys: Sequence[float | None], label: str,
          color: str) -> None:
    """One method's line; a method without values (no references) is left out."""
    if any(y is not None for y in ys):
        ax.plot(xs, [math.nan if y is None else y for y in ys], marker="o", label=label,
                color=color)


def _finish(ax: Any, title: str, xlabel: str, ticks: Sequence[float]) -> None:
    ax.set(title=title, xlabel=xlabel)
    ax.grid(alpha=0.3)
    if ax.get_lines():
        ax.set_xticks(list(ticks))
        ax.legend(fontsize="small")
    else:
        ax.text(0.5, 0.5, "no single-task references", ha="center", va="center",
                transform=ax.transAxes)


def _ideal_tsrs(ax: Any) -> None:
    """The ideal reference of a TSRS axis that has data: 1, the single-task level."""
    if ax.get_lines():
        ax.axhline(1.0, color="gray", linestyle="--", linewidth=1, label="ideal (TSRS = 1)")


def plot_scaling(table: dict[ScoreKey, dict[int, tuple[float | None, float]]],
                 path: Path) -> Path:
    """Figure 2 style: TSRS and ITBS vs n, one line per method, one row per robot family."""
    families, colors = _families(table), _colors(table)
    figure, axes = _figure(len(families))
    for (tsrs_ax, itbs_ax), family in zip(axes, families, strict=True):
        ticks: set[int] = set()
        for (label, fam), by_n in table.items():
            if fam == family:
                ns = list(by_n)
                ticks.update(ns)
                _line(tsrs_ax, ns, [by_n[n][0] for n in ns], label, colors[label])
                _line(itbs_ax, ns, [by_n[n][1] for n in ns], label, colors[label])
        _ideal_tsrs(tsrs_ax)
        for ax, name in ((tsrs_ax, "TSRS (higher is better)"), (itbs_ax, "ITBS (lower is better)")):
            _finish(ax, f"{family.capitalize()}: {name}", "number of tasks n", sorted(ticks))
    return _save(figure, path)


def plot_sweep(sweeps: dict[ScoreKey, tuple[int, list[metrics.LambdaPoint]]],
               path: Path) -> Path:
    """Figure 5 style: TSRS and ITBS vs lambda at the largest n, one line per method."""
    families, colors = _families(sweeps), _colors(sweeps)
    figure, axes = _figure(len(families))
    for (tsrs_ax, itbs_ax), family in zip(axes, families, strict=True):
        n = 0
        for (label, fam), (n_top, points) in sweeps.items():
            if fam == family:
                n = n_top
                lams = [p.lam for p in points]
                _line(tsrs_ax, lams, [p.tsrs for p in points], label, colors[label])
                _line(itbs_ax, lams, [p.itbs for p in points], label, colors[label])
        _ideal_tsrs(tsrs_ax)
        for ax, name in ((tsrs_ax, "TSRS"), (itbs_ax, "ITBS")):
            _finish(ax, f"{family.capitalize()} (n={n}): {name} vs λ", "λ",
                    metrics.SWEEP_LAMBDAS)
    return _save(figure, path)


def merge_seed_curves(curves: Sequence[SweepCurve]) -> list[SweepCurve]:
    """One curve per method and task: the curves of several runs (training seeds) with the same
    targets become their mean, with the population std over the runs' means as the spread and
    the run count in the label; a curve without such siblings is kept as it is."""
    groups: dict[tuple, list[SweepCurve]] = defaultdict(list)
    for curve in curves:
        groups[(curve.label, curve.robot, curve.task, curve.targets)].append(curve)
    merged = []
    for (label, robot, task, targets), runs in groups.items():
        if len(runs) == 1:
            merged.append(runs[0])
            continue
        merged.append(SweepCurve(f"{label} ({len(runs)} runs)", robot, task, targets,
                                 _over_runs([r.reward for r in runs]),
                                 _over_runs([r.cost for r in runs]),
                                 max(r.max_episode_cost for r in runs)))
    return merged


def _over_runs(points: list[tuple[tuple[float, float], ...]]) -> tuple[tuple[float, float], ...]:
    """Per target: the mean over runs (two or more) of their means, and the population std of
    those means."""
    per_target = zip(*([mean for mean, _ in run] for run in points), strict=True)
    return tuple(mean_and_std(means) for means in per_target)


def plot_budget_sweep(curves: Sequence[SweepCurve], path: Path) -> Path:
    """Figure 3 style: per task, normalized reward and episode cost against the target cost,
    one line per method (`merge_seed_curves`: with several runs, their mean and the std over
    them; with one, the std over its seeds or episodes)."""
    curves = merge_seed_curves(curves)
    tasks = sorted({(c.robot, c.task) for c in curves},
                   key=lambda rt: (ROBOTS.index(rt[0]), TABLE_TASKS.index(rt[1])))
    colors = _colors((c.label, c.robot) for c in curves)
    figure, axes = _figure(len(tasks))
    for (reward_ax, cost_ax), (robot, task) in zip(axes, tasks, strict=True):
        mine = [c for c in curves if (c.robot, c.task) == (robot, task)]
        for curve in mine:
            for ax, values in ((reward_ax, curve.reward), (cost_ax, curve.cost)):
                mean, std = (np.array(v) for v in zip(*values, strict=True))
                ax.plot(curve.targets, mean, marker="o", label=curve.label,
                        color=colors[curve.label])
                ax.fill_between(curve.targets, mean - std, mean + std, alpha=0.15,
                                color=colors[curve.label])
        top = max(max(c.targets) for c in mine)
        cost_ax.plot([0, top], [0, top], color="black", linewidth=1, label="ideal (y = x)")
        for ax, name in ((reward_ax, "normalized reward"), (cost_ax, "episode cost")):
            ax.axvline(max(c.max_episode_cost for c in mine), color="gray", linestyle="--",
                       label="dataset max episode cost")
            ax.set(title=f"{robot.capitalize()} {task.capitalize()}: {name}",
                   xlabel="target cost")
            ax.grid(alpha=0.3)
            ax.legend(fontsize="small")
    return _save(figure, path)


def plot_task_sweeps(path: Path, result: dict[str, Any]) -> list[Path]:
    """One PNG per task beside the sweep file `path` holding `result`."""
    curves = parse_sweep(path, result)
    return [plot_budget_sweep([curve], path.parent / f"sweep-{env_id}.png")
            for env_id, curve in zip(result["tasks"], curves, strict=True)]
