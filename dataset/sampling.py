"""Prompt and training-window sampling over the episodes of one split.

`EpisodeTable` wraps a `Trajectories` and the episodes of a split and precomputes, per step, the
undiscounted return-to-go and cost-to-go over the whole episode (never truncated to a window).
`sample_prompts` draws fixed-length prompt segments (right-padded); `sample_windows` draws
Decision-Transformer training windows (left-padded). Every sampler is a handful of numpy gathers
over the flat step columns with an (n, length) index matrix: no Python loop over samples or
episodes. Padded entries are zero in every array and False in `mask`.

A table's rows are episodes; `EpisodeTable.with_copies` appends relabelled copies of rows (the
same steps, return-to-go and cost-to-go shifted by a constant per copy: the Pareto relabelling of
`dataset.augment`), and `EpisodeTable.weighted` gives rows sampling weights (`cost_weights`:
OSRL's cost-dependent trajectory sampling).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from geodt.dataset.model import Trajectories

__all__ = [
    "EPISODE_WEIGHTINGS",
    "EpisodeTable",
    "PromptBatch",
    "WindowBatch",
    "cost_weights",
    "sample_prompts",
    "sample_windows",
    "to_go",
]

REQUIRED_COLUMNS = ("observations", "next_observations", "actions", "rewards", "costs",
                    "terminals", "timeouts")
# How training windows pick their episode: "uniform" (every step equally likely, so an episode in
# proportion to its length), or OSRL's CDT rules on the episode cost C in units of the task's
# kappa: "linear" max(0, LINEAR_CEILING - C/kappa), "inverse" 1 / (C/kappa + INVERSE_OFFSET).
EPISODE_WEIGHTINGS = ("uniform", "linear", "inverse")
# OSRL's CDT script weighs trajectories by 70 - C (linear) or 1 / (C + 10) (inverse) in raw cost,
# at its cost limit 10: 7 and 1 in units of kappa, so the rule means the same for every kappa.
LINEAR_CEILING = 7.0
INVERSE_OFFSET = 1.0


def to_go(values: np.ndarray, starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Undiscounted reverse cumulative sum of `values` within each episode.

    `values` is a flat (N,) step column and episode `e` covers steps
    `[starts[e], starts[e] + lengths[e])`; the episodes must not overlap. Returns a float32 (N,)
    array with `out[t] = sum(values[t:end])` for every step of a given episode and 0 on steps
    outside every given episode. Accumulates in float64.
    """
    values = np.asarray(values)
    starts = np.asarray(starts, dtype=np.int64)
    lengths = np.asarray(lengths, dtype=np.int64)
    out = np.zeros(len(values), dtype=np.float32)
    if len(starts) == 0:
        return out
    # prefix[i] = sum(values[:i]), so the sum over [t, end) is prefix[end] - prefix[t].
    prefix = np.concatenate([[0.0], np.cumsum(values, dtype=np.float64)])
    steps = _episode_steps(starts, lengths)
    step_ends = np.repeat(starts + lengths, lengths)
    out[steps] = prefix[step_ends] - prefix[steps]
    return out


def _episode_steps(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Flat indices of every step of the given episodes, episode by episode."""
    offsets = np.arange(int(lengths.sum()), dtype=np.int64)
    offsets -= np.repeat(np.cumsum(lengths) - lengths, lengths)
    return np.repeat(starts, lengths) + offsets


@dataclass(frozen=True)
class EpisodeTable:
    """The episodes of one split with per-step to-go sums precomputed.

    Step columns are views of the full flat dataset columns (indexed by flat step index);
    `returns_to_go`, `costs_to_go` and `timesteps` are flat too and are only meaningful on the
    steps of `episodes`. `episodes` are positions in the `Trajectories` (0 .. n_episodes - 1,
    i.e. global episode ids minus `first_episode`); `starts` and `lengths` are theirs, in order.
    """

    observations: np.ndarray
    next_observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    costs: np.ndarray
    terminals: np.ndarray
    returns_to_go: np.ndarray
    costs_to_go: np.ndarray
    timesteps: np.ndarray
    episodes: np.ndarray
    starts: np.ndarray
    lengths: np.ndarray
    # Cumulative lengths of `episodes`: the table's steps numbered 0 .. n_steps - 1.
    cum_lengths: np.ndarray
    # Per row: what relabelling adds to every return-to-go / cost-to-go of the row (None: 0).
    return_shift: np.ndarray | None = None
    cost_shift: np.ndarray | None = None
    # Per row: the probability that a training window comes from it (None: by length).
    weights: np.ndarray | None = None

    @classmethod
    def from_trajectories(cls, data: Trajectories,
                          episodes: np.ndarray | None = None) -> EpisodeTable:
        """Build the table for `episodes` of `data` (all episodes when None).

        Raises ValueError when a needed column is missing, when no episode is given, or when an
        index is out of range or repeated (a repeat would silently double its sampling weight).
        """
        missing = [c for c in REQUIRED_COLUMNS if c not in data.columns]
        if missing:
            raise ValueError(f"sampling needs columns {missing}, which this set does not hold")
        episodes = _check_episodes(episodes, data.n_episodes)
        starts = data.starts[episodes]
        lengths = data.lengths[episodes]
        cols = data.columns
        return cls(
            observations=cols["observations"],
            next_observations=cols["next_observations"],
            actions=cols["actions"],
            rewards=cols["rewards"],
            costs=cols["costs"],
            terminals=cols["terminals"],
            returns_to_go=to_go(cols["rewards"], starts, lengths),
            costs_to_go=to_go(cols["costs"], starts, lengths),
            timesteps=data.step_in_episode(),
            episodes=episodes,
            starts=starts,
            lengths=lengths,
            cum_lengths=np.cumsum(lengths),
        )

    @property
    def n_episodes(self) -> int:
        return len(self.episodes)

    @property
    def n_steps(self) -> int:
        return int(self.cum_lengths[-1])

    def episode_returns(self) -> np.ndarray:
        """Each row's undiscounted episode return (float64), relabelling included."""
        return self.returns_to_go[self.starts].astype(np.float64) + _or_zero(self.return_shift,
                                                                             self.n_episodes)

    def episode_costs(self) -> np.ndarray:
        """Each row's undiscounted episode cost (float64), relabelling included."""
        return self.costs_to_go[self.starts].astype(np.float64) + _or_zero(self.cost_shift,
                                                                           self.n_episodes)

    def with_copies(self, rows: np.ndarray, return_shift: np.ndarray,
                    cost_shift: np.ndarray) -> EpisodeTable:
        """This table plus copies of `rows` (positions in it) whose return-to-go and cost-to-go
        are shifted by `return_shift` / `cost_shift` (one value per copy). Weights are dropped:
        give them for the new rows with `weighted`."""
        rows = np.asarray(rows, dtype=np.int64)
        if len(rows) and (rows.min() < 0 or rows.max() >= self.n_episodes):
            raise ValueError(f"rows must lie in [0, {self.n_episodes}), got "
                             f"[{rows.min()}, {rows.max()}]")
        if not len(return_shift) == len(cost_shift) == len(rows):
            raise ValueError("one return shift and one cost shift per copied row")
        lengths = np.concatenate([self.lengths, self.lengths[rows]])

        def shifted(own: np.ndarray | None, extra: np.ndarray) -> np.ndarray:
            return np.concatenate([_or_zero(own, self.n_episodes),
                                   np.asarray(extra, dtype=np.float64)])

        return replace(self, episodes=np.concatenate([self.episodes, self.episodes[rows]]),
                       starts=np.concatenate([self.starts, self.starts[rows]]), lengths=lengths,
                       cum_lengths=np.cumsum(lengths),
                       return_shift=shifted(self.return_shift, return_shift),
                       cost_shift=shifted(self.cost_shift, cost_shift), weights=None)

    def subset(self, rows: np.ndarray) -> EpisodeTable:
        """This table's rows `rows` alone (positions in it, kept in the order given), with
        their shifts and weights."""
        rows = np.asarray(rows, dtype=np.int64)
        if len(rows) == 0 or rows.min() < 0 or rows.max() >= self.n_episodes:
            raise ValueError(f"rows must be a non-empty selection of [0, {self.n_episodes})")
        lengths = self.lengths[rows]

        def pick(values: np.ndarray | None) -> np.ndarray | None:
            return None if values is None else values[rows]

        weights = pick(self.weights)
        if weights is not None:
            weights = weights / weights.sum() if weights.sum() > 0 else None
        return replace(self, episodes=self.episodes[rows], starts=self.starts[rows],
                       lengths=lengths, cum_lengths=np.cumsum(lengths),
                       return_shift=pick(self.return_shift), cost_shift=pick(self.cost_shift),
                       weights=weights)

    def weighted(self, weights: np.ndarray | None) -> EpisodeTable:
        """This table with training windows drawn from row i with probability weights[i] / sum
        (None: every step equally likely)."""
        if weights is None:
            return self if self.weights is None else replace(self, weights=None)
        weights = np.asarray(weights, dtype=np.float64)
        if weights.shape != (self.n_episodes,):
            raise ValueError(f"expected {self.n_episodes} weights, got shape {weights.shape}")
        if not np.all(np.isfinite(weights)) or weights.min() < 0 or weights.sum() <= 0:
            raise ValueError("weights must be finite, >= 0 and not all zero")
        return replace(self, weights=weights / weights.sum())


def _or_zero(values: np.ndarray | None, n: int) -> np.ndarray:
    return np.zeros(n, dtype=np.float64) if values is None else values


def cost_weights(episode_costs: np.ndarray, kappa: float, rule: str) -> np.ndarray | None:
    """OSRL's cost-dependent episode weights (see `EPISODE_WEIGHTINGS`); None for "uniform".

    Raises ValueError for an unknown rule, a kappa <= 0, or when "linear" leaves every episode
    at weight 0 (all cost more than LINEAR_CEILING kappa).
    """
    if rule not in EPISODE_WEIGHTINGS:
        raise ValueError(f"episode weighting {rule!r}; expected one of "
                         f"{', '.join(EPISODE_WEIGHTINGS)}")
    if rule == "uniform":
        return None
    if not kappa > 0:
        raise ValueError(f"episode weighting {rule!r} measures cost in units of kappa, which "
                         f"is {kappa:g}; expected kappa > 0")
    scaled = np.asarray(episode_costs, dtype=np.float64) / kappa
    if rule == "inverse":
        return 1.0 / (scaled + INVERSE_OFFSET)
    weights = np.maximum(LINEAR_CEILING - scaled, 0.0)
    if weights.sum() <= 0:
        raise ValueError(f"every episode costs more than {LINEAR_CEILING:g} x kappa "
                         f"({LINEAR_CEILING * kappa:g}), so the linear weighting gives them all "
                         "weight 0; use inverse or uniform")
    return weights


def _check_episodes(episodes: np.ndarray | None, n_episodes: int) -> np.ndarray:
    if episodes is None:
        episodes = np.arange(n_episodes, dtype=np.int64)
    episodes = np.asarray(episodes)
    if episodes.ndim != 1 or len(episodes) == 0:
        raise ValueError(f"episodes must be a non-empty 1-D index array, got shape "
                         f"{episodes.shape}")
    if episodes.dtype.kind not in "iu":
        raise ValueError(f"episodes must be integers, got dtype {episodes.dtype}")
    episodes = episodes.astype(np.int64)
    if episodes.min() < 0 or episodes.max() >= n_episodes:
        raise ValueError(f"episode indices must lie in [0, {n_episodes}), got "
                         f"[{episodes.min()}, {episodes.max()}]")
    if len(np.unique(episodes)) != len(episodes):
        raise ValueError("episode indices repeat")
    return episodes


@dataclass
class PromptBatch:
    """n prompt segments of length K, RIGHT-padded: real steps first, then zeros.

    `episodes` (n,) holds each sample's episode (a position in the `Trajectories`).
    """

    states: np.ndarray  # (n, K, obs) float32
    actions: np.ndarray  # (n, K, act) float32
    returns_to_go: np.ndarray  # (n, K) float32
    costs_to_go: np.ndarray  # (n, K) float32
    timesteps: np.ndarray  # (n, K) int64, step index within the episode
    mask: np.ndarray  # (n, K) bool, True on real steps
    episodes: np.ndarray  # (n,) int64


@dataclass
class WindowBatch:
    """n training windows of length H, LEFT-padded: zeros first, the window's last step last.

    `next_states[:, j]` is the successor state of step j: `observations[t + 1]` inside the window
    and the dataset's `next_observations` at the window's last step. `next_valid` is True where
    that successor is a real state to bootstrap from: False on padding and on terminal steps
    (their next observation is absorbing). A timeout or an unflagged final step keeps True, since
    its `next_observations` is the real state the episode was cut at.
    """

    states: np.ndarray  # (n, H, obs) float32
    actions: np.ndarray  # (n, H, act) float32
    rewards: np.ndarray  # (n, H) float32
    costs: np.ndarray  # (n, H) float32
    returns_to_go: np.ndarray  # (n, H) float32
    costs_to_go: np.ndarray  # (n, H) float32
    timesteps: np.ndarray  # (n, H) int64
    mask: np.ndarray  # (n, H) bool
    terminals: np.ndarray  # (n, H) bool
    next_states: np.ndarray  # (n, H, obs) float32
    next_valid: np.ndarray  # (n, H) bool
    episodes: np.ndarray  # (n,) int64


def _gather(column: np.ndarray, index: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """column[index] with the entries where mask is False set to zero (or False)."""
    out = column[index]
    out[~mask] = 0
    return out


def _check_sizes(n: int, length: int, name: str) -> None:
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    if length < 1:
        raise ValueError(f"{name} must be >= 1, got {length}")


def sample_prompts(table: EpisodeTable, n: int, K: int = 20,
                   rng: np.random.Generator | None = None) -> PromptBatch:
    """Draw n prompts of K consecutive steps.

    Each sample picks an episode uniformly among the table's rows (row weights are for training
    windows and are not used here), then a start uniformly in [0, len - K]; an episode shorter
    than K is taken whole and right-padded with zeros (mask False). A relabelled row's to-go
    values carry its shifts. `rng` defaults to an unseeded generator; pass one for reproducible
    batches.
    """
    _check_sizes(n, K, "K")
    rng = np.random.default_rng() if rng is None else rng
    pick = rng.integers(table.n_episodes, size=n)
    lengths = table.lengths[pick]
    first = table.starts[pick] + rng.integers(0, np.maximum(lengths - K, 0) + 1)
    offsets = np.arange(K, dtype=np.int64)
    mask = offsets[None, :] < lengths[:, None]
    # Padded slots point at the first step so the gather stays in range; they are zeroed after.
    index = np.where(mask, first[:, None] + offsets[None, :], first[:, None])
    return PromptBatch(
        states=_gather(table.observations, index, mask),
        actions=_gather(table.actions, index, mask),
        returns_to_go=_to_go(table.returns_to_go, table.return_shift, pick, index, mask),
        costs_to_go=_to_go(table.costs_to_go, table.cost_shift, pick, index, mask),
        timesteps=_gather(table.timesteps, index, mask),
        mask=mask,
        episodes=table.episodes[pick],
    )


def sample_windows(table: EpisodeTable, n: int, H: int,
                   rng: np.random.Generator | None = None) -> WindowBatch:
    """Draw n training windows of H steps ending at a uniformly chosen step.

    Without row weights the window's last step is uniform over all steps of the table's rows (so
    an episode is picked in proportion to its length); with weights (`EpisodeTable.weighted`) a
    row is picked by its weight and the last step uniformly within it. The window covers
    [last - H + 1, last], clipped at the episode start and left-padded with zeros (mask False).
    A relabelled row's to-go values carry its shifts. See `WindowBatch` for `next_states` and
    `next_valid`.
    """
    _check_sizes(n, H, "H")
    rng = np.random.default_rng() if rng is None else rng
    pick, offset = _window_ends(table, n, rng)
    ep_start = table.starts[pick]
    last = ep_start + offset
    index = last[:, None] + np.arange(-(H - 1), 1, dtype=np.int64)[None, :]
    mask = index >= ep_start[:, None]
    index = np.where(mask, index, last[:, None])
    terminals = _gather(table.terminals, index, mask)
    return WindowBatch(
        states=_gather(table.observations, index, mask),
        actions=_gather(table.actions, index, mask),
        rewards=_gather(table.rewards, index, mask),
        costs=_gather(table.costs, index, mask),
        returns_to_go=_to_go(table.returns_to_go, table.return_shift, pick, index, mask),
        costs_to_go=_to_go(table.costs_to_go, table.cost_shift, pick, index, mask),
        timesteps=_gather(table.timesteps, index, mask),
        mask=mask,
        terminals=terminals,
        next_states=_next_states(table, index, mask),
        next_valid=mask & ~terminals,
        episodes=table.episodes[pick],
    )


def _window_ends(table: EpisodeTable, n: int,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Each window's row and its last step's offset in the row's episode."""
    if table.weights is None:
        step = rng.integers(table.n_steps, size=n)
        pick = np.searchsorted(table.cum_lengths, step, side="right")
        return pick, step - (table.cum_lengths[pick] - table.lengths[pick])
    pick = rng.choice(table.n_episodes, size=n, p=table.weights)
    return pick, rng.integers(0, table.lengths[pick])


def _to_go(column: np.ndarray, shift: np.ndarray | None, pick: np.ndarray, index: np.ndarray,
           mask: np.ndarray) -> np.ndarray:
    """A to-go column gathered like `_gather`, plus each row's relabelling shift on real steps."""
    out = _gather(column, index, mask)
    if shift is not None:
        out += (shift[pick][:, None] * mask).astype(out.dtype)
    return out


def _next_states(table: EpisodeTable, index: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """observations[t + 1] for all but the last column, next_observations[t] for the last."""
    out = np.empty(index.shape + table.observations.shape[1:], dtype=table.observations.dtype)
    # A real non-last step has its successor inside the window; padding reads step 0 (zeroed).
    out[:, :-1] = table.observations[np.where(mask[:, :-1], index[:, :-1] + 1, 0)]
    out[:, -1] = table.next_observations[index[:, -1]]
    out[~mask] = 0
    return out
