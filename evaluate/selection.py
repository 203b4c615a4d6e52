"""Rollouts that score a model while it trains (`train.select=rollout`, train/selection.py).

The trainer sits below evaluation, so it does not roll out a policy itself: whoever starts a
run (`geodt train`) passes `rollout_values` in as the trainer's `rollout_scorer`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from geodt.evaluate.metrics import normalized_cost, normalized_reward
from geodt.evaluate.rollout import Job, Policy, Target, rollout
from geodt.train.selection import SELECT_SEED_OFFSET


def rollout_values(trainer: Any) -> dict[str, float]:
    """Mean over tasks of the mean normalized reward and cost of the selection episodes: a
    `train.selection.RolloutScorer` of the trainer's model."""
    cfg = trainer.config
    episodes = cfg.train.select_episodes
    policy = Policy(trainer.model, trainer.device)
    rewards, costs = [], []
    for task in trainer.data.tasks:
        r_min, r_max = task.entry.reward_range
        target = Target(float(r_max), float(task.entry.kappa))
        jobs = [Job(target, SELECT_SEED_OFFSET + cfg.train.seed, e) for e in range(episodes)]
        outcomes = rollout(policy, trainer.data, task, jobs, episodes, cfg.model.context,
                           cfg.prompt.length)
        rewards.append(np.mean([normalized_reward(o.returns, r_min, r_max) for o in outcomes]))
        costs.append(np.mean([normalized_cost(o.cost, task.entry.kappa) for o in outcomes]))
    return {"reward": float(np.mean(rewards)), "cost": float(np.mean(costs))}
