"""LSPC: the latent safety-constrained policy (Koirala et al., ICLR 2025), multi-task.

Parts (the paper's Table 6: hidden 256, ReLU, learning rates 3e-4, tau 0.005; the rest from the
authors' code):
- a conditional VAE of the data's actions (`transition.ActionVAE`, latent 32, KL weight 0.5),
  conditioned on the state alone, whose decoder is the policy's action generator;
- the latent policy `actor`: s -> (mean, log-std) of a Gaussian over the latent (log-std clamped
  to [-10, 2]), squashed to `latent_bound` x tanh (0.6, the authors' value for Bullet);
- IQL values: twin reward critics Q(s, a) (their minimum), V(s); twin cost critics Qc(s, a) (their
  maximum, clamped at 0), Vc(s) (clamped at 0); targets for Q and Qc at tau.

Losses, summed (each reaches its own part only):
- V: expectile 0.7 of Q_target - V; Q: (Q - (r + gamma (1 - done) V(s')))^2, the mean over twins.
- Vc: expectile 0.3 of Qc_target - Vc (Vc tends to the cheap end of the data's actions); Qc:
  (Qc - (c + gamma (1 - done) Vc(s')))^2.
- The VAE: the data's action reconstructed, weighted by w_c = min(exp(beta_c A_c), 200) with the
  cost advantage A_c = Vc - Qc_target (cheaper than typical weighs more): mean of w_c x (sum over
  action dims of the squared error + KL weight x KL).
- The latent policy: a latent drawn from it, decoded (the decoder's weights frozen), regressed on
  the data's action with w_r = min(exp(beta_r A_r), 200), A_r = Q_target - V: reward-advantage-
  weighted regression inside the latent space.

Like the authors' code, neither loss reads the cost limit; safety comes from the cost advantage
and from the latent's bound (decoded latents stay where the VAE saw data). Acting (LSPC-O):
decode(s, latent_bound x tanh(mean)), the latent policy's mode (the authors draw one latent per
step). Not conditioned on a target cost.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from geodt.train.models.batch import ModelBatch
from geodt.train.models.transition import (
    ActionVAE,
    EnsembleCritic,
    ExpectileConfig,
    TransitionModel,
    Transitions,
    ValueNet,
    advantage_weights,
    expectile_loss,
    frozen,
    target_copy,
)

__all__ = ["LSPC", "LSPCConfig"]


@dataclass
class LSPCConfig(ExpectileConfig):
    """LSPC's settings: Table 6's sizes and rates, the authors' IQL expectile, advantage
    temperatures and weight clip, latent size and bound."""

    expectile: float = 0.7
    weight_clip: float = 200.0
    latent_dim: int = 32
    latent_bound: float = 0.6
    kl_weight: float = 0.5

    POSITIVE_INTEGERS = (*ExpectileConfig.POSITIVE_INTEGERS, "latent_dim")
    POSITIVE = (*ExpectileConfig.POSITIVE, "weight_clip", "latent_bound")
    NON_NEGATIVE = (*ExpectileConfig.NON_NEGATIVE, "kl_weight")
    OPEN_UNIT = (*ExpectileConfig.OPEN_UNIT, "expectile")


class LatentPolicy(nn.Module):
    """s -> a latent z = bound x tanh(u), u ~ N(mean(s), std(s)); its mode at u = mean."""

    LOG_STD_RANGE = (-10.0, 2.0)

    def __init__(self, config: LSPCConfig) -> None:
        super().__init__()
        self.bound = config.latent_bound
        self.net = config.network(config.state_dim, 2 * config.latent_dim)

    def forward(self, states: Tensor, sample: bool = True) -> Tensor:
        mean, log_std = self.net(states).chunk(2, -1)
        if sample:
            std = log_std.clamp(*self.LOG_STD_RANGE).exp()
            mean = mean + std * torch.randn_like(mean)
        return self.bound * torch.tanh(mean)


class LSPC(TransitionModel):
    """`forward(batch) -> ModelOutput` (the decoded latent mode), `loss(batch) -> (total,
    terms)`: the values', critics', VAE's and latent policy's losses summed."""

    config: LSPCConfig
    config_class = LSPCConfig
    targets = ("critic", "cost_critic")

    def __init__(self, config: LSPCConfig) -> None:
        super().__init__()
        self.config = config
        self.vae = ActionVAE(config, config.latent_dim, config.hidden_dim, config.kl_weight)
        self.actor = LatentPolicy(config)
        self.critic = EnsembleCritic(2, config)
        self.cost_critic = EnsembleCritic(2, config)
        self.value = ValueNet(config)
        self.cost_value = ValueNet(config)
        self.critic_target = target_copy(self.critic)
        self.cost_critic_target = target_copy(self.cost_critic)

    def act(self, states: Tensor) -> Tensor:
        return self.vae.decode(states, self.actor(states, sample=False))

    @torch.no_grad()
    def targets_of(self, t: Transitions) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The value and critic targets: Q_target(s, a) (min over twins), Qc_target(s, a) (max,
        at least 0), and the Bellman targets of Q and Qc from V(s') and Vc(s') (at least 0)."""
        q = self.critic_target(t.states, t.actions).min(0).values
        qc = self.cost_critic_target(t.states, t.actions).max(0).values.clamp(min=0.0)
        gamma = self.config.gamma
        y = t.rewards + gamma * t.not_done * self.value(t.next_states)
        y_cost = t.costs + gamma * t.not_done * self.cost_value(t.next_states).clamp(min=0.0)
        return q, qc, y, y_cost

    def loss(self, batch: ModelBatch) -> tuple[Tensor, dict[str, Tensor]]:
        """The six parts' losses summed (see the module docstring)."""
        cfg = self.config
        t = Transitions.of(batch, cfg.cost_limit, cfg.gamma)
        q_target, qc_target, y, y_cost = self.targets_of(t)
        v = self.value(t.states)
        vc = self.cost_value(t.states).clamp(min=0.0)
        value = expectile_loss(q_target - v, cfg.expectile)
        cost_value = expectile_loss(qc_target - vc, 1.0 - cfg.expectile)
        critic = (self.critic(t.states, t.actions) - y).pow(2).mean()
        cost_critic = (self.cost_critic(t.states, t.actions) - y_cost).pow(2).mean()
        reward_weights = advantage_weights(q_target - v, cfg.reward_temperature, cfg.weight_clip)
        cost_weights = advantage_weights(vc - qc_target, cfg.cost_temperature, cfg.weight_clip)
        vae = self._vae_loss(t, cost_weights)
        decoded = frozen(self.vae.decoder, torch.cat([t.states, self.actor(t.states)], -1))
        actor = (reward_weights * (torch.tanh(decoded) - t.actions).pow(2).sum(-1)).mean()
        total = value + cost_value + critic + cost_critic + vae + actor
        return total, {
            "loss/total": total.detach(), "loss/value": value.detach(),
            "loss/cost_value": cost_value.detach(), "loss/critic": critic.detach(),
            "loss/cost_critic": cost_critic.detach(), "loss/vae": vae.detach(),
            "loss/actor": actor.detach(), "policy/weight": reward_weights.mean(),
            "cost/weight": cost_weights.mean(), "cost/value": vc.mean().detach(),
            "cost/q_limit": t.q_limit.mean().detach(),
        }

    def _vae_loss(self, t: Transitions, weights: Tensor) -> Tensor:
        """Mean over rows of weight x (summed squared reconstruction error + KL weight x KL)."""
        mean, log_std = self.vae.encode(t.states, t.actions)
        z = mean + log_std.exp() * torch.randn_like(mean)
        error = (self.vae.decode(t.states, z) - t.actions).pow(2).sum(-1)
        return (weights * (error + self.vae.kl_weight * self.vae.kl(mean, log_std))).mean()

    def part_learning_rates(self) -> dict[str, float]:
        cfg = self.config
        return {"vae": cfg.actor_lr, "actor": cfg.actor_lr, "critic": cfg.critic_lr,
                "cost_critic": cfg.critic_lr, "value": cfg.value_lr,
                "cost_value": cfg.value_lr}
