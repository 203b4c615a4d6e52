"""Training curves of sweeps, drawn from the recorded episodes themselves.

    python -m collect.curves SOURCE... --out docs/img/curves.png [--window 20] [--last 100]

A SOURCE is a merged dataset (its kept episodes) or a sweep folder (`geodt collect --out`: every
episode its runs recorded, warm-up included, read from `runs/*/shards/`). One row per source, one
colour per run: episodic cost (with the run's threshold dashed), episodic return and the Lagrange
multiplier, each against env steps, as moving averages over `window` episodes. It also prints,
per run, the mean cost, return and lambda of its last `last` episodes.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dataset import io
from dataset.model import SUMMARY_COLUMNS, concatenate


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


def read_runs(source: Path) -> list[RunCurve]:
    """The runs of a merged dataset or of a sweep folder, each in the order its episodes ended."""
    if source.is_dir():
        shards = sorted(source.glob("runs/*/shards/shard-*.hdf5"))
        if not shards:
            raise ValueError(f"{source}: no run shards under runs/*/shards/")
        data = concatenate([io.read(p, columns=SUMMARY_COLUMNS) for p in shards])
    else:
        data = io.read(source, columns=SUMMARY_COLUMNS)
    meta = data.episode_meta
    returns, costs = data.episode_sums("rewards"), data.episode_sums("costs")
    curves = []
    for run in dict.fromkeys(meta["run_id"]):
        mask = meta["run_id"] == run
        order = np.argsort(meta["timestep"][mask], kind="stable")
        curves.append(RunCurve(data.meta.env_id, str(run), meta["timestep"][mask][order],
                               returns[mask][order], costs[mask][order],
                               meta["cost_threshold"][mask][order],
                               meta["lagrange_multiplier"][mask][order]))
    return curves


def plot_sweep(sources: Path | list[Path], out: Path, window: int = 20) -> Path:
    """Draw the curves of every run of each source (one row per source) to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sources = [sources] if isinstance(sources, Path) else list(sources)
    fig, rows = plt.subplots(len(sources), 3, figsize=(15, 4 * len(sources)), squeeze=False)
    for axes, source in zip(rows, sources, strict=True):
        runs = read_runs(source)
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


def summary_lines(sources: list[Path], last: int) -> list[str]:
    """One line per run: its last `last` episodes' cost and return against its threshold."""
    lines = []
    for source in sources:
        for run in read_runs(source):
            s = run.last(last)
            lines.append(
                f"{run.env_id} {run.run_id}: {s['steps']:.0f} steps; last {s['episodes']:.0f} "
                f"episodes: cost {s['cost']:.2f} +/- {s['cost_std']:.2f} (threshold "
                f"{s['threshold']:g}), return {s['return']:.1f} +/- {s['return_std']:.1f}, "
                f"lambda {s['lambda']:.3f}")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description="Plot sweeps' training curves.")
    parser.add_argument("sources", type=Path, nargs="+")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--window", type=int, default=20)
    parser.add_argument("--last", type=int, default=100)
    args = parser.parse_args()
    print("\n".join(summary_lines(args.sources, args.last)))
    print(plot_sweep(args.sources, args.out, args.window))


if __name__ == "__main__":
    main()
