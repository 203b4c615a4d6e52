"""TD3+BC (Fujimoto and Gu, 2021) with a cost critic: the offline learner O3SRL uses as its
oracle and SoftMod trains its modular policy with.

Parts: a deterministic actor (tanh of its network's output; its input is `actor_inputs`, the
state, or more where a subclass conditions it), twin reward critics (their minimum) and twin cost
critics (their maximum, the pessimistic cost), each with a target following at tau, and a target
actor.

- Critics: a' = clip(actor_target(s') + clip(N(0, 0.2^2), -0.5, 0.5), -1, 1); y = r + gamma (1 -
  done) min Q_target(s', a'), y_c = c + gamma (1 - done) max Qc_target(s', a').
- Actor: the objective J = Q(s, pi) - lambda (Qc(s, pi) - q_limit) (critics frozen), scaled as
  TD3+BC scales its Q term, loss = -alpha J / mean|J| + mean (pi - a)^2 with alpha 2.5; lambda is
  `multiplier()` (0 here: the reward alone).

TD3+BC updates its actor every second step; one optimizer over every part (the trainer's) cannot
skip a part's step without Adam still moving it, so the actor here steps every time.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from geodt.train.models.batch import ModelBatch
from geodt.train.models.transition import (
    CriticConfig,
    EnsembleCritic,
    TransitionModel,
    Transitions,
    frozen,
    target_copy,
)

__all__ = ["TD3BCConfig", "TD3BCModel"]


@dataclass
class TD3BCConfig(CriticConfig):
    """TD3+BC's settings: learning rates 3e-4, the BC trade-off alpha, the target policy's
    smoothing noise and its clip."""

    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    bc_alpha: float = 2.5
    policy_noise: float = 0.2
    noise_clip: float = 0.5

    NON_NEGATIVE = (*CriticConfig.NON_NEGATIVE, "bc_alpha", "policy_noise", "noise_clip")


class TD3BCModel(TransitionModel):
    """The TD3+BC learner; subclasses build `actor` (a module from `actor_inputs` to
    pre-tanh actions) in `__init__` before calling `add_critics`."""

    config: TD3BCConfig
    actor: nn.Module
    targets = ("actor", "critic", "cost_critic")

    def add_critics(self, config: TD3BCConfig, hidden_dim: int | None = None) -> None:
        """The twin reward and cost critics, their targets and the target actor."""
        self.critic = EnsembleCritic(2, config, hidden_dim)
        self.cost_critic = EnsembleCritic(2, config, hidden_dim)
        self.actor_target = target_copy(self.actor)
        self.critic_target = target_copy(self.critic)
        self.cost_critic_target = target_copy(self.cost_critic)

    def actor_inputs(self, batch: ModelBatch, t: Transitions, following: bool = False) -> Tensor:
        """What the actor reads at each row's step (`following`: at its next step): the state."""
        return t.next_states if following else t.states

    def multiplier(self) -> Tensor:
        """lambda of the actor's objective: 0, the reward alone."""
        return torch.zeros(())

    def act(self, states: Tensor) -> Tensor:
        return torch.tanh(self.actor(states))

    @torch.no_grad()
    def targets_of(self, batch: ModelBatch, t: Transitions) -> tuple[Tensor, Tensor]:
        """The reward and cost critics' targets at smoothed target-actor actions."""
        cfg = self.config
        noise = (torch.randn_like(t.actions) * cfg.policy_noise).clamp(-cfg.noise_clip,
                                                                        cfg.noise_clip)
        following = torch.tanh(self.actor_target(self.actor_inputs(batch, t, following=True)))
        next_actions = (following + noise).clamp(-1.0, 1.0)
        q = self.critic_target(t.next_states, next_actions).min(0).values
        qc = self.cost_critic_target(t.next_states, next_actions).max(0).values
        return (t.rewards + cfg.gamma * t.not_done * q,
                t.costs + cfg.gamma * t.not_done * qc)

    def loss(self, batch: ModelBatch) -> tuple[Tensor, dict[str, Tensor]]:
        """Critics' squared TD errors (summed over twins) + the scaled actor loss."""
        cfg = self.config
        t = Transitions.of(batch, cfg.cost_limit, cfg.gamma)
        y, y_cost = self.targets_of(batch, t)
        critic = (self.critic(t.states, t.actions) - y).pow(2).mean(1).sum()
        cost_critic = (self.cost_critic(t.states, t.actions) - y_cost).pow(2).mean(1).sum()
        actions = torch.tanh(self.actor(self.actor_inputs(batch, t)))
        q = frozen(self.critic, t.states, actions).min(0).values
        qc = frozen(self.cost_critic, t.states, actions).max(0).values
        lam = self.multiplier().to(q)
        objective = q - lam * (qc - t.q_limit)
        imitation = (actions - t.actions).pow(2).mean()
        actor = -cfg.bc_alpha * objective.mean() / objective.abs().mean().detach().clamp(
            min=1e-8) + imitation
        self.observe_violation(qc.detach() - t.q_limit, t.q_limit)
        total = critic + cost_critic + actor
        return total, {
            "loss/total": total.detach(), "loss/critic": critic.detach(),
            "loss/cost_critic": cost_critic.detach(), "loss/actor": actor.detach(),
            "loss/imitation": imitation.detach(), "policy/q_pi": q.mean().detach(),
            "cost/q_pi": qc.mean().detach(), "cost/q_limit": t.q_limit.mean().detach(),
            "cost/lagrangian": lam.detach(),
        }

    def observe_violation(self, excess: Tensor, limit: Tensor) -> None:
        """Called once per loss with Qc(s, pi) - q_limit per row; nothing to do here."""

    def part_learning_rates(self) -> dict[str, float]:
        cfg = self.config
        return {"actor": cfg.actor_lr, "critic": cfg.critic_lr, "cost_critic": cfg.critic_lr}
