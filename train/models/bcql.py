"""BCQ-Lagrangian: batch-constrained Q-learning with a PID Lagrangian on the cost critic.

Parts (OSRL's BCQ-L, with the paper's Table 6 sizes):
- a conditional VAE of the data's actions (`transition.ActionVAE`, width 400, KL weight 0.5);
- a perturbation actor: xi(s, a) = clip(a + phi tanh(f([s, a])), -1, 1), phi = 0.05, applied to
  the VAE's decoded action, so the policy stays near the data;
- twin reward critics and twin cost critics ([s, a] -> 256 -> 256 -> 1, ReLU), each with a
  target network (and a target actor) following at tau = 0.005.

Targets: from s' repeated `samples` (10) times, a' = xi_target(s', vae(s')), and
y = r + gamma (1 - done) max_over_samples(0.75 min(Q1, Q2) + 0.25 max(Q1, Q2)); the cost target
y_c = c + gamma max_over_samples(the same mix of the cost critics), with no done mask (OSRL's).
Actor: a = xi(s, vae(s)) minimises -min(Q1, Q2) + lambda (min(Qc1, Qc2) - q_limit), where
q_limit = limit (1 - gamma^T) / (1 - gamma) / T spreads each task's episode cost limit over its
time limit T, and lambda comes from a PID controller (KP 0.1, KI 0.003, KD 0.001) on the mean of
(min Qc - q_limit). The multiplier is updated in training mode only.

Acting: xi(s, vae(s)) with the VAE's latent at 0 (OSRL draws a clipped latent at every step).
The policy is not conditioned on a target cost: it is trained for its cost limit.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from geodt.train.models.batch import ModelBatch
from geodt.train.models.transition import (
    PIDMultiplier,
    Transitions,
    ValueConfig,
    ValueModel,
    frozen,
    target_copy,
)

__all__ = ["BCQL", "BCQLConfig"]


@dataclass
class BCQLConfig(ValueConfig):
    """BCQ-L's settings: the shared Q-learner fields plus the perturbation scale, the target
    mix and the PID gains (OSRL's defaults)."""

    phi: float = 0.05
    target_mix: float = 0.75
    pid_kp: float = 0.1
    pid_ki: float = 0.003
    pid_kd: float = 0.001

    NON_NEGATIVE = (*ValueConfig.NON_NEGATIVE, "phi", "pid_kp", "pid_ki", "pid_kd")

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0.0 <= self.target_mix <= 1.0:
            raise ValueError(f"target_mix must lie in [0, 1], got {self.target_mix}")


class Perturbation(nn.Module):
    """xi(s, a) = clip(a + phi tanh(f([s, a])), -1, 1)."""

    def __init__(self, config: BCQLConfig) -> None:
        super().__init__()
        self.phi = config.phi
        self.net = config.network(config.state_dim + config.act_dim, config.act_dim)

    def forward(self, states: Tensor, actions: Tensor) -> Tensor:
        shift = self.phi * torch.tanh(self.net(torch.cat([states, actions], -1)))
        return (actions + shift).clamp(-1.0, 1.0)


class BCQL(ValueModel):
    """`forward(batch) -> ModelOutput` (the policy's action), `loss(batch) -> (total, terms)`:
    the VAE, critic, cost-critic and actor losses summed (each reaches its own part only)."""

    config: BCQLConfig
    config_class = BCQLConfig
    targets = ("actor", "critic", "cost_critic")

    def __init__(self, config: BCQLConfig) -> None:
        super().__init__()
        self.config = config
        self.add_value_parts(config)
        self.actor = Perturbation(config)
        self.actor_target = target_copy(self.actor)
        self.multiplier = PIDMultiplier(config.pid_kp, config.pid_ki, config.pid_kd)

    def act(self, states: Tensor) -> Tensor:
        return self.actor(states, self.vae.decode(states))

    def _mixed(self, q: Tensor) -> Tensor:
        """BCQ's soft clipped double Q: mix x min + (1 - mix) x max over the twins."""
        mix = self.config.target_mix
        return mix * q.min(0).values + (1 - mix) * q.max(0).values

    @torch.no_grad()
    def targets_of(self, t: Transitions) -> tuple[Tensor, Tensor]:
        """The reward and cost critics' regression targets."""
        k, B = self.config.samples, t.states.shape[0]
        next_states = t.next_states.repeat_interleave(k, 0)
        next_actions = self.actor_target(next_states, self.vae.decode(next_states))
        q = self._mixed(self.critic_target(next_states, next_actions)).view(B, k).max(1).values
        qc = self._mixed(self.cost_critic_target(next_states, next_actions))
        qc = qc.view(B, k).max(1).values
        gamma = self.config.gamma
        return t.rewards + gamma * t.not_done * q, t.costs + gamma * qc

    def loss(self, batch: ModelBatch) -> tuple[Tensor, dict[str, Tensor]]:
        """VAE + critics' squared TD errors (summed over twins) + the Lagrangian actor loss."""
        t = Transitions.of(batch, self.config.cost_limit, self.config.gamma)
        vae = self.vae.loss(t.states, t.actions)
        y, y_cost = self.targets_of(t)
        critic = (self.critic(t.states, t.actions) - y).pow(2).mean(1).sum()
        cost_critic = (self.cost_critic(t.states, t.actions) - y_cost).pow(2).mean(1).sum()
        actions = self.actor(t.states, self.vae.decode(t.states).detach())
        q = frozen(self.critic, t.states, actions).min(0).values
        qc = frozen(self.cost_critic, t.states, actions).min(0).values
        excess = qc - t.q_limit
        lam = self.multiplier.update(excess.mean()) if self.training \
            else self.multiplier.value.clone()
        actor = -q.mean() + (lam * excess).mean()
        total = vae + critic + cost_critic + actor
        return total, {
            "loss/total": total.detach(), "loss/vae": vae.detach(),
            "loss/critic": critic.detach(), "loss/cost_critic": cost_critic.detach(),
            "loss/actor": actor.detach(), "cost/lagrangian": lam.detach(),
            "cost/q_pi": qc.mean().detach(), "cost/q_limit": t.q_limit.mean().detach(),
            "policy/q_pi": q.mean().detach(),
        }
