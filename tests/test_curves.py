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


@pytest.fixture(scope="module")
def sweep(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A tiny BallRun sweep (thresholds 5 and 20, 400 steps each): its folder and dataset."""
    from geodt.collect.job import PPOSettings
    from geodt.collect.sweep import SweepSpec, run_sweep

    folder = tmp_path_factory.mktemp("sweep")
    spec = SweepSpec(robot="ball", task="run", out=folder, thresholds=[5.0, 20.0], steps=400,
                     n_envs=1, warmup=0.5, grid_filter=None,
                     ppo=PPOSettings(n_steps=100, batch_size=100, n_epochs=1))
    return folder, run_sweep(spec).dataset


def test_plot_and_summary_from_a_sweep(tmp_path: Path, sweep: tuple[Path, Path]) -> None:
    """A dataset gives its kept episodes; the sweep folder gives every episode of every run,
    warm-up included, each run in the order its episodes ended."""
    from geodt.collect.curves import plot_sweep, read_runs, summary_lines
    from geodt.dataset import io

    folder, dataset = sweep
    png = plot_sweep([dataset, folder], tmp_path / "c.png", window=2)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    kept, every = read_runs(dataset), read_runs(folder)
    assert [len(r.costs) for r in kept] == [2, 2] and [len(r.costs) for r in every] == [4, 4]
    [run] = [r for r in every if r.run_id == "limit-20-seed-0"]
    shard = io.read(folder / "runs" / "limit-20-seed-0" / "shards" / "shard-00003.hdf5")
    assert list(run.timestep) == [100, 200, 300, 400]
    assert run.costs[-1] == shard.episode_sums("costs")[-1]
    last = run.last(3)
    assert last["cost"] == np.mean(run.costs[-3:]) and last["threshold"] == 20.0
    [line] = [x for x in summary_lines([folder], 3) if "limit-20" in x]
    assert line.startswith("SafetyBallRun-v0 limit-20-seed-0: 400 steps; last 3 episodes: cost")
    # --only keeps one run of each source, in order
    assert [r.run_id for r in read_runs(folder, ["limit-5-seed-0"])] == ["limit-5-seed-0"]
    lines = summary_lines([folder, dataset], 3, ["limit-20-seed-0", "limit-5-seed-0"])
    assert [line.split()[1] for line in lines] == ["limit-20-seed-0:", "limit-5-seed-0:"]
    with pytest.raises(ValueError,
                       match="no run limit-7-seed-0; it has limit-20-seed-0, limit-5-seed-0"):
        read_runs(folder, ["limit-7-seed-0"])
    with pytest.raises(ValueError, match="one run id per source"):
        summary_lines([folder, dataset], 3, ["limit-5-seed-0"])


def test_a_runs_last_episodes_are_its_latest(tmp_path: Path) -> None:
    from geodt.collect.curves import RunCurve

    run = RunCurve("SafetyBallRun-v0", "r", np.array([100, 200, 300, 400]),
                   np.array([1.0, 2.0, 3.0, 4.0]), np.array([10.0, 0.0, 2.0, 4.0]),
                   np.array([40.0, 30.0, 20.0, 10.0]), np.array([0.0, 0.5, 1.0, 2.0]))
    assert run.last(2) == {"episodes": 2.0, "steps": 400.0, "threshold": 10.0, "cost": 3.0,
                           "cost_std": 1.0, "return": 3.5, "return_std": 0.5, "lambda": 1.5}


def test_episodes_stored_out_of_order_are_read_in_the_order_they_ended(
        tmp_path: Path, sweep: tuple[Path, Path]) -> None:
    """Each run's thresholds (a moving one here) and multipliers follow its timesteps."""
    from geodt.collect.curves import read_runs
    from geodt.dataset import io
    from geodt.dataset.model import Trajectories, concatenate

    data = io.read(sweep[1])
    meta = dict(data.episode_meta)
    meta["cost_threshold"] = meta["timestep"] / 100.0
    meta["lagrange_multiplier"] = meta["timestep"] / 1000.0
    marked = Trajectories(data.columns, data.meta, meta)
    backwards = concatenate([marked.select_episodes(i, i + 1)
                             for i in reversed(range(marked.n_episodes))])
    stored = backwards.episode_meta["timestep"]
    assert list(stored) != sorted(stored)  # the file's own order is not the order they ended
    path = tmp_path / "backwards.hdf5"
    io.write(path, backwards)
    runs = read_runs(path)
    assert len(runs) == 2
    for run in runs:
        assert list(run.timestep) == sorted(run.timestep)
        assert np.array_equal(run.threshold, run.timestep / 100.0)
        assert np.array_equal(run.multiplier, run.timestep / 1000.0)
    forward = {r.run_id: r for r in read_runs(sweep[1])}
    for run in runs:
        assert np.array_equal(run.costs, forward[run.run_id].costs)
        assert np.array_equal(run.returns, forward[run.run_id].returns)
