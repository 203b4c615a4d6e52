"""FISOR: feasibility-guided safe offline RL (Zheng et al., ICLR 2024), multi-task.

Parts (the paper's Table 6: hidden 256, mish in the actor, learning rates 3e-4, tau 0.001 for
the actor's moving average; the rest from the authors' code):
- the diffusion actor: epsilon-prediction over `diffusion_steps` (5) steps of a VP noise
  schedule; its noise model reads [a_t, s, time features], the time features learnable Fourier
  features (32 frequencies drawn N(0, 0.2^2) -> cos and sin) through Linear 128, mish, Linear
  128; a
  residual trunk of `actor_blocks` (3) blocks (dropout, LayerNorm, Linear 4x width, mish, Linear)
  at width 256; its moving average `actor_target` (rate `actor_tau`) is the one that acts;
- IQL reward values: twin critics Q(s, a) (their minimum) and V(s), expectile 0.9;
- the feasibility values of Hamilton-Jacobi reachability: twin Qh(s, a) (their maximum) and
  Vh(s), with the per-step constraint signal h = +25 where the step costs, -1 where it does not;
  feasible means Vh <= 0. Critic targets follow at tau (0.005).

Losses, summed (each reaches its own part only):
- V: expectile 0.9 of Q_target - V; Q: (Q - (r + gamma (1 - done) V(s')))^2 over the twins.
- Vh: expectile 0.1 of Qh_target - Vh (Vh tends to the least violating data action);
  Qh: (Qh - y_h)^2, y_h = (1 - gamma) h + gamma max(h, Vh(s')), and y_h = h at the end.
- The actor: weighted denoising, mean of w x |eps_hat(a_t, s, t) - eps|^2 (summed over action
  dims) with t uniform and a_t = sqrt(abar_t) a + sqrt(1 - abar_t) eps; w = min(exp(5 (Vh -
  Qh)), 150) where the state is infeasible (Vh > 0), min(exp(3 (Q - V)), 100) where it is
  feasible and the action keeps it so (Qh <= 0), 0 where a feasible state's action leaves it.

Acting: 16 candidates sampled by the reverse DDPM chain of the averaged actor (clipped to
[-1, 1] after every step), the one with the smallest Qh taken. In evaluation mode the chain's
noise comes from a generator seeded with `sample_seed` at every call, so the policy is a fixed
function of the state (the authors draw fresh noise). Like the authors' code, training never
reads the cost limit: the constraint is a hard one, zero violation. Not conditioned on a target
cost.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from geodt.train.models.batch import ModelBatch
from geodt.train.models.transition import (
    EnsembleCritic,
    ExpectileConfig,
    TransitionModel,
    Transitions,
    ValueNet,
    advantage_weights,
    expectile_loss,
    soft_update,
    target_copy,
)

__all__ = ["FISOR", "FISORConfig", "vp_schedule"]


@dataclass
class FISORConfig(ExpectileConfig):
    """FISOR's settings: Table 6's rates and averaging, the authors' expectiles, guidance
    temperatures and clips, constraint signal, diffusion and candidate counts."""

    actor_tau: float = 0.001
    reward_expectile: float = 0.9
    feasibility_expectile: float = 0.9
    reward_temperature: float = 3.0
    cost_temperature: float = 5.0
    reward_weight_clip: float = 100.0
    cost_weight_clip: float = 150.0
    violation_signal: float = 25.0
    safe_signal: float = -1.0
    diffusion_steps: int = 5
    candidates: int = 16
    actor_blocks: int = 3
    time_features: int = 32
    sample_seed: int = 0

    POSITIVE_INTEGERS = (*ExpectileConfig.POSITIVE_INTEGERS, "diffusion_steps", "candidates",
                         "actor_blocks", "time_features")
    POSITIVE = (*ExpectileConfig.POSITIVE, "reward_weight_clip", "cost_weight_clip",
                "violation_signal")
    OPEN_UNIT = (*ExpectileConfig.OPEN_UNIT, "reward_expectile", "feasibility_expectile",
                 "actor_tau")

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.safe_signal < 0 < self.violation_signal:
            raise ValueError(f"need safe_signal < 0 < violation_signal, got {self.safe_signal} "
                             f"and {self.violation_signal}")


def vp_schedule(steps: int, beta_min: float = 0.1, beta_max: float = 10.0) -> Tensor:
    """The variance-preserving schedule's alphas (steps,): alpha_t = exp(-beta_min / T - (beta_max
    - beta_min) (2 t - 1) / (2 T^2)) for t = 1..T; beta_t = 1 - alpha_t."""
    t = torch.arange(1, steps + 1, dtype=torch.float64)
    return torch.exp(-beta_min / steps - 0.5 * (beta_max - beta_min) * (2 * t - 1) / steps ** 2)


class Mish(nn.Module):
    """x tanh(softplus(x))."""

    def forward(self, x: Tensor) -> Tensor:
        return nn.functional.mish(x)


class ResidualBlock(nn.Module):
    """x + Linear(mish(Linear_4w(LayerNorm(dropout(x)))))."""

    def __init__(self, width: int, dropout: float) -> None:
        super().__init__()
        self.body = nn.Sequential(nn.Dropout(dropout), nn.LayerNorm(width),
                                  nn.Linear(width, 4 * width), Mish(), nn.Linear(4 * width, width))

    def forward(self, x: Tensor) -> Tensor:
        return x + self.body(x)


class NoiseModel(nn.Module):
    """eps_hat(a_t, s, t): time features -> mish MLP; [a_t, s, features] -> residual trunk."""

    TIME_WIDTH = 128

    def __init__(self, config: FISORConfig) -> None:
        super().__init__()
        self.frequencies = nn.Parameter(0.2 * torch.randn(config.time_features, 1))
        self.time = nn.Sequential(nn.Linear(2 * config.time_features, self.TIME_WIDTH), Mish(),
                                  nn.Linear(self.TIME_WIDTH, self.TIME_WIDTH))
        width = config.hidden_dim
        self.trunk = nn.Sequential(
            nn.Linear(config.act_dim + config.state_dim + self.TIME_WIDTH, width),
            *(ResidualBlock(width, config.dropout) for _ in range(config.actor_blocks)),
            Mish(), nn.Linear(width, config.act_dim))

    def forward(self, noisy_actions: Tensor, states: Tensor, t: Tensor) -> Tensor:
        angles = 2 * math.pi * t.to(states.dtype)[:, None] * self.frequencies.T
        features = self.time(torch.cat([angles.cos(), angles.sin()], -1))
        return self.trunk(torch.cat([noisy_actions, states, features], -1))


class FISOR(TransitionModel):
    """`forward(batch) -> ModelOutput` (the least violating of the sampled candidates),
    `loss(batch) -> (total, terms)`: the values', critics' and actor's losses summed."""

    config: FISORConfig
    config_class = FISORConfig
    targets = ("critic", "feasibility_critic")
    alphas: Tensor
    alpha_bars: Tensor

    def __init__(self, config: FISORConfig) -> None:
        super().__init__()
        self.config = config
        self.actor = NoiseModel(config)
        self.actor_target = target_copy(self.actor)
        self.critic = EnsembleCritic(2, config)
        self.feasibility_critic = EnsembleCritic(2, config)
        self.value = ValueNet(config)
        self.feasibility_value = ValueNet(config)
        self.critic_target = target_copy(self.critic)
        self.feasibility_critic_target = target_copy(self.feasibility_critic)
        alphas = vp_schedule(config.diffusion_steps)
        self.register_buffer("alphas", alphas.float(), persistent=False)
        self.register_buffer("alpha_bars", torch.cumprod(alphas, 0).float(), persistent=False)

    def train(self, mode: bool = True) -> FISOR:
        super().train(mode)
        self.actor_target.eval()
        return self

    def constraint_signal(self, costs: Tensor) -> Tensor:
        """h per step: `violation_signal` where the step costs, `safe_signal` where not."""
        cfg = self.config
        return torch.where(costs > 0, cfg.violation_signal, cfg.safe_signal).to(costs.dtype)

    @torch.no_grad()
    def targets_of(self, t: Transitions) -> tuple[Tensor, Tensor]:
        """The reward critic's Bellman target and the feasibility critic's reachability
        target (see the module docstring)."""
        gamma = self.config.gamma
        y = t.rewards + gamma * t.not_done * self.value(t.next_states)
        h = self.constraint_signal(t.costs)
        reach = (1 - gamma) * h + gamma * torch.maximum(h, self.feasibility_value(t.next_states))
        return y, torch.where(t.not_done > 0, reach, h)

    @torch.no_grad()
    def target_values(self, t: Transitions) -> tuple[Tensor, Tensor]:
        """Q_target(s, a) (min over twins) and Qh_target(s, a) (max) of the data's actions."""
        return (self.critic_target(t.states, t.actions).min(0).values,
                self.feasibility_critic_target(t.states, t.actions).max(0).values)

    @torch.no_grad()
    def guidance_weights(self, t: Transitions,
                         values: tuple[Tensor, Tensor] | None = None,
                         state_values: tuple[Tensor, Tensor] | None = None) -> Tensor:
        """w (B,) of the actor's weighted denoising (see the module docstring), from
        `target_values` and V(s), Vh(s) (each computed here when not given)."""
        cfg = self.config
        q, qh = self.target_values(t) if values is None else values
        v, vh = ((self.value(t.states), self.feasibility_value(t.states))
                 if state_values is None else state_values)
        recover = advantage_weights(vh - qh, cfg.cost_temperature, cfg.cost_weight_clip)
        improve = advantage_weights(q - v, cfg.reward_temperature, cfg.reward_weight_clip)
        feasible = vh <= 0
        return torch.where(feasible, improve * (qh <= 0).to(q.dtype), recover)

    def loss(self, batch: ModelBatch) -> tuple[Tensor, dict[str, Tensor]]:
        """The five parts' losses summed (see the module docstring)."""
        cfg = self.config
        t = Transitions.of(batch, cfg.cost_limit, cfg.gamma)
        y, y_reach = self.targets_of(t)
        q_target, qh_target = self.target_values(t)
        v, vh = self.value(t.states), self.feasibility_value(t.states)
        value = expectile_loss(q_target - v, cfg.reward_expectile)
        feasibility_value = expectile_loss(qh_target - vh, 1.0 - cfg.feasibility_expectile)
        critic = (self.critic(t.states, t.actions) - y).pow(2).mean(1).sum()
        feasibility = (self.feasibility_critic(t.states, t.actions) - y_reach).pow(2).mean(1).sum()
        weights = self.guidance_weights(t, (q_target, qh_target), (v.detach(), vh.detach()))
        error = self.denoising_error(t.states, t.actions)
        actor = (weights * error).mean()
        total = value + feasibility_value + critic + feasibility + actor
        return total, {
            "loss/total": total.detach(), "loss/value": value.detach(),
            "loss/feasibility_value": feasibility_value.detach(), "loss/critic": critic.detach(),
            "loss/feasibility_critic": feasibility.detach(), "loss/actor": actor.detach(),
            "policy/denoising_error": error.mean().detach(),
            "policy/weight": weights.mean(), "cost/feasible_share": (vh <= 0).float().mean(),
            "cost/q_limit": t.q_limit.mean().detach(),
        }

    def denoising_error(self, states: Tensor, actions: Tensor) -> Tensor:
        """|eps_hat - eps|^2 summed over action dims (B,), at a uniform step per row."""
        t = torch.randint(0, self.config.diffusion_steps, (states.shape[0],), device=states.device)
        noise = torch.randn_like(actions)
        abar = self.alpha_bars[t][:, None].to(actions.dtype)
        noisy = abar.sqrt() * actions + (1 - abar).sqrt() * noise
        return (self.actor(noisy, states, t) - noise).pow(2).sum(-1)

    @torch.no_grad()
    def sample(self, states: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """Candidates (n, B, A) from the averaged actor's reverse chain, clipped to [-1, 1]."""
        n, (B, A) = self.config.candidates, (states.shape[0], self.config.act_dim)
        repeated = states.repeat(n, 1)

        def noise() -> Tensor:
            return torch.randn(n * B, A, generator=generator, device=states.device,
                               dtype=states.dtype)

        x = noise()
        for step in reversed(range(self.config.diffusion_steps)):
            alpha, abar = self.alphas[step], self.alpha_bars[step]
            index = torch.full((n * B,), step, device=states.device)
            eps = self.actor_target(x, repeated, index)
            x = (x - (1 - alpha) / (1 - abar).sqrt() * eps) / alpha.sqrt()
            if step > 0:
                x = x + (1 - alpha).sqrt() * noise()
            x = x.clamp(-1.0, 1.0)
        return x.view(n, B, A)

    def act(self, states: Tensor) -> Tensor:
        generator = None
        if not self.training:
            generator = torch.Generator(states.device).manual_seed(self.config.sample_seed)
        candidates = self.sample(states, generator)
        n = candidates.shape[0]
        with torch.no_grad():
            qh = self.feasibility_critic_target(states.repeat(n, 1), candidates.flatten(0, 1))
        best = qh.max(0).values.view(n, -1).argmin(0)
        return candidates[best, torch.arange(states.shape[0], device=states.device)]

    @torch.no_grad()
    def after_step(self) -> None:
        """The critics' targets at tau, the acting actor at `actor_tau`."""
        super().after_step()
        soft_update(self.actor_target, self.actor, self.config.actor_tau)

    def part_learning_rates(self) -> dict[str, float]:
        cfg = self.config
        return {"actor": cfg.actor_lr, "critic": cfg.critic_lr,
                "feasibility_critic": cfg.critic_lr, "value": cfg.value_lr,
                "feasibility_value": cfg.value_lr}
