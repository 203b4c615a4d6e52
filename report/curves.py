"""Learning curves of a long comparison: methods trained with several seeds and evaluated at
several training steps.

From one point per (method label, family, training seed, training step) this module computes
the mean and population std over the seeds at every step (`curve_summary`), the area under a
curve as its trapezoid mean over the steps (`area_under_curve`), and a seed-paired comparison
of two methods (`compare`): the differences first − second at the last step both share and of
each seed's area, each with a percentile bootstrap interval over the training seeds
(`paired_bootstrap`). It lays them out as report tables (`curve_tables`) and draws the curves
(`plot_learning_curves`).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from geodt.dataset.errors import MetadataError
from geodt.evaluate.metrics import SAFE_COST
from geodt.report.figures import _colors, _families, _figure, _save
from geodt.report.labels import family_order, label_order, method_label
from geodt.report.load import EvalRun, seed_identity
from geodt.report.tables import DASH, Cell, Table, _fmt

DIGITS = 3  # the points are averages over a run's tasks: 3 decimals, as the tables' averages
# The file of a run's last checkpoint (train/trainer.py), as an eval file names it.
LAST_CHECKPOINT = "last.pt"


@dataclass(frozen=True)
class CurvePoint:
    """One evaluation of one run at one training step."""

    label: str  # method label, e.g. "GeoDT", "CDT"
    family: str  # robot family, e.g. "car"
    seed: int  # training seed
    step: int  # training step of the evaluated checkpoint
    reward: float  # the run's average normalized reward over its tasks at that step
    cost: float  # the run's average normalized cost over its tasks


@dataclass(frozen=True)
class CurveStat:
    """One method's curve at one step: mean and population std over the training seeds."""

    reward_mean: float
    reward_std: float
    cost_mean: float
    cost_std: float
    seeds: tuple[int, ...]


@dataclass(frozen=True)
class Interval:
    """A mean over n values and its bootstrap interval [low, high]."""

    mean: float
    low: float
    high: float
    n: int


@dataclass(frozen=True)
class Comparison:
    """Label `first` minus label `second` on one family, paired by training seed: at the last
    shared step (`reward`, `cost`) and of each seed's area under the curve over the shared
    steps (`auc_reward`, `auc_cost`)."""

    first: str
    second: str
    family: str
    seeds: tuple[int, ...]
    steps: tuple[int, ...]
    reward: Interval
    cost: Interval
    auc_reward: Interval
    auc_cost: Interval
    level: float
    # the seeds' own differences at the last shared step, in `seeds` order (reward, cost)
    by_seed: tuple[tuple[float, float], ...] = ()


Curves = dict[tuple[str, str], dict[int, dict[int, CurvePoint]]]  # (label, family) -> step -> seed


def _grouped(points: Iterable[CurvePoint]) -> Curves:
    """The points per (label, family), step and seed; a point given twice is refused."""
    curves: Curves = defaultdict(lambda: defaultdict(dict))
    for p in points:
        by_seed = curves[(p.label, p.family)][p.step]
        if p.seed in by_seed:
            raise ValueError(f"two points for {p.label} on {p.family}, seed {p.seed}, "
                             f"step {p.step}")
        by_seed[p.seed] = p
    return curves


def _sorted_keys(keys: Iterable[tuple[str, str]]) -> list[tuple[str, str]]:
    return sorted(keys, key=lambda k: (family_order(k[1]), label_order(k[0]), k))


def _stat(by_seed: dict[int, CurvePoint]) -> CurveStat:
    seeds = tuple(sorted(by_seed))
    rewards = [by_seed[s].reward for s in seeds]
    costs = [by_seed[s].cost for s in seeds]
    return CurveStat(float(np.mean(rewards)), float(np.std(rewards)), float(np.mean(costs)),
                     float(np.std(costs)), seeds)


def curve_summary(points: Iterable[CurvePoint]) -> dict[tuple[str, str], dict[int, CurveStat]]:
    """(label, family) -> step -> mean and population std (ddof=0) over the seeds of that
    step; keys in the report's family and method order, steps increasing."""
    curves = _grouped(points)
    return {key: {step: _stat(curves[key][step]) for step in sorted(curves[key])}
            for key in _sorted_keys(curves)}


def area_under_curve(steps: Sequence[int], values: Sequence[float]) -> float:
    """The trapezoid area of the curve divided by its step range (last − first step): a
    constant curve's area is the constant; a single point gives its value. Steps must be
    strictly increasing."""
    if len(steps) != len(values):
        raise ValueError(f"{len(steps)} steps but {len(values)} values")
    if not steps:
        raise ValueError("no points to take the area under")
    xs, ys = np.asarray(steps, np.float64), np.asarray(values, np.float64)
    if np.any(np.diff(xs) <= 0):
        raise ValueError(f"steps must be strictly increasing, got {list(steps)}")
    if len(xs) == 1:
        return float(ys[0])
    area = float(np.sum(np.diff(xs) * (ys[1:] + ys[:-1]) / 2))
    return area / float(xs[-1] - xs[0])


def paired_bootstrap(differences: Sequence[float], resamples: int = 10000, seed: int = 0,
                     level: float = 0.95) -> Interval:
    """The mean of seed-paired differences and its percentile bootstrap interval at `level`:
    `resamples` draws of the n differences with replacement (numpy default_rng(seed)), the
    interval between the (1 − level)/2 and (1 + level)/2 quantiles of the draws' means. With
    one difference the interval is that difference."""
    values = np.asarray(differences, np.float64)
    if values.size == 0:
        raise ValueError("no differences to bootstrap")
    if not np.isfinite(values).all():
        raise ValueError(f"non-finite differences: {values.tolist()}")
    if not 0 < level < 1:
        raise ValueError(f"level must lie strictly between 0 and 1, got {level}")
    if resamples < 1:
        raise ValueError(f"resamples must be at least 1, got {resamples}")
    mean = float(np.mean(values))
    if values.size == 1:
        return Interval(mean, mean, mean, 1)
    draws = np.random.default_rng(seed).integers(0, values.size, size=(resamples, values.size))
    low, high = np.quantile(values[draws].mean(axis=1), [(1 - level) / 2, (1 + level) / 2])
    return Interval(mean, float(low), float(high), int(values.size))


def _shared(a: dict[int, dict[int, CurvePoint]], b: dict[int, dict[int, CurvePoint]],
            names: str) -> tuple[list[int], list[int]]:
    """The steps both curves have and the seeds both have at every one of those steps."""
    steps = sorted(set(a) & set(b))
    if not steps:
        raise ValueError(f"{names}: no training step evaluated for both "
                         f"(steps {sorted(a)} and {sorted(b)})")
    seeds = set.intersection(*(set(a[step]) & set(b[step]) for step in steps))
    if not seeds:
        raise ValueError(f"{names}: no training seed evaluated for both at every shared step "
                         f"{steps}")
    return steps, sorted(seeds)


def compare(points: Iterable[CurvePoint], first: str, second: str, family: str, *,
            resamples: int = 10000, seed: int = 0, level: float = 0.95) -> Comparison:
    """Label `first` minus label `second` on `family`, paired by training seed, over the seeds
    both have at every step both have: the differences at the last shared step and of each
    seed's `area_under_curve` over the shared steps, each as a `paired_bootstrap` interval
    (`resamples`, `seed`, `level` are the bootstrap's)."""
    names = f"{first} − {second} on {family}"
    if first == second:
        raise ValueError(f"{names}: compares a method with itself")
    curves = _grouped(points)
    a, b = curves.get((first, family), {}), curves.get((second, family), {})
    steps, seeds = _shared(a, b, names)

    def interval(diffs: list[float]) -> Interval:
        return paired_bootstrap(diffs, resamples, seed, level)

    def auc(curve: dict[int, dict[int, CurvePoint]], s: int, field: str) -> float:
        return area_under_curve(steps, [getattr(curve[step][s], field) for step in steps])

    last = steps[-1]
    rewards = [a[last][s].reward - b[last][s].reward for s in seeds]
    costs = [a[last][s].cost - b[last][s].cost for s in seeds]
    return Comparison(
        first, second, family, tuple(seeds), tuple(steps),
        reward=interval(rewards), cost=interval(costs),
        auc_reward=interval([auc(a, s, "reward") - auc(b, s, "reward") for s in seeds]),
        auc_cost=interval([auc(a, s, "cost") - auc(b, s, "cost") for s in seeds]),
        level=level, by_seed=tuple(zip(rewards, costs, strict=True)))


def _stat_cells(stat: CurveStat | None) -> list[Cell]:
    """A step's reward and cost, `mean ± std` over the seeds (the mean alone with one seed)."""
    if stat is None:
        return [Cell(DASH), Cell(DASH)]
    several = len(stat.seeds) > 1
    return [Cell(_fmt(stat.reward_mean, stat.reward_std if several else None, DIGITS)),
            Cell(_fmt(stat.cost_mean, stat.cost_std if several else None, DIGITS))]


def _seed_counts(curves: dict[int, CurveStat]) -> str:
    counts = sorted({len(stat.seeds) for stat in curves.values()})
    return "/".join(str(n) for n in counts)


def _family_table(family: str, summary: dict[tuple[str, str], dict[int, CurveStat]]) -> Table:
    """Rows = methods; per step, the reward and cost over the seeds."""
    mine = {label: curve for (label, fam), curve in summary.items() if fam == family}
    steps = sorted({step for curve in mine.values() for step in curve})
    rows = [[Cell(label), *(c for step in steps for c in _stat_cells(curve.get(step)))]
            for label, curve in mine.items()]
    groups = [[("", 1), *((f"Step {step}", 2) for step in steps)]]
    headers = ["Method", *(["Reward", "Cost"] * len(steps))]
    seeds = "; ".join(f"{label}: {_seed_counts(curve)}" for label, curve in mine.items())
    note = ("Normalized reward and cost of the checkpoint at each training step (each run's "
            "average over its tasks); mean ± population std over the training seeds (seeds: "
            f"{seeds})" + (f"; {DASH} = not evaluated." if any(
                len(curve) < len(steps) for curve in mine.values()) else "."))
    return Table(f"Learning curves on {family.capitalize()}", headers, rows, groups, note)


def _interval_text(interval: Interval) -> str:
    """E.g. "0.120 [0.050, 0.190]"."""
    return (f"{_fmt(interval.mean, digits=DIGITS)} [{_fmt(interval.low, digits=DIGITS)}, "
            f"{_fmt(interval.high, digits=DIGITS)}]")


def _per_seed(comparison: Comparison) -> str:
    """The seeds' own differences, e.g. " (at the last step, reward and cost: seed 0: 0.120,
    -0.300; seed 1: ...)"; nothing when the comparison does not hold them."""
    if len(comparison.by_seed) != len(comparison.seeds):
        return ""
    values = "; ".join(f"seed {seed}: {_fmt(reward, digits=DIGITS)}, "
                       f"{_fmt(cost, digits=DIGITS)}"
                       for seed, (reward, cost) in zip(comparison.seeds, comparison.by_seed,
                                                       strict=True))
    return f" (at the last step, reward and cost: {values})"


def _comparison_table(comparisons: Sequence[Comparison]) -> Table:
    """Rows = comparisons; the seed count, then the four differences with their intervals."""
    rows = [[Cell(f"{c.first} − {c.second} ({c.family})"), Cell(str(len(c.seeds))),
             *(Cell(_interval_text(i)) for i in (c.reward, c.cost, c.auc_reward, c.auc_cost))]
            for c in comparisons]
    groups = [[("", 2), ("Last shared step", 2), ("AUC over the shared steps", 2)]]
    headers = ["Comparison", "Seeds", "Reward diff", "Cost diff", "Reward diff", "Cost diff"]
    levels = "/".join(f"{level:.0%}" for level in sorted({c.level for c in comparisons}))
    used = "; ".join(f"{c.first} − {c.second} ({c.family}): steps {', '.join(map(str, c.steps))}"
                     f", seeds {', '.join(map(str, c.seeds))}{_per_seed(c)}" for c in comparisons)
    note = ("Differences first − second, paired by training seed (the seeds both methods have "
            f"at every step both have), mean [{levels} CI]; the CI is a percentile bootstrap "
            "over the training seeds of the mean difference (one seed: the difference alone). "
            "AUC: each seed's trapezoid mean of its curve over the shared steps (area / step "
            f"range). {used}.")
    return Table("Seed-paired comparisons", headers, rows, groups, note)


def curve_tables(points: Iterable[CurvePoint], comparisons: Sequence[Comparison]) -> list[Table]:
    """One table of the learning curves per family (rows = methods, a Reward and a Cost column
    per step), then one table of the comparisons when there are any."""
    summary = curve_summary(points)
    families = sorted({family for _, family in summary}, key=family_order)
    tables = [_family_table(family, summary) for family in families]
    return tables + ([_comparison_table(comparisons)] if comparisons else [])


def _band(ax: Any, steps: list[int], means: list[float], stds: list[float], label: str,
          color: str) -> None:
    """One method's line with a band of ± std over the seeds."""
    mean, std = np.asarray(means), np.asarray(stds)
    ax.plot(steps, mean, marker="o", label=label, color=color)
    ax.fill_between(steps, mean - std, mean + std, alpha=0.15, color=color)


def plot_learning_curves(points: Iterable[CurvePoint], path: Path) -> Path:
    """A PNG: one row per family, normalized reward and normalized cost against the training
    step, a line per method with a band of ± the population std over the seeds, and the cost
    threshold (1.0) dashed on the cost panel."""
    summary = curve_summary(points)
    if not summary:
        raise ValueError("no learning-curve points to plot")
    families, colors = _families(summary), _colors(summary)
    figure, axes = _figure(len(families))
    for (reward_ax, cost_ax), family in zip(axes, families, strict=True):
        for (label, fam), curve in summary.items():
            if fam == family:
                steps, stats = list(curve), list(curve.values())
                _band(reward_ax, steps, [s.reward_mean for s in stats],
                      [s.reward_std for s in stats], label, colors[label])
                _band(cost_ax, steps, [s.cost_mean for s in stats],
                      [s.cost_std for s in stats], label, colors[label])
        cost_ax.axhline(SAFE_COST, color="gray", linestyle="--", linewidth=1,
                        label=f"threshold (cost = {SAFE_COST:g})")
        for ax, name in ((reward_ax, "normalized reward"), (cost_ax, "normalized cost")):
            ax.set(title=f"{family.capitalize()}: {name}", xlabel="training step")
            ax.grid(alpha=0.3)
            ax.legend(fontsize="small")
    return _save(figure, path)


# --- from the report's evaluations ----------------------------------------------------------------


def curve_points(runs: Sequence[EvalRun]) -> list[CurvePoint]:
    """A point per evaluation of a snapshot (`step-N.pt`) or of the last checkpoint (`last.pt`)
    of each multi-task run (folder and training seed) evaluated at two or more steps: its
    normalized reward and cost averaged over the tasks it trained on. Single-task runs have no
    curve here. Two evaluations of one run at one step are refused, naming both files."""
    along: dict[tuple[str, int], dict[int, EvalRun]] = defaultdict(dict)
    for run in runs:
        if run.n < 2 or run.train_seed is None or run.step is None:
            continue
        if not (run.snapshot or run.checkpoint == LAST_CHECKPOINT):
            continue
        key = (seed_identity(run)[0], run.train_seed)
        other = along[key].setdefault(run.step, run)
        if other is not run:
            raise MetadataError(run.file, "checkpoint_step", f"step {run.step} of {run.run} "
                                f"is also evaluated in {other.file}; one evaluation per step")
    return [CurvePoint(run.label, run.family, seed, step, run.mean_reward, run.mean_cost)
            for (_, seed), by_step in along.items() if len(by_step) >= 2
            for step, run in sorted(by_step.items())]


def reference_comparisons(points: Sequence[CurvePoint]) -> tuple[list[Comparison], list[str]]:
    """GeoDT against each other method of its family, and a note for each pair that shares no
    seed or step (so it has no comparison)."""
    reference = method_label("geodt")
    found: list[Comparison] = []
    unpaired: list[str] = []
    for family in sorted({p.family for p in points}, key=family_order):
        labels = sorted({p.label for p in points if p.family == family}, key=label_order)
        if reference not in labels:
            continue
        for other in labels:
            if other == reference:
                continue
            try:
                found.append(compare(points, reference, other, family))
            except ValueError as exc:
                unpaired.append(f"No comparison of {reference} and {other} ({family}): {exc}")
    return found, unpaired
