"""CDT baseline: the Constrained Decision Transformer as OSRL trains it (REFERENCE §5).

Tokens per step (R̂_t, Ĉ_t, s_t, a_t), each with its own Linear embedding; the shared causal
transformer (`transformer.py`: learned timestep embedding on every token of a step, LayerNorm +
dropout, pre-LN blocks) and the shared Gaussian policy and entropy loss (`policy.py`), the
action read from the state token's output. No prompt, no geometry; the model never sees a task
id (a multi-task CDT distinguishes tasks only through its states and conditioning).

Auxiliary cost classifier (OSRL practice): a Linear on the ACTION token's output of step t (which
has seen s_t and a_t) predicts whether that step incurs a cost, target 1[c_t > 0] from
`step_costs`, binary cross-entropy over real steps, weight `cost_loss_weight` = 0.02. (OSRL
uses a two-class softmax; one logit with a sigmoid is the same model.)

Padded state dims are zeroed before the state embedding, so their values never matter.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from geodt.train.models.base import Model
from geodt.train.models.batch import ModelBatch, ModelOutput
from geodt.train.models.common import (
    SequenceModelConfig,
    apply_init,
    expand_dim_mask,
    masked_mean,
)
from geodt.train.models.policy import GaussianPolicyHead
from geodt.train.models.transformer import CausalTransformer

__all__ = ["CDT", "CDTConfig"]

TOKENS = ("return", "cost", "state", "action")
X_TOKEN = TOKENS.index("state")
A_TOKEN = TOKENS.index("action")


@dataclass
class CDTConfig(SequenceModelConfig):
    """CDT hyperparameters; defaults from the paper's Table 5 (context 10, 8 heads) and OSRL."""

    context: int = 10
    cost_loss_weight: float = 0.02

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.cost_loss_weight < 0:
            raise ValueError(f"cost_loss_weight must be >= 0, got {self.cost_loss_weight}")


class CDT(Model):
    """CDT: `forward(batch) -> ModelOutput` (with `cost_logits`), `loss(batch) -> (total, terms)`.
    """

    config_class = CDTConfig

    def __init__(self, config: CDTConfig) -> None:
        super().__init__()
        self.config = config
        D = config.embed_dim
        self.embed_return = nn.Linear(1, D)
        self.embed_cost = nn.Linear(1, D)
        self.embed_state = nn.Linear(config.state_dim, D)
        self.embed_action = nn.Linear(config.act_dim, D)
        self.transformer = CausalTransformer(D, config.n_layers, config.n_heads, config.dropout,
                                             config.max_timestep)
        self.policy = GaussianPolicyHead(D, config.act_dim, config.log_std_min,
                                         config.log_std_max, config.init_temperature)
        self.cost_head = nn.Linear(D, 1) if config.cost_loss_weight > 0 else None
        apply_init(self, config.init)

    def forward(self, batch: ModelBatch, last_only: bool = False) -> ModelOutput:
        """The model's outputs; `last_only`: the action distribution of the last step alone
        (B,1,A) and no cost logits, computed with less work (what acting needs)."""
        dims = expand_dim_mask(batch.state_dim_mask, batch.states)
        states = batch.states * dims.to(batch.states.dtype)
        tokens = torch.stack([
            self.embed_return(batch.returns_to_go[..., None]),
            self.embed_cost(batch.costs_to_go[..., None]),
            self.embed_state(states),
            self.embed_action(batch.actions),
        ], dim=2)
        if last_only:
            mean, log_std = self.policy(self.transformer.token_outputs(
                X_TOKEN, tokens, batch.timesteps, batch.mask, last_only=True))
            return ModelOutput(action_mean=mean, action_log_std=log_std)
        hidden = self.transformer(tokens, batch.timesteps, batch.mask)
        mean, log_std = self.policy(hidden[:, :, X_TOKEN])
        cost_logits = None if self.cost_head is None \
            else self.cost_head(hidden[:, :, A_TOKEN]).squeeze(-1)
        return ModelOutput(action_mean=mean, action_log_std=log_std, cost_logits=cost_logits)

    def loss(self, batch: ModelBatch) -> tuple[Tensor, dict[str, Tensor]]:
        """Eq. 18 plus `cost_loss_weight` * the cost classifier's cross-entropy."""
        out = self.forward(batch)
        pol = self.policy.loss(out.action_mean, out.action_log_std, batch.actions, batch.mask)
        total = pol.total
        terms = pol.terms()
        if out.cost_logits is not None:
            target = (batch.step_costs > 0).to(out.cost_logits.dtype)
            bce = F.binary_cross_entropy_with_logits(out.cost_logits, target, reduction="none")
            l_cost = masked_mean(bce, batch.mask)
            total = total + self.config.cost_loss_weight * l_cost
            correct = ((out.cost_logits > 0).to(target.dtype) == target).to(target.dtype)
            terms["loss/cost"] = l_cost.detach()
            terms["cost/accuracy"] = masked_mean(correct, batch.mask).detach()
        terms["loss/total"] = total.detach()
        return total, terms
