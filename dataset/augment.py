"""Pareto-frontier return relabelling: the data augmentation of OSRL's CDT, for one task.

Given the (episode cost C, episode return R) of a task's train episodes, `relabel` proposes
relabelled copies of some episodes: the same steps, with every return-to-go and cost-to-go of
the copy shifted by a constant so that the copy claims a (target cost, target return) pair at or
above the data's Pareto frontier. A model conditioned on a budget then sees more examples of
"high return at this cost" than the data holds. The steps:

1. Grid filter: a 10 x 50 grid of (C, R) cells over the data's range; a cell with more than
   10 episodes keeps 10 drawn at random, a cell with fewer than 3 is dropped (outliers). The
   filtered episodes are the only ones the frontier and the copies are made from.
2. Pareto frontier: the filtered episodes that no other has beaten (lower or equal cost and
   higher or equal return, one of them strictly); a polynomial of degree `degree` (at most
   the number of frontier points - 1) fitted to them gives R_pf(C).
3. Targets: `share` x (filtered episodes) target costs evenly spaced over the filtered cost
   range; each target return is drawn uniformly in [R_pf(c) + gain, R_max + headroom] (never
   below R_pf(c) + gain).
4. Sources: each target takes the nearest filtered episode (Euclidean in raw (C, R)) whose cost
   is at most the target cost. A second, third, ... target that lands on the same episode is
   moved to another episode j of cost <= C_i and return >= R_i - `max_decrease`, drawn with
   probability proportional to 1 / (distance(i, j) + beta) (the episode itself included).
5. The copy's shifts are (target return - R_source, target cost - C_source); the cost shift is
   never negative, so a copy never claims less cost than its steps incurred.

`gain`, `headroom` and `max_decrease` are in units of the task's return range (max - min over
its train episodes), so one setting serves tasks whose returns differ by an order of magnitude;
see docs/model.md for OSRL's values and how these defaults follow from them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Relabelling", "RelabelSettings", "grid_filter", "pareto_front", "relabel"]

# OSRL's grid filter before its frontier fit: 10 cost x 50 return cells, at most 10 episodes
# per cell, cells of 2 or fewer dropped.
COST_BINS, RETURN_BINS = 10, 50
MAX_PER_CELL, MIN_PER_CELL = 10, 3
# OSRL's `beta`: the distance offset of the 1 / (distance + beta) spreading weights (raw units).
SPREAD_BETA = 1.0
# OSRL's `min_reward` (1 raw, over return ranges of 370-1300): the least a target return lies above
# the frontier, in units of the return range (the median over its eight Bullet configs).
FRONTIER_GAIN = 0.0014


@dataclass(frozen=True)
class RelabelSettings:
    """`share`: copies per filtered episode (OSRL's `augment_percent`); `degree`: the frontier
    polynomial's (`deg`); `headroom`: how far above the largest episode return target returns
    may go (`max_reward`); `max_decrease`: how much lower a repeated target's new source may
    return (`max_rew_decrease`). The last two in units of the return range."""

    share: float = 0.2
    degree: int = 4
    headroom: float = 0.06
    max_decrease: float = 0.17


@dataclass(frozen=True)
class Relabelling:
    """Copies to add: the episode each copies (a position in the given arrays) and its shifts;
    `target_costs` / `target_returns` are what the copies claim (source value + shift)."""

    rows: np.ndarray  # (n,) int64
    return_shift: np.ndarray  # (n,) float64
    cost_shift: np.ndarray  # (n,) float64
    target_costs: np.ndarray
    target_returns: np.ndarray

    @classmethod
    def empty(cls) -> Relabelling:
        none = np.zeros(0, dtype=np.float64)
        return cls(np.zeros(0, dtype=np.int64), none, none, none, none)


def _cells(values: np.ndarray, bins: int) -> np.ndarray:
    """The bin of each value among `bins` equal bins over [min, max] (max in the last)."""
    lo, hi = float(values.min()), float(values.max())
    if hi <= lo:
        return np.zeros(len(values), dtype=np.int64)
    return np.minimum(((values - lo) / (hi - lo) * bins).astype(np.int64), bins - 1)


def grid_filter(costs: np.ndarray, returns: np.ndarray,
                rng: np.random.Generator) -> np.ndarray:
    """Sorted positions of the episodes the grid filter keeps (step 1 of the module docstring)."""
    costs, returns = np.asarray(costs, np.float64), np.asarray(returns, np.float64)
    if len(costs) == 0:
        return np.zeros(0, dtype=np.int64)
    cell = _cells(costs, COST_BINS) * RETURN_BINS + _cells(returns, RETURN_BINS)
    order = np.lexsort((rng.random(len(cell)), cell))  # by cell, randomly within a cell
    in_order = cell[order]
    rank = np.arange(len(cell)) - np.searchsorted(in_order, in_order, side="left")
    size = np.bincount(cell)[in_order]
    keep = (rank < MAX_PER_CELL) & (size >= MIN_PER_CELL)
    return np.sort(order[keep])


def pareto_front(costs: np.ndarray, returns: np.ndarray) -> np.ndarray:
    """Positions of the non-dominated episodes (lower cost and higher return are better), by
    increasing cost; of identical points one is kept."""
    costs, returns = np.asarray(costs, np.float64), np.asarray(returns, np.float64)
    order = np.lexsort((-returns, costs))  # by cost, the best return first among equal costs
    best_before = np.maximum.accumulate(np.concatenate([[-np.inf], returns[order][:-1]]))
    return order[returns[order] > best_before]


def frontier_fit(costs: np.ndarray, returns: np.ndarray, degree: int) -> np.polynomial.Polynomial:
    """R_pf(C): a least-squares polynomial through the frontier points (degree capped at their
    number - 1; the domain is mapped to [-1, 1], so high degrees stay well conditioned)."""
    degree = min(degree, len(costs) - 1)
    if degree == 0 or np.ptp(costs) == 0:
        return np.polynomial.Polynomial([float(np.mean(returns))])
    return np.polynomial.Polynomial.fit(costs, returns, degree)


def _nearest_below(costs: np.ndarray, returns: np.ndarray, target_costs: np.ndarray,
                   target_returns: np.ndarray) -> np.ndarray:
    """For each target, the nearest episode in (C, R) among those with C <= target cost."""
    distance = np.hypot(costs[None, :] - target_costs[:, None],
                        returns[None, :] - target_returns[:, None])
    distance[costs[None, :] > target_costs[:, None]] = np.inf
    return distance.argmin(axis=1)


def _spread_repeats(costs: np.ndarray, returns: np.ndarray, source: np.ndarray,
                    max_decrease: float, rng: np.random.Generator) -> np.ndarray:
    """Move every target but the first that shares a source (step 4 of the module docstring)."""
    source = source.copy()
    first = np.zeros(len(source), dtype=bool)
    first[np.unique(source, return_index=True)[1]] = True
    repeats = np.flatnonzero(~first)
    if len(repeats) == 0:
        return source
    anchor = source[repeats]
    dc = costs[None, :] - costs[anchor][:, None]
    dr = returns[None, :] - returns[anchor][:, None]
    allowed = (dc <= 0) & (dr >= -max_decrease)  # the anchor itself is always allowed
    weight = np.where(allowed, 1.0 / (np.hypot(dc, dr) + SPREAD_BETA), 0.0)
    cumulative = np.cumsum(weight, axis=1)
    draw = (1.0 - rng.random(len(repeats))) * cumulative[:, -1]  # in (0, total]
    source[repeats] = (cumulative < draw[:, None]).sum(axis=1)
    return source


def relabel(costs: np.ndarray, returns: np.ndarray, settings: RelabelSettings,
            rng: np.random.Generator) -> Relabelling:
    """The relabelled copies for episodes with these costs and returns (module docstring);
    none when the grid filter keeps no episode or `share` x kept rounds down to 0."""
    costs, returns = np.asarray(costs, np.float64), np.asarray(returns, np.float64)
    kept = grid_filter(costs, returns, rng)
    n = int(settings.share * len(kept))
    if n == 0:
        return Relabelling.empty()
    c, r = costs[kept], returns[kept]
    front = pareto_front(c, r)
    frontier = frontier_fit(c[front], r[front], settings.degree)
    span = float(returns.max() - returns.min())
    target_costs = np.linspace(c.min(), c.max(), n)
    low = frontier(target_costs) + FRONTIER_GAIN * span
    high = np.maximum(returns.max() + settings.headroom * span, low)
    target_returns = rng.uniform(low, high)
    source = _nearest_below(c, r, target_costs, target_returns)
    source = _spread_repeats(c, r, source, settings.max_decrease * span, rng)
    rows = kept[source]
    return Relabelling(rows, target_returns - returns[rows], target_costs - costs[rows],
                       target_costs, target_returns)
