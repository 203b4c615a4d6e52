"""Training curves of sweeps, drawn from the recorded episodes themselves.

    python -m geodt.collect.curves SOURCE... --out docs/img/curves.png [--window 20] [--last 100]
        [--only RUN_ID ...]

A SOURCE is a merged dataset (its kept episodes) or a sweep folder (`geodt collect --out`: every
episode its runs recorded, warm-up included, read from `runs/*/shards/`). One row per source, one
colour per run: episodic cost (with the run's threshold dashed), episodic return and the Lagrange
multiplier, each against env steps, as moving averages over `window` episodes. It also prints,
per run, the mean cost, return and lambda of its last `last` episodes. `--only`, once per
source, keeps one run of each (`--only limit-10-seed-0` for a dataset's threshold-10 run).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geodt.dataset import io
from geodt.dataset.model import SUMMARY_COLUMNS, concatenate


def moving_average(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over up to `window` values (shorter at the start)."""
    sums = np.cumsum(np.insert(values.astype(np.float64), 0, 0.0))
    counts = np.minimum(np.arange(1, len(values) + 1), window)
    return (sums[1:] - sums[np.arange(1, len(values) + 1) - counts]) / counts


@dataclass
class RunCurve:
    """One run's episodes in the order they ended."""

    env_id: str
    run_id: str
    timestep: np.ndarray
    returns: np.ndarray
    costs: np.ndarray
    threshold: np.ndarray
    multiplier: np.ndarray

    def last(self, n: int) -> dict[str, float]:
        """Mean and std of cost and return, and mean lambda, over the last `n` episodes."""
        costs, returns = self.costs[-n:], self.returns[-n:]
        return {"episodes": float(len(costs)), "steps": float(self.timestep.max()),
                "threshold": float(self.threshold[-1]), "cost": float(costs.mean()),
                "cost_std": float(costs.std()), "return": float(returns.mean()),
                "return_std": float(returns.std()),
                "lambda": float(self.multiplier[-n:].mean())}


def read_runs(source: Path, only: Sequence[str] | None = None) -> list[RunCurve]:
    """The runs of a merged dataset or of a sweep folder, each in the order its episodes ended;
    with `only`, the runs of those ids alone (ValueError naming the ids it lacks)."""
    if source.is_dir():
        shards = sorted(source.glob("runs/*/shards/shard-*.hdf5"))
        if not shards:
            raise ValueError(f"{source}: no run shards under runs/*/shards/")
        data = concatenate([io.read(p, columns=SUMMARY_COLUMNS) for p in shards])
    else:
        data = io.read(source, columns=SUMMARY_COLUMNS)
    meta = data.episode_meta
    returns, costs = data.episode_sums("rewards"), data.episode_sums("costs")
    runs = list(dict.fromkeys(meta["run_id"]))
    missing = sorted(set(only or ()) - set(runs))
    if missing:
        raise ValueError(f"{source}: no run {', '.join(missing)}; it has {', '.join(runs)}")
    curves = []
    for run in runs if only is None else [r for r in runs if r in only]:
        mask = meta["run_id"] == run
        order = np.argsort(meta["timestep"][mask], kind="stable")
        curves.append(RunCurve(data.meta.env_id, str(run), meta["timestep"][mask][order],
                               returns[mask][order], costs[mask][order],
                               meta["cost_threshold"][mask][order],
                               meta["lagrange_multiplier"][mask][order]))
    return curves


def plot_sweep(sources: Path | list[Path], out: Path, window: int = 20,
               only: Sequence[str] | None = None) -> Path:
    """Draw the curves of every run of each source (or, with `only`, of the one run it names
    for each source in turn), one row per source, to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sources = [sources] if isinstance(sources, Path) else list(sources)
    picks = _picks(sources, only)
    fig, rows = plt.subplots(len(sources), 3, figsize=(15, 4 * len(sources)), squeeze=False)
    for axes, source, pick in zip(rows, sources, picks, strict=True):
        runs = read_runs(source, pick)
        for i, run in enumerate(runs):
            color = f"C{i}"
            axes[0].plot(run.timestep, moving_average(run.costs, window), color=color,
                         label=run.run_id)
            axes[0].plot(run.timestep, run.threshold, color=color, linestyle="--")
            axes[1].plot(run.timestep, moving_average(run.returns, window), color=color,
                         label=run.run_id)
            axes[2].plot(run.timestep, run.multiplier, color=color, label=run.run_id)
        titles = ("episodic cost (dashed: threshold)", "episodic return", "Lagrange multiplier")
        for ax, title in zip(axes, titles, strict=True):
            ax.set_title(f"{runs[0].env_id}: {title}")
            ax.set_xlabel("env steps")
            ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 0))
            ax.grid(alpha=0.3)
        axes[1].legend()
    fig.suptitle(f"moving averages over {window} episodes")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def summary_lines(sources: list[Path], last: int, only: Sequence[str] | None = None
                  ) -> list[str]:
    """One line per run (with `only`, of the run it names for each source): its last `last`
    episodes' cost and return against its threshold."""
    lines = []
    for source, pick in zip(sources, _picks(sources, only), strict=True):
        for run in read_runs(source, pick):
            s = run.last(last)
            lines.append(
                f"{run.env_id} {run.run_id}: {s['steps']:.0f} steps; last {s['episodes']:.0f} "
                f"episodes: cost {s['cost']:.2f} +/- {s['cost_std']:.2f} (threshold "
                f"{s['threshold']:g}), return {s['return']:.1f} +/- {s['return_std']:.1f}, "
                f"lambda {s['lambda']:.3f}")
    return lines


def _picks(sources: list[Path], only: Sequence[str] | None) -> list[list[str] | None]:
    """The run to read of each source: all (None) without `only`, else one id per source."""
    if only is None:
        return [None] * len(sources)
    if len(only) != len(sources):
        raise ValueError(f"--only names {len(only)} runs for {len(sources)} sources; give one "
                         "run id per source, in the same order")
    return [[run] for run in only]


def main() -> None:
    parser = argparse.ArgumentParser(description="Plot sweeps' training curves.")
    parser.add_argument("sources", type=Path, nargs="+")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--window", type=int, default=20)
    parser.add_argument("--last", type=int, default=100)
    parser.add_argument("--only", action="append", metavar="RUN_ID",
                        help="one per source, in order: the only run to draw of it "
                             "(limit-10-seed-0)")
    args = parser.parse_args()
    print("\n".join(summary_lines(args.sources, args.last, args.only)))
    print(plot_sweep(args.sources, args.out, args.window, args.only))


if __name__ == "__main__":
    main()
