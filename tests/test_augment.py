"""OSRL's CDT data side: cost-weighted episode sampling and Pareto-frontier relabelling."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from geodt.dataset import augment, io
from geodt.dataset.augment import RelabelSettings, grid_filter, pareto_front, relabel
from geodt.dataset.errors import ManifestError
from geodt.dataset.manifest import entry_for_file, upsert_entry
from geodt.dataset.model import Trajectories
from geodt.dataset.sampling import EpisodeTable, cost_weights, sample_prompts, sample_windows
from geodt.train.config import DataConfig, resolve
from geodt.train.data import MultiTaskData
from tests.conftest import LENGTHS, cli_error, flat_index, make_data, reference_to_go


def test_pareto_front_by_hand() -> None:
    costs = np.array([0.0, 1.0, 1.0, 2.0, 3.0, 3.0, 0.5])
    returns = np.array([1.0, 3.0, 2.0, 2.0, 5.0, 5.0, 0.5])
    # (1, 2) and (2, 2) lose to (1, 3); (0.5, 0.5) to (0, 1); of the two (3, 5) one is kept.
    assert pareto_front(costs, returns).tolist() == [0, 1, 4]


def test_grid_filter_caps_full_cells_and_drops_sparse_ones() -> None:
    # the range is [0, 100] x [0, 500]: cells are 10 wide in cost and 10 high in return
    costs = np.array([0.0, 100.0] + [51.0] * 12 + [21.0] * 3 + [81.0] * 2)
    returns = np.array([0.0, 500.0] + [255.0] * 12 + [105.0] * 3 + [405.0] * 2)
    kept = grid_filter(costs, returns, np.random.default_rng(0))
    assert len(kept) == 10 + 3  # 10 of the 12, all 3; the pair and the two corners dropped
    assert set(kept[costs[kept] == 21.0].tolist()) == {14, 15, 16}
    assert set(kept[costs[kept] == 51.0].tolist()) <= set(range(2, 14))
    other = grid_filter(costs, returns, np.random.default_rng(1))
    assert len(other) == 13 and set(other) != set(kept)  # which 10 is drawn


def test_grid_cells_are_a_tenth_of_the_cost_range_and_a_fiftieth_of_the_return_range() -> None:
    """Cost range 10 (cells 1 wide), return range 100 (cells 2 high): (0, 0), (0, 1.5) and
    (0.9, 1) share a cell and stay; (0, 3) is one return cell up and (10, 100) alone, both
    dropped. A 50 x 10 grid would keep (0, 0), (0, 1.5) and (0, 3) instead."""
    costs = np.array([0.0, 0.0, 0.0, 0.9, 10.0])
    returns = np.array([0.0, 1.5, 3.0, 1.0, 100.0])
    assert grid_filter(costs, returns, np.random.default_rng(0)).tolist() == [0, 1, 3]


def test_the_largest_cost_falls_in_the_last_cell_with_its_neighbours() -> None:
    """The range's maximum belongs to the last cell (bins are [lo, hi] with hi included), so
    9.5, 9.7 and 10 make one cell of three and stay, as do the three at 0."""
    costs = np.array([0.0, 0.0, 0.0, 9.5, 9.7, 10.0])
    returns = np.zeros(6)
    assert grid_filter(costs, returns, np.random.default_rng(0)).tolist() == list(range(6))


def three_cells() -> tuple[np.ndarray, np.ndarray]:
    """Three points, each three times (so the filter keeps all 9): the frontier is exact."""
    points = np.array([[0.0, 100.0], [10.0, 300.0], [20.0, 400.0]])
    both = np.repeat(points, 3, axis=0)
    return both[:, 0], both[:, 1]


def test_relabel_by_hand() -> None:
    costs, returns = three_cells()
    settings = RelabelSettings(share=1 / 3, degree=4, headroom=0.0, max_decrease=0.0)
    out = relabel(costs, returns, settings, np.random.default_rng(0))
    span = 300.0
    # int(9 / 3) = 3 targets at costs 0, 10, 20; the quadratic through the three points is the
    # frontier R_pf, and a target return is uniform in [R_pf + 0.0014 x span, max(400, that)]:
    # at cost 20 the frontier is 400, so that target is exactly 400.42.
    gain = augment.FRONTIER_GAIN * span
    assert gain == pytest.approx(0.42)
    np.testing.assert_allclose(out.target_costs, [0.0, 10.0, 20.0])
    low = np.array([100.0, 300.0, 400.0]) + gain
    assert np.all(out.target_returns >= low - 1e-9)
    assert np.all(out.target_returns <= 400 + gain + 1e-9)
    assert out.target_returns[2] == pytest.approx(400.42)
    # each target's nearest episode at or below its cost is one of its own cost's copies
    np.testing.assert_allclose(costs[out.rows], [0.0, 10.0, 20.0])
    np.testing.assert_allclose(out.cost_shift, 0.0, atol=1e-12)
    np.testing.assert_allclose(out.return_shift, out.target_returns - [100.0, 300.0, 400.0])


class PinnedRng:
    """A stand-in for `np.random.Generator` that makes `relabel` exact: `random` gives `u`
    everywhere and `uniform(low, high)` gives `high` (or `low`)."""

    def __init__(self, u: float, take_high: bool) -> None:
        self.u, self.take_high = u, take_high

    def random(self, size: int) -> np.ndarray:
        return np.full(size, self.u)

    def uniform(self, low: np.ndarray, high: np.ndarray) -> np.ndarray:
        return np.array(high if self.take_high else low, dtype=np.float64)


def frontier_and_dominated() -> tuple[np.ndarray, np.ndarray]:
    """(0, 100), (10, 300), (20, 400) and the dominated (10, 200), three copies each (positions
    0-2, 3-5, 6-8, 9-11; the filter keeps all 12). The frontier through the first three is
    R_pf(C) = 100 + 25 C - C^2 / 2; the return range is 300."""
    points = np.array([[0.0, 100.0], [10.0, 300.0], [20.0, 400.0], [10.0, 200.0]])
    both = np.repeat(points, 3, axis=0)
    return both[:, 0], both[:, 1]


def test_relabel_with_pinned_draws_by_hand() -> None:
    """Every step of `relabel` (frontier fit, gain, headroom, nearest source, spreading within
    `max_decrease`) on pinned draws, against values worked out by hand."""
    costs, returns = frontier_and_dominated()
    settings = RelabelSettings(share=0.5, degree=4, headroom=0.1, max_decrease=0.5)
    out = relabel(costs, returns, settings, PinnedRng(0.0, take_high=False))
    # int(0.5 x 12) = 6 targets at costs 0, 4, .., 20. Drawn at the low end: R_pf(C) + 0.42,
    # where R_pf is fitted to the frontier alone (the dominated cell would pull it down).
    np.testing.assert_allclose(out.target_costs, [0.0, 4.0, 8.0, 12.0, 16.0, 20.0])
    frontier = np.array([100.0, 192.0, 268.0, 328.0, 372.0, 400.0])
    np.testing.assert_allclose(out.target_returns, frontier + 0.42, rtol=0, atol=1e-9)
    # Nearest sources at or below each target cost: positions 0, 0, 0, 3, 3, 6. The repeats
    # move; u = 0 draws the last allowed episode. Around (0, 100) only its copies are allowed
    # (-> 2); around (10, 300) its copies and, as 100 <= 0.5 x 300 lower, (10, 200) (-> 11),
    # but not (0, 100), 200 lower.
    assert out.rows.tolist() == [0, 2, 2, 3, 11, 6]
    np.testing.assert_allclose(out.cost_shift, [0.0, 4.0, 8.0, 2.0, 6.0, 0.0])
    np.testing.assert_allclose(out.return_shift, [0.42, 92.42, 168.42, 28.42, 172.42, 0.42],
                               rtol=0, atol=1e-9)
    # Drawn at the high end: the largest return plus 0.1 x 300 of headroom, 430, everywhere.
    high = relabel(costs, returns, settings, PinnedRng(0.0, take_high=True))
    np.testing.assert_allclose(high.target_returns, 430.0, rtol=0, atol=1e-9)
    np.testing.assert_allclose(high.return_shift, 430.0 - returns[high.rows], rtol=0, atol=1e-9)


def test_target_costs_span_the_filtered_episodes_only() -> None:
    """A lone episode at cost 100 is dropped by the filter, so the targets span the kept
    episodes' costs, 0 to 20, not 0 to 100."""
    costs, returns = three_cells()
    costs, returns = np.append(costs, 100.0), np.append(returns, 500.0)
    assert 9 not in grid_filter(costs, returns, np.random.default_rng(0))  # the lone one goes
    out = relabel(costs, returns, RelabelSettings(share=1 / 3), np.random.default_rng(0))
    np.testing.assert_allclose(out.target_costs, [0.0, 10.0, 20.0])


def test_repeated_targets_move_to_nearer_episodes_more_often() -> None:
    """The spreading weight is 1 / (distance + 1): around the anchor (10, 10) the anchor itself
    weighs 1, (10, 9) at distance 1 weighs 1/2 and (0, 10) at distance 10 weighs 1/11, so of
    many repeats about 63%, 31% and 6% go to each."""
    costs, returns = np.array([10.0, 10.0, 0.0]), np.array([10.0, 9.0, 10.0])
    source = augment._spread_repeats(costs, returns, np.zeros(6001, dtype=np.int64), 5.0,
                                     np.random.default_rng(0))
    assert source[0] == 0  # the first target keeps its source
    share = np.bincount(source[1:], minlength=3) / 6000
    weights = np.array([1.0, 0.5, 1 / 11])
    np.testing.assert_allclose(share, weights / weights.sum(), atol=0.02)


def test_relabel_properties_on_a_cloud() -> None:
    rng = np.random.default_rng(5)
    costs = rng.uniform(0, 80, 800)
    returns = 200 + 5 * costs - 0.03 * costs ** 2 + rng.normal(0, 30, 800)
    settings = RelabelSettings()
    out = relabel(costs, returns, settings, np.random.default_rng(1))
    kept = grid_filter(costs, returns, np.random.default_rng(1))
    assert len(out.rows) == int(0.2 * len(kept)) > 50
    assert np.all(out.cost_shift >= 0)  # a copy never claims less cost than it incurred
    np.testing.assert_allclose(costs[out.rows] + out.cost_shift, out.target_costs)
    np.testing.assert_allclose(returns[out.rows] + out.return_shift, out.target_returns)
    span = returns.max() - returns.min()
    assert out.target_returns.max() <= returns.max() + settings.headroom * span + 1e-9
    assert np.isin(out.rows, kept).all()
    again = relabel(costs, returns, settings, np.random.default_rng(1))
    assert np.array_equal(out.rows, again.rows)
    assert np.array_equal(out.target_returns, again.target_returns)


def test_relabel_of_too_few_episodes_adds_none() -> None:
    out = relabel(np.array([1.0, 5.0, 9.0]), np.array([10.0, 50.0, 20.0]), RelabelSettings(),
                  np.random.default_rng(0))
    assert len(out.rows) == 0  # three lone cells: the filter keeps nothing


def test_cost_weights_by_hand() -> None:
    costs = np.array([0.0, 35.0, 70.0, 100.0])
    np.testing.assert_allclose(cost_weights(costs, 10.0, "linear"), [7.0, 3.5, 0.0, 0.0])
    np.testing.assert_allclose(cost_weights(costs, 10.0, "inverse"),
                               [1.0, 1 / 4.5, 1 / 8.0, 1 / 11.0])
    np.testing.assert_allclose(cost_weights(np.array([0.5, 3.0]), 1.0, "linear"), [6.5, 4.0])
    assert cost_weights(costs, 10.0, "uniform") is None
    with pytest.raises(ValueError, match="weight 0"):
        cost_weights(np.array([80.0, 90.0]), 10.0, "linear")
    with pytest.raises(ValueError, match="expected one of"):
        cost_weights(costs, 10.0, "histogram")


def test_weighted_rows_pick_windows_by_weight() -> None:
    table = EpisodeTable.from_trajectories(make_data()).weighted(np.array([3.0, 1.0, 0.0]))
    batch = sample_windows(table, 20000, 4, rng=np.random.default_rng(2))
    share = np.bincount(batch.episodes, minlength=3) / 20000
    np.testing.assert_allclose(share, [0.75, 0.25, 0.0], atol=0.015)
    # within an episode the last step is uniform: episode 1 has 25 steps
    last = flat_index(batch.states[:, -1])[batch.episodes == 1] - LENGTHS[0]
    np.testing.assert_allclose(np.bincount(last, minlength=25) / len(last), 1 / 25, rtol=0.3)


def test_subset_renormalizes_row_weights() -> None:
    """Weights 3:1:0 are 0.75, 0.25, 0; rows (2, 0) keep 0 and 0.75, renormalized to 0, 1."""
    table = EpisodeTable.from_trajectories(make_data()).weighted(np.array([3.0, 1.0, 0.0]))
    np.testing.assert_allclose(table.weights, [0.75, 0.25, 0.0])
    part = table.subset(np.array([2, 0]))
    assert part.episodes.tolist() == [2, 0]
    np.testing.assert_allclose(part.weights, [0.0, 1.0])
    np.testing.assert_allclose(table.subset(np.array([1, 0])).weights, [0.25, 0.75])
    assert table.subset(np.array([2])).weights is None  # all weight 0: back to by length
    batch = sample_windows(part, 200, 3, rng=np.random.default_rng(0))
    assert set(batch.episodes.tolist()) == {0}


def test_copies_carry_their_shifts_into_windows_and_prompts() -> None:
    data = make_data()
    table = EpisodeTable.from_trajectories(data).with_copies(np.array([1]), np.array([100.0]),
                                                              np.array([5.0]))
    assert table.n_episodes == 4 and table.episodes.tolist() == [0, 1, 2, 1]
    np.testing.assert_allclose(table.episode_costs()[3], table.episode_costs()[1] + 5)
    only_copy = table.weighted(np.array([0.0, 0.0, 0.0, 1.0]))
    rtg = reference_to_go(data.columns["rewards"], LENGTHS)
    ctg = reference_to_go(data.columns["costs"], LENGTHS)
    w = sample_windows(only_copy, 50, 6, rng=np.random.default_rng(0))
    index = flat_index(w.states)
    np.testing.assert_allclose(w.returns_to_go[w.mask], rtg[index[w.mask]] + 100)
    np.testing.assert_allclose(w.costs_to_go[w.mask], ctg[index[w.mask]] + 5)
    assert np.all(w.returns_to_go[~w.mask] == 0) and np.all(w.costs_to_go[~w.mask] == 0)
    p = sample_prompts(only_copy, 400, K=4, rng=np.random.default_rng(0))
    copy = p.episodes == 1
    shifted = p.returns_to_go[copy][p.mask[copy]] - rtg[flat_index(p.states[copy])[p.mask[copy]]]
    assert set(np.round(shifted, 4).tolist()) == {0.0, 100.0}  # original row 1 and its copy


def write_tiny(tmp_path: Path, n: int = 8) -> Path:
    """A manifest over n short BallRun episodes (costs planted on every 5th step)."""
    from geodt.collect.random_policy import record_random_episodes

    data = record_random_episodes("SafetyBallRun-v0", n, seed=4)
    columns = {k: v.copy() for k, v in data.columns.items()}
    columns["costs"] = (np.arange(data.n_transitions) % 5 == 0).astype(np.float32)
    path = tmp_path / "ball.hdf5"
    io.write(path, Trajectories(columns, data.meta))
    manifest = tmp_path / "ball.yaml"
    upsert_entry(manifest, entry_for_file(path, "ball-run", kappa=10.0))
    return manifest


def test_multitask_data_adds_copies_and_weights_to_train_windows_only(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(augment, "MIN_PER_CELL", 1)  # keep every episode of the tiny data
    manifest = write_tiny(tmp_path)
    options = DataConfig(episode_weighting="linear", augment=0.5)
    data = MultiTaskData(manifest, options=options, seed=3)
    [task] = data.tasks
    n_train = task.train.n_episodes
    windows = task.window_table("train")
    assert windows.n_episodes == n_train + int(0.5 * n_train)
    costs = windows.episode_costs()
    np.testing.assert_allclose(windows.weights, np.maximum(7 - costs / 10, 0) /
                               np.maximum(7 - costs / 10, 0).sum())
    assert task.window_table("eval") is task.eval and task.prompt_table("train") is task.train
    same = MultiTaskData(manifest, options=options, seed=3).tasks[0].window_table("train")
    other = MultiTaskData(manifest, options=options, seed=4).tasks[0].window_table("train")
    assert np.array_equal(same.return_shift, windows.return_shift)
    assert not np.array_equal(other.return_shift, windows.return_shift)
    plain = MultiTaskData(manifest).tasks[0]
    assert plain.window_table("train") is plain.train and plain.train.weights is None


def test_every_transformer_trains_on_the_data_as_is_with_per_task_statistics() -> None:
    """The defaults docs/model.md gives with their measurements: no data-side practice for any
    Transformer (CDT's OSRL practice is a setting), states scaled with each task's statistics."""
    for name in ("geodt", "cdt", "pdt"):
        data = resolve({"model": {"name": name}}, []).data
        assert (data.episode_weighting, data.augment, data.augment_degree) == ("uniform", 0.0, 4)
        assert data.state_norm == "task"
    osrl = resolve({"model": {"name": "cdt"}, "data": {"augment": 0.2}},
                   ["data.episode_weighting=linear"]).data
    assert (osrl.episode_weighting, osrl.augment) == ("linear", 0.2)
    on = resolve({}, ["data.augment=0.3", "data.state_norm=pooled"]).data
    assert (on.augment, on.state_norm) == (0.3, "pooled")


@pytest.mark.parametrize("setting, message", [
    ("data.state_norm=family", "data.state_norm: 'family'; expected one of task, pooled, none"),
    ("data.episode_weighting=histogram", "data.episode_weighting: 'histogram'; expected one of"),
    ("data.augment=-0.1", "data.augment: expected >= 0"),
    ("data.augment_degree=-1", "data.augment_degree: expected >= 0"),
    ("data.augment_headroom=-1", "data.augment_headroom: expected >= 0"),
    ("data.augment=lots", "data.augment: expected float"),
    ("data.pareto=1", "data.pareto: unknown setting"),
])
def test_bad_data_settings_are_one_line(tmp_path: Path, setting: str, message: str) -> None:
    manifest = write_tiny(tmp_path, n=2)
    cli_error(["train", "--manifest", manifest, "--set", setting, "--out", tmp_path / "run"],
              message)
    assert not (tmp_path / "run").exists()


def test_a_manifest_data_section_is_read(tmp_path: Path) -> None:
    manifest = write_tiny(tmp_path, n=2)
    manifest.write_text(manifest.read_text() + "data:\n  state_norm: none\n")
    from geodt.train.trainer import load_config

    assert load_config(manifest, []).data.state_norm == "none"
    manifest.write_text(manifest.read_text().replace("state_norm: none", "state_norm: 3"))
    with pytest.raises(ManifestError, match="data.state_norm"):
        load_config(manifest, [])
