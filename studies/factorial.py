"""The effects of two on/off settings trained in a 2 x 2 study, paired by training seed.

`studies/car-defaults-arms.yaml` trains one model with each of two settings off and on (arms
`neither`, `pooled`, `init-osrl`, `both`). For every training seed this reads each arm's
evaluation (`<family>/<arm>/seed=<s>/eval/eval.json`) and forms, for a measure m:

- the main effect of the first setting: ((first - neither) + (both - second)) / 2,
- the main effect of the second: ((second - neither) + (both - first)) / 2,
- the interaction: (both - second) - (first - neither),

then the mean of each over the seeds with a 95% percentile-bootstrap interval
(`report.curves.paired_bootstrap`, 10,000 resamples), printed as a Markdown table.

    python studies/factorial.py runs/car-defaults-arms/car --first pooled --second init-osrl
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from pathlib import Path

from geodt.report.curves import Interval, paired_bootstrap
from geodt.report.load import EvalRun, load_eval

Measure = Callable[[EvalRun], float]


def average_cost(evaluation: EvalRun) -> float:
    """The normalized cost averaged over the tasks (and target costs: the report's Avg cost)."""
    return evaluation.mean_cost


def average_reward(evaluation: EvalRun) -> float:
    """The normalized reward averaged over the tasks (and target costs: the report's Avg
    reward)."""
    return evaluation.mean_reward


def task_cost(robot: str, task: str, target_cost: float) -> Measure:
    """One task's mean episode cost (normalized cost x kappa) at one target cost."""

    def measure(evaluation: EvalRun) -> float:
        result = next((r for r in evaluation.results if (r.robot, r.task) == (robot, task)), None)
        if result is None or result.normalization is None:
            raise KeyError(f"{evaluation.file}: no {robot} {task} result with its kappa")
        for cost, _, normalized_cost in result.by_target:
            if cost == target_cost:
                return normalized_cost * result.normalization.kappa
        raise KeyError(f"{evaluation.file}: {robot} {task} has no evaluation at target cost "
                       f"{target_cost}")

    return measure


def effects(values: dict[str, Sequence[float]], first: str, second: str
            ) -> dict[str, list[float]]:
    """Per-seed main effects and interaction from each arm's per-seed values (same seed order)."""
    rows = zip(values["neither"], values[first], values[second], values["both"], strict=True)
    main_first, main_second, interaction = [], [], []
    for neither, with_first, with_second, both in rows:
        main_first.append(((with_first - neither) + (both - with_second)) / 2)
        main_second.append(((with_second - neither) + (both - with_first)) / 2)
        interaction.append((both - with_second) - (with_first - neither))
    return {first: main_first, second: main_second, "interaction": interaction}


def read_arm(family: Path, arm: str, seeds: Sequence[int], measure: Measure) -> list[float]:
    """One arm's measure for each training seed, from its run folders' evaluations."""
    values = []
    for seed in seeds:
        path = family / arm / f"seed={seed}" / "eval" / "eval.json"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no evaluation for arm {arm!r}, seed {seed}")
        values.append(measure(load_eval(path)))
    return values


def _interval_text(interval: Interval) -> str:
    return f"{interval.mean:+.3f} [{interval.low:+.3f}, {interval.high:+.3f}]"


def table(family: Path, first: str, second: str, seeds: Sequence[int],
          measures: dict[str, Measure]) -> str:
    """The Markdown table: one row per effect, per measure its per-seed values and interval."""
    arms = ("neither", first, second, "both")
    by_measure = {name: effects({arm: read_arm(family, arm, seeds, measure) for arm in arms},
                                first, second) for name, measure in measures.items()}
    header = ["effect"] + [f"{name}: per seed; mean [95% CI]" for name in measures]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for effect in (first, second, "interaction"):
        cells = [effect]
        for per_effect in by_measure.values():
            diffs = per_effect[effect]
            seeds_text = " / ".join(f"{d:+.2f}" for d in diffs)
            cells.append(f"{seeds_text}; {_interval_text(paired_bootstrap(diffs))}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    """Print the effects table of a 2 x 2 study's family folder."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("family", type=Path, help="the study's family folder, e.g. runs/S/car")
    parser.add_argument("--first", default="pooled", help="the arm with only the first setting on")
    parser.add_argument("--second", default="init-osrl", help="the arm with only the second on")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--task", nargs=2, default=["car", "run"], metavar=("ROBOT", "TASK"),
                        help="the task of the cost column")
    args = parser.parse_args(argv)
    robot, task = args.task
    measures = {"Avg cost": average_cost, "Avg reward": average_reward,
                f"{robot} {task} cost at 0": task_cost(robot, task, 0)}
    print(table(args.family, args.first, args.second, args.seeds, measures))


if __name__ == "__main__":
    main()
