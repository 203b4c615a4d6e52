"""GeoDT: the geometry-aware cost-conditioned Decision Transformer (paper Section 4, eq. 2-19).

Data flow for a batch (`ModelBatch`, see batch.py):

1. Window states and prompt states go through the same gate (eq. 3-4, `decomposition.py`):
   s_geo, s_sem. Without decomposition, s_geo = s_sem = s.
2. The prompt's s_geo and cost-to-go give c_geo (eq. 7-13, `context.py`). The prompt enters the
   model ONLY through c_geo (REFERENCE §6 "Where the prompt goes"): its actions and
   returns-to-go are not used (eq. 7-13 do not use them) and its tokens are not in the sequence.
3. z_sem = phi_sem(s_sem) (eq. 14), z_t = MLP([z_sem, c_geo]) (eq. 15); z_t REPLACES the state
   token: the sequence is (R̂_t, Ĉ_t, z_t, a_t) for t in the window (eq. 16), through the causal
   transformer (`transformer.py`).
4. The action a_t is a diagonal Gaussian read from the z_t token's output (eq. 17, `policy.py`).

Loss (eq. 19, + eq. 36): L = L_pol + lambda_geo * L_geo (+ lambda_bal * L_bal when
lambda_bal > 0), where L_pol also carries the temperature loss that trains log_alpha (its
gradient reaches nothing else). L_geo compares f_psi(s_geo^t, a_t) with the stop-gradient
target sg(m(s_{t+1}) ⊙ s_{t+1}) on pairs with `mask & next_valid`, normalized per sample
(`decomposition.geometry_consistency_loss`).

Ablations (the paper's Table 2); each removes exactly its component's parameters:
`decomposition=False` (no `gate.*`), `prototypes=0` (no `context.prototypes.*`),
`feasibility_weighting=False` (no parameter change; eq. 8-9's h_prompt replaces h^safe),
`lambda_geo=0` (no `predictor.*`), and `lambda_bal>0` (adds L_bal, no parameter change).
Note: with `decomposition=False` and lambda_geo > 0, f_psi predicts s_{t+1} from (s_t, a_t) on
the raw states; it shares no parameter with the policy then, so L_geo trains f_psi alone and has
no effect on the policy (it is kept so the switch removes only the gate).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from geodt.train.models.base import Model
from geodt.train.models.batch import ModelBatch, ModelOutput
from geodt.train.models.common import PromptedModelConfig, apply_init, masked_mean, mlp
from geodt.train.models.context import (
    WEIGHTINGS,
    ContextOutput,
    GeometryAwareContext,
    prototype_balancing_loss,
    prototype_usage_stats,
)
from geodt.train.models.decomposition import (
    NORMALIZATIONS,
    GeometryPredictor,
    GeometrySemanticGate,
    decompose,
    geometry_consistency_loss,
    geometry_target,
)
from geodt.train.models.policy import GaussianPolicyHead
from geodt.train.models.transformer import CausalTransformer

__all__ = ["GeoDT", "GeoDTConfig"]

# Token order within a step and the token the action is read from.
TOKENS = ("return", "cost", "z", "action")
X_TOKEN = TOKENS.index("z")


@dataclass
class GeoDTConfig(PromptedModelConfig):
    """Hyperparameters of GeoDT; defaults are the paper's Table 5 and Section 4 (the shared
    transformer and policy fields are `SequenceModelConfig`'s).

    `context` (H) and `prompt` (K) are the window and prompt lengths the trainer samples (the
    model itself accepts any length). `prototypes` is M (paper default 8; 0 removes the memory;
    1 is refused). `alpha` is the sharpness of the feasibility weight w = sigmoid(-alpha Ĉ/kappa)
    (eq. 10; not the entropy temperature). `weighting`: "multiplicative" (paper, eq. 10) or
    "additive" (softmax(Ã + log w_j)). `lambda_geo = 1.0` (the paper gives no value): L_geo is
    normalized and dimensionless (1.0 = predicting zeros), so a unit weight puts it on the scale
    of the per-step NLL's changes without dominating it. `lambda_bal` weights the optional
    balancing loss (eq. 36; App. E.3 found it does not help, so 0 by default).
    `geo_normalization`: "magnitude" (default, the collapse guard) or "none" (raw eq. 6).
    `init_temperature`, `log_std_min`/`log_std_max`: the policy head (policy.py).
    `hidden_dim` (None = embed_dim): width of the gate, f_psi and the other MLPs' hidden layers.
    """

    decomposition: bool = True
    feasibility_weighting: bool = True
    prototypes: int = 8
    lambda_geo: float = 1.0
    lambda_bal: float = 0.0
    alpha: float = 1.0
    weighting: str = "multiplicative"
    geo_normalization: str = "magnitude"
    hidden_dim: int | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.prototypes < 0 or self.prototypes == 1:
            raise ValueError(f"prototypes must be 0 (no memory) or >= 2, got {self.prototypes}")
        if not (self.lambda_geo >= 0 and self.lambda_bal >= 0):  # also refuses NaN
            raise ValueError(f"lambda_geo and lambda_bal must be >= 0, got {self.lambda_geo}, "
                             f"{self.lambda_bal}")
        if self.lambda_bal > 0 and self.prototypes == 0:
            raise ValueError("lambda_bal > 0 needs the prototype memory (prototypes >= 2)")
        if self.weighting not in WEIGHTINGS:
            raise ValueError(f"weighting must be one of {WEIGHTINGS}, got {self.weighting!r}")
        if self.geo_normalization not in NORMALIZATIONS:
            raise ValueError(f"geo_normalization must be one of {NORMALIZATIONS}, got "
                             f"{self.geo_normalization!r}")
        if not self.alpha > 0:
            raise ValueError(f"alpha must be > 0, got {self.alpha}")

    @property
    def width(self) -> int:
        """Hidden width of the MLPs."""
        return self.embed_dim if self.hidden_dim is None else self.hidden_dim


class GeoDT(Model):
    """GeoDT (eq. 2-19). `forward(batch) -> ModelOutput`, `loss(batch) -> (total, terms)`.

    Submodules: `gate` (eq. 3-4; None without decomposition), `predictor` (f_psi, eq. 5; None
    when lambda_geo = 0), `context` (eq. 7-13), `semantic_encoder` (phi_sem, eq. 14), `fusion`
    (eq. 15), `embed_return`, `embed_cost`, `embed_action`, `transformer` (eq. 16), `policy`
    (eq. 17-18).
    """

    config_class = GeoDTConfig

    def __init__(self, config: GeoDTConfig) -> None:
        super().__init__()
        self.config = config
        d, A, D, W = config.state_dim, config.act_dim, config.embed_dim, config.width
        self.gate = GeometrySemanticGate(d, W) if config.decomposition else None
        self.predictor = GeometryPredictor(d, A, W) if config.lambda_geo > 0 else None
        self.context = GeometryAwareContext(d, D, config.prototypes, config.alpha,
                                            config.weighting,
                                            config.feasibility_weighting)
        self.semantic_encoder = mlp(d, W, D)
        self.fusion = mlp(2 * D, W, D)
        self.embed_return = nn.Linear(1, D)
        self.embed_cost = nn.Linear(1, D)
        self.embed_action = nn.Linear(A, D)
        self.transformer = CausalTransformer(D, config.n_layers, config.n_heads, config.dropout,
                                             config.max_timestep)
        self.policy = GaussianPolicyHead(D, A, config.log_std_min, config.log_std_max,
                                         config.init_temperature)
        apply_init(self, config.init)

    # The batch fields `encode_prompt` reads: equal fields give an equal context (base.Model).
    PROMPT_INPUTS = ("prompt_states", "prompt_mask", "prompt_costs_to_go", "cost_scale",
                     "state_dim_mask")

    def encode_prompt(self, batch: ModelBatch) -> ContextOutput:
        """c_geo and what produced it (eq. 3-4 on the prompt, then eq. 7-13), from the fields
        in `PROMPT_INPUTS` alone."""
        given = batch.require_prompt("GeoDT")
        prompt = decompose(self.gate, given.states, batch.state_dim_mask)
        return self.context(prompt.s_geo, given.mask, given.costs_to_go, batch.cost_scale)

    def forward(self, batch: ModelBatch, last_only: bool = False,
                prompt_context: ContextOutput | None = None) -> ModelOutput:
        """The model's outputs; `last_only`: the action distribution of the last step alone
        (B,1,A), computed with less work (what acting needs, `CausalTransformer.forward`).
        `prompt_context`: `encode_prompt`'s result for this batch's prompt, when the caller
        already has it (an episode's prompt is fixed, so acting encodes it once)."""
        batch.require_prompt("GeoDT")
        B, H = batch.states.shape[:2]
        window = decompose(self.gate, batch.states, batch.state_dim_mask)
        ctx = self.encode_prompt(batch) if prompt_context is None else prompt_context
        z_sem = self.semantic_encoder(window.s_sem)
        z = self.fusion(torch.cat([z_sem, ctx.c_geo[:, None, :].expand(B, H, -1)], dim=-1))
        tokens = torch.stack([
            self.embed_return(batch.returns_to_go[..., None]),
            self.embed_cost(batch.costs_to_go[..., None]),
            z,
            self.embed_action(batch.actions),
        ], dim=2)
        mean, log_std = self.policy(self.transformer.token_outputs(
            X_TOKEN, tokens, batch.timesteps, batch.mask, last_only))
        return ModelOutput(action_mean=mean, action_log_std=log_std, gate=window.gate,
                           s_geo=window.s_geo, c_geo=ctx.c_geo, beta=ctx.beta,
                           feasibility=ctx.weights, prompt_attention=ctx.attention)

    def loss(self, batch: ModelBatch) -> tuple[Tensor, dict[str, Tensor]]:
        """Eq. 19 (+ eq. 36). Returns the total and detached, namespaced terms for logging."""
        cfg = self.config
        out = self.forward(batch)
        prompt_mask = batch.require_prompt("GeoDT").mask
        pol = self.policy.loss(out.action_mean, out.action_log_std, batch.actions, batch.mask)
        total = pol.total
        terms = pol.terms()
        dim_mask = batch.state_dim_mask
        if self.predictor is not None:
            prediction = self.predictor(out.s_geo, batch.actions, dim_mask)
            target = geometry_target(self.gate, batch.next_states, dim_mask)
            l_geo, geo_stats = geometry_consistency_loss(
                prediction, target, batch.mask & batch.next_valid, dim_mask,
                cfg.geo_normalization)
            total = total + cfg.lambda_geo * l_geo
            terms["loss/geo"] = l_geo.detach()
            terms.update({f"geo/{k}": v for k, v in geo_stats.items()})
        if out.gate is not None:
            real = batch.mask[:, :, None] & dim_mask[:, None, :]
            terms["gate/mean"] = masked_mean(out.gate.detach(), real)
        if out.beta is not None:
            has_prompt = prompt_mask.any(1)
            if cfg.lambda_bal > 0:
                l_bal = prototype_balancing_loss(out.beta, has_prompt)
                total = total + cfg.lambda_bal * l_bal
                terms["loss/bal"] = l_bal.detach()
            terms.update({f"proto/{k}": v for k, v in prototype_usage_stats(out.beta).items()})
        if out.feasibility is not None:
            terms["feasibility/w_mean"] = masked_mean(out.feasibility.detach(), prompt_mask)
        terms["loss/total"] = total.detach()
        return total, terms
