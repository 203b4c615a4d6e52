"""Training curves of a sweep, drawn from the recorded episodes themselves.

    python -m collect.curves DATASET.hdf5 --out docs/img/curves.png [--window 20]

One colour per run: episodic cost (with the run's threshold dashed), episodic return and the
Lagrange multiplier, each against env steps, as moving averages over `window` episodes.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from dataset import io
from dataset.model import SUMMARY_COLUMNS


def moving_average(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over up to `window` values (shorter at the start)."""
    sums = np.cumsum(np.insert(values.astype(np.float64), 0, 0.0))
    counts = np.minimum(np.arange(1, len(values) + 1), window)
    return (sums[1:] - sums[np.arange(1, len(values) + 1) - counts]) / counts


def plot_sweep(dataset: Path, out: Path, window: int = 20) -> Path:
    """Draw the curves of every run in a merged sweep dataset to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = io.read(dataset, columns=SUMMARY_COLUMNS)
    meta = data.episode_meta
    returns, costs = data.episode_sums("rewards"), data.episode_sums("costs")
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for i, run in enumerate(dict.fromkeys(meta["run_id"])):
        mask = meta["run_id"] == run
        steps, color = meta["timestep"][mask], f"C{i}"
        axes[0].plot(steps, moving_average(costs[mask], window), color=color, label=run)
        axes[0].plot(steps, meta["cost_threshold"][mask], color=color, linestyle="--")
        axes[1].plot(steps, moving_average(returns[mask], window), color=color, label=run)
        axes[2].plot(steps, meta["lagrange_multiplier"][mask], color=color, label=run)
    titles = ("episodic cost (dashed: threshold)", "episodic return", "Lagrange multiplier")
    for ax, title in zip(axes, titles, strict=True):
        ax.set_title(title)
        ax.set_xlabel("env steps")
        ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 0))
        ax.grid(alpha=0.3)
    axes[1].legend()
    fig.suptitle(f"{data.meta.env_id}: moving averages over {window} episodes")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description="Plot a sweep's training curves.")
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--window", type=int, default=20)
    args = parser.parse_args()
    print(plot_sweep(args.dataset, args.out, args.window))


if __name__ == "__main__":
    main()
