"""PPO-Lagrangian on stable-baselines3's PPO, extended through SB3's own hooks.

- `CostRolloutBuffer` (a `RolloutBuffer` subclass) also stores per-step costs and cost values and
  computes cost advantages with the same GAE recursion SB3 uses for rewards.
- `CostCallback` runs inside SB3's rollout loop. `on_step` stores the raw `info["cost"]` (seen
  before SB3 changes anything) and remembers the terminal observation of every time-limit
  truncation. `on_rollout_end` (after SB3 computed reward advantages, before `train()`) evaluates
  the cost critic on the whole rollout in one batch (it does not change during a rollout, so
  this equals evaluating it step by step), adds the truncation bootstrap
  gamma * V_c(terminal observation) to the cost of truncated steps (as SB3 does for rewards),
  computes cost advantages, updates lambda from the undiscounted costs of the episodes completed
  in that rollout, replaces the advantages the policy is trained on with
  (A_r - lambda A_c) / (1 + lambda), and fits the cost critic.
- `PPOLagrangian` (a small PPO subclass) owns the separate cost critic, its optimizer and the
  multiplier, and adds `CostCallback` to every `learn()`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback, CallbackList

from collect.lagrange import make_multiplier

CostLimit = Callable[[float], float]  # fraction of training done -> threshold
COST_CRITIC_BATCH = 1024


def gae(rewards: np.ndarray, values: np.ndarray, episode_starts: np.ndarray,
        last_values: np.ndarray, last_dones: np.ndarray, gamma: float,
        lam: float) -> tuple[np.ndarray, np.ndarray]:
    """GAE(lambda) advantages and lambda-returns over a (steps, envs) rollout.

    `episode_starts[t]` marks that step t began a new episode (so t-1 ended one); `last_values`
    and `last_dones` describe the state after the final step. Truncated episodes must already
    carry their bootstrap in `rewards`.
    """
    advantages = np.zeros_like(rewards, dtype=np.float32)
    running = np.zeros(rewards.shape[1], dtype=np.float32)
    for t in reversed(range(len(rewards))):
        if t == len(rewards) - 1:
            next_non_terminal = 1.0 - last_dones.astype(np.float32)
            next_values = last_values
        else:
            next_non_terminal = 1.0 - episode_starts[t + 1]
            next_values = values[t + 1]
        delta = rewards[t] + gamma * next_values * next_non_terminal - values[t]
        running = delta + gamma * lam * next_non_terminal * running
        advantages[t] = running
    return advantages, advantages + values


def constant_cost_limit(threshold: float) -> CostLimit:
    """A threshold that stays put."""
    return lambda _done: threshold


def linear_cost_limit(start: float, end: float) -> CostLimit:
    """A threshold that moves linearly from `start` to `end` over the run (DSRL style)."""
    return lambda done: start + (end - start) * min(max(done, 0.0), 1.0)


class CostRolloutBuffer(RolloutBuffer):
    """A rollout buffer that also holds costs, cost values and cost advantages."""

    def reset(self) -> None:
        super().reset()
        shape = (self.buffer_size, self.n_envs)
        self.costs = np.zeros(shape, dtype=np.float32)
        self.cost_values = np.zeros(shape, dtype=np.float32)
        self.cost_advantages = np.zeros(shape, dtype=np.float32)
        self.cost_returns = np.zeros(shape, dtype=np.float32)

    def add_costs(self, costs: np.ndarray) -> None:
        """Raw costs of the step `add()` will store next."""
        self.costs[self.pos] = costs

    def compute_cost_advantage(self, last_cost_values: np.ndarray, dones: np.ndarray) -> None:
        self.cost_advantages, self.cost_returns = gae(
            self.costs, self.cost_values, self.episode_starts, last_cost_values, dones,
            self.gamma, self.gae_lambda)


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int = 1) -> th.nn.Sequential:
    """A tanh MLP (SB3's default activation for PPO)."""
    layers: list[th.nn.Module] = []
    for width in hidden:
        layers += [th.nn.Linear(in_dim, width), th.nn.Tanh()]
        in_dim = width
    layers.append(th.nn.Linear(in_dim, out_dim))
    return th.nn.Sequential(*layers)


class PPOLagrangian(PPO):
    """PPO whose policy is trained on cost-penalized advantages with an adaptive multiplier."""

    def __init__(self, policy: Any, env: Any, cost_limit: float | CostLimit = 10.0,
                 lagrangian: str = "pid", cost_net_arch: Sequence[int] = (128, 128),
                 **kwargs: Any) -> None:
        self.cost_limit = cost_limit if callable(cost_limit) else constant_cost_limit(cost_limit)
        self.multiplier = make_multiplier(lagrangian)
        self.cost_net_arch = tuple(cost_net_arch)
        self.policy_updates = 0
        self.last_episode_cost = float("nan")
        kwargs.setdefault("rollout_buffer_class", CostRolloutBuffer)
        super().__init__(policy, env, **kwargs)

    def _setup_model(self) -> None:
        super()._setup_model()
        obs_dim = int(np.prod(self.observation_space.shape))
        self.cost_critic = mlp(obs_dim, self.cost_net_arch).to(self.device)
        self.cost_optimizer = th.optim.Adam(self.cost_critic.parameters(), lr=self.lr_schedule(1))

    def current_cost_limit(self) -> float:
        """The threshold now (it moves only under a linear schedule)."""
        return float(self.cost_limit(1.0 - self._current_progress_remaining))

    def predict_cost_values(self, obs: np.ndarray) -> np.ndarray:
        """V_c for raw observations of any leading shape, flattened: (..., obs) -> (prod(...),)."""
        obs_dim = int(np.prod(self.observation_space.shape))
        with th.no_grad():
            tensor = th.as_tensor(np.asarray(obs), dtype=th.float32, device=self.device)
            return self.cost_critic(tensor.reshape(-1, obs_dim)).cpu().numpy().ravel()

    def fit_cost_critic(self) -> float:
        """Regress V_c on the rollout's cost returns (n_epochs passes of minibatches).

        The regression uses minibatches of COST_CRITIC_BATCH (at least the policy's batch):
        a plain MSE fit needs no small batches, and this keeps the fit a small share of a
        rollout's time.
        """
        buffer: CostRolloutBuffer = self.rollout_buffer  # type: ignore[assignment]
        obs = th.as_tensor(buffer.observations.reshape(-1, buffer.observations.shape[-1]),
                           dtype=th.float32, device=self.device)
        targets = th.as_tensor(buffer.cost_returns.reshape(-1), device=self.device)
        losses = []
        for _ in range(self.n_epochs):
            order = th.randperm(len(obs), device=self.device)
            for batch in order.split(max(self.batch_size, COST_CRITIC_BATCH)):
                loss = th.nn.functional.mse_loss(self.cost_critic(obs[batch]).ravel(),
                                                 targets[batch])
                self.cost_optimizer.zero_grad()
                loss.backward()
                th.nn.utils.clip_grad_norm_(self.cost_critic.parameters(), self.max_grad_norm)
                self.cost_optimizer.step()
                losses.append(loss.item())
        return float(np.mean(losses))

    def learn(self, total_timesteps: int, callback: Any = None, **kwargs: Any) -> PPOLagrangian:
        extra = callback if isinstance(callback, list) else [callback] if callback else []
        return super().learn(total_timesteps, CallbackList([CostCallback(), *extra]), **kwargs)


class CostCallback(BaseCallback):
    """The Lagrangian part of PPO-Lagrangian, run at SB3's rollout hooks."""

    model: PPOLagrangian

    def _on_training_start(self) -> None:
        self.running_cost = np.zeros(self.training_env.num_envs)
        self.completed_costs: list[float] = []
        self.truncations: list[tuple[int, int, np.ndarray]] = []  # (step, env, final obs)

    def _on_step(self) -> bool:
        infos, dones = self.locals["infos"], self.locals["dones"]
        buffer: CostRolloutBuffer = self.model.rollout_buffer  # type: ignore[assignment]
        raw = np.array([float(info.get("cost", 0.0)) for info in infos])
        buffer.add_costs(raw)
        for i in np.flatnonzero(dones):
            final = infos[i].get("terminal_observation")
            if infos[i].get("TimeLimit.truncated") and final is not None:
                self.truncations.append((buffer.pos, int(i), final))
        self.running_cost += raw
        for i in np.flatnonzero(dones):
            self.completed_costs.append(float(self.running_cost[i]))
            self.running_cost[i] = 0.0
        return True

    def _on_rollout_end(self) -> None:
        model = self.model
        buffer: CostRolloutBuffer = model.rollout_buffer  # type: ignore[assignment]
        steps, envs = buffer.costs.shape
        buffer.cost_values = model.predict_cost_values(buffer.observations).reshape(steps, envs)
        if self.truncations:
            t, i, final = zip(*self.truncations, strict=True)
            buffer.costs[list(t), list(i)] += model.gamma * model.predict_cost_values(
                np.stack(final))
            self.truncations = []
        buffer.compute_cost_advantage(model.predict_cost_values(self.locals["new_obs"]),
                                      self.locals["dones"])
        limit = model.current_cost_limit()
        if self.completed_costs:
            mean_cost = float(np.mean(self.completed_costs))
            model.multiplier.update(mean_cost, limit)
            model.logger.record("rollout/ep_cost_mean", mean_cost)
            model.last_episode_cost = mean_cost
        lam = model.multiplier.value
        buffer.advantages = (buffer.advantages - lam * buffer.cost_advantages) / (1.0 + lam)
        model.logger.record("train/cost_value_loss", model.fit_cost_critic())
        model.logger.record("train/lagrange_multiplier", lam)
        model.logger.record("rollout/cost_limit", limit)
        self.completed_costs = []
        model.policy_updates += 1
