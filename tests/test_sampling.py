"""Value checks for prompt and window sampling on small synthetic datasets."""

from __future__ import annotations

import numpy as np
import pytest

from geodt.dataset.model import Trajectories
from geodt.dataset.sampling import EpisodeTable, sample_prompts, sample_windows, to_go
from tests.conftest import ACT, LENGTHS, OBS, flat_index, make_data, reference_to_go


def episode_of(index: np.ndarray, lengths=LENGTHS) -> np.ndarray:
    return np.searchsorted(np.cumsum(lengths), index, side="right")


def test_to_go_matches_loop_reference():
    data = make_data()
    table = EpisodeTable.from_trajectories(data)
    for name, got in (("rewards", table.returns_to_go), ("costs", table.costs_to_go)):
        assert got.dtype == np.float32
        np.testing.assert_array_equal(got, reference_to_go(data.columns[name], LENGTHS))
    # Rewards are 0..L-1, so the episode's first step carries L(L-1)/2.
    assert table.returns_to_go[3] == 25 * 24 / 2


def test_to_go_subset_leaves_other_steps_zero():
    data = make_data()
    out = to_go(data.columns["rewards"], data.starts[[2]], data.lengths[[2]])
    np.testing.assert_array_equal(out[:28], 0)
    np.testing.assert_array_equal(out[28:], reference_to_go(data.columns["rewards"][28:], [8]))


def test_prompt_from_short_episode_is_right_padded():
    data = make_data()
    table = EpisodeTable.from_trajectories(data, np.array([2]))
    batch = sample_prompts(table, 50, K=20, rng=np.random.default_rng(0))
    assert batch.states.shape == (50, 20, OBS)
    assert batch.actions.shape == (50, 20, ACT)
    assert batch.timesteps.dtype == np.int64
    np.testing.assert_array_equal(batch.mask.sum(axis=1), 8)
    assert batch.mask[:, :8].all()
    np.testing.assert_array_equal(flat_index(batch.states[:, :8]), np.tile(np.arange(28, 36),
                                                                           (50, 1)))
    np.testing.assert_array_equal(batch.timesteps[:, :8], np.tile(np.arange(8), (50, 1)))
    for array in (batch.states, batch.actions, batch.returns_to_go, batch.costs_to_go,
                  batch.timesteps):
        assert not array[:, 8:].any()
    np.testing.assert_array_equal(batch.returns_to_go[0, :8], table.returns_to_go[28:36])
    np.testing.assert_array_equal(batch.costs_to_go[0, :8], table.costs_to_go[28:36])


def test_prompt_from_long_episode_uses_every_start():
    data = make_data()
    table = EpisodeTable.from_trajectories(data, np.array([1]))
    batch = sample_prompts(table, 500, K=20, rng=np.random.default_rng(1))
    assert batch.mask.all()
    index = flat_index(batch.states)
    first = index[:, 0]
    np.testing.assert_array_equal(index, first[:, None] + np.arange(20))
    # Episode 1 covers flat steps 3..27, so a 20-step prompt starts at step 0..5 of it.
    assert set(first.tolist()) == set(range(3, 9))
    np.testing.assert_array_equal(batch.timesteps, index - 3)
    np.testing.assert_array_equal(batch.returns_to_go, table.returns_to_go[index])
    np.testing.assert_array_equal(batch.actions[..., 1], index + 1.5)


def test_windows_are_left_padded_near_episode_start():
    data = make_data()
    table = EpisodeTable.from_trajectories(data)
    H = 10
    batch = sample_windows(table, 2000, H, rng=np.random.default_rng(2))
    assert batch.states.shape == (2000, H, OBS)
    last = flat_index(batch.states[:, -1])
    assert batch.mask[:, -1].all()
    starts = data.starts[episode_of(last)]
    real = np.minimum(last - starts + 1, H)
    np.testing.assert_array_equal(batch.mask.sum(axis=1), real)
    offsets = np.arange(H)
    np.testing.assert_array_equal(batch.mask, offsets[None, :] >= H - real[:, None])
    pad = ~batch.mask
    for array in (batch.states, batch.actions, batch.rewards, batch.costs, batch.returns_to_go,
                  batch.costs_to_go, batch.timesteps, batch.terminals, batch.next_states):
        assert not array[pad].any()
    expected = last[:, None] - (H - 1) + offsets[None, :]
    np.testing.assert_array_equal(flat_index(batch.states)[batch.mask], expected[batch.mask])
    np.testing.assert_array_equal(batch.timesteps[batch.mask], (expected - starts[:, None])
                                  [batch.mask])
    flat = expected[batch.mask]
    np.testing.assert_array_equal(batch.rewards[batch.mask], data.columns["rewards"][flat])
    np.testing.assert_array_equal(batch.costs[batch.mask], data.columns["costs"][flat])
    np.testing.assert_array_equal(batch.returns_to_go[batch.mask], table.returns_to_go[flat])
    np.testing.assert_array_equal(batch.costs_to_go[batch.mask], table.costs_to_go[flat])
    np.testing.assert_array_equal(batch.terminals[batch.mask], data.columns["terminals"][flat])
    # Window ending at the first step of an episode: H-1 padded entries.
    at_start = last == starts
    assert at_start.any()
    np.testing.assert_array_equal(batch.mask[at_start].sum(axis=1), 1)


def test_next_states_and_next_valid():
    data = make_data()
    table = EpisodeTable.from_trajectories(data)
    batch = sample_windows(table, 2000, 6, rng=np.random.default_rng(3))
    index = flat_index(batch.states)
    inner = batch.mask[:, :-1]
    np.testing.assert_array_equal(batch.next_states[:, :-1][inner],
                                  data.columns["observations"][index[:, :-1][inner] + 1])
    np.testing.assert_array_equal(batch.next_states[:, -1],
                                  data.columns["next_observations"][index[:, -1]])
    assert not batch.next_valid[~batch.mask].any()
    last = index[:, -1]
    # Flat step 2 ends episode 0 (terminal), 27 ends episode 1 (timeout), 35 episode 2 (terminal).
    for step, valid in ((2, False), (27, True), (35, False)):
        hit = last == step
        assert hit.any()
        assert (batch.next_valid[hit, -1] == valid).all()
        assert batch.terminals[hit, -1].all() == (not valid)
    np.testing.assert_array_equal(batch.next_valid, batch.mask & ~batch.terminals)
    assert batch.next_valid[~np.isin(last, (2, 35))].sum() == batch.mask[
        ~np.isin(last, (2, 35))].sum()


def test_one_step_episode_at_end_of_data():
    data = make_data(lengths=(2, 1), flags=("terminal", "timeout"))
    table = EpisodeTable.from_trajectories(data)
    batch = sample_windows(table, 200, 4, rng=np.random.default_rng(4))
    last = flat_index(batch.states[:, -1])
    single = last == 2
    assert single.any()
    assert (batch.mask[single] == [False, False, False, True]).all()
    assert batch.next_valid[single, -1].all()
    prompts = sample_prompts(table, 200, K=4, rng=np.random.default_rng(4))
    np.testing.assert_array_equal(prompts.mask.sum(axis=1), data.lengths[prompts.episodes])


def test_subset_never_samples_outside():
    data = make_data()
    table = EpisodeTable.from_trajectories(data, np.array([0, 2]))
    rng = np.random.default_rng(5)
    windows = sample_windows(table, 5000, 12, rng=rng)
    prompts = sample_prompts(table, 5000, K=20, rng=rng)
    for batch in (windows, prompts):
        assert set(np.unique(batch.episodes).tolist()) == {0, 2}
        index = flat_index(batch.states)[batch.mask]
        assert set(np.unique(episode_of(index)).tolist()) == {0, 2}
        rows = np.broadcast_to(batch.episodes[:, None], batch.mask.shape)[batch.mask]
        np.testing.assert_array_equal(episode_of(index), rows)


def test_seeded_reproducibility():
    table = EpisodeTable.from_trajectories(make_data())

    def draw(seed: int):
        rng = np.random.default_rng(seed)
        return sample_windows(table, 64, 10, rng=rng), sample_prompts(table, 64, rng=rng)

    (w1, p1), (w2, p2), (w3, p3) = draw(7), draw(7), draw(8)
    for a, b in ((w1, w2), (p1, p2)):
        for name, value in vars(a).items():
            np.testing.assert_array_equal(value, getattr(b, name))
    assert not np.array_equal(w1.states, w3.states)
    assert not np.array_equal(p1.states, p3.states)


def test_window_end_is_uniform_over_steps():
    data = make_data()
    table = EpisodeTable.from_trajectories(data)
    n = 20000
    batch = sample_windows(table, n, 5, rng=np.random.default_rng(9))
    last = flat_index(batch.states[:, -1])
    total = sum(LENGTHS)
    share = np.bincount(batch.episodes, minlength=3) / n
    np.testing.assert_allclose(share, np.array(LENGTHS) / total, rtol=0.10)
    per_step = np.bincount(last, minlength=total) / n
    np.testing.assert_allclose(per_step, 1 / total, rtol=0.25)


def test_bad_episode_indices_are_refused():
    data = make_data()
    for bad in (np.array([], dtype=np.int64), np.array([3]), np.array([-1]), np.array([1, 1]),
                np.array([0.0])):
        with pytest.raises(ValueError):
            EpisodeTable.from_trajectories(data, bad)
    partial = Trajectories({k: data.columns[k] for k in ("rewards", "costs", "terminals",
                                                         "timeouts")}, data.meta)
    with pytest.raises(ValueError, match="observations"):
        EpisodeTable.from_trajectories(partial)


def test_empty_batch_shapes():
    table = EpisodeTable.from_trajectories(make_data())
    rng = np.random.default_rng(0)
    assert sample_windows(table, 0, 4, rng=rng).next_states.shape == (0, 4, OBS)
    assert sample_prompts(table, 0, K=5, rng=rng).actions.shape == (0, 5, ACT)


def test_episode_returns_and_costs_by_hand() -> None:
    """Each row's episode return and cost are its first step's to-go sums, plus its shifts.

    Rewards are the step index: 0+1+2 = 3, 0+..+24 = 300 and 0+..+7 = 28. Costs are 1 on the
    flat steps divisible by 3: step 0 (episode 0), 3, 6, .., 27 (nine in episode 1) and 30, 33.
    """
    table = EpisodeTable.from_trajectories(make_data())
    assert table.episode_returns().tolist() == [3.0, 300.0, 28.0]
    assert table.episode_costs().tolist() == [1.0, 9.0, 2.0]
    copied = table.with_copies(np.array([2, 0]), np.array([10.0, -1.5]), np.array([0.5, 4.0]))
    assert copied.episode_returns().tolist() == [3.0, 300.0, 28.0, 38.0, 1.5]
    assert copied.episode_costs().tolist() == [1.0, 9.0, 2.0, 2.5, 5.0]
    only_last = EpisodeTable.from_trajectories(make_data(), np.array([2]))
    assert only_last.episode_returns().tolist() == [28.0]
    assert only_last.episode_costs().tolist() == [2.0]
