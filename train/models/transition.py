"""What the step-based baselines (BC-All, BC-Safe, BCQ-L, CPQ, LSPC, SoftMod, FISOR, O3SRL)
share.

These models read single transitions, not windows: the trainer samples windows of one step
(they have no `context` setting; `ModelSection.context` is 1 for them) from the same splits,
with equal draws per task, so a batch row is (s, a, r, c, s', done) of one task, its state
zero-padded to the family's size with the dims mask. Nothing here sees a task id.

- `TransitionConfig`: the fields every such model has (sizes, dropout, the actor's rate);
  `CriticConfig` adds discount, target rate, the critics' rate and the cost limit, `ValueConfig`
  the behaviour VAE of BCQ-L and CPQ.
- `Transitions`: a `ModelBatch` read as transitions, with each row's per-step cost limit.
- `EnsembleCritic`: n Q-networks over (s, a), computed as one batched matmul per layer.
- `ActionVAE`: the behaviour model of BCQ and CPQ, LSPC's generative policy (a conditional VAE
  over actions); `ValueNet`: V(s) of the IQL-style learners (LSPC, FISOR);
  `expectile_loss` and `advantage_weights`: their value and regression losses' pieces.
- `PIDMultiplier`: the PID Lagrangian multiplier of BCQ-L, kept in buffers (saved, resumed).
- `frozen`: a module's forward with its parameters detached (an actor's loss through a critic
  must not train the critic).

Learning rates are per part (actor, critic, VAE) as OSRL trains them; the trainer builds one
optimizer with a parameter group per part (`optimizer_groups`) and calls `after_step` after each
update (the targets' soft update). The parts' losses are summed into one: each loss reaches only
its own part's parameters, so one backward pass and one optimizer step give the same update as
one optimizer per part.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any, ClassVar, cast

import torch
from torch import Tensor, nn
from torch.func import functional_call

from geodt.train.models.base import Model
from geodt.train.models.batch import COST_TRANSFORMS, ModelBatch, ModelOutput
from geodt.train.models.common import check_positive_integers, mlp

__all__ = ["ActionVAE", "CriticConfig", "EnsembleCritic", "ExpectileConfig", "PIDMultiplier",
           "TransitionConfig", "TransitionModel", "Transitions", "ValueConfig", "ValueModel",
           "ValueNet", "advantage_weights", "expectile_loss", "frozen", "last_states",
           "per_step_cost_limit", "soft_update", "target_copy"]


@dataclass
class TransitionConfig:
    """Fields of every step-based baseline; defaults from the paper's Table 6 (hidden 256,
    dropout 0.1, learning rate 1e-3) and OSRL (two hidden layers, ReLU). Subclasses name their
    bounded fields in `POSITIVE_INTEGERS`, `POSITIVE` (> 0), `NON_NEGATIVE` and `OPEN_UNIT`
    ((0, 1)); `__post_init__` checks them all."""

    state_dim: int
    act_dim: int
    hidden_dim: int = 256
    n_hidden: int = 2
    dropout: float = 0.1
    actor_lr: float = 1e-3
    cost_transform: str = "none"

    POSITIVE_INTEGERS: ClassVar[tuple[str, ...]] = ("state_dim", "act_dim", "hidden_dim",
                                                    "n_hidden")
    POSITIVE: ClassVar[tuple[str, ...]] = ("actor_lr",)
    NON_NEGATIVE: ClassVar[tuple[str, ...]] = ()
    OPEN_UNIT: ClassVar[tuple[str, ...]] = ()

    def __post_init__(self) -> None:
        """Validate the fields; raise ValueError naming the field."""
        check_positive_integers(self, self.POSITIVE_INTEGERS)
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must lie in [0, 1), got {self.dropout}")
        bounds = ((self.POSITIVE, "> 0", lambda v: v > 0),
                  (self.NON_NEGATIVE, ">= 0", lambda v: v >= 0),
                  (self.OPEN_UNIT, "in (0, 1)", lambda v: 0 < v < 1))
        for names, wanted, holds in bounds:
            for name in names:
                if not holds(getattr(self, name)):  # NaN fails every bound
                    raise ValueError(f"{name} must be {wanted}, got {getattr(self, name)}")
        if self.cost_transform not in COST_TRANSFORMS:
            raise ValueError(f"cost_transform must be one of {COST_TRANSFORMS}, "
                             f"got {self.cost_transform!r}")

    def network(self, in_dim: int, out_dim: int, hidden_dim: int | None = None) -> nn.Sequential:
        """An MLP of this config's depth, width (or `hidden_dim`), ReLU and dropout."""
        return mlp(in_dim, hidden_dim or self.hidden_dim, out_dim, self.n_hidden, self.dropout,
                   activation=nn.ReLU)


@dataclass
class CriticConfig(TransitionConfig):
    """A learner with critics: discount, target rate, the critics' learning rate, and
    `cost_limit`, the episode cost limit in units of each task's kappa (1: 10, and 1 on Gather, as
    the paper's App. D.2 sets it; the methods that ignore the limit in training keep it for the
    cost threshold their logs report)."""

    gamma: float = 0.99
    tau: float = 0.005
    critic_lr: float = 1e-3
    cost_limit: float = 1.0

    POSITIVE = (*TransitionConfig.POSITIVE, "critic_lr", "cost_limit")
    OPEN_UNIT: ClassVar[tuple[str, ...]] = ("gamma",)

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"tau must lie in (0, 1], got {self.tau}")


@dataclass
class ExpectileConfig(CriticConfig):
    """The IQL-style learners' fields (LSPC, FISOR): the critics' fields at Table 6's 3e-4
    rates, a state-value network's rate, and the advantage-weighted regression's temperatures
    (on the reward's and the cost's advantage)."""

    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    value_lr: float = 3e-4
    reward_temperature: float = 2.0
    cost_temperature: float = 2.0

    POSITIVE = (*CriticConfig.POSITIVE, "value_lr")
    NON_NEGATIVE = (*CriticConfig.NON_NEGATIVE, "reward_temperature", "cost_temperature")


@dataclass
class ValueConfig(CriticConfig):
    """A constrained Q-learner's fields (BCQ-L, CPQ): the critic fields plus the behaviour VAE's
    size, rate and KL weight, and the actions drawn per state."""

    vae_lr: float = 1e-3
    vae_hidden_dim: int = 400
    kl_weight: float = 0.5
    samples: int = 10

    POSITIVE_INTEGERS = (*CriticConfig.POSITIVE_INTEGERS, "vae_hidden_dim", "samples")
    POSITIVE = (*CriticConfig.POSITIVE, "vae_lr")
    NON_NEGATIVE: ClassVar[tuple[str, ...]] = ("kl_weight",)


def per_step_cost_limit(cost_limit: Tensor, gamma: float, horizon: Tensor) -> Tensor:
    """OSRL's threshold on Q_c: an episode limit spread evenly over T steps, discounted:
    limit * (1 - gamma^T) / (1 - gamma) / T, per row."""
    T = horizon.to(cost_limit.dtype)
    return cost_limit * (1 - gamma ** T) / (1 - gamma) / T


@dataclass
class Transitions:
    """The last step of each window: states (B,d) masked to the task's dims, actions (B,A),
    rewards and costs (B,), next states (B,d), `not_done` (B,) (1 where s' is a real state to
    bootstrap from), and `q_limit` (B,): the per-step threshold on Q_c of each row's task."""

    states: Tensor
    actions: Tensor
    rewards: Tensor
    costs: Tensor
    next_states: Tensor
    not_done: Tensor
    q_limit: Tensor

    @classmethod
    def of(cls, batch: ModelBatch, cost_limit: float, gamma: float) -> Transitions:
        """Read a batch's last steps; the cost limit is `cost_limit` x kappa in the batch's
        cost units (`cost_scale`)."""
        states, next_states = last_states(batch), last_states(batch, batch.next_states)
        limit = cost_limit * batch.cost_scale.to(states.dtype)
        return cls(states, batch.actions[:, -1], batch.step_rewards[:, -1].to(states.dtype),
                   batch.step_costs[:, -1].to(states.dtype), next_states,
                   batch.next_valid[:, -1].to(states.dtype),
                   per_step_cost_limit(limit, gamma, batch.horizon))


def last_states(batch: ModelBatch, windows: Tensor | None = None) -> Tensor:
    """The last step of `windows` (default: the batch's states) as (B, d), zero on the dims
    the sample's task lacks."""
    windows = batch.states if windows is None else windows
    return windows[:, -1] * batch.state_dim_mask.to(windows.dtype)


class EnsembleLinear(nn.Module):
    """n independent Linear layers applied to n inputs at once: (n, B, i) -> (n, B, o)."""

    def __init__(self, n: int, in_dim: int, out_dim: int) -> None:
        super().__init__()
        layers = [nn.Linear(in_dim, out_dim) for _ in range(n)]  # each with PyTorch's init
        self.weight = nn.Parameter(torch.stack([layer.weight.T for layer in layers]))
        self.bias = nn.Parameter(torch.stack([layer.bias[None] for layer in layers]))

    def forward(self, x: Tensor) -> Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleCritic(nn.Module):
    """n Q-networks [s, a] -> hidden (ReLU, dropout) -> 1, evaluated together; (n, B)."""

    def __init__(self, n: int, config: TransitionConfig, hidden_dim: int | None = None) -> None:
        super().__init__()
        width = hidden_dim or config.hidden_dim
        dims = [config.state_dim + config.act_dim] + [width] * config.n_hidden + [1]
        self.n = n
        self.layers = nn.ModuleList(EnsembleLinear(n, a, b)
                                    for a, b in zip(dims[:-1], dims[1:], strict=True))
        self.dropout = nn.Dropout(config.dropout) if config.dropout > 0 else nn.Identity()

    def forward(self, states: Tensor, actions: Tensor) -> Tensor:
        x = torch.cat([states, actions], -1).expand(self.n, *states.shape[:-1], -1)
        for layer in self.layers[:-1]:
            x = self.dropout(torch.relu(layer(x)))
        return self.layers[-1](x).squeeze(-1)


class ActionVAE(nn.Module):
    """A conditional VAE of the data's actions: encoder [s, a] -> (mu, log sigma) of a latent
    (BCQ-L and CPQ: 2 A dims; LSPC: 32), log sigma clamped to [-4, 15], decoder [s, z] -> tanh
    action. `decode`
    without z samples z ~ N(0, 1) clipped to [-0.5, 0.5] in training (BCQ's choice: near the
    mode) and takes z = 0 in eval mode."""

    LOG_STD_RANGE = (-4.0, 15.0)
    Z_CLIP = 0.5

    def __init__(self, config: TransitionConfig, latent_dim: int, width: int,
                 kl_weight: float) -> None:
        super().__init__()
        d, A = config.state_dim, config.act_dim
        self.latent_dim = latent_dim
        self.kl_weight = kl_weight
        self.encoder = config.network(d + A, 2 * self.latent_dim, width)
        self.decoder = config.network(d + self.latent_dim, A, width)

    def encode(self, states: Tensor, actions: Tensor) -> tuple[Tensor, Tensor]:
        mean, log_std = self.encoder(torch.cat([states, actions], -1)).chunk(2, -1)
        return mean, log_std.clamp(*self.LOG_STD_RANGE)

    def decode(self, states: Tensor, z: Tensor | None = None) -> Tensor:
        """The decoded action for latent `z`; None: a clipped draw (training) or the latent
        mean 0 (evaluation, so that acting is reproducible)."""
        if z is None and not self.training:
            z = states.new_zeros(*states.shape[:-1], self.latent_dim)
        if z is None:
            z = torch.randn(*states.shape[:-1], self.latent_dim, device=states.device,
                            dtype=states.dtype).clamp(-self.Z_CLIP, self.Z_CLIP)
        return torch.tanh(self.decoder(torch.cat([states, z], -1)))

    def kl(self, mean: Tensor, log_std: Tensor) -> Tensor:
        """KL(q(z|s,a) || N(0, 1)) averaged over latent dims, per row."""
        return -0.5 * (1 + 2 * log_std - mean.pow(2) - (2 * log_std).exp()).mean(-1)

    def loss(self, states: Tensor, actions: Tensor) -> Tensor:
        """Reconstruction MSE + kl_weight x KL, over the batch."""
        mean, log_std = self.encode(states, actions)
        z = mean + log_std.exp() * torch.randn_like(mean)
        recon = self.decode(states, z)
        return (recon - actions).pow(2).mean() + self.kl_weight * self.kl(mean, log_std).mean()


class PIDMultiplier(nn.Module):
    """The PID Lagrangian multiplier of BCQ-L (Stooke et al.): from the error e = mean(Q_c -
    limit) of each update, lambda = relu(KP relu(e) + KI I + KD relu(e - e_prev)) with the
    integral I = relu(I + e). Its state lives in buffers, so checkpoints carry it."""

    integral: Tensor
    previous_error: Tensor
    value: Tensor

    def __init__(self, kp: float, ki: float, kd: float) -> None:
        super().__init__()
        self.gains = (kp, ki, kd)
        self.register_buffer("integral", torch.zeros(()))
        self.register_buffer("previous_error", torch.zeros(()))
        self.register_buffer("value", torch.zeros(()))

    @torch.no_grad()
    def update(self, error: Tensor) -> Tensor:
        """Take one error, return the new multiplier (detached)."""
        kp, ki, kd = self.gains
        error = error.detach().to(self.integral.dtype)
        rise = torch.relu(error - self.previous_error)
        self.integral.copy_(torch.relu(self.integral + error))
        self.previous_error.copy_(error)
        self.value.copy_(torch.relu(kp * torch.relu(error) + ki * self.integral + kd * rise))
        return self.value.clone()


def expectile_loss(diff: Tensor, expectile: float) -> Tensor:
    """IQL's asymmetric square of `diff` = target - prediction: weight `expectile` where the
    target lies above, 1 - `expectile` where below; the mean over rows. An expectile above 0.5
    pulls the prediction toward the targets' upper values, below 0.5 toward the lower ones."""
    weight = torch.where(diff > 0, expectile, 1.0 - expectile)
    return (weight * diff.pow(2)).mean()


def advantage_weights(advantage: Tensor, temperature: float, clip: float) -> Tensor:
    """Advantage-weighted regression's weights, min(exp(temperature x advantage), clip),
    detached (the weights steer the regression, they are not trained)."""
    return torch.exp(temperature * advantage.detach()).clamp(max=clip)


class ValueNet(nn.Module):
    """V(s): the config's MLP from states to one value, (B,)."""

    def __init__(self, config: TransitionConfig) -> None:
        super().__init__()
        self.net = config.network(config.state_dim, 1)

    def forward(self, states: Tensor) -> Tensor:
        return self.net(states).squeeze(-1)


def target_copy(module: nn.Module) -> nn.Module:
    """A frozen copy of `module` to serve as its slowly-following target."""
    target = copy.deepcopy(module)
    for param in target.parameters():
        param.requires_grad_(False)
    return target.eval()


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """target <- tau source + (1 - tau) target, parameter by parameter."""
    for t, s in zip(target.parameters(), source.parameters(), strict=True):
        t.lerp_(s, tau)


def frozen(module: nn.Module, *inputs: Tensor) -> Tensor:
    """`module(*inputs)` with its parameters detached: gradients reach the inputs only."""
    params = {name: p.detach() for name, p in module.named_parameters()}
    return functional_call(module, params, inputs)


class TransitionModel(Model):
    """Behaviour the step-based models share: targets stay in eval mode, one parameter group
    per part, and `forward` gives the policy's action for the last step of each window."""

    config: TransitionConfig
    targets: tuple[str, ...] = ()  # names of (target, source) pairs for the soft update

    def act(self, states: Tensor) -> Tensor:
        """The policy's action for states (B, d), deterministic in eval mode."""
        raise NotImplementedError

    def forward(self, batch: ModelBatch, last_only: bool = False) -> ModelOutput:
        """The action of the last step of each window (B, 1, A); the log-std is zero-filled
        (the policies act deterministically). `last_only` changes nothing: one step is read."""
        mean = self.act(last_states(batch))[:, None]
        return ModelOutput(action_mean=mean, action_log_std=torch.zeros_like(mean))

    def train(self, mode: bool = True) -> TransitionModel:
        super().train(mode)
        for name in self.targets:
            getattr(self, f"{name}_target").eval()
        return self

    @torch.no_grad()
    def after_step(self) -> None:
        """Move every target a step `tau` (the config's) toward its network."""
        for name in self.targets:
            soft_update(getattr(self, f"{name}_target"), getattr(self, name),
                        cast(CriticConfig, self.config).tau)

    def part_learning_rates(self) -> dict[str, float]:
        """Top-level submodule name -> its learning rate (every trainable part is listed)."""
        raise NotImplementedError

    def optimizer_groups(self, weight_decay: float) -> list[dict]:
        """One Adam group per part, at the part's learning rate, with `weight_decay`."""
        groups: list[dict[str, Any]] = []
        for part, lr in self.part_learning_rates().items():
            params = [p for p in getattr(self, part).parameters() if p.requires_grad]
            if params:
                groups.append({"name": part, "params": params, "lr": lr,
                               "weight_decay": weight_decay})
        listed = {id(p) for g in groups for p in g["params"]}
        missed = [n for n, p in self.named_parameters() if p.requires_grad and id(p) not in listed]
        if missed:
            raise RuntimeError(f"parameters outside every part: {', '.join(missed)}")
        return groups


class ValueModel(TransitionModel):
    """What BCQ-L and CPQ add: a behaviour VAE, reward and cost critics of 2 networks each with
    their targets, and one learning rate per part."""

    config: ValueConfig

    def add_value_parts(self, config: ValueConfig) -> None:
        """Build the VAE, the two critics and their targets."""
        self.vae = ActionVAE(config, 2 * config.act_dim, config.vae_hidden_dim,
                             config.kl_weight)
        self.critic = EnsembleCritic(2, config)
        self.cost_critic = EnsembleCritic(2, config)
        self.critic_target = target_copy(self.critic)
        self.cost_critic_target = target_copy(self.cost_critic)

    def part_learning_rates(self) -> dict[str, float]:
        cfg = self.config
        return {"vae": cfg.vae_lr, "actor": cfg.actor_lr, "critic": cfg.critic_lr,
                "cost_critic": cfg.critic_lr}
