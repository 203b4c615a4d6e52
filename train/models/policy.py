"""Stochastic policy (eq. 17) and its entropy-regularized likelihood loss (eq. 18).

- `GaussianPolicyHead`: mu and log-sigma from a token output (two Linear layers), log-sigma
  clamped to [log_std_min, log_std_max]; it also owns the learnable entropy temperature
  `log_alpha` (init log 0.1, target entropy -act_dim by default), OSRL's CDT practice.
- `policy_loss`: L_pol = -(masked mean log pi(a|o)) - lambda * H(pi(.|o)) (eq. 18), with
  lambda = exp(log_alpha) detached, plus the temperature loss
  exp(log_alpha) * (H - target).detach() that trains log_alpha toward the target entropy.

Decisions (REFERENCE §6, "Entropy term"):

- Log-probability and entropy are SUMMED over action dims (the joint density of the diagonal
  Gaussian), then averaged over real steps. OSRL averages them per action dim too, while its
  target entropy -act_dim is on the scale of the sum; the mismatch keeps the entropy above the
  target and makes the temperature decay steadily. Summing puts the entropy and its target on
  one scale. (Consequence: the NLL's scale grows with act_dim.)
- The mean is unbounded (no tanh); evaluation clips it to the action bounds. The hard clamp of
  log-sigma stops its gradient outside [-5, 2] (sigma in [0.0067, 7.4]; actions lie in [-1, 1]).
- lambda of eq. 18 is this temperature: the paper does not give a value.
- `action_dim_mask` (B, A) masks padded action dims if families with different action sizes are
  ever mixed (the batch contract has no such field today: one family per model).
- The temperature's gradient is unrelated to the model's: train `log_alpha` without weight
  decay and outside the model's gradient clipping (`common.parameter_groups`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from geodt.train.models.common import masked_mean

__all__ = ["GaussianPolicyHead", "PolicyLoss", "gaussian_entropy", "gaussian_log_prob",
           "policy_loss"]

_LOG_2PI = math.log(2.0 * math.pi)


class GaussianPolicyHead(nn.Module):
    """Eq. 17: pi(.|o_t) = N(mu(h_t), diag(sigma(h_t)^2)) from the state/z token output h_t."""

    def __init__(self, embed_dim: int, act_dim: int, log_std_min: float = -5.0,
                 log_std_max: float = 2.0, init_temperature: float = 0.1,
                 target_entropy: float | None = None) -> None:
        super().__init__()
        if not log_std_min < log_std_max:
            raise ValueError(f"need log_std_min < log_std_max, got {log_std_min}, {log_std_max}")
        if init_temperature <= 0:
            raise ValueError(f"init_temperature must be > 0, got {init_temperature}")
        self.act_dim = act_dim
        self.log_std_min = log_std_min
        self.log_std_max = log_std_max
        self.target_entropy = -float(act_dim) if target_entropy is None else target_entropy
        self.mean = nn.Linear(embed_dim, act_dim)
        self.log_std = nn.Linear(embed_dim, act_dim)
        self.log_alpha = nn.Parameter(torch.tensor(math.log(init_temperature)))

    @property
    def temperature(self) -> Tensor:
        return self.log_alpha.exp()

    def forward(self, h: Tensor) -> tuple[Tensor, Tensor]:
        """(mean, clamped log-std), each (..., act_dim)."""
        log_std = self.log_std(h).clamp(self.log_std_min, self.log_std_max)
        return self.mean(h), log_std

    def loss(self, mean: Tensor, log_std: Tensor, actions: Tensor, mask: Tensor,
             action_dim_mask: Tensor | None = None) -> PolicyLoss:
        """`policy_loss` with this head's temperature and target entropy."""
        return policy_loss(mean, log_std, actions, mask, self.log_alpha, self.target_entropy,
                           action_dim_mask)


def gaussian_log_prob(mean: Tensor, log_std: Tensor, actions: Tensor) -> Tensor:
    """Per-dimension log-density of a diagonal Gaussian."""
    z = (actions - mean) * torch.exp(-log_std)
    return -0.5 * z.pow(2) - log_std - 0.5 * _LOG_2PI


def gaussian_entropy(log_std: Tensor) -> Tensor:
    """Per-dimension entropy of a diagonal Gaussian."""
    return log_std + 0.5 * (1.0 + _LOG_2PI)


@dataclass
class PolicyLoss:
    """Pieces of eq. 18. `total` = `policy` + `temperature_loss` is what to minimize.

    `nll` = -(masked mean joint log-prob); `entropy` = masked mean joint entropy; `policy` =
    nll - temperature * entropy (temperature detached); `temperature_loss` trains log_alpha only.
    All but `total`, `policy` and `temperature_loss` are detached.
    """

    total: Tensor
    policy: Tensor
    nll: Tensor
    entropy: Tensor
    temperature: Tensor
    temperature_loss: Tensor

    def terms(self) -> dict[str, Tensor]:
        """Detached scalars for logging, with namespaced keys."""
        return {
            "loss/policy": self.policy.detach(),
            "loss/nll": self.nll,
            "loss/temperature": self.temperature_loss.detach(),
            "policy/entropy": self.entropy,
            "policy/temperature": self.temperature,
        }


def policy_loss(mean: Tensor, log_std: Tensor, actions: Tensor, mask: Tensor,
                log_alpha: Tensor, target_entropy: float,
                action_dim_mask: Tensor | None = None) -> PolicyLoss:
    """Eq. 18 over the real steps (`mask` (B, H) True), actions (B, H, A).

    See the module docstring for the per-step sum over action dims and the temperature update.
    """
    log_prob = gaussian_log_prob(mean, log_std, actions)
    entropy = gaussian_entropy(log_std)
    if action_dim_mask is not None:
        dims = action_dim_mask[:, None, :].to(log_prob.dtype)
        log_prob, entropy = log_prob * dims, entropy * dims
    nll = -masked_mean(log_prob.sum(-1), mask)
    mean_entropy = masked_mean(entropy.sum(-1), mask)
    alpha = log_alpha.exp()
    policy = nll - alpha.detach() * mean_entropy
    temperature_loss = alpha * (mean_entropy.detach() - target_entropy)
    return PolicyLoss(total=policy + temperature_loss, policy=policy, nll=nll.detach(),
                      entropy=mean_entropy.detach(), temperature=alpha.detach(),
                      temperature_loss=temperature_loss)
