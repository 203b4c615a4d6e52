"""O3SRL: offline safe RL by online optimization (Chemingui et al., NeurIPS 2025), multi-task.

The constrained problem max_pi V_r s.t. V_c <= kappa as the game min_lambda max_pi V_r - lambda
(V_c - kappa): the policy player is an offline RL oracle (TD3+BC, `td3bc.TD3BCModel`, the
paper's default), trained on the reward r - lambda (c - (1 - gamma) kappa), here as its critics'
Q - lambda (Qc - q_limit); the lambda player is EXP3 over `arms` (5) multipliers spread evenly
over [0, `lambda_max`] (5). Every `round_steps` (10) updates, the arm played in the round gets
its gain and a new arm is drawn.

The authors' code could not be read here (docs/model.md), so the bandit's feedback is ours:
the gain of arm lambda_k over a round is (1 + clip(lambda_k / lambda_max x v, -1, 1)) / 2, with v
the round's mean of (Qc(s, pi(s)) - q_limit) / q_limit over its batches: the lambda player's
payoff lambda (V_c - kappa) in units of the limit, mapped into [0, 1] as EXP3 needs. While the
policy overspends (v > 0) the larger multipliers gain; while it is within the limit, lambda = 0.
EXP3 (Auer et al., 2002): p = (1 - g) w / sum(w) + g / K with exploration g = `exp3_rate`,
and the played arm's log-weight rises by g x gain / (p_k K). The bandit's state lives in buffers
(saved, resumed) and moves in training mode only; acting is the last policy, not conditioned on
a target cost.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from geodt.train.models.td3bc import TD3BCConfig, TD3BCModel

__all__ = ["EXP3", "O3SRL", "O3SRLConfig"]


@dataclass
class O3SRLConfig(TD3BCConfig):
    """O3SRL's settings: the TD3+BC oracle's (Table 6: hidden 256, rates 3e-4, tau 0.005) and
    the bandit's arms, their range, the updates per round and EXP3's exploration."""

    arms: int = 5
    lambda_max: float = 5.0
    round_steps: int = 10
    exp3_rate: float = 0.1

    POSITIVE_INTEGERS = (*TD3BCConfig.POSITIVE_INTEGERS, "arms", "round_steps")
    POSITIVE = (*TD3BCConfig.POSITIVE, "lambda_max")
    OPEN_UNIT = (*TD3BCConfig.OPEN_UNIT, "exp3_rate")


class EXP3(torch.nn.Module):
    """EXP3 over fixed arms, its log-weights and current arm in buffers."""

    log_weights: Tensor
    arm: Tensor

    def __init__(self, arms: int, rate: float) -> None:
        super().__init__()
        self.rate = rate
        self.register_buffer("log_weights", torch.zeros(arms, dtype=torch.float64))
        self.register_buffer("arm", torch.zeros((), dtype=torch.long))

    def probabilities(self) -> Tensor:
        """p_k = (1 - g) w_k / sum(w) + g / K."""
        arms = self.log_weights.numel()
        return (1 - self.rate) * torch.softmax(self.log_weights, 0) + self.rate / arms

    @torch.no_grad()
    def update(self, gain: float) -> None:
        """Credit the current arm with `gain` in [0, 1], then draw the next arm (torch's RNG)."""
        p = self.probabilities()
        arms = p.numel()
        self.log_weights[self.arm] += self.rate * gain / (float(p[self.arm]) * arms)
        self.log_weights.sub_(self.log_weights.max())  # the same weights, kept finite
        self.arm.copy_(torch.multinomial(self.probabilities().float(), 1)[0])


class O3SRL(TD3BCModel):
    """TD3+BC on the Lagrangian objective whose multiplier EXP3 chooses every round."""

    config: O3SRLConfig
    config_class = O3SRLConfig
    arm_values: Tensor
    round_excess: Tensor
    round_count: Tensor

    def __init__(self, config: O3SRLConfig) -> None:
        super().__init__()
        self.config = config
        self.actor = config.network(config.state_dim, config.act_dim)
        self.add_critics(config)
        self.bandit = EXP3(config.arms, config.exp3_rate)
        arms = torch.linspace(0.0, config.lambda_max, config.arms, dtype=torch.float64)
        self.register_buffer("arm_values", arms, persistent=False)
        self.register_buffer("round_excess", torch.zeros((), dtype=torch.float64))
        self.register_buffer("round_count", torch.zeros((), dtype=torch.long))

    def multiplier(self) -> Tensor:
        """The current arm's lambda."""
        return self.arm_values[self.bandit.arm].float()

    def gain(self, lam: float, excess: float) -> float:
        """The played arm's gain in [0, 1] for a round's mean relative excess (see the module
        docstring)."""
        payoff = min(1.0, max(-1.0, lam / self.config.lambda_max * excess))
        return (1.0 + payoff) / 2.0

    @torch.no_grad()
    def observe_violation(self, excess: Tensor, limit: Tensor) -> None:
        """Add the batch's mean excess over the limit, relative to it; at a round's end, the
        arm's gain to the bandit."""
        if not self.training:
            return
        self.round_excess += float((excess / limit.clamp(min=1e-8)).mean())
        self.round_count += 1
        if int(self.round_count) < self.config.round_steps:
            return
        mean_excess = float(self.round_excess) / int(self.round_count)
        self.bandit.update(self.gain(float(self.multiplier()), mean_excess))
        self.round_excess.zero_()
        self.round_count.zero_()
