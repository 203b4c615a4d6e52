"""CPQ: constraints-penalized Q-learning (Xu et al., 2022), as OSRL trains it.

Parts: a squashed-Gaussian actor (s -> 256 -> 256 -> mean, log-std clamped to [-20, 2], action
tanh of a draw), reward and cost critics of 2 networks each (their minimum is used), each with a
target following at tau, and a conditional VAE of the data's actions (`transition.ActionVAE`).

- Reward critic: y = r + gamma (1 - done) 1[Qc_target(s', a') <= q_limit] Q_target(s', a'),
  a' drawn from the actor at s': a next state whose action is expected to overspend is worth 0.
- Cost critic: y_c = c + gamma Qc_target(s', a'), plus the out-of-distribution penalty:
  `samples` (10) actions drawn from the actor at s; those whose VAE latent has a KL at or above
  the batch's 0.75 quantile count as unlike the data, and their mean cost value qc_ood is pushed
  up by the loss term -alpha (qc_ood - qc_limit), qc_limit = 1.5 q_limit. alpha follows
  alpha += alpha_lr (qc_limit - qc_ood), clipped to [0, alpha_max]: it grows while the unlikely
  actions look cheap. OSRL computes qc_ood with the target cost critic under no_grad, which
  leaves the term without any gradient; `ood_gradient=false` (default) is OSRL's loss, true takes
  qc_ood from the cost critic itself so that the penalty acts. On CarRun the acting penalty
  drove the cost value of the policy's actions far above the limit and starved the actor
  (docs/benchmarks.md, CPQ parity), and with OSRL's loss ours matches OSRL's CPQ.
- Actor: maximise mean(1[Qc(s, a) <= q_limit] Q(s, a)) for a drawn from the actor.
- q_limit = limit (1 - gamma^T) / (1 - gamma) / T per task (see `transition.per_step_cost_limit`).

Acting: tanh(mean), as OSRL evaluates. The OOD actions are squashed by tanh before the critic and
the VAE see them (OSRL passes the draws before tanh). Not conditioned on a target cost.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from geodt.train.models.batch import ModelBatch
from geodt.train.models.transition import Transitions, ValueConfig, ValueModel, frozen

__all__ = ["CPQ", "CPQConfig"]

OOD_QUANTILE = 0.75


@dataclass
class CPQConfig(ValueConfig):
    """CPQ's settings: the shared Q-learner fields plus the penalty's scale factor, alpha's
    rate and bound (OSRL's defaults) and where the penalty's gradient comes from."""

    qc_scale: float = 1.5
    alpha_lr: float = 1e-3
    alpha_max: float = 1.0
    ood_gradient: bool = False

    POSITIVE = (*ValueConfig.POSITIVE, "qc_scale", "alpha_lr", "alpha_max")


class SquashedGaussianActor(nn.Module):
    """s -> (mean, log-std) of a Gaussian whose draws are squashed by tanh."""

    LOG_STD_RANGE = (-20.0, 2.0)

    def __init__(self, config: CPQConfig) -> None:
        super().__init__()
        self.net = config.network(config.state_dim, 2 * config.act_dim)

    def distribution(self, states: Tensor) -> torch.distributions.Normal:
        mean, log_std = self.net(states).chunk(2, -1)
        return torch.distributions.Normal(mean, log_std.clamp(*self.LOG_STD_RANGE).exp())

    def sample(self, states: Tensor, n: int | None = None) -> Tensor:
        """Reparameterised tanh draws: (B, A), or (n, B, A) for `n` draws per state."""
        dist = self.distribution(states)
        return torch.tanh(dist.rsample(() if n is None else (n,)))

    def mode(self, states: Tensor) -> Tensor:
        return torch.tanh(self.distribution(states).mean)


class CPQ(ValueModel):
    """`forward(batch) -> ModelOutput` (tanh of the actor's mean), `loss(batch) -> (total,
    terms)`: the VAE, critic, cost-critic and actor losses summed (each reaches its own part)."""

    config: CPQConfig
    alpha: Tensor  # a buffer: CPQ's penalty multiplier, saved with the weights
    config_class = CPQConfig
    targets = ("critic", "cost_critic")

    def __init__(self, config: CPQConfig) -> None:
        super().__init__()
        self.config = config
        self.add_value_parts(config)
        self.actor = SquashedGaussianActor(config)
        self.register_buffer("alpha", torch.zeros(()))

    def act(self, states: Tensor) -> Tensor:
        return self.actor.mode(states)

    @torch.no_grad()
    def targets_of(self, t: Transitions) -> tuple[Tensor, Tensor]:
        """The reward critic's (constraint-masked) and the cost critic's targets."""
        next_actions = self.actor.sample(t.next_states)
        q = self.critic_target(t.next_states, next_actions).min(0).values
        qc = self.cost_critic_target(t.next_states, next_actions).min(0).values
        gamma = self.config.gamma
        feasible = (qc <= t.q_limit).to(q.dtype)
        return t.rewards + gamma * t.not_done * feasible * q, t.costs + gamma * qc

    def ood_cost(self, t: Transitions) -> Tensor:
        """qc_ood (B,): the mean over the `samples` drawn actions of each state of 1[unlikely]
        x Q_c, unlikely meaning a VAE latent KL at or above the batch's 0.75 quantile. The cost
        critic is evaluated on the unlikely draws alone: the others are multiplied by 0, so they
        change neither the value nor its gradient (a quarter of the work)."""
        k, B = self.config.samples, t.states.shape[0]
        with torch.no_grad():
            actions = self.actor.sample(t.states, k).flatten(0, 1)  # (k B, A)
            states = t.states.repeat(k, 1)  # row j * B + b is state b, like the actions
            kl = self.vae.kl(*self.vae.encode(states, actions))
            rows = torch.nonzero(kl >= torch.quantile(kl, OOD_QUANTILE)).squeeze(1)
        critic = self.cost_critic if self.config.ood_gradient else self.cost_critic_target
        with torch.set_grad_enabled(self.config.ood_gradient and torch.is_grad_enabled()):
            picked = critic(states[rows], actions[rows]).min(0).values
        qc = picked.new_zeros(k * B).index_copy(0, rows, picked)
        return qc.view(k, B).mean(0)

    def loss(self, batch: ModelBatch) -> tuple[Tensor, dict[str, Tensor]]:
        """VAE + critics' squared TD errors (summed over members) - alpha (qc_ood - qc_limit)
        + the constraint-masked actor loss."""
        cfg = self.config
        t = Transitions.of(batch, cfg.cost_limit, cfg.gamma)
        vae = self.vae.loss(t.states, t.actions)
        y, y_cost = self.targets_of(t)
        critic = (self.critic(t.states, t.actions) - y).pow(2).mean(1).sum()
        qc_limit = cfg.qc_scale * t.q_limit
        qc_ood = self.ood_cost(t)
        if self.training:
            step = cfg.alpha_lr * (qc_limit - qc_ood.detach()).mean()
            self.alpha.copy_((self.alpha + step).clamp(0.0, cfg.alpha_max))
        alpha = self.alpha.clone()
        penalty = -alpha * (qc_ood - qc_limit).mean()
        cost_td = (self.cost_critic(t.states, t.actions) - y_cost).pow(2).mean(1).sum()
        actions = self.actor.sample(t.states)
        q = frozen(self.critic, t.states, actions).min(0).values
        qc = frozen(self.cost_critic, t.states, actions).min(0).values
        within = (qc.detach() <= t.q_limit).to(q.dtype)
        actor = -(within * q).mean()
        total = vae + critic + cost_td + penalty + actor
        return total, {
            "loss/total": total.detach(), "loss/vae": vae.detach(),
            "loss/critic": critic.detach(), "loss/cost_critic": cost_td.detach(),
            "loss/ood_penalty": penalty.detach(), "loss/actor": actor.detach(),
            "cost/alpha": alpha.detach(), "cost/q_ood": qc_ood.mean().detach(),
            "cost/q_pi": qc.mean().detach(), "cost/q_limit": t.q_limit.mean().detach(),
            "cost/within_share": within.mean().detach(), "policy/q_pi": q.mean().detach(),
        }
