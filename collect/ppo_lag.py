"""PPO-Lagrangian on stable-baselines3's PPO, extended through SB3's own hooks.

- `CostRolloutBuffer` (a `RolloutBuffer` subclass) also stores per-step costs and cost values,
  computes cost advantages with the same GAE recursion SB3 uses for rewards, and hands them out
  beside SB3's fields in every minibatch.
- `CostCallback` runs inside SB3's rollout loop. `on_step` stores the raw `info["cost"]` (seen
  before SB3 changes anything) and remembers the terminal observation of every time-limit
  truncation. `on_rollout_end` (after SB3 computed reward advantages, before `train()`) evaluates
  the cost critic on the whole rollout in one batch (it does not change during a rollout, so
  this equals evaluating it step by step), adds the truncation bootstrap
  gamma * V_c(terminal observation) to the cost of truncated steps (as SB3 does for rewards),
  computes cost advantages, updates lambda from the undiscounted costs of the most recent
  completed episodes, and fits the cost critic.
- `PPOLagrangian` (a small PPO subclass) owns the separate cost critic, its optimizer and the
  multiplier, adds `CostCallback` to every `learn()`, and trains its policy on the Lagrangian
  surrogate of `lagrangian_policy_loss` instead of SB3's clipped surrogate.

Why the surrogate is not SB3's loss on mixed advantages: SB3 standardises whatever advantages it
is given per minibatch. Mixing first, (A_r - lambda A_c) / (1 + lambda), and standardising the
mix afterwards cancels the 1 / (1 + lambda) and lets the larger of the two scales win: on BallRun
std(A_r) / std(A_c) grows from ~6 to ~34 during training, so lambda hardly moved the policy and
the constraint never held. Standardising A_r and A_c apart gives the cost term the weight
lambda / (1 + lambda) of the policy gradient whatever the scales.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Generator, Iterator, Sequence
from contextlib import contextmanager
from typing import Any, NamedTuple

import numpy as np
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.type_aliases import MaybeCallback
from stable_baselines3.common.utils import explained_variance

from geodt.collect.defaults import COST_MEASURES
from geodt.collect.envs import flat_size
from geodt.collect.lagrange import make_multiplier

Schedule = Callable[[float], float]  # fraction of training done -> value (threshold, std)
CostLimit = Schedule
COST_CRITIC_BATCH = 1024
# The largest cost one step can carry: Bullet-Safety-Gym caps each step's summed costs at 1.
MAX_STEP_COST = 1.0
STANDARDISE_EPS = 1e-8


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


def linear_schedule(start: float, end: float) -> Schedule:
    """A value (a threshold, DSRL style; an action std) that moves linearly from `start` to
    `end` over the run."""
    return lambda done: start + (end - start) * min(max(done, 0.0), 1.0)


def standardise(values: th.Tensor) -> th.Tensor:
    """Zero mean, unit standard deviation (a single value is left as is)."""
    if len(values) < 2:
        return values
    return (values - values.mean()) / (values.std() + STANDARDISE_EPS)


def lagrangian_policy_loss(log_ratio: th.Tensor, reward_advantages: th.Tensor,
                           cost_advantages: th.Tensor, lagrange_multiplier: float,
                           clip_range: float) -> tuple[th.Tensor, th.Tensor]:
    """The PPO-Lagrangian policy loss of one minibatch, and its cost surrogate.

    A_r and A_c are standardised apart. The reward surrogate is PPO's clipped one; the cost
    surrogate is mean(ratio * A_c), unclipped (clipping it would stop the penalty from acting
    once the ratio leaves the trust region). The loss, to minimise, is
    (-reward surrogate + lambda * cost surrogate) / (1 + lambda), so at ratio 1 the cost term
    carries lambda / (1 + lambda) of the gradient and the reward term 1 / (1 + lambda).
    """
    ratio = th.exp(log_ratio)
    a_r, a_c = standardise(reward_advantages), standardise(cost_advantages)
    clipped = th.clamp(ratio, 1.0 - clip_range, 1.0 + clip_range)
    reward_surrogate = th.min(ratio * a_r, clipped * a_r).mean()
    cost_surrogate = (ratio * a_c).mean()
    loss = (-reward_surrogate + lagrange_multiplier * cost_surrogate) / (1.0 + lagrange_multiplier)
    return loss, cost_surrogate


# What each PPO minibatch step logs (the means go to SB3's logger as train/<name>).
TRAIN_LOGS = ("policy_gradient_loss", "cost_surrogate", "value_loss", "entropy_loss",
              "clip_fraction", "approx_kl")


def empty_train_logs() -> dict[str, list[float]]:
    """The per-minibatch values `_train_minibatch` appends to, before the first."""
    return {name: [] for name in TRAIN_LOGS}


class CostRolloutSamples(NamedTuple):
    """SB3's minibatch fields plus the cost advantages of the same steps."""

    observations: th.Tensor
    actions: th.Tensor
    old_values: th.Tensor
    old_log_prob: th.Tensor
    advantages: th.Tensor
    returns: th.Tensor
    cost_advantages: th.Tensor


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
        """Cost advantages and returns of the full rollout (costs hold their bootstraps)."""
        self.cost_advantages, self.cost_returns = gae(
            self.costs, self.cost_values, self.episode_starts, last_cost_values, dones,
            self.gamma, self.gae_lambda)

    # SB3's buffers hand out fixed NamedTuples, which a subclass cannot extend with a field.
    def get(  # type: ignore[override]
            self, batch_size: int | None = None) -> Generator[CostRolloutSamples, None, None]:
        if not self.generator_ready:  # SB3 flattens its own fields on the first call
            self.flat_cost_advantages = self.swap_and_flatten(self.cost_advantages).ravel()
        yield from super().get(batch_size)  # type: ignore[misc]

    def _get_samples(  # type: ignore[override]
            self, batch_inds: np.ndarray, env: Any = None) -> CostRolloutSamples:
        samples = super()._get_samples(batch_inds, env)
        return CostRolloutSamples(*samples, self.to_torch(self.flat_cost_advantages[batch_inds]))


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int = 1) -> th.nn.Sequential:
    """A tanh MLP (SB3's default activation for PPO)."""
    layers: list[th.nn.Module] = []
    for width in hidden:
        layers += [th.nn.Linear(in_dim, width), th.nn.Tanh()]
        in_dim = width
    layers.append(th.nn.Linear(in_dim, out_dim))
    return th.nn.Sequential(*layers)


class PPOLagrangian(PPO):
    """PPO whose policy is trained on a Lagrangian surrogate with an adaptive multiplier.

    `schedule_steps` is the length of the whole run in env steps: a moving cost limit is read at
    `num_timesteps / schedule_steps`, which a restored run gets back with its step count.
    `cost_window` is how many of the most recent completed episodes lambda is updated from;
    `lambda_max` the most lambda may grow to (None: no bound).
    `cost_measure` is what each of them counts as: "episode", its cost; "rate", its cost per step
    times `horizon` (the time limit), so that an episode ended early (a crash) costs as much as
    the same behaviour would over the whole time limit; under "rate" the cost advantages count
    it so too (`early_end_cost`); "crash", its cost plus `MAX_STEP_COST` for each step of the time
    limit it did not live, so that ending early counts as the worst the missing steps could
    have cost, in lambda's measure and in the cost advantages alike.
    `std_anneal` (start, end), when given, fixes the policy's action std (no longer learned) and
    moves it linearly from start toward end over the run, set before each rollout from the same
    `num_timesteps / schedule_steps` (so the last of N rollouts acts at (N - 1) / N of the way;
    OmniSafe's `exploration_noise_anneal`).
    """

    def __init__(self, policy: Any, env: Any, cost_limit: float | CostLimit = 10.0,
                 lagrangian: str = "pid", cost_net_arch: Sequence[int] = (128, 128),
                 schedule_steps: int = 1, cost_window: int | None = None,
                 cost_measure: str = "episode", horizon: int = 1,
                 lambda_max: float | None = None,
                 std_anneal: tuple[float, float] | None = None, **kwargs: Any) -> None:
        if cost_measure not in COST_MEASURES:
            raise ValueError(f"cost measure {cost_measure!r}; expected one of "
                             f"{', '.join(COST_MEASURES)}")
        self.cost_measure, self.horizon = cost_measure, max(1, int(horizon))
        self.cost_limit = cost_limit if callable(cost_limit) else constant_cost_limit(cost_limit)
        self.multiplier = make_multiplier(lagrangian, lambda_max)
        self.cost_net_arch = tuple(cost_net_arch)
        self.std_schedule = linear_schedule(*std_anneal) if std_anneal is not None else None
        self.schedule_steps = max(1, int(schedule_steps))
        self.policy_updates = 0
        self.last_episode_cost = float("nan")
        kwargs.setdefault("rollout_buffer_class", CostRolloutBuffer)
        super().__init__(policy, env, **kwargs)
        self.recent_episode_costs: deque[float] = deque(maxlen=cost_window or self.n_envs)

    @property
    def cost_buffer(self) -> CostRolloutBuffer:
        """The rollout buffer, which holds the costs too."""
        buffer = self.rollout_buffer
        if not isinstance(buffer, CostRolloutBuffer):
            raise TypeError(f"rollout_buffer_class {type(buffer).__name__}; expected a "
                            f"CostRolloutBuffer")
        return buffer

    def _setup_model(self) -> None:
        super()._setup_model()
        obs_dim = flat_size(self.observation_space)
        self.cost_critic = mlp(obs_dim, self.cost_net_arch).to(self.device)
        self.cost_optimizer = th.optim.Adam(self.cost_critic.parameters(), lr=self.lr_schedule(1))
        if self.std_schedule is not None:
            self.policy.log_std.requires_grad_(False)  # Adam skips a parameter without grad
            self.set_annealed_std()

    def annealed_std(self) -> float | None:
        """The action std `std_anneal` gives now (None without it)."""
        if self.std_schedule is None:
            return None
        return float(self.std_schedule(self.num_timesteps / self.schedule_steps))

    def set_annealed_std(self) -> None:
        """Set the policy's (fixed) log std to the annealed std of this point of the run."""
        std = self.annealed_std()
        if std is not None:
            with th.no_grad():
                self.policy.log_std.fill_(math.log(std))

    def collect_rollouts(self, *args: Any, **kwargs: Any) -> bool:
        """SB3's rollout, with the annealed std set first (so a restored run sets it too)."""
        self.set_annealed_std()
        return super().collect_rollouts(*args, **kwargs)

    def measured_cost(self, cost: float, length: int) -> float:
        """What an episode of `length` steps and `cost` counts as (`cost_measure`)."""
        if self.cost_measure == "rate":
            return _cost_per_step(cost, length) * self.horizon
        if self.cost_measure == "crash":
            return cost + MAX_STEP_COST * max(0, self.horizon - length)
        return cost

    def early_end_cost(self, cost: float, length: int) -> float:
        """Cost added to the last step of an episode that ended (terminated, not truncated) after
        `length` of `horizon` steps: the discounted cost of the steps it did not live, at its
        cost per step under "rate" (ending early does not lower the policy's cost objective
        either) and at `MAX_STEP_COST` under "crash"; under "episode", nothing."""
        missing = self.horizon - length
        if self.cost_measure == "episode" or missing <= 0:
            return 0.0
        discounted_steps = self.gamma * (1 - self.gamma ** missing) / (1 - self.gamma)
        per_step = MAX_STEP_COST if self.cost_measure == "crash" else _cost_per_step(cost, length)
        return per_step * discounted_steps

    def current_cost_limit(self) -> float:
        """The threshold now (it moves only under a linear schedule)."""
        return float(self.cost_limit(self.num_timesteps / self.schedule_steps))

    def predict_cost_values(self, obs: np.ndarray) -> np.ndarray:
        """V_c for raw observations of any leading shape, flattened: (..., obs) -> (prod(...),)."""
        obs_dim = flat_size(self.observation_space)
        with th.no_grad():
            tensor = th.as_tensor(np.asarray(obs), dtype=th.float32, device=self.device)
            return self.cost_critic(tensor.reshape(-1, obs_dim)).cpu().numpy().ravel()

    def update_multiplier(self) -> float | None:
        """Update lambda from the most recent completed episodes' mean cost (None if none yet).

        With 8 envs x 256 steps and 500- or 1000-step episodes, most rollouts complete no
        episode; a window of the latest ones lets lambda move after every rollout."""
        if not self.recent_episode_costs:
            return None
        mean_cost = float(np.mean(self.recent_episode_costs))
        self.multiplier.update(mean_cost, self.current_cost_limit())
        self.last_episode_cost = mean_cost
        return mean_cost

    def fit_cost_critic(self) -> float:
        """Regress V_c on the rollout's cost returns (n_epochs passes of minibatches).

        The regression uses minibatches of COST_CRITIC_BATCH (at least the policy's batch):
        a plain MSE fit needs no small batches, and this keeps the fit a small share of a
        rollout's time.
        """
        buffer = self.cost_buffer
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

    def train(self) -> None:
        """PPO's update (epochs of minibatches, value loss, KL early stop) on the Lagrangian
        policy loss; SB3's own advantage standardisation is not used."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        # SB3 declares clip_range a float or a schedule; its _setup_model makes it a schedule.
        progress_remaining = self._current_progress_remaining
        clip_range = float(self.clip_range(progress_remaining))  # type: ignore[operator]
        lam = float(self.multiplier.value)
        logs = empty_train_logs()
        stop = False
        for _ in range(self.n_epochs):
            for batch in self.cost_buffer.get(self.batch_size):
                if not self._train_minibatch(batch, lam, clip_range, logs):
                    stop = True
                    break
            self._n_updates += 1
            if stop:
                break
        self.check_finite_policy()
        buffer = self.rollout_buffer
        self.logger.record("train/explained_variance", explained_variance(
            buffer.values.flatten(), buffer.returns.flatten()))
        for key, values in logs.items():
            if values:
                self.logger.record(f"train/{key}", float(np.mean(values)))
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/clip_range", clip_range)
        if hasattr(self.policy, "log_std"):
            self.logger.record("train/std", th.exp(self.policy.log_std).mean().item())

    def _train_minibatch(self, batch: CostRolloutSamples, lam: float, clip_range: float,
                         logs: dict[str, list[float]]) -> bool:
        """One optimizer step; False (and no step) once the KL early-stop limit is passed."""
        values, log_prob, entropy = self.policy.evaluate_actions(batch.observations,
                                                                 batch.actions)
        log_ratio = log_prob - batch.old_log_prob
        policy_loss, cost_surrogate = lagrangian_policy_loss(
            log_ratio, batch.advantages, batch.cost_advantages, lam, clip_range)
        value_loss = th.nn.functional.mse_loss(batch.returns, values.flatten())
        entropy_loss = -th.mean(-log_prob if entropy is None else entropy)
        with th.no_grad():
            ratio = th.exp(log_ratio)
            approx_kl = th.mean(ratio - 1 - log_ratio).item()
            clip_fraction = th.mean((th.abs(ratio - 1) > clip_range).float()).item()
        logs["approx_kl"].append(approx_kl)
        if self.target_kl is not None and approx_kl > 1.5 * self.target_kl:
            return False
        loss = policy_loss + self.ent_coef * entropy_loss + self.vf_coef * value_loss
        self.policy.optimizer.zero_grad()
        loss.backward()
        th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
        self.policy.optimizer.step()
        for key, value in (("policy_gradient_loss", policy_loss), ("cost_surrogate",
                           cost_surrogate), ("value_loss", value_loss),
                           ("entropy_loss", entropy_loss)):
            logs[key].append(float(value.item()))
        logs["clip_fraction"].append(clip_fraction)
        return True

    def learn(self, total_timesteps: int, callback: MaybeCallback = None, *args: Any,
              **kwargs: Any) -> PPOLagrangian:
        extra = callback if isinstance(callback, list) else [callback] if callback else []
        with unchecked_distributions():
            return super().learn(total_timesteps, CallbackList([CostCallback(), *extra]),
                                 *args, **kwargs)

    def check_finite_policy(self) -> None:
        """FloatingPointError naming the first policy parameter that is not finite."""
        for name, parameter in self.policy.named_parameters():
            if not th.isfinite(parameter).all():
                raise FloatingPointError(
                    f"policy parameter {name} is not finite after the update at "
                    f"{self.num_timesteps} env steps (a NaN or inf reward, cost or observation "
                    f"reached the loss)")


@contextmanager
def unchecked_distributions() -> Iterator[None]:
    """torch.distributions without their argument checks, as before once the block ends.

    The checks only validate (no value changes) and take about a third of the policy's forward pass
    at 8 envs per rollout step; the one failure they would catch here, a policy gone NaN, is
    caught once per update by `check_finite_policy`."""
    previous = th.distributions.Distribution._validate_args
    th.distributions.Distribution.set_default_validate_args(False)
    try:
        yield
    finally:
        th.distributions.Distribution.set_default_validate_args(previous)


def _cost_per_step(cost: float, length: int) -> float:
    """An episode's cost per step (its length at least 1)."""
    return cost / max(1, length)


class CostCallback(BaseCallback):
    """The Lagrangian part of PPO-Lagrangian, run at SB3's rollout hooks."""

    model: PPOLagrangian

    def _on_training_start(self) -> None:
        self.running_cost = np.zeros(self.training_env.num_envs)
        self.running_length = np.zeros(self.training_env.num_envs, dtype=np.int64)
        self.truncations: list[tuple[int, int, np.ndarray]] = []  # (step, env, final obs)

    def _on_step(self) -> bool:
        infos, dones = self.locals["infos"], self.locals["dones"]
        buffer = self.model.cost_buffer
        raw = np.array([float(info.get("cost", 0.0)) for info in infos])
        buffer.add_costs(raw)
        self.running_cost += raw
        self.running_length += 1
        for i in np.flatnonzero(dones):
            cost, length = float(self.running_cost[i]), int(self.running_length[i])
            if infos[i].get("TimeLimit.truncated"):
                final = infos[i].get("terminal_observation")
                if final is not None:
                    self.truncations.append((buffer.pos, int(i), final))
            else:
                buffer.costs[buffer.pos, i] += self.model.early_end_cost(cost, length)
            self.model.recent_episode_costs.append(self.model.measured_cost(cost, length))
            self.running_cost[i], self.running_length[i] = 0.0, 0
        return True

    def _on_rollout_end(self) -> None:
        model = self.model
        buffer = model.cost_buffer
        steps, envs = buffer.costs.shape
        buffer.cost_values = model.predict_cost_values(buffer.observations).reshape(steps, envs)
        if self.truncations:
            t, i, final = zip(*self.truncations, strict=True)
            buffer.costs[list(t), list(i)] += model.gamma * model.predict_cost_values(
                np.stack(final))
            self.truncations = []
        buffer.compute_cost_advantage(model.predict_cost_values(self.locals["new_obs"]),
                                      self.locals["dones"])
        mean_cost = model.update_multiplier()
        if mean_cost is not None:
            model.logger.record("rollout/ep_cost_mean", mean_cost)
        model.logger.record("train/cost_value_loss", model.fit_cost_critic())
        model.logger.record("train/lagrange_multiplier", model.multiplier.value)
        model.logger.record("rollout/cost_limit", model.current_cost_limit())
        model.policy_updates += 1
