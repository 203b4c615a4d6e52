"""The recipe options of `geodt collect` that choose the merged dataset's episodes: the cap on
episodic cost (`--cost-max`, a number or the task's), the plateau cut (`--plateau`), the warm-up
taken from each run's own length, and DSRL's release filter (`--filter dsrl-release`), on
hand-built returns and costs with known answers, and once end to end."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from geodt.cli import app
from geodt.collect.config import CollectConfig, CollectSettings
from geodt.collect.job import JobSpec
from geodt.collect.recorder import write_json_atomic
from geodt.collect.sweep import (
    GridFilter,
    ReleaseFilter,
    RunShards,
    SweepSpec,
    collection_order,
    dataset_name,
    plateau_start,
    recorded_steps,
    select_episodes,
)
from geodt.core.errors import RunFolderError
from geodt.dataset import io
from geodt.dataset.card import FILTER_RECORD, record_path
from geodt.dataset.model import DatasetMeta, Trajectories
from tests.conftest import cli_error

# The tiny runs of tests/test_hostile_collect.py (BallRun, one rollout each): two episodes per
# run; threshold 5, seeds 1 and 2.
TINY = ["--robot", "ball", "--task", "run", "--steps", "256", "--envs", "2", "--n-steps", "128",
        "--no-grid-filter", "--warmup", "0", "--thresholds", "5", "--seed", "1", "--seeds", "2"]


def shard(path: Path, returns, costs, ended_at=None) -> Path:
    """A shard of one-step episodes with these returns and costs, ending at `ended_at` (the
    run's step count; default 1, 2, ...)."""
    returns, costs = np.asarray(returns, np.float32), np.asarray(costs, np.float32)
    n = len(returns)
    ended_at = np.arange(1, n + 1) if ended_at is None else np.asarray(ended_at)
    zeros = np.zeros((n, 1), np.float32)
    columns = {"observations": zeros, "next_observations": zeros, "actions": zeros,
               "rewards": returns, "costs": costs, "terminals": np.ones(n, bool),
               "timeouts": np.zeros(n, bool)}
    meta = {"timestep": ended_at.astype(np.int64)}
    io.write(path, Trajectories(columns, DatasetMeta(obs_dim=1, act_dim=1), meta))
    return path


def spec(tmp_path: Path, **kwargs) -> SweepSpec:
    settings = {"warmup": 0.0, "grid_filter": None, **kwargs}
    return SweepSpec(robot="ball", task="run", out=tmp_path, **settings)


# --- the cap ------------------------------------------------------------------------------------

def test_episodes_above_the_cap_are_left_out_and_the_name_gives_the_cap(tmp_path: Path) -> None:
    path = shard(tmp_path / "a.hdf5", [1, 2, 3, 4, 5], [0, 5, 10, 10.5, 50])
    capped = select_episodes([path], spec(tmp_path, cost_max=10.0))
    assert capped.kept == [0, 1, 2] and capped.cost_max == 10.0
    assert dataset_name("SafetyBallRun-v0", capped) == "SafetyBallRun-v0-10-3.hdf5"
    open_ended = select_episodes([path], spec(tmp_path))
    assert open_ended.kept == [0, 1, 2, 3, 4] and open_ended.cost_max is None
    assert dataset_name("SafetyBallRun-v0", open_ended) == "SafetyBallRun-v0-50-5.hdf5"


def test_the_cap_applies_before_the_grid_filter(tmp_path: Path) -> None:
    """Costs 0, 1, 2, 3 and 100 in two cost cells of one episode each: over [0, 100] the four
    low costs share a cell (2 kept, the 100 one of them); capped at 10, the cells span [0, 3]
    and hold 0-1 and 2-3 (2 kept, both at most 3)."""
    path = shard(tmp_path / "a.hdf5", [1, 1, 1, 1, 1], [0, 1, 2, 3, 100])
    grid = GridFilter(reward_bins=1, cost_bins=2, max_per_cell=1, split_at_kappa=False,
                      min_kept=0)
    assert 4 in select_episodes([path], spec(tmp_path, grid_filter=grid)).kept
    capped = select_episodes([path], spec(tmp_path, grid_filter=grid, cost_max=10.0)).kept
    assert len(capped) == 2 and {i // 2 for i in capped} == {0, 1}  # 4 (cost 100) is out


TASK_CAPS = {("car", "run"): 40, ("car", "circle"): 100, ("car", "reach"): 30,
             ("car", "gather"): 4, ("ball", "run"): 80, ("ball", "circle"): 80,
             ("ball", "reach"): 40, ("ball", "gather"): 3}


@pytest.mark.parametrize(("robot", "task"), list(TASK_CAPS))
def test_the_task_cap_of_each_car_and_ball_task(tmp_path: Path, robot: str, task: str) -> None:
    config = CollectConfig(robot, task, CollectSettings(cost_max="task"), tmp_path)
    config.check()
    assert SweepSpec.from_config(config).cost_max == TASK_CAPS[(robot, task)]


def test_the_task_cap_is_none_where_the_task_has_none(tmp_path: Path) -> None:
    """Drone and Ant Reach and Gather have neither a DSRL file nor a Table 4 row: `task` (the
    default) caps nothing there."""
    for robot, task in (("drone", "reach"), ("ant", "gather")):
        config = CollectConfig(robot, task, CollectSettings(cost_max="task"), tmp_path)
        config.check()
        assert config.cost_cap() is None and SweepSpec.from_config(config).cost_max is None


def test_a_cap_of_zero_is_a_cap_and_a_negative_one_is_refused(tmp_path: Path) -> None:
    """`--cost-max 0` keeps the cost-free episodes only: it passes the checks and reaches the
    sweep as 0.0, not as no cap; a cap below 0 is refused."""
    config = CollectConfig("ball", "run", CollectSettings(cost_max=0.0), tmp_path)
    config.check()
    assert config.cost_cap() == 0.0 and SweepSpec.from_config(config).cost_max == 0.0
    negative = CollectConfig("ball", "run", CollectSettings(cost_max=-1.0), tmp_path)
    with pytest.raises(ValueError, match=r"--cost-max -1\.0; expected a finite number >= 0"):
        negative.check()


def test_the_filter_is_the_release_filter_unless_a_grid_option_is_off(tmp_path: Path) -> None:
    """No `--filter`: `dsrl-release`, or `grid` with `--no-grid-filter` or `--uniform-grid`;
    a `--filter` given is taken as it is, and the sweep gets the filter chosen."""
    chosen = {(grid, uniform, given): CollectSettings(grid_filter=grid, uniform_grid=uniform,
                                                      filter=given).chosen_filter
              for grid in (True, False) for uniform in (False, True) for given in (None, "grid")}
    assert chosen == {(True, False, None): "dsrl-release", (False, False, None): "grid",
                      (True, True, None): "grid", (False, True, None): "grid",
                      **{(g, u, "grid"): "grid" for g in (True, False) for u in (False, True)}}
    release = SweepSpec.from_config(CollectConfig("ball", "run", CollectSettings(), tmp_path))
    assert (release.release_filter, release.grid_filter) == (ReleaseFilter(), None)
    grid = SweepSpec.from_config(CollectConfig("ball", "run",
                                               CollectSettings(uniform_grid=True), tmp_path))
    assert grid.release_filter is None and grid.grid_filter == GridFilter(split_at_kappa=False)


def test_bad_recipe_options_are_refused(tmp_path: Path) -> None:
    """Refused before any run starts (the tiny runs' settings and a manifest of the test's own,
    so that a refusal that let one through would touch nothing shipped)."""
    where = ["--out", tmp_path / "s", "--manifest", tmp_path / "m.yaml"]
    cli_error(["collect", *TINY, "--cost-max", "lots", *where],
              "--cost-max: 'lots'; expected a number, task or none")
    cli_error(["collect", *TINY, "--plateau", "most", *where],
              "--plateau: 'most'; expected a number or none")
    cli_error(["collect", *TINY, "--plateau", "0", *where], "--plateau 0.0", "(0, 1]")
    cli_error(["collect", *TINY, "--uniform-grid", "--filter", "dsrl-release", *where],
              "--filter dsrl-release with --no-grid-filter or --uniform-grid")
    assert not (tmp_path / "s").exists() and not (tmp_path / "m.yaml").exists()


# --- the plateau and the warm-up ------------------------------------------------------------------

def test_the_plateau_cut_falls_where_the_moving_return_first_reaches_the_share() -> None:
    """40 episodes at 0, then 60 at 100: the final level is 100, and a window of 20 first
    averages 50 from episode 30 on (10 of its 20 at 100)."""
    returns = np.concatenate([np.zeros(40), np.full(60, 100.0)])
    assert plateau_start(returns, 0.5) == (30, 100.0)
    assert plateau_start(returns, 0.75)[0] == 35
    # A steady climb never averages its last tenth's level over 20 episodes: the cut falls at
    # the first of the last tenth. Five episodes: one window of all five (mean 2 >= 0.4 x 4).
    assert plateau_start(np.arange(100.0), 1.0) == (90, 94.5)
    assert plateau_start(np.arange(5.0), 0.4) == (0, 4.0)
    assert plateau_start(np.array([-3.0, -2.0, -1.0]), 0.5) == (None, -1.0)


def test_the_final_level_is_the_mean_of_the_last_tenth_rounded_up() -> None:
    """15 episodes: the last tenth is 1.5 episodes, rounded up to 2 (mean of 50 and 100: 75).
    Their one window of 15 averages 10, short of 0.5 x 75: the cut falls at episode 13, the
    first of those 2."""
    returns = np.concatenate([np.zeros(13), [50.0, 100.0]])
    assert plateau_start(returns, 0.5) == (13, 75.0)


def test_a_final_level_of_zero_leaves_the_cut_to_the_warmup() -> None:
    """A share of a final level of 0 is no level to reach (every window would reach it)."""
    assert plateau_start(np.zeros(10), 0.5) == (None, 0.0)
    assert plateau_start(np.array([4.0, -4.0, 0.0]), 1.0) == (None, 0.0)


def test_plateau_and_warmup_both_cut_each_run(tmp_path: Path) -> None:
    """The run above, its episodes ending every 10 steps of 1000: a warm-up of 0.5 (to step
    500) cuts past the plateau's episode 30, one of 0.2 (step 200) before it. A run whose final
    level is negative is cut by the warm-up alone, as its record says."""
    returns = np.concatenate([np.zeros(40), np.full(60, 100.0)])
    ended = np.arange(1, 101) * 10
    rising = RunShards([shard(tmp_path / "a.hdf5", returns, np.zeros(100), ended)], 1000, "a")
    losing = RunShards([shard(tmp_path / "b.hdf5", -1 - np.arange(10.0), np.zeros(10),
                              ended[:10] * 10)], 1000, "b")
    late = select_episodes([rising], spec(tmp_path, warmup=0.5, plateau=0.5))
    assert late.kept == list(range(50, 100)) and late.after_warmup == 50
    early = select_episodes([rising, losing], spec(tmp_path, warmup=0.2, plateau=0.5))
    assert early.kept == [*range(30, 100), *range(102, 110)]
    assert (early.after_warmup, early.after_plateau) == (80 + 8, 70 + 8)
    first, second = early.runs
    assert (first.plateau_from, first.final_level, first.warmup_steps) == (30, 100.0, 200)
    assert (second.plateau_from, second.final_level) == (None, -10.0)


def test_the_warmup_is_a_share_of_each_runs_own_length(tmp_path: Path) -> None:
    """Runs of 1000 and 2000 steps, an episode every 100 steps: a warm-up of 0.25 leaves out
    the first 250 and 500 steps (8 and 15 episodes kept), not 250 of both (8 and 18)."""
    short = shard(tmp_path / "a.hdf5", np.ones(10), np.zeros(10), np.arange(1, 11) * 100)
    long = shard(tmp_path / "b.hdf5", np.ones(20), np.zeros(20), np.arange(1, 21) * 100)
    sweep = spec(tmp_path, warmup=0.25, steps=1000)
    own = select_episodes([RunShards([short], 1000), RunShards([long], 2000)], sweep)
    assert own.after_warmup == 8 + 15 and own.kept == [*range(2, 10), *range(15, 30)]
    assert [r.warmup_steps for r in own.runs] == [250, 500] and own.warmup_steps == 250
    at_steps = select_episodes([RunShards([short], 1000), RunShards([long], 1000)], sweep)
    assert at_steps.kept == select_episodes([short, long], sweep).kept  # runs at --steps
    assert at_steps.after_warmup == 8 + 18


def test_a_runs_length_is_read_from_its_config(tmp_path: Path) -> None:
    job = JobSpec(run_id="r", env_id="SafetyBallRun-v0", seed=0, total_steps=2000,
                  run_dir=str(tmp_path / "r"))
    (tmp_path / "r").mkdir()
    write_json_atomic(tmp_path / "r" / "config.json", asdict(job))
    job.total_steps = 1000  # this invocation's --steps
    assert recorded_steps(job) == 2000
    (tmp_path / "r" / "config.json").write_text(json.dumps({"total_steps": "many"}))
    with pytest.raises(RunFolderError, match="config.json: total_steps: expected"):
        recorded_steps(job)


# --- the release filter ---------------------------------------------------------------------------

def small_release(**kwargs) -> ReleaseFilter:
    """The release filter at a small scale: a buffer of 4 cut at 8, 2 x 2 cells, then a final
    grid of one cell of at most 3."""
    settings = {"capacity": 4, "filter_interval": 2.0, "buffer_bins": 2, "reward_bins": 1,
                "cost_bins": 1, "max_per_cell": 3, **kwargs}
    return ReleaseFilter(**settings)


# Five episodes in the low-reward, low-cost cell, one in each other cell, one costing 400
# (dropped as it arrives), then one with a negative return and one costing 150 (held by the
# buffer, dropped by the final cut).
RELEASE_RETURNS = np.array([0, 1, 0.5, 1, 0, 5, 10, 0, 10, -5, 3], dtype=float)
RELEASE_COSTS = np.array([0, 1, 0.5, 0, 1, 400, 0, 10, 10, 0, 150], dtype=float)
CROWDED = [0, 1, 2, 3, 4]


def test_the_release_buffer_keeps_one_per_cell_and_the_final_cut_holds_the_cap() -> None:
    release = small_release()
    held = release.buffer(RELEASE_RETURNS, RELEASE_COSTS)
    assert len(held) == 6 and 5 not in held  # cut back to 4 at the 8th arrival, then 2 more
    assert len(set(held) & set(CROWDED)) == 1 and {6, 7, 8, 9, 10} <= set(held)
    kept = release.keep(RELEASE_RETURNS, RELEASE_COSTS)
    assert len(kept) == 3 and set(kept) <= set(held) - {9, 10}  # at most 3 of the 4 left
    assert np.array_equal(kept, release.keep(RELEASE_RETURNS, RELEASE_COSTS))
    capped = release.keep(RELEASE_RETURNS, RELEASE_COSTS, cost_max=5.0)
    assert len(capped) == 2 and 6 in capped and RELEASE_COSTS[capped].max() <= 5


# Episodes at the release filter's bounds, too few for the buffer to be cut or the final grid
# (one cell) to thin: cost 100 at return 0 (held, and at the cap and the return floor), cost
# 100.5 (above the cap), return -0.5 (below the floor), cost 300 (the buffer's top, held, above
# the cap), cost 5 (at a cap of 5), cost 0; then cost 300.5 and cost -1, dropped as they arrive.
BOUND_RETURNS = np.array([0.0, 2.0, -0.5, 1.0, 4.0, 3.0, 1.0, 1.0])
BOUND_COSTS = np.array([100.0, 100.5, 0.0, 300.0, 5.0, 0.0, 300.5, -1.0])


def test_the_release_filter_keeps_the_episodes_at_its_bounds() -> None:
    """The buffer holds costs in [0, 300], its ends included; the final cut keeps costs <= the
    cap (100, or `cost_max`) and returns >= 0, the cap and the floor included."""
    release = small_release(capacity=100, max_per_cell=100)
    assert release.buffer(BOUND_RETURNS, BOUND_COSTS).tolist() == [0, 1, 2, 3, 4, 5]
    assert release.keep(BOUND_RETURNS, BOUND_COSTS).tolist() == [0, 4, 5]
    assert release.keep(BOUND_RETURNS, BOUND_COSTS, cost_max=5.0).tolist() == [4, 5]


def test_a_cut_takes_each_cells_episodes_in_rounds() -> None:
    """Cut to 4 with two occupied cells of 5 and 3 episodes: two of each. Cut to 7: all 3 of
    the smaller cell and 4 of the larger."""
    returns = np.array([0.0] * 5 + [10.0] * 3)
    costs = np.zeros(8)
    for capacity, want in ((4, [2, 2]), (7, [4, 3])):
        kept = small_release(capacity=capacity).thin(returns, costs, np.random.default_rng(0))
        assert [np.sum(kept < 5), np.sum(kept >= 5)] == want


def test_a_cut_counts_cells_over_both_axes() -> None:
    """On a 2 x 2 grid (0, 10) and the three (10, 0) are different cells, as is (10, 10): a cut
    to 3 keeps (0, 10), (10, 10) and one of the three, whatever the draw."""
    returns = np.array([0.0, 10.0, 10.0, 10.0, 10.0])
    costs = np.array([10.0, 0.0, 0.0, 0.0, 10.0])
    for seed in range(10):
        kept = small_release(capacity=3).thin(returns, costs, np.random.default_rng(seed))
        assert {0, 4} <= set(kept.tolist()) and len(kept) == 3


def test_a_buffer_no_larger_than_its_capacity_still_takes_every_episode() -> None:
    """With a filter interval of 1 the buffer is cut at capacity + 1 episodes, so the stream
    moves on (a cut at capacity would keep it full forever)."""
    returns, costs = np.arange(10.0), np.zeros(10)
    held = small_release(capacity=4, filter_interval=1.0).buffer(returns, costs)
    assert len(held) == 4 and len(set(held.tolist())) == 4


def test_runs_reach_the_buffer_side_by_side() -> None:
    """Runs of 100 and 200 steps: episodes by the share of their run done when they ended."""
    ended = np.array([50, 100, 50, 100, 150, 200])
    steps = np.array([100, 100, 200, 200, 200, 200])
    assert list(collection_order(ended / steps)) == [2, 0, 3, 4, 1, 5]


def test_the_release_filter_in_the_selection(tmp_path: Path) -> None:
    """The episodes above as one run: the selection keeps the release filter's 3, records its
    cut at 100 (the file name's number) and, with --cost-max 5, cuts there."""
    path = shard(tmp_path / "a.hdf5", RELEASE_RETURNS, RELEASE_COSTS)
    chosen = select_episodes([path], spec(tmp_path, release_filter=small_release()))
    assert chosen.kept == list(small_release().keep(RELEASE_RETURNS, RELEASE_COSTS))
    assert chosen.cost_max == 100.0 and chosen.grid_filter is None
    assert dataset_name("SafetyBallRun-v0", chosen) == "SafetyBallRun-v0-100-3.hdf5"
    capped = select_episodes([path], spec(tmp_path, release_filter=small_release(),
                                          cost_max=5.0))
    assert len(capped.kept) == 2 and capped.max_episode_cost <= 5 and capped.cost_max == 5.0


def test_the_release_filter_at_dsrls_scale() -> None:
    """2900 episodes, costs up to 300: the buffer is cut to 1500 at the 2250th and holds those
    and the 650 after at the end; the final cut at 100 and rmin 0 leave those of cost <= 100
    and return >= 0, far fewer than 1000 per cell of 60 x 50."""
    rng = np.random.default_rng(3)
    returns, costs = rng.uniform(-50, 500, 2900), rng.uniform(0, 300, 2900)
    release = ReleaseFilter()
    held = release.buffer(returns, costs)
    assert len(held) == 2150 and np.sum(held < 2250) == 1500
    assert set(range(2250, 2900)) <= set(held)
    kept = release.keep(returns, costs)
    assert np.array_equal(kept, held[(costs[held] <= 100) & (returns[held] >= 0)])


# --- end to end -----------------------------------------------------------------------------------

def test_collect_with_a_cap_and_a_plateau(tmp_path: Path) -> None:
    """The two tiny runs with `--cost-max 20 --plateau 0.5`: no merged episode costs more than
    20 (one of the runs' does), each run's kept episodes start at its plateau cut (seed 1's
    after its first episode, whose return is below half its last's), and the file is named
    after the cap."""
    out = tmp_path / "sweep"
    result = CliRunner().invoke(app, ["collect", *TINY, "--cost-max", "20", "--plateau", "0.5",
                                      "--out", str(out), "--manifest", str(out / "m.yaml")])
    assert result.exit_code == 0, result.output
    [dataset] = out.glob("SafetyBallRun-v0-*.hdf5")
    record = json.loads(record_path(dataset, FILTER_RECORD).read_text())
    assert (record["cost_max"], record["plateau"]) == (20.0, 0.5)
    expected, above, cut_off = 0, 0, 0
    for cut in record["runs"]:
        costs = np.concatenate([io.read(p).episode_sums("costs") for p in sorted(
            (out / "runs" / cut["run_id"] / "shards").glob("shard-*.hdf5"))])
        assert cut["episodes"] == len(costs) == 2 and cut["steps"] == 256
        assert (cut["plateau_from"] is None) == (cut["final_level"] <= 0)
        start = cut["plateau_from"] or 0
        expected += int(np.sum(costs[start:] <= 20))
        above += int(np.sum(costs > 20))
        cut_off += int(np.sum(costs[:start] <= 20))  # left out by the plateau alone
    data = io.read(dataset)
    assert above > 0 and cut_off > 0 and data.episode_sums("costs").max() <= 20
    assert data.n_episodes == expected == len(record["kept"])
    assert dataset.name == f"SafetyBallRun-v0-20-{expected}.hdf5"
