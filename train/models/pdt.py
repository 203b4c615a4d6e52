"""Prompt-DT baseline (REFERENCE §5): a Decision Transformer with a trajectory prompt prepended.

Tokens per step are (R̂_t, s_t, a_t) by default (Prompt-DT conditions on returns only);
`use_cost=True` adds cost-to-go tokens: (R̂_t, Ĉ_t, s_t, a_t). The prompt (RIGHT-padded, K
steps) is embedded with SEPARATE embeddings (`prompt_embed_*`, including its own timestep
embedding), laid out step by step in the same token order, and placed as a prefix before the
trajectory: every trajectory token may attend to every valid prompt token (`transformer.py`).
The action is read from the state token's output of each step. The model never sees a task id:
the prompt, drawn from the sample's own task by the trainer, is the only task signal.

Decision: the policy is the same diagonal Gaussian with the entropy-regularized likelihood
(`policy.py`) as GeoDT and CDT, so the three models differ only in how they condition, not in
their action loss; the original Prompt-DT uses a deterministic tanh head with an MSE loss.
Default 1 attention head (the paper's Table 5).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from geodt.train.models.base import Model
from geodt.train.models.batch import ModelBatch, ModelOutput
from geodt.train.models.common import PromptedModelConfig, apply_init, expand_dim_mask
from geodt.train.models.policy import GaussianPolicyHead
from geodt.train.models.transformer import CausalTransformer

__all__ = ["PromptDT", "PromptDTConfig"]


@dataclass
class PromptDTConfig(PromptedModelConfig):
    """Prompt-DT hyperparameters; defaults: the paper's Table 5 (1 head, context 20, prompt 20)."""

    n_heads: int = 1
    use_cost: bool = False

    @property
    def tokens(self) -> tuple[str, ...]:
        """Token order within a step."""
        if self.use_cost:
            return ("return", "cost", "state", "action")
        return ("return", "state", "action")


class PromptDT(Model):
    """Prompt-DT: `forward(batch) -> ModelOutput`, `loss(batch) -> (total, terms)`."""

    config_class = PromptDTConfig

    def __init__(self, config: PromptDTConfig) -> None:
        super().__init__()
        self.config = config
        D, d, A = config.embed_dim, config.state_dim, config.act_dim
        self.x_token = config.tokens.index("state")
        self.embed_return = nn.Linear(1, D)
        self.embed_cost = nn.Linear(1, D) if config.use_cost else None
        self.embed_state = nn.Linear(d, D)
        self.embed_action = nn.Linear(A, D)
        self.prompt_embed_return = nn.Linear(1, D)
        self.prompt_embed_cost = nn.Linear(1, D) if config.use_cost else None
        self.prompt_embed_state = nn.Linear(d, D)
        self.prompt_embed_action = nn.Linear(A, D)
        self.prompt_embed_timestep = nn.Embedding(config.max_timestep, D)
        self.transformer = CausalTransformer(D, config.n_layers, config.n_heads, config.dropout,
                                             config.max_timestep)
        self.policy = GaussianPolicyHead(D, A, config.log_std_min, config.log_std_max,
                                         config.init_temperature)
        apply_init(self, config.init)

    def _tokens(self, returns: Tensor, costs: Tensor, states: Tensor, actions: Tensor,
                dim_mask: Tensor, prompt: bool) -> Tensor:
        """Per-step tokens (B, T, n, D) in `config.tokens` order."""
        prefix = "prompt_embed_" if prompt else "embed_"
        dims = expand_dim_mask(dim_mask, states)
        parts = [getattr(self, prefix + "return")(returns[..., None])]
        if self.config.use_cost:
            parts.append(getattr(self, prefix + "cost")(costs[..., None]))
        parts.append(getattr(self, prefix + "state")(states * dims.to(states.dtype)))
        parts.append(getattr(self, prefix + "action")(actions))
        return torch.stack(parts, dim=2)

    def forward(self, batch: ModelBatch, last_only: bool = False) -> ModelOutput:
        """The model's outputs; `last_only`: the action distribution of the last step alone
        (B,1,A), computed with less work (what acting needs)."""
        given = batch.require_prompt("PromptDT")
        B, K = given.mask.shape
        n = len(self.config.tokens)
        prompt = self._tokens(given.returns_to_go, given.costs_to_go, given.states,
                              given.actions, batch.state_dim_mask, prompt=True)
        steps = given.timesteps.clamp(0, self.config.max_timestep - 1)
        steps = steps.masked_fill(~given.mask, 0)
        prompt = prompt + self.prompt_embed_timestep(steps)[:, :, None, :]
        prefix = prompt.reshape(B, K * n, -1)
        prefix_mask = given.mask[:, :, None].expand(B, K, n).reshape(B, K * n)
        tokens = self._tokens(batch.returns_to_go, batch.costs_to_go, batch.states,
                              batch.actions, batch.state_dim_mask, prompt=False)
        mean, log_std = self.policy(self.transformer.token_outputs(
            self.x_token, tokens, batch.timesteps, batch.mask, last_only, prefix, prefix_mask))
        return ModelOutput(action_mean=mean, action_log_std=log_std)

    def loss(self, batch: ModelBatch) -> tuple[Tensor, dict[str, Tensor]]:
        """Eq. 18 (the shared policy loss)."""
        out = self.forward(batch)
        pol = self.policy.loss(out.action_mean, out.action_log_std, batch.actions, batch.mask)
        terms = pol.terms()
        terms["loss/total"] = pol.total.detach()
        return pol.total, terms
