"""Which checkpoint becomes `best.pt` (`train.select`).

Every `train.eval_every` steps the trainer scores the model and keeps the best score so far:

- `loss` (default): the negative log-likelihood of the eval split's actions (eq. 18's first
  term) on a fixed batch, dropout off; lower is better. BC's is the mean squared error of those
  actions (`held_out_term`); BCQ-L and CPQ have none and default to `rollout`. The temperature
  terms are left out: the trained loss equals nll + alpha * act_dim plus the auxiliary terms,
  so a choice by it would follow the learned temperature alpha rather than how well the policy
  explains held-out actions.
- `rollout`: `train.select_episodes` episodes per task in the real environment, at the target
  return r_max and the target cost kappa of the task (the defaults of `geodt eval`), scored by
  the mean over tasks of normalized cost (eq. 21) and normalized reward (eq. 20). OSRL keeps the
  checkpoint with the lowest cost and breaks ties by the highest reward; here every safe score
  (normalized cost <= 1) ties on cost, so among safe checkpoints the highest reward wins, and
  while none is safe the lowest cost does (then the highest reward). The episodes are the same at
  every evaluation (seeds of their own, apart from `geodt eval`'s 0, 1, 2) in fresh envs.
  Rolling out is the evaluation layer's work, above this one: the trainer is given a
  `RolloutScorer` (`geodt train` passes geodt.evaluate.selection.rollout_values).

`eval.csv` logs the held-out term (`nll`, BC's `mse`) and `loss` (the total, for reference) at
every evaluation, and `reward` and `cost` with `rollout`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

from geodt.dataset.errors import ManifestError
from geodt.train.models import MODELS

SELECTIONS = ("loss", "rollout")
SAFE_COST = 1.0  # normalized cost at which a policy is safe (eq. 21)
SELECT_SEED_OFFSET = 10_000  # selection episodes use seeds apart from geodt eval's 0, 1, 2
# The trainer's model scored by rollouts: {"reward": ..., "cost": ...}, the means over tasks of
# the selection episodes' normalized reward and cost.
RolloutScorer = Callable[[Any], dict[str, float]]


@dataclass(frozen=True)
class Score:
    """One evaluation: the step, what is logged, and the sort key (lower is better)."""

    step: int
    values: dict[str, float]
    key: tuple[float, ...]

    def to_dict(self) -> dict[str, Any]:
        """Plain data for a checkpoint."""
        return {**asdict(self), "key": list(self.key)}

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> Score | None:
        return None if data is None else cls(int(data["step"]), dict(data["values"]),
                                             tuple(data["key"]))

    def better_than(self, other: Score | None) -> bool:
        """Strictly better (an equal score keeps the earlier checkpoint)."""
        return other is None or self.key < other.key

    def describe(self) -> str:
        """E.g. "step 2000, nll 1.2345, loss 0.9876"."""
        return ", ".join([f"step {self.step}", *(f"{k} {v:.4f}" for k, v in self.values.items())])


def rollout_key(cost: float, reward: float) -> tuple[float, float]:
    """Sort key of a rollout score: cost first, every safe cost counting as SAFE_COST, then
    the higher reward."""
    return (max(cost, SAFE_COST), -reward)


def held_out_term(model: str) -> str | None:
    """The loss term `train.select=loss` minimises for a model ("loss/nll" for the
    Transformers, "loss/mse" for BC), or None when it has none (BCQ-L, CPQ): its registry
    entry's `held_out_term`."""
    return MODELS[model].held_out_term


def held_out_name(term: str) -> str:
    """The eval.csv column of a held-out term: "loss/nll" -> "nll"."""
    return term.rsplit("/", 1)[-1]


def check_selection(select: str, data: Any, rollout_scorer: RolloutScorer | None) -> None:
    """`rollout` needs a scorer of rollouts and every task's reward range to normalize rewards
    (eq. 20)."""
    if select != "rollout":
        return
    if rollout_scorer is None:
        raise ValueError("train.select=rollout: the trainer needs a rollout_scorer "
                         "(geodt.evaluate.selection.rollout_values)")
    for task in data.tasks:
        r_min, r_max = task.entry.reward_range
        if not r_max > r_min:
            raise ManifestError(data.manifest.path, f"{task.entry.id}.reward_range",
                                f"[{r_min:g}, {r_max:g}]; train.select=rollout normalizes reward "
                                "(eq. 20) and needs r_max > r_min")


def score(trainer: Any, eval_terms: dict[str, float]) -> Score:
    """The trainer's model scored by `train.select` (rollouts on the main process only)."""
    values = dict(eval_terms)
    if trainer.config.train.select == "rollout":
        if not trainer.dist.main:  # only the main process keeps checkpoints
            return Score(trainer.step, values, (math.inf,))
        values |= trainer.rollout_scorer(trainer)
        return Score(trainer.step, values, rollout_key(values["cost"], values["reward"]))
    term = held_out_term(trainer.config.model.name)
    if term is None:
        raise ValueError(f"train.select=loss: {trainer.config.model.name} has no held-out term")
    return Score(trainer.step, values, (values[held_out_name(term)],))
