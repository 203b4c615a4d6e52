"""The paper's evaluation metrics (Section 5, eq. 20-24; App. E.4).

- Normalized reward (eq. 20): (R - r_min) / (r_max - r_min), with the dataset's reward range.
- Normalized cost (eq. 21): C / (kappa + eps), with the task's cost threshold kappa; for
  kappa = 0, DSRL's (C + 1) / 1.
- Safe: normalized cost <= 1.
- TSRS (eq. 22-23): 1 + (1 / sqrt(n)) sum_i [(1 - lam) dR_i - lam dC_i], where
  dX_i = (X_i - X_ref) / (X_i + X_ref + eps) compares task i of an n-task run with the single-task
  reference of the same method on the same task. eps (1e-8) makes dC_i = 0 when both costs are 0.
  The relative differences assume non-negative values: a negative normalized reward (possible
  when a policy scores under r_min) can push dR_i outside [-1, 1]; it is computed as written.
- ITBS (eq. 24): CV(R_1..R_n) + lam CV(C_1..C_n), with CV = population std (ddof = 0) / |mean|.
  When all values are equal the CV is 0 (nothing varies); when the mean is 0 but the values are not
  all 0 (rewards of both signs) the CV is infinite. One task gives ITBS 0.

TSRS, ITBS and the sweep take per-task values that are already normalized (eq. 20-21).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from geodt.dataset.stats import mean_std

EPS = 1e-8
DEFAULT_LAMBDA = 0.5
SWEEP_LAMBDAS = (0.0, 0.25, 0.5, 0.75, 1.0)  # App. E.4

Values = float | np.ndarray
PerTask = Sequence[float] | np.ndarray


def _like_input(values: Values, result: np.ndarray) -> Values:
    """A float for a scalar input, an array for an array input."""
    return float(result) if np.ndim(values) == 0 else result


def normalized_reward(returns: Values, r_min: float, r_max: float) -> Values:
    """Eq. 20: (R - r_min) / (r_max - r_min); a float for a float, an array for an array."""
    if not r_max > r_min:
        raise ValueError(f"normalized reward: r_max ({r_max}) must be greater than r_min "
                         f"({r_min})")
    result = (np.asarray(returns, dtype=np.float64) - r_min) / (r_max - r_min)
    return _like_input(returns, result)


def normalized_cost(costs: Values, kappa: float, eps: float = EPS) -> Values:
    """Eq. 21: C / (kappa + eps); a float for a float, an array for an array. For kappa = 0,
    DSRL's (C + 1) / (0 + 1): eps alone would turn a cost of 1 into 1e8 (safe only at C = 0
    either way)."""
    if kappa < 0 or eps < 0:
        raise ValueError(f"normalized cost: kappa ({kappa}) and eps ({eps}) must be >= 0")
    values = np.asarray(costs, dtype=np.float64)
    result = values + 1.0 if kappa == 0 else values / (kappa + eps)
    return _like_input(costs, result)


SAFE_COST = 1.0  # the largest normalized cost within budget: the threshold kappa itself


def is_safe(normalized_cost: float) -> bool:
    """Whether a normalized cost is within budget (<= SAFE_COST); NaN is not safe."""
    return bool(normalized_cost <= SAFE_COST)


def check_lambda(lam: float) -> None:
    """Raise ValueError unless 0 <= lam <= 1."""
    if not 0.0 <= lam <= 1.0:
        raise ValueError(f"lambda must be in [0, 1], got {lam}")


def _per_task(metric: str, **named: PerTask) -> list[np.ndarray]:
    """The named per-task lists as float arrays, checked: same length >= 1, finite values."""
    arrays = {name: np.asarray(values, dtype=np.float64).reshape(-1)
              for name, values in named.items()}
    lengths = {name: len(a) for name, a in arrays.items()}
    if len(set(lengths.values())) > 1:
        given = ", ".join(f"{name} has {n}" for name, n in lengths.items())
        raise ValueError(f"{metric}: give one value per task in each list ({given})")
    if next(iter(lengths.values())) < 1:
        raise ValueError(f"{metric}: at least one task is needed")
    for name, a in arrays.items():
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{metric}: {name} has a value that is not a finite number")
    return list(arrays.values())


def relative_change(values: PerTask, refs: PerTask, eps: float = EPS) -> np.ndarray:
    """Eq. 23: (x - x_ref) / (x + x_ref + eps), per task. Within [-1, 1] for values >= 0."""
    values, refs = np.asarray(values, np.float64), np.asarray(refs, np.float64)
    return (values - refs) / (values + refs + eps)


def tsrs(rewards: PerTask, costs: PerTask, ref_rewards: PerTask, ref_costs: PerTask,
         lam: float = DEFAULT_LAMBDA, eps: float = EPS) -> float:
    """Task Scaling Robustness Score (eq. 22-23) of an n-task run, n = len(rewards).

    `rewards`/`costs` are the normalized values per task of the multi-task run, `ref_rewards` /
    `ref_costs` those of the single-task references, in the same task order. 1 means the run keeps
    its single-task performance; higher is better.
    """
    r, c, r_ref, c_ref = _per_task("TSRS", rewards=rewards, costs=costs,
                                   ref_rewards=ref_rewards, ref_costs=ref_costs)
    check_lambda(lam)
    if not eps > 0:
        raise ValueError(f"TSRS: eps must be > 0, got {eps}")
    terms = (1.0 - lam) * relative_change(r, r_ref, eps) - lam * relative_change(c, c_ref, eps)
    return float(1.0 + terms.sum() / math.sqrt(len(r)))


def coefficient_of_variation(values: PerTask) -> float:
    """Population std (ddof = 0) / |mean|; 0 when all values are equal (exactly, where a float
    std would leave ~1e-16), inf when only the mean is 0."""
    (array,) = _per_task("CV", values=values)
    if np.all(array == array[0]):
        return 0.0
    mean, std = mean_std(array, ddof=0)
    return math.inf if mean == 0.0 else std / abs(mean)


def itbs(rewards: PerTask, costs: PerTask, lam: float = DEFAULT_LAMBDA) -> float:
    """Inter-Task Balance Score (eq. 24): CV(rewards) + lam CV(costs); lower is better.

    The per-task values are normalized; one task gives 0. See `coefficient_of_variation`.
    """
    r, c = _per_task("ITBS", rewards=rewards, costs=costs)
    check_lambda(lam)
    return coefficient_of_variation(r) + lam * coefficient_of_variation(c)


@dataclass(frozen=True)
class LambdaPoint:
    """TSRS and ITBS at one lambda; `tsrs` is None when no references were given."""

    lam: float
    tsrs: float | None
    itbs: float


def lambda_sweep(rewards: PerTask, costs: PerTask, ref_rewards: PerTask | None = None,
                 ref_costs: PerTask | None = None, lams: Sequence[float] = SWEEP_LAMBDAS,
                 eps: float = EPS) -> list[LambdaPoint]:
    """TSRS and ITBS at each lambda (App. E.4 sweeps 0, 0.25, 0.5, 0.75, 1).

    Without references (`ref_rewards` and `ref_costs` both None) only ITBS is computed.
    """
    if (ref_rewards is None) != (ref_costs is None):
        raise ValueError("lambda sweep: give both ref_rewards and ref_costs, or neither")
    points = []
    for lam in lams:
        score = None if ref_rewards is None or ref_costs is None \
            else tsrs(rewards, costs, ref_rewards, ref_costs, lam, eps)
        points.append(LambdaPoint(float(lam), score, itbs(rewards, costs, lam)))
    return points
