"""Moving averages and the sweep plot."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from geodt.collect.curves import moving_average


def test_moving_average_by_hand() -> None:
    values = np.array([1.0, 3.0, 5.0, 7.0])
    assert np.allclose(moving_average(values, 2), [1.0, 2.0, 4.0, 6.0])
    assert np.allclose(moving_average(values, 10), [1.0, 2.0, 3.0, 4.0])


def test_plot_and_summary_from_a_sweep(tmp_path: Path) -> None:
    """A dataset gives its kept episodes; the sweep folder gives every episode of every run,
    warm-up included, each run in the order its episodes ended."""
    from geodt.collect.curves import plot_sweep, read_runs, summary_lines
    from geodt.collect.job import PPOSettings
    from geodt.collect.sweep import SweepSpec, run_sweep
    from geodt.dataset import io

    spec = SweepSpec(robot="ball", task="run", out=tmp_path, thresholds=[5.0, 20.0], steps=400,
                     n_envs=1, warmup=0.5, grid_filter=None,
                     ppo=PPOSettings(n_steps=100, batch_size=100, n_epochs=1))
    dataset = run_sweep(spec).dataset
    png = plot_sweep([dataset, tmp_path], tmp_path / "c.png", window=2)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    kept, every = read_runs(dataset), read_runs(tmp_path)
    assert [len(r.costs) for r in kept] == [2, 2] and [len(r.costs) for r in every] == [4, 4]
    [run] = [r for r in every if r.run_id == "limit-20-seed-0"]
    shard = io.read(tmp_path / "runs" / "limit-20-seed-0" / "shards" / "shard-00003.hdf5")
    assert list(run.timestep) == [100, 200, 300, 400]
    assert run.costs[-1] == shard.episode_sums("costs")[-1]
    last = run.last(3)
    assert last["cost"] == np.mean(run.costs[-3:]) and last["threshold"] == 20.0
    [line] = [x for x in summary_lines([tmp_path], 3) if "limit-20" in x]
    assert line.startswith("SafetyBallRun-v0 limit-20-seed-0: 400 steps; last 3 episodes: cost")
    # --only keeps one run of each source, in order
    assert [r.run_id for r in read_runs(tmp_path, ["limit-5-seed-0"])] == ["limit-5-seed-0"]
    lines = summary_lines([tmp_path, dataset], 3, ["limit-20-seed-0", "limit-5-seed-0"])
    assert [line.split()[1] for line in lines] == ["limit-20-seed-0:", "limit-5-seed-0:"]
    with pytest.raises(ValueError,
                       match="no run limit-7-seed-0; it has limit-20-seed-0, limit-5-seed-0"):
        read_runs(tmp_path, ["limit-7-seed-0"])
    with pytest.raises(ValueError, match="one run id per source"):
        summary_lines([tmp_path, dataset], 3, ["limit-5-seed-0"])
