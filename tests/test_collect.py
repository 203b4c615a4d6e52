"""The collector on real envs: reproducibility, lossless recording, resume after kill -9,
sweeps on both backends, bad options."""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from typer.testing import CliRunner

from geodt.cli import app
from geodt.collect.job import (
    JobSpec,
    PPOSettings,
    _restore,
    _save,
    build_model,
    load_checkpoint,
    run_job,
)
from geodt.collect.random_policy import record_random_episodes
from geodt.collect.recorder import ShardStore
from geodt.collect.sweep import GridFilter, SweepSpec, run_sweep, select_episodes
from geodt.collect.workers import THREAD_VARIABLES, collector_environment
from geodt.core.errors import OptionError, RunFolderError
from geodt.dataset import io
from geodt.dataset.card import FILTER_RECORD, record_path
from geodt.dataset.model import concatenate
from geodt.dataset.validate import validate_file
from tests.conftest import one_error_line
from tests.processes import live_members

TINY = PPOSettings(n_steps=128, batch_size=128, n_epochs=2)


def tiny_job(tmp_path: Path, name: str, steps: int = 1024, **kwargs) -> JobSpec:
    return JobSpec(run_id=name, env_id=kwargs.pop("env_id", "SafetyBallRun-v0"), seed=0,
                   total_steps=steps, run_dir=str(tmp_path / name), threshold=5.0, n_envs=2,
                   ppo=TINY, **kwargs)


@pytest.mark.parametrize("env_id", ["SafetyCarRun-v0", "SafetyCarReach-v0", "SafetyBallReach-v0"])
def test_same_seed_bit_identical_episodes(env_id: str) -> None:
    first = record_random_episodes(env_id, 1, seed=11)
    time.sleep(0.2)  # Reach's moving obstacle used to read the wall clock
    second = record_random_episodes(env_id, 1, seed=11)
    for name, column in first.columns.items():
        assert column.tobytes() == second.columns[name].tobytes(), (env_id, name)


def test_the_zero_action_is_safe_and_earns_nothing_on_ball_run() -> None:
    """The trivial safe policy the collector's returns are compared with."""
    data = record_random_episodes("SafetyBallRun-v0", 1, seed=0, constant_action=np.zeros(2))
    assert np.all(data.columns["actions"] == 0) and data.episode_meta["policy"][0] == "constant"
    assert data.episode_sums("costs")[0] == 0 and abs(data.episode_sums("rewards")[0]) < 1.0


def test_training_runs_are_reproducible(tmp_path: Path) -> None:
    a = run_job(tiny_job(tmp_path, "a"))
    b = run_job(tiny_job(tmp_path, "b"))
    data_a = concatenate([io.read(p) for p in a.shards])
    data_b = concatenate([io.read(p) for p in b.shards])
    for name, column in data_a.columns.items():
        assert column.tobytes() == data_b.columns[name].tobytes(), name


def test_recording_is_lossless_and_valid(tmp_path: Path) -> None:
    result = run_job(tiny_job(tmp_path, "rec"))
    assert result.episodes == 10  # 1024 steps / 100-step episodes, 2 envs: 5 complete each
    for shard in result.shards:
        assert validate_file(shard).findings == []
    data = concatenate([io.read(p) for p in result.shards])
    cols, ends = data.columns, data.ends
    assert list(data.lengths) == [100] * 10 and cols["timeouts"][ends - 1].all()
    assert not cols["terminals"].any()
    # The final next observation is the true one, not the reset observation of the same env's
    # next episode (which the vectorised env hands back in its place).
    meta = data.episode_meta
    for env in (0, 1):
        episodes = np.flatnonzero(meta["env_index"] == env)
        assert len(episodes) == 5
        for earlier, later in zip(episodes[:-1], episodes[1:], strict=True):
            assert not np.array_equal(cols["next_observations"][ends[earlier] - 1],
                                      cols["observations"][data.starts[later]])
    assert list(meta["run_episode"]) == list(range(10))
    assert set(meta["env_index"]) == {0, 1}
    assert (meta["cost_threshold"] == 5.0).all()
    assert np.all(np.diff(meta["timestep"]) >= 0)
    # Random BallRun episodes cost more than the threshold of 5: lambda was raised at the first
    # rollout end and the episodes after it carry it.
    assert meta["lagrange_multiplier"][0] == 0.0 and meta["lagrange_multiplier"][-1] > 0
    assert len(set(meta["env_seed"])) == 10
    # The recorded step costs are the env's: the last two episodes' sums are the costs PPO
    # itself counted for them (its window of recent episodes, one per env).
    recent = load_checkpoint(tmp_path / "rec" / "checkpoint.pt")["recent_episode_costs"]
    last_two = [float(cols["costs"][data.starts[e]:ends[e]].sum()) for e in (-2, -1)]
    assert max(recent) > 5.0 and sorted(last_two) == pytest.approx(sorted(recent))


def test_a_restored_store_removes_the_shards_written_after_its_checkpoint(tmp_path: Path) -> None:
    store = ShardStore(tmp_path / "shards")
    episode = record_random_episodes("SafetyBallRun-v0", 1, seed=0)
    store.commit(episode)
    checkpoint = store.state()
    store.commit(episode)
    store.commit(episode)
    assert len(list((tmp_path / "shards").glob("shard-*.hdf5"))) == 3
    resumed = ShardStore(tmp_path / "shards")
    resumed.restore(checkpoint["committed"], checkpoint["episodes"], checkpoint["sha256"])
    assert sorted(p.name for p in (tmp_path / "shards").iterdir()) == ["shard-00000.hdf5"]
    assert (resumed.episodes, resumed.state()) == (1, checkpoint)


def _same(saved: object, again: object, where: str = "") -> None:
    """Nested equality of two checkpoints' contents, tensors bit for bit."""
    if isinstance(saved, dict):
        assert isinstance(again, dict) and saved.keys() == again.keys(), where
        for key in saved:
            _same(saved[key], again[key], f"{where}.{key}")
    elif isinstance(saved, (list, tuple)):
        assert isinstance(again, (list, tuple)) and len(saved) == len(again), where
        for i, (a, b) in enumerate(zip(saved, again, strict=True)):
            _same(a, b, f"{where}[{i}]")
    elif isinstance(saved, torch.Tensor):
        assert isinstance(again, torch.Tensor) and torch.equal(saved, again), where
    else:
        assert saved == again, where


def test_a_restored_job_holds_its_checkpoint_exactly(tmp_path: Path) -> None:
    """Restoring a job's checkpoint into a fresh model, envs and store and saving them again
    gives the same checkpoint: policy, cost critic, both optimizers, the Lagrange state, the
    recent episode costs, the counters, the shards and every RNG state come back."""
    spec = tiny_job(tmp_path, "restore", steps=512)
    run_job(spec)
    checkpoint = Path(spec.run_dir) / "checkpoint.pt"
    saved = load_checkpoint(checkpoint)
    assert max(saved["recent_episode_costs"]) > 0 and saved["counters"]["policy_updates"] > 0
    assert saved["multiplier"] != build_model(spec)[0].multiplier.state_dict()
    random.random(), np.random.random(), torch.rand(1)  # move every global stream on
    model, envs = build_model(spec)
    store = ShardStore(Path(spec.run_dir) / "shards")
    assert _restore(model, envs, store, checkpoint) == saved["attempt"] + 1
    _save(model, envs, store, tmp_path / "again.pt", saved["attempt"])
    _same(saved, load_checkpoint(tmp_path / "again.pt"))


def _collect_args(out: Path, steps: int) -> list[str]:
    return ["collect", "--robot", "ball", "--task", "run", "--thresholds", "5", "--steps",
            str(steps), "--envs", "2", "--n-steps", "128", "--out", str(out), "--manifest",
            str(out / "m.yaml"), "--no-grid-filter", "--warmup", "0", "--plateau", "none",
            "--cost-max", "none"]  # every episode kept


def _collected_hash(out: Path, env: dict[str, str]) -> str:
    subprocess.run([sys.executable, "-m", "geodt", *_collect_args(out, 1024)], env=env, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return yaml.safe_load((out / "m.yaml").read_text())["datasets"][0]["content_hash"]


def test_the_collector_leaves_mkl_its_choice_unless_told(tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """With MKL_CBWR unset, the job processes run with MKL's own kernel choice (the bits of an
    empty MKL_CBWR: the datasets of manifests/collected.yaml were collected so); a code path the
    user fixes reaches them."""
    bare = {k: v for k, v in os.environ.items() if k != "MKL_CBWR"}
    assert (_collected_hash(tmp_path / "unset", bare)
            == _collected_hash(tmp_path / "empty", {**bare, "MKL_CBWR": ""}))
    for name in ("MKL_CBWR", *THREAD_VARIABLES):
        monkeypatch.delenv(name, raising=False)
    assert collector_environment(3) == {"OMP_NUM_THREADS": "3", "OPENBLAS_NUM_THREADS": "3",
                                        "MKL_NUM_THREADS": "3"}
    monkeypatch.setenv("MKL_CBWR", "AVX2")
    assert collector_environment(1)["MKL_CBWR"] == "AVX2"


def test_kill_and_resume(tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    args = _collect_args(out, 6144)
    proc = subprocess.Popen([sys.executable, "-m", "geodt", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    shards = out / "runs" / "limit-5-seed-0" / "shards"
    deadline = time.time() + 120
    while time.time() < deadline and len(list(shards.glob("shard-*.hdf5"))) < 3:
        time.sleep(0.1)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (out / "runs" / "limit-5-seed-0" / "done.json").exists()
    refused = CliRunner().invoke(app, args)
    assert refused.exit_code == 2 and "--resume" in refused.stderr
    resumed = CliRunner().invoke(app, [*args, "--resume"])
    assert resumed.exit_code == 0, resumed.output
    [dataset] = out.glob("SafetyBallRun-v0-*.hdf5")
    assert validate_file(dataset).ok
    data = io.read(dataset)
    ids = data.episode_meta["run_episode"]
    assert list(ids) == list(range(data.n_episodes))
    assert data.n_episodes >= 50  # 6144 steps x 2 envs of 100-step episodes, minus dropped ones
    assert (out / "runs" / "limit-5-seed-0" / "logs" / "attempt-1" / "progress.csv").exists()
    # What was committed before the kill is the uninterrupted run's, byte for byte; after the
    # resume the envs start new episodes, so the rest differs, and the records say it resumed.
    straight = tmp_path / "straight"
    assert CliRunner().invoke(app, _collect_args(straight, 6144)).exit_code == 0
    [whole] = straight.glob("SafetyBallRun-v0-*.hdf5")
    names = [p.name for p in sorted(shards.glob("shard-*.hdf5"))]
    same = [io.info(shards / n).content_hash == io.info(
        straight / "runs" / "limit-5-seed-0" / "shards" / n).content_hash for n in names]
    assert same[:2] == [True, True] and not all(same)  # 3 shards at the kill: 2 checkpointed
    assert io.info(dataset).content_hash != io.info(whole).content_hash
    record = json.loads(dataset.with_name(dataset.name + ".collect.json").read_text())
    assert record["resumed"] == {"limit-5-seed-0": 1}
    assert "Resumed runs: limit-5-seed-0 (1 time)." in \
        dataset.with_name(dataset.name + ".card.md").read_text()
    straight_record = json.loads(whole.with_name(whole.name + ".collect.json").read_text())
    assert straight_record["resumed"] == {}


def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)  # a shell's background job starts ignoring it


@pytest.mark.parametrize("target", ["main", "group", "sigterm"])
def test_an_interrupt_stops_every_run(tmp_path: Path, target: str) -> None:
    """Ctrl-C (the whole process group), `kill -INT` or `kill -TERM` to the collector alone
    stops the runs in its workers, the one the pool had queued ahead included (3 runs on 2
    workers), instead of waiting for them to finish."""
    out = tmp_path / "sweep"
    args = [*_collect_args(out, 1_000_000), "--thresholds", "5,10,20", "--jobs", "2"]
    proc = subprocess.Popen([sys.executable, "-m", "geodt", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=_default_sigint)
    progress = [out / "runs" / f"limit-{t}-seed-0" / "progress.json" for t in (5, 10)]
    deadline = time.time() + 120
    while time.time() < deadline and not all(p.exists() for p in progress):
        time.sleep(0.1)
    assert all(p.exists() for p in progress), "both runs should have started"
    if target in ("main", "sigterm"):
        proc.send_signal(signal.SIGINT if target == "main" else signal.SIGTERM)
    else:
        os.killpg(proc.pid, signal.SIGINT)
    try:
        _, stderr = proc.communicate(timeout=60)
    finally:
        os.killpg(proc.pid, signal.SIGKILL) if proc.poll() is None else None
    assert proc.returncode == 130 and "interrupted" in stderr
    assert "Traceback" not in stderr
    assert not any((out / "runs" / f"limit-{t}-seed-0" / "done.json").exists()
                   for t in (5, 10, 20))
    deadline = time.time() + 10
    while time.time() < deadline and live_members(proc.pid):
        time.sleep(0.1)
    assert live_members(proc.pid) == []  # no worker is left running


def test_sweep_merges_filters_and_summarizes(tmp_path: Path) -> None:
    spec = SweepSpec(robot="ball", task="run", out=tmp_path / "s", thresholds=[2.0, 30.0],
                     steps=512, n_envs=2, jobs=2, ppo=TINY, grid_filter=GridFilter(
                         reward_bins=3, cost_bins=2, max_per_cell=2, min_kept=0),
                     manifest=tmp_path / "m.yaml")
    commented = "# my runs: keep this line\nversion: 1\ndatasets: []  # filled by collect\n" \
        "\n# training settings\ntrain:\n  steps: 10   # short\n"
    (tmp_path / "m.yaml").write_text(commented)
    seen: list[list[dict]] = []
    result = run_sweep(spec, progress=seen.append)
    # the progress callback saw both runs, and last at their end
    assert seen and all(len(states) == 2 for states in seen)
    assert [(s["run_id"], s["timesteps"]) for s in seen[-1]] == [
        ("limit-2-seed-0", 512), ("limit-30-seed-0", 512)]
    assert 0 < len(result.kept_episodes) <= 12
    data = io.read(result.dataset)
    assert data.n_episodes == len(result.kept_episodes) == result.entry.episodes
    max_cost = int(np.ceil(data.episode_sums("costs").max()))
    assert result.dataset.name == f"SafetyBallRun-v0-{max_cost}-{data.n_episodes}.hdf5"
    assert {row[0] for row in result.summary} == {"2", "30"}
    assert sum(int(row[1]) for row in result.summary) == data.n_episodes
    text = (tmp_path / "m.yaml").read_text()  # collect's entry, the user's comments kept
    assert text.startswith("# my runs: keep this line\nversion: 1\ndatasets:")
    assert "  - id: ball-run" in text and text.endswith(
        "\n# training settings\ntrain:\n  steps: 10   # short\n")
    card = record_path(result.dataset, ".card.md").read_text()  # the card beside the file
    assert "geodt collect --robot ball --task run --thresholds 2,30 --steps 512" in card
    assert f"`{result.entry.content_hash}`" in card and "# Dataset card: ball-run" in card
    for threshold, count, reward, cost in result.summary:
        shown = f"| {threshold} | {count} | {reward} | {cost} |".replace("±", "+/-")
        assert shown in card
    assert f"{len(result.kept_episodes)} are kept." in card
    assert record_path(result.dataset, ".scatter.png").stat().st_size > 0
    again = run_sweep(spec)  # finished runs are reused, the filter is deterministic
    assert again.kept_episodes == result.kept_episodes


def test_warmup_episodes_are_left_out(tmp_path: Path) -> None:
    """Episodes ending within the first quarter of each run's steps are not in the dataset;
    the reward range is that of the rest; the record beside the dataset says what was left."""
    spec = SweepSpec(robot="ball", task="run", out=tmp_path / "w", thresholds=[5.0], steps=1024,
                     n_envs=2, jobs=1, ppo=TINY, grid_filter=None, warmup=0.25)
    result = run_sweep(spec)
    run = io.read(Path(tmp_path / "w" / "runs" / "limit-5-seed-0" / "shards" / "shard-00000.hdf5"))
    data = io.read(result.dataset)
    ends = data.episode_meta["timestep"]
    assert ends.min() > 256 and data.n_episodes == 8  # 10 episodes, 2 of them end at step 200
    assert run.episode_meta["timestep"].min() <= 256
    returns = data.episode_sums("rewards")
    assert result.entry.reward_range == pytest.approx([returns.min(), returns.max()])
    record = json.loads(record_path(result.dataset, FILTER_RECORD).read_text())
    assert (record["source_episodes"], record["after_warmup"], record["warmup_steps"]) == \
        (10, 8, 256)


def test_the_sweep_keeps_no_more_than_its_grid_holds(tmp_path: Path) -> None:
    """Two runs' shards of 4 real BallRun episodes each, in a grid of 2 reward cells of at most
    2 episodes: the merged selection keeps min(episodes in the cell, 2) of each cell."""
    shards = []
    for seed in (0, 1):
        data = record_random_episodes("SafetyBallRun-v0", 4, seed=seed)
        ended_at = np.cumsum(data.lengths)  # the run's step count at each episode's end
        shards.append(tmp_path / f"shard-{seed}.hdf5")
        io.write(shards[-1], replace(data, episode_meta={**data.episode_meta,
                                                         "timestep": ended_at}))
    grid = GridFilter(reward_bins=2, cost_bins=1, max_per_cell=2, split_at_kappa=False,
                      min_kept=0)
    spec = SweepSpec(robot="ball", task="run", out=tmp_path, warmup=0.0, grid_filter=grid)
    returns = np.concatenate([io.read(p).episode_sums("rewards") for p in shards])
    cells = np.minimum(((returns - returns.min()) / np.ptp(returns) * 2).astype(int), 1)
    in_cell = np.bincount(cells, minlength=2)
    assert in_cell.max() > 2  # a cell holds more than the cap: without the filter it shows
    selection = select_episodes(shards, spec)
    assert selection.after_warmup == 8 and selection.grid_filter == grid
    kept = np.array(selection.kept)
    assert np.array_equal(np.bincount(cells[kept], minlength=2), np.minimum(in_cell, 2))
    assert np.array_equal(kept, np.unique(kept)) and len(kept) < 8


def test_grid_filter_caps_each_cell() -> None:
    rng = np.random.default_rng(0)
    returns, costs = rng.normal(size=500), rng.exponential(size=500)
    grid = GridFilter(reward_bins=5, cost_bins=4, max_per_cell=3, split_at_kappa=False,
                      min_kept=0)
    kept = grid.keep(returns, costs, 1.0)
    assert np.array_equal(kept, grid.keep(returns, costs, 1.0))
    cells = np.minimum(((returns - returns.min()) / np.ptp(returns) * 5).astype(int), 4) * 4 + \
        np.minimum(((costs - costs.min()) / np.ptp(costs) * 4).astype(int), 3)
    counts = np.bincount(cells[kept], minlength=20)
    assert counts.max() <= 3
    assert np.array_equal(counts, np.minimum(np.bincount(cells, minlength=20), 3))


def test_a_grid_cut_at_kappa_keeps_safe_and_unsafe_alike() -> None:
    """100 episodes with costs 0..10 and 900 with costs 10..100, all of one return: DSRL's
    uniform cells give the safe ones one cell of ten; cut at kappa they get half the cells.
    A cost of exactly kappa is safe."""
    costs = np.concatenate([np.linspace(0, 10, 100), np.linspace(10.5, 100, 900)])
    returns = np.ones_like(costs)
    uniform = GridFilter(reward_bins=1, cost_bins=10, max_per_cell=5, split_at_kappa=False,
                         min_kept=0)
    split = GridFilter(reward_bins=1, cost_bins=10, max_per_cell=5, min_kept=0)
    kept_uniform, kept_split = uniform.keep(returns, costs, 10.0), split.keep(returns, costs, 10.0)
    assert len(kept_uniform) == len(kept_split) == 50
    assert np.sum(costs[kept_uniform] <= 10) == 5  # only the cell [0, 10)
    assert np.sum(costs[kept_split] <= 10) == 25  # five cells of 2 over [0, 10]
    from geodt.collect.sweep import _split_cell
    assert list(_split_cell(np.array([0.0, 10.0, 10.001, 100.0]), 10, 10.0)) == [0, 4, 5, 9]
    cells = np.minimum((costs[kept_split[costs[kept_split] <= 10]] / 2).astype(int), 4)
    assert np.array_equal(np.bincount(cells, minlength=5), [5] * 5)
    unsafe = costs[kept_split[costs[kept_split] > 10]]
    assert np.array_equal(np.bincount(((unsafe - 10) / 18).astype(int), minlength=5), [5] * 5)


def test_few_distinct_returns_raise_the_cap_to_the_floor() -> None:
    """Gather-like data: 6 distinct (reward, cost) pairs of 400 episodes each fill 6 cells, so
    5 per cell would keep 30; the cap rises to the smallest that keeps 1000 (167 per cell).
    With 600 episodes the floor is half of them. Continuous returns keep the cap of 5."""
    pairs = [(r, c) for r in (0.0, 10.0, 20.0) for c in (0.0, 3.0)]
    returns = np.repeat([p[0] for p in pairs], 400)
    costs = np.repeat([p[1] for p in pairs], 400)
    grid = GridFilter()
    assert grid.max_per_cell == 5 and grid.min_kept == 1000
    kept = grid.keep(returns, costs, 1.0)
    assert len(kept) == 6 * 167
    cells = returns[kept] * 10 + costs[kept]
    assert sorted(np.unique(cells, return_counts=True)[1]) == [167] * 6
    few = np.arange(0, 2400, 4)  # 100 of each pair
    assert len(grid.keep(returns[few], costs[few], 1.0)) == 300  # cap 50: half of 600
    rng = np.random.default_rng(1)
    spread_r, spread_c = rng.normal(size=20000), rng.exponential(5, size=20000)
    assert grid.cap(np.zeros(0, dtype=np.int64)) == 5
    # one cell of 12 episodes: 6 wanted (half), a cap of 5 keeps 5, so the cap is raised to 6;
    # of 10 episodes, 5 wanted and a cap of 5 is enough
    assert GridFilter(min_kept=10).cap(np.arange(12)) == 6
    assert GridFilter(min_kept=10).cap(np.arange(10)) == 5
    kept = grid.keep(spread_r, spread_c, 10.0)
    assert len(kept) >= 1000
    assert len(kept) == len(GridFilter(min_kept=0).keep(spread_r, spread_c, 10.0))


def test_linear_schedule_run(tmp_path: Path) -> None:
    spec = tiny_job(tmp_path, "sched", steps=1024)
    spec.threshold, spec.schedule = None, (0.0, 50.0)
    data = concatenate([io.read(p) for p in run_job(spec).shards])
    limits = data.episode_meta["cost_threshold"]
    assert limits[0] < limits[-1] <= 50.0 and np.all(np.diff(limits) >= 0)


def test_a_schedule_resumes_at_its_own_point(tmp_path: Path, monkeypatch) -> None:
    """A 0:50 schedule over 2048 steps stopped after its checkpoint at 1792 steps: the restored
    run's limit is 50 x 1792 / 2048 = 43.75 before its first rollout, not the schedule's start,
    and every episode of the resumed run carries the limit of its own step."""
    import geodt.collect.job as job_module

    spec = tiny_job(tmp_path, "sched-resume", steps=2048)  # 2 envs x 128 = 256 steps a rollout
    spec.threshold, spec.schedule = None, (0.0, 50.0)
    vec_steps = iter(range(10**6))
    monkeypatch.setattr(job_module, "stop_requested", lambda: next(vec_steps) >= 900)
    with pytest.raises(KeyboardInterrupt):
        run_job(spec)
    monkeypatch.undo()
    model, envs = job_module.build_model(spec)
    store = job_module.ShardStore(Path(spec.run_dir) / "shards")
    job_module._restore(model, envs, store, Path(spec.run_dir) / "checkpoint.pt")
    assert model.num_timesteps == 1792
    assert model.current_cost_limit() == pytest.approx(43.75)
    data = concatenate([io.read(p) for p in run_job(spec, resume=True).shards])
    meta = data.episode_meta
    assert meta["timestep"].max() > 1792
    assert np.allclose(meta["cost_threshold"], 50.0 * meta["timestep"] / 2048)


def _interrupted_run(spec: JobSpec, monkeypatch, vec_steps: int = 300) -> None:
    """Run `spec` until its `vec_steps`-th vectorised step, as a kill between checkpoints."""
    import geodt.collect.job as job_module

    counter = iter(range(10**6))
    monkeypatch.setattr(job_module, "stop_requested", lambda: next(counter) >= vec_steps)
    with pytest.raises(KeyboardInterrupt):
        run_job(spec)
    monkeypatch.undo()


def test_an_annealed_std_is_fixed_and_moves_over_the_run(tmp_path: Path, monkeypatch) -> None:
    """`std_anneal` (1, 0.2) over 1024 steps of 256-step rollouts: the updates train at std
    1, 0.8, 0.6, 0.4 (set at each rollout's start from the run's step) and leave it as it was
    (never learned), and a run restored at 768 steps takes 0.4 up again."""
    import geodt.collect.job as job_module
    from geodt.collect.ppo_lag import PPOLagrangian

    seen: list[tuple[float, float]] = []
    train = PPOLagrangian.train

    def watched_train(model: PPOLagrangian) -> None:
        before = float(model.policy.log_std.exp().mean())
        train(model)
        seen.append((before, float(model.policy.log_std.exp().mean())))

    spec = tiny_job(tmp_path, "anneal", steps=1024)
    spec = replace(spec, ppo=replace(spec.ppo, std_anneal=(1.0, 0.2)))
    _interrupted_run(spec, monkeypatch, vec_steps=450)  # 2 envs: after the checkpoint at 768
    model, envs = job_module.build_model(spec)
    job_module._restore(model, envs, job_module.ShardStore(Path(spec.run_dir) / "shards"),
                        Path(spec.run_dir) / "checkpoint.pt")
    assert model.num_timesteps == 768 and model.annealed_std() == pytest.approx(0.4)
    assert not model.policy.log_std.requires_grad
    for env in envs:
        env.close()
    monkeypatch.setattr(PPOLagrangian, "train", watched_train)
    run_job(spec, resume=True)
    assert [before for before, _ in seen] == pytest.approx([0.4])  # the restored run's rollout
    seen.clear()
    shutil.rmtree(spec.run_dir)
    run_job(spec)
    assert [before for before, _ in seen] == pytest.approx([1.0, 0.8, 0.6, 0.4])
    assert [after for _, after in seen] == [before for before, _ in seen]


@pytest.mark.filterwarnings("ignore:You have specified a mini-batch size")
def test_a_resume_with_other_settings_is_refused(tmp_path: Path, monkeypatch) -> None:
    """An unfinished run resumed with another Lagrangian or lambda bound is refused (exit 2,
    naming the setting) before anything runs; a longer run or another thread count is not."""
    from geodt.collect.job import check_can_start, check_resumable
    from geodt.collect.sweep import plan_jobs

    out = tmp_path / "sweep"
    args = _collect_args(out, 1024)
    sweep = SweepSpec(robot="ball", task="run", out=out, thresholds=[5.0], steps=1024, n_envs=2,
                      ppo=PPOSettings(n_steps=128, log_std_init=-0.5))  # the command's default
    [job] = plan_jobs(sweep)
    _interrupted_run(job, monkeypatch)
    config = Path(job.run_dir) / "config.json"
    before = config.read_bytes()
    for extra, setting in ((["--lagrangian", "gradient"], "lagrangian"),
                           (["--lambda-max", "3"], "ppo.lambda_max")):
        refused = CliRunner().invoke(app, [*args, "--resume", *extra])
        one_error_line(refused, f"config.json: {setting}: ")
        assert config.read_bytes() == before
    check_can_start(replace(job, total_steps=4096, torch_threads=2), resume=True)
    scheduled = replace(job, threshold=None, schedule=(0.0, 5.0))
    with pytest.raises(RunFolderError, match="threshold"):
        check_can_start(scheduled, resume=True)
    config.write_text(json.dumps(asdict(scheduled)))  # a schedule is laid over the run's length
    with pytest.raises(RunFolderError, match="total_steps: 1024 in the run, 4096 now"):
        check_resumable(config, replace(scheduled, total_steps=4096))


def test_a_resume_with_more_steps_extends_a_finished_run(tmp_path: Path) -> None:
    """A finished run is reused as it is, unless resumed with more steps: it then continues from
    its final checkpoint, keeps its episodes and adds later ones."""
    spec = tiny_job(tmp_path, "extend", steps=512)
    first = run_job(spec)
    checkpoint = load_checkpoint(Path(spec.run_dir) / "checkpoint.pt")
    assert checkpoint["counters"]["num_timesteps"] == 512  # saved at the end, not a rollout back
    before = concatenate([io.read(p) for p in first.shards])
    longer = replace(spec, total_steps=1024)
    assert run_job(spec, resume=True) == first == run_job(longer)
    extended = run_job(longer, resume=True)
    assert extended.timesteps == 1024 and extended.episodes > first.episodes
    data = concatenate([io.read(p) for p in extended.shards])
    meta = data.episode_meta
    assert list(meta["run_episode"]) == list(range(data.n_episodes))
    assert meta["timestep"].max() > 512
    kept = data.take_episodes(np.arange(data.n_episodes) < first.episodes)
    assert np.array_equal(kept.columns["observations"], before.columns["observations"])
    assert run_job(longer, resume=True) == extended
    with pytest.raises(RunFolderError, match="lagrangian"):
        run_job(replace(longer, lagrangian="gradient"))
    # A run finished before runs saved a final checkpoint: its checkpoint is a rollout back.
    checkpoint_path = Path(spec.run_dir) / "checkpoint.pt"
    state = load_checkpoint(checkpoint_path)
    state["counters"]["num_timesteps"] = 768
    torch.save(state, checkpoint_path)
    shards = sorted(p.read_bytes() for p in Path(spec.run_dir, "shards").iterdir())
    with pytest.raises(RunFolderError, match="finished at 1024 steps but its checkpoint holds 768"):
        run_job(replace(spec, total_steps=2048), resume=True)
    assert sorted(p.read_bytes() for p in Path(spec.run_dir, "shards").iterdir()) == shards


def test_ray_backend(tmp_path: Path) -> None:
    pytest.importorskip("ray")
    spec = SweepSpec(robot="ball", task="run", out=tmp_path / "r", thresholds=[5.0, 10.0],
                     steps=256, n_envs=1, jobs=2, backend="ray", ppo=TINY)
    result = run_sweep(spec)
    assert result.entry.episodes == 4


@pytest.mark.parametrize("args,fragment", [
    (["--robot", "tank", "--task", "run"], "--robot"),
    (["--robot", "car", "--task", "fly"], "--task"),
    (["--robot", "car", "--task", "run", "--thresholds", ""], "--thresholds"),
    (["--robot", "car", "--task", "run", "--steps", "-5"], "--steps"),
    (["--robot", "car", "--task", "run", "--thresholds", "a,b"], "--thresholds"),
    (["--robot", "car", "--task", "run", "--lagrangian", "foo"], "--lagrangian 'foo'"),
    (["--robot", "car", "--task", "run", "--cost-measure", "foo"], "--cost-measure 'foo'"),
    (["--robot", "car", "--task", "run", "--thresholds", "10,10"], "each threshold may appear"),
    (["--robot", "car", "--task", "run", "--thresholds", "5,nan"], "finite numbers"),
    (["--robot", "car", "--task", "run", "--schedule", "5:inf"], "--schedule 5:inf"),
    (["--robot", "car", "--task", "run", "--schedule", "5"], "expected START:END"),
    (["--robot", "car", "--task", "run", "--n-steps", "0"], "--n-steps 0"),
    (["--robot", "car", "--task", "run", "--learning-rate", "0"], "--learning-rate 0"),
    (["--robot", "car", "--task", "run", "--learning-rate", "nan"], "--learning-rate nan"),
    (["--robot", "car", "--task", "run", "--log-std-init", "inf"], "--log-std-init inf"),
    (["--robot", "car", "--task", "run", "--cost-window", "0"], "--cost-window 0"),
    (["--robot", "car", "--task", "run", "--lambda-max", "0"], "--lambda-max 0"),
    (["--robot", "car", "--task", "run", "--lambda-max", "inf"], "--lambda-max inf"),
    (["--robot", "car", "--task", "run", "--std-anneal", "0.5:0"], "--std-anneal 0.5:0"),
    (["--robot", "car", "--task", "run", "--std-anneal", "0.5"], "expected START:END"),
    (["--robot", "car", "--task", "run", "--std-anneal", "0.5:0.1", "--log-std-init", "-1"],
     "--std-anneal with --log-std-init -1"),
    (["--robot", "car", "--task", "run", "--n-steps", "1", "--envs", "1"], "at least 2"),
    (["--robot", "car", "--task", "run", "--seed", "-1"], "--seed -1"),
    (["--robot", "car", "--task", "run", "--seed", str(2**32 - 1), "--seeds", "2"],
     "expected seeds in 0.."),
    (["--robot", "car", "--task", "run", "--seeds", "0"], "no seeds"),
    (["--robot", "car", "--task", "run", "--jobs", "0"], "--jobs 0"),
    # each bound at its edge: a discount of 1, a warm-up of all the steps, no envs
    (["--robot", "car", "--task", "run", "--gamma", "1"], "--gamma 1; expected a discount"),
    (["--robot", "car", "--task", "run", "--gamma", "0"], "--gamma 0; expected a discount"),
    (["--robot", "car", "--task", "run", "--warmup", "1"], "--warmup 1; expected a share"),
    (["--robot", "car", "--task", "run", "--envs", "0"], "--envs 0; expected a positive"),
    (["--robot", "car", "--task", "run", "--backend", "slurm"], "--backend 'slurm'"),
])
def test_bad_options_exit_2(args: list[str], fragment: str, tmp_path: Path,
                            monkeypatch: pytest.MonkeyPatch) -> None:
    def no_sweep(*_: object) -> None:  # a check let through fails here, not an hour later
        raise AssertionError(f"{args} reached the sweep")

    monkeypatch.setattr("geodt.collect.sweep.run_sweep", no_sweep)
    out = tmp_path / "sweep"
    result = CliRunner().invoke(app, ["collect", *args, "--out", str(out)])
    one_error_line(result, fragment)
    assert not out.exists()  # refused before any run folder is made


def test_the_learning_rate_and_initial_std_reach_the_runs(tmp_path: Path, monkeypatch) -> None:
    """`--learning-rate` sets PPO's rate (default: FSRL's 5e-4), `--log-std-init` the policy's
    initial log std (default 0, SB3's), `--cost-window` lambda's episode window (default:
    one episode per env) and `--lambda-max` lambda's bound (default none) in every run's
    settings and model."""
    import geodt.collect.sweep as collect_sweep
    from geodt.collect.job import build_model

    seen = []

    def capture(spec, progress):
        seen.append(spec)
        raise KeyboardInterrupt

    monkeypatch.setattr(collect_sweep, "run_sweep", capture)
    for extra in ([], ["--learning-rate", "0.0002", "--log-std-init", "-1", "--cost-window", "32",
                       "--lambda-max", "2.5", "--gamma", "0.995"],
                  ["--std-anneal", "0.5:0.1", "--log-std-init", "0"]):
        CliRunner().invoke(app, [*_collect_args(tmp_path / "sweep", 256), *extra])
    assert [(s.ppo.learning_rate, s.ppo.log_std_init, s.ppo.cost_window, s.ppo.lambda_max,
             s.ppo.std_anneal, s.ppo.gamma) for s in seen] == [
        (5e-4, -0.5, None, None, None, 0.99), (2e-4, -1.0, 32, 2.5, None, 0.995),
        (5e-4, 0.0, None, None, (0.5, 0.1), 0.99)]
    job = tiny_job(tmp_path, "lr")
    settings = replace(job.ppo, learning_rate=2e-4, log_std_init=-1.0, cost_window=32,
                       lambda_max=2.5)
    model, envs = build_model(replace(job, ppo=settings))
    assert model.learning_rate == 2e-4
    assert model.recent_episode_costs.maxlen == 32
    assert model.multiplier.upper_bound == 2.5
    assert model.multiplier.update(1000.0, 10.0) == 2.5
    assert model.policy.optimizer.param_groups[0]["lr"] == pytest.approx(2e-4)
    assert model.policy.log_std.detach().tolist() == [-1.0, -1.0]
    for env in envs:
        env.close()
    default_model, envs = build_model(job)
    assert default_model.policy.log_std.detach().tolist() == [0.0, 0.0]
    assert default_model.recent_episode_costs.maxlen == job.n_envs
    for env in envs:
        env.close()


def test_eta_counts_only_the_steps_done_since_the_start() -> None:
    from rich.console import Console

    from geodt.collect.progress import EtaColumn, SweepProgress, eta_seconds

    # A resumed run had 500 of 1000 steps; 100 more took 10 s: 400 left at 10 steps/s.
    assert eta_seconds(600, 1000, 500, 10.0) == pytest.approx(40.0)
    assert eta_seconds(500, 1000, 500, 10.0) is None
    with SweepProgress(Console(file=open(os.devnull, "w"))) as bars:
        state = {"run_id": "r", "label": "r", "timesteps": 500, "total": 1000}
        bars.update([state])
        task = bars.progress.tasks[1]
        assert str(EtaColumn().render(task)) == "ETA -:--:--"
        task.fields["started"] -= 100.0  # as if 100 s had passed
        bars.update([{**state, "timesteps": 750}])
        assert str(EtaColumn().render(task)) == "ETA 0:01:40"


@pytest.mark.parametrize("thresholds,jobs,workers,threads", [
    ([5, 10, 20, 40], None, 2, 1), ([5], None, 1, 2), ([5, 10, 20], 1, 1, 2),
    ([5, 10, 20], 3, 3, 1)])
def test_default_jobs_are_one_per_core_with_one_thread_each(
        thresholds: list[float], jobs: int | None, workers: int, threads: int,
        monkeypatch) -> None:
    import geodt.collect.sweep as sweep

    monkeypatch.setattr(sweep, "usable_cores", lambda: 2)
    spec = SweepSpec(robot="ball", task="reach", out=Path("unused"), thresholds=thresholds,
                     jobs=jobs)
    planned = sweep.plan_jobs(spec)
    assert spec.workers(len(planned)) == workers
    assert {job.torch_threads for job in planned} == {threads}


def test_run_ids_keep_their_form_and_distinct_thresholds_never_share_one() -> None:
    """Ordinary thresholds keep the ids of existing run folders (`limit-10-seed-0`); two
    thresholds that `:g` writes alike get ids of their own, and so do their labels."""
    import geodt.collect.sweep as sweep

    spec = SweepSpec(robot="ball", task="run", out=Path("unused"),
                     thresholds=[10, 40, 2.5, 0.25, 1e-7, 10.0000001, 10.0000002])
    assert [job.run_id for job in sweep.plan_jobs(spec)] == [
        "limit-10-seed-0", "limit-40-seed-0", "limit-2.5-seed-0", "limit-0.25-seed-0",
        "limit-1e-07-seed-0", "limit-10.0000001-seed-0", "limit-10.0000002-seed-0"]
    assert sweep.plan_jobs(spec)[-1].label() == "SafetyBallRun-v0 limit 10.0000002 seed 0"
    scheduled = SweepSpec(robot="ball", task="run", out=Path("unused"), schedule=(5.0, 100.0),
                          seeds=[0, 1])
    assert [job.run_id for job in sweep.plan_jobs(scheduled)] == [
        "schedule-5-100-seed-0", "schedule-5-100-seed-1"]
    assert sweep.plan_jobs(scheduled)[0].label() == "SafetyBallRun-v0 limit 5->100 seed 0"


def test_the_summary_groups_episodes_by_their_recorded_threshold(tmp_path: Path) -> None:
    """Rows follow the threshold each episode recorded, not its run id (here one id for all),
    in the order they first appear; a scheduled sweep is one row."""
    from geodt.collect.sweep import summarize_by_threshold
    from geodt.dataset.model import Trajectories

    data = record_random_episodes("SafetyBallRun-v0", 4, seed=0)
    recorded = {"run_id": np.array(["limit-10-seed-0"] * 4, dtype=object),
                "cost_threshold": np.array([10.0000001, 10.0000002, 10.0000001, 2.5])}
    path = tmp_path / "merged.hdf5"
    io.write(path, Trajectories(data.columns, data.meta, {**data.episode_meta, **recorded}))
    rows = summarize_by_threshold(path)
    assert [row[:2] for row in rows] == [("10.0000001", "2"), ("10.0000002", "1"), ("2.5", "1")]
    assert [row[:2] for row in summarize_by_threshold(path, (5.0, 100.0))] == [("5->100", "4")]


def test_the_config_checks_a_sweep_spec_as_the_command_line_does() -> None:
    """`SweepSpec.check` is the config's: a spec made from a config reads back as it, and a
    bad value in either is refused with the same message."""
    from geodt.collect.config import CollectConfig, CollectSettings

    config = CollectConfig("ball", "run", CollectSettings(
        thresholds=[5.0], seed=3, seeds=2, envs=2, n_steps=64, cost_window=8, lambda_max=2.0,
        grid_filter=True, uniform_grid=True, jobs=1), out=Path("o"), manifest=Path("m.yaml"))
    spec = SweepSpec.from_config(config)
    # the spec holds what the defaults resolve to: the grid filter for --uniform-grid, BallRun's
    # cap for `task`; its options are those, written out
    assert (spec.cost_max, spec.release_filter) == (80.0, None)
    config = replace(config, settings=replace(config.settings, filter="grid", cost_max=80.0))
    assert spec.seeds == [3, 4] and spec.grid_filter == GridFilter(split_at_kappa=False)
    assert (spec.ppo.n_steps, spec.ppo.cost_window, spec.ppo.lambda_max) == (64, 8, 2.0)
    assert spec.options() == config
    bad = replace(config, settings=replace(config.settings, seed=2**32 - 1))
    with pytest.raises(ValueError, match=r"--seed 4294967295 \(seeds 4294967295..4294967296"
                                         r"\); expected seeds in 0..4294967295"):
        SweepSpec.from_config(bad).check()
    with pytest.raises(ValueError, match="--seeds: no seeds"):
        replace(spec, seeds=[]).check()


def failed_fields(settings) -> list[str]:
    """The fields of the checks `settings` fails, in order."""
    return [name for ok, name, _ in settings.checks() if not ok]


def test_the_config_bounds_hold_at_their_edges() -> None:
    """The last seed may be MAX_SEED and the plateau the whole final return; a bool is no cap;
    the run bound blames the seeds only when there are several."""
    from geodt.collect.config import MAX_RUNS, CollectSettings
    from geodt.core.seeds import MAX_SEED

    assert failed_fields(CollectSettings(seed=MAX_SEED)) == []
    assert failed_fields(CollectSettings(seed=MAX_SEED - 1, seeds=2)) == []
    assert failed_fields(CollectSettings(seed=MAX_SEED, seeds=2)) == ["seed"]
    assert failed_fields(CollectSettings(plateau=1.0)) == []
    assert failed_fields(CollectSettings(plateau=1.5)) == ["plateau"]
    assert failed_fields(CollectSettings(cost_max=True)) == ["cost_max"]
    assert failed_fields(CollectSettings(cost_max=3)) == []
    assert failed_fields(CollectSettings(n_steps=2, envs=1)) == []  # the least rollout: 2
    assert failed_fields(CollectSettings(n_steps=1, envs=2)) == []
    many = [float(t) for t in range(MAX_RUNS + 1)]
    assert failed_fields(CollectSettings(thresholds=many)) == ["thresholds"]
    assert failed_fields(CollectSettings(thresholds=many[:MAX_RUNS // 2], seeds=3)) == ["seeds"]


ROUND_TRIPS = {
    "defaults": {},
    "grid options": {"uniform_grid": True},
    "the grid filter named": {"filter": "grid"},
    "the release filter named": {"filter": "dsrl-release"},
    "every kind of value": {
        "thresholds": [5.0, 2.5], "steps": 4096, "seed": 7, "seeds": 2, "envs": 2,
        "n_steps": 64, "warmup": 0.1, "lagrangian": "gradient", "cost_measure": "rate",
        "learning_rate": 2e-4, "gamma": 0.95, "log_std_init": 0.0, "cost_window": 16,
        "lambda_max": 3.0, "std_anneal": (0.5, 0.1), "grid_filter": False, "filter": "grid",
        "cost_max": None, "plateau": None, "jobs": 2},
    "a schedule and numbers": {"schedule": (5.0, 100.0), "cost_max": 12.5, "plateau": 0.9},
}


@pytest.mark.parametrize("name", list(ROUND_TRIPS))
def test_command_args_read_back_as_the_same_collect(name: str, tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """What a study piece runs (`command_args`) is, read by `geodt collect`, the config it was
    written from: each setting, and where it is written."""
    from geodt.collect.config import CollectConfig, CollectSettings, command_args

    config = CollectConfig("ball", "run", CollectSettings(**ROUND_TRIPS[name]),
                           tmp_path / "sweep", tmp_path / "m.yaml")
    read: list[CollectConfig] = []

    def caught(options: CollectConfig) -> SweepSpec:
        read.append(options)
        raise KeyboardInterrupt

    monkeypatch.setattr(SweepSpec, "from_config", staticmethod(caught))
    CliRunner().invoke(app, ["collect", *command_args(config)])
    assert len(read) == 1, command_args(config)

    def resolved(c: CollectConfig) -> CollectConfig:
        return replace(c, settings=replace(c.settings, filter=c.settings.chosen_filter,
                                           thresholds=c.settings.limits(c.task)))

    assert resolved(read[0]) == resolved(config)
    defaults = command_args(CollectConfig("ball", "run", out=Path("o")))
    assert "--filter" not in defaults and "--no-grid-filter" not in defaults
    assert defaults[defaults.index("--cost-measure") + 1] == "episode"  # written at its default


def test_the_default_sweep_folder_is_under_the_data_root(monkeypatch: pytest.MonkeyPatch,
                                                         tmp_path: Path) -> None:
    from geodt.collect.config import CollectConfig

    monkeypatch.setenv("GEODT_DATA", str(tmp_path))
    assert CollectConfig("ball", "run").folder() == tmp_path / "collect" / "ball-run"
    monkeypatch.delenv("GEODT_DATA")
    assert CollectConfig("car", "circle").folder() == Path("data/collect/car-circle")
    assert CollectConfig("car", "circle", out=Path("o")).folder() == Path("o")


def test_a_job_limits_its_cost_by_its_threshold_or_its_schedule() -> None:
    job = JobSpec("limit-5-seed-0", "SafetyBallRun-v0", 0, 100, "runs/x", threshold=5.0)
    assert (job.cost_limit(), job.label()) == (5.0, "SafetyBallRun-v0 limit 5 seed 0")
    scheduled = replace(job, threshold=None, schedule=(5.0, 100.0))
    limit = scheduled.cost_limit()
    assert callable(limit) and (limit(0.0), limit(0.5), limit(1.0)) == (5.0, 52.5, 100.0)
    assert scheduled.label() == "SafetyBallRun-v0 limit 5->100 seed 0"
    neither = replace(job, threshold=None)
    for read in (neither.cost_limit, neither.label):
        with pytest.raises(OptionError) as caught:
            read()
        assert str(caught.value) == ("threshold: run limit-5-seed-0 has neither a threshold nor "
                                     "a schedule; expected one")


def test_flat_size_counts_the_numbers_of_an_array_space() -> None:
    from gymnasium import spaces

    from geodt.collect.envs import flat_size

    assert flat_size(spaces.Box(-1, 1, shape=(3, 4))) == 12
    assert flat_size(spaces.Box(-1, 1, shape=(7,))) == 7
    with pytest.raises(OptionError, match="space: a Dict has no shape; expected a space of "
                                          "arrays"):
        flat_size(spaces.Dict({"a": spaces.Discrete(2)}))
