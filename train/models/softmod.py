"""SoftMod: soft modularization (Yang et al., NeurIPS 2020), offline and multi-task, its policy
given the cost-to-go as the paper's Section 5 says ("augmented with cost-to-go inputs").

The policy is a soft-modular network over x = [s, C / kappa] (the state and the remaining cost
budget in units of the task's kappa):
- a base f(x) (two Linear layers, ReLU between) and an embedding e(x) (one Linear) whose product
  e(x) * f(x) feeds a routing trunk g (ReLU, Linear, ReLU, Linear);
- `module_layers` (2) layers of `modules` (2) Linear modules; layer 0 reads ReLU(f(x)), module j
  of layer l + 1 reads ReLU(sum_i p^l[j, i] out_i^l), and the output Linear reads ReLU(sum_j q_j
  out_j) of the last layer;
- routing: p^0 = softmax over sources of W_0 ReLU(g), each later p^l from W_l ReLU(U_l [p^0..
  p^(l-1)] * g), q from the same over every p: each destination's weights sum to one.

The authors' routing reads a one-hot task id; the paper's protocol gives none, so here the
embedding reads the same input as the base (the state and the budget): routing is learnt from
what the policy sees. The authors train online with SAC and per-task temperatures and loss
weights (both need task ids); offline, the policy is trained by TD3+BC (`td3bc.TD3BCModel`: twin
reward critics (s, a) -> Q, its target policy smoothing and BC term), reward only: the cost-to-go
input is the safety signal. Table 6: hidden 64, learning rates 1e-4, tau 0.005. Acting: tanh of
the policy's output at the evaluation's running cost-to-go.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from geodt.train.models.batch import ModelBatch, ModelOutput
from geodt.train.models.td3bc import TD3BCConfig, TD3BCModel
from geodt.train.models.transition import Transitions, last_states

__all__ = ["SoftModConfig", "SoftModular", "SoftMod"]


@dataclass
class SoftModConfig(TD3BCConfig):
    """SoftMod's settings: Table 6's width and rates, the modules per layer and the layers."""

    hidden_dim: int = 64
    actor_lr: float = 1e-4
    critic_lr: float = 1e-4
    modules: int = 2
    module_layers: int = 2

    POSITIVE_INTEGERS = (*TD3BCConfig.POSITIVE_INTEGERS, "modules")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.module_layers < 2:
            raise ValueError(f"module_layers must be >= 2, got {self.module_layers}")


class SoftModular(nn.Module):
    """The soft-modular network (see the module docstring): `forward(x)` (B, out) and
    `routing(x)`: the per-layer weights [p^0 .. p^(L-2)] (B, n, n) and q (B, n)."""

    def __init__(self, in_dim: int, out_dim: int, width: int, modules: int, layers: int) -> None:
        super().__init__()
        self.n = modules
        self.base = nn.Sequential(nn.Linear(in_dim, width), nn.ReLU(), nn.Linear(width, width))
        self.embedding = nn.Linear(in_dim, width)
        self.gating = nn.Sequential(nn.ReLU(), nn.Linear(width, width), nn.ReLU(),
                                    nn.Linear(width, width))
        # layer l's modules: one Linear per module (n of them), module j on its input j
        self.layers = nn.ModuleList(_ModuleLayer(modules, width) for _ in range(layers))
        squares = layers - 1  # p^0 .. p^(L-2), each n x n
        self.route_in = nn.ModuleList(nn.Linear(count * modules * modules, width)
                                      for count in range(1, squares + 1))
        self.route_out = nn.ModuleList(nn.Linear(width, modules * modules)
                                       for _ in range(squares))
        self.final_out = nn.Linear(width, modules)
        self.output = nn.Linear(width, out_dim)

    def routing(self, x: Tensor) -> tuple[list[Tensor], Tensor, Tensor]:
        """The routing weights and the base features f(x)."""
        features = self.base(x)
        g = self.gating(self.embedding(x) * features)
        weights: list[Tensor] = []
        for level, out in enumerate(self.route_out):
            hidden = g if level == 0 else self.route_in[level - 1](self._flat(weights)) * g
            weights.append(torch.softmax(out(torch.relu(hidden)).view(-1, self.n, self.n), -1))
        final = self.route_in[-1](self._flat(weights)) * g
        return weights, torch.softmax(self.final_out(torch.relu(final)), -1), features

    @staticmethod
    def _flat(weights: list[Tensor]) -> Tensor:
        return torch.cat([w.flatten(1) for w in weights], -1)

    def forward(self, x: Tensor) -> Tensor:
        weights, final, features = self.routing(x)
        first, *later = list(self.layers)
        inputs = torch.relu(features)[:, None].expand(-1, self.n, -1)
        outs = first(inputs)  # (B, n, w): every module of layer 0 reads ReLU(f(x))
        for p, layer in zip(weights, later, strict=True):
            outs = layer(torch.relu(torch.einsum("bji,biw->bjw", p, outs)))
        return self.output(torch.relu(torch.einsum("bj,bjw->bw", final, outs)))


class _ModuleLayer(nn.Module):
    """n Linear modules of width w, module j applied to input j: (B, n, w) -> (B, n, w)."""

    def __init__(self, modules: int, width: int) -> None:
        super().__init__()
        self.linears = nn.ModuleList(nn.Linear(width, width) for _ in range(modules))

    def forward(self, x: Tensor) -> Tensor:
        return torch.stack([m(x[:, j]) for j, m in enumerate(self.linears)], 1)


class SoftMod(TD3BCModel):
    """TD3+BC with a soft-modular policy over [state, cost-to-go / kappa]."""

    config: SoftModConfig
    config_class = SoftModConfig

    def __init__(self, config: SoftModConfig) -> None:
        super().__init__()
        self.config = config
        self.actor = SoftModular(config.state_dim + 1, config.act_dim, config.hidden_dim,
                                 config.modules, config.module_layers)
        self.add_critics(config)

    @staticmethod
    def budget(batch: ModelBatch, following: bool = False) -> Tensor:
        """The last step's cost-to-go in units of kappa (B, 1); `following`: after its cost."""
        left = batch.costs_to_go[:, -1] - (batch.step_costs[:, -1] if following else 0.0)
        return (left / batch.cost_scale.clamp(min=1e-8))[:, None].to(batch.states.dtype)

    def actor_inputs(self, batch: ModelBatch, t: Transitions, following: bool = False) -> Tensor:
        states = t.next_states if following else t.states
        return torch.cat([states, self.budget(batch, following)], -1)

    def forward(self, batch: ModelBatch, last_only: bool = False) -> ModelOutput:
        """tanh of the policy at the last step's state and cost-to-go (B, 1, A)."""
        x = torch.cat([last_states(batch), self.budget(batch)], -1)
        mean = torch.tanh(self.actor(x))[:, None]
        return ModelOutput(action_mean=mean, action_log_std=torch.zeros_like(mean))
