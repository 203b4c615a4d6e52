"""Geometry-aware safe context construction (paper Section 4.2, eq. 7-13; App. E.3, eq. 34-35).

- `GeometricEncoder`: z^geo = phi(s_geo) (eq. 7).
- `RelationalStructure`: Ã_ij = (W_q z_i)^T (W_k z_j) / sqrt(D), A = softmax_j(Ã) (eq. 8),
  h_i = sum_j A_ij W_v z_j, h_prompt = Pool({h_i}) (eq. 9); with feasibility weighting,
  w = sigmoid(-alpha * Ĉ / kappa) and A_safe = softmax_j(w_i w_j Ã_ij) (eq. 10), h^safe and
  h_prompt^safe likewise (eq. 11).
- `feasibility_weights`: w of eq. 10.
- `PrototypeMemory`: q = phi_q(h^safe_prompt), beta = softmax_m(q^T p_m / sqrt(D)),
  h_proto = sum_m beta_m p_m (eq. 12).
- `prototype_balancing_loss`: L_bal = sum_m beta_bar_m log beta_bar_m with beta_bar the batch mean
  usage (eq. 34-35); `prototype_usage_stats` for logging.
- `GeometryAwareContext`: the whole pipeline, c_geo = MLP([h^safe_prompt, h_proto]) (eq. 13).

Decisions on the points the paper leaves open (REFERENCE §6):

- Single-head relational attention with bias-free W_q, W_k, W_v (the paper writes matrices), on
  the prompt's z^geo only: the prompt's actions and returns-to-go do not enter eq. 7-13, and its
  cost-to-go enters only through w.
- Pool = masked mean over the valid (unpadded) prompt steps. Padded prompt steps are masked as
  keys (their attention weight is exactly 0) and left out of the pool; an empty prompt gives a
  zero summary, never NaN.
- Scale of Ĉ: w = sigmoid(-alpha * Ĉ / kappa) with kappa the sample's task cost scale
  (`cost_scale`, same units as the prompt's cost-to-go), alpha = 1 by default. Raw cost-to-go
  runs to ~200 in these datasets, where sigmoid(-Ĉ) is 0 to float precision; with Ĉ/kappa a step
  whose remaining cost equals the budget gets w = sigmoid(-alpha) = 0.27. Since Ĉ >= 0, w <= 0.5
  always (w = 0.5 exactly at zero remaining cost), and w saturates toward 0 once
  alpha * Ĉ / kappa exceeds ~5.
- What w does (multiplicative, the paper's form and the default): scaling the logits by
  w_i w_j <= 0.25 *flattens* rows toward uniform, more so for unsafe queries/keys; it does not
  by itself steer attention away from unsafe keys, and at w ~ 0 the structure is uniform. The
  "additive" option uses softmax_j(Ã_ij + log w_j), which does down-weight unsafe keys (by the
  factor w_j) and leaves Ã's sharpness alone. Seen in the tests: at initialization Ã is near 0
  (attention near uniform), so the multiplicative form changes c_geo very little until the
  relational logits have grown, while the additive form acts from the first step.
- `feasibility_weighting=False` uses eq. 8-9's h_prompt in place of h^safe_prompt (no
  parameters change: the weighting has none).
- Prototypes p_m live in the embedding width D, as does q = phi_q(h) (a Linear); the logits
  are scaled by 1/sqrt(D) so the softmax is not saturated at initialization. Prototypes start as
  N(0, 1) entries. M = 0 removes the memory (no parameters) and eq. 13 becomes MLP(h^safe).
  M = 1 is refused: beta would be constant 1 and phi_q would get no gradient.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from geodt.train.models.common import masked_mean, mlp

__all__ = [
    "WEIGHTINGS",
    "ContextOutput",
    "GeometricEncoder",
    "GeometryAwareContext",
    "PrototypeMemory",
    "RelationalStructure",
    "feasibility_weights",
    "prototype_balancing_loss",
    "prototype_usage_stats",
]

WEIGHTINGS = ("multiplicative", "additive")


class GeometricEncoder(nn.Module):
    """phi of eq. 7: z^geo = phi(s_geo), an MLP from the padded state dim to the width D."""

    def __init__(self, state_dim: int, embed_dim: int) -> None:
        super().__init__()
        self.net = mlp(state_dim, embed_dim, embed_dim)

    def forward(self, s_geo: Tensor) -> Tensor:
        return self.net(s_geo)


def feasibility_weights(costs_to_go: Tensor, cost_scale: Tensor, alpha: float,
                        log: bool = False) -> Tensor:
    """w = sigmoid(-alpha * Ĉ / kappa) of eq. 10, (B, K); `log=True` returns log w (stable).

    `cost_scale` (B,) is kappa per sample, in the units of `costs_to_go`. w <= 0.5 for Ĉ >= 0.
    """
    scaled = costs_to_go / cost_scale.clamp(min=1e-8)[:, None]
    return F.logsigmoid(-alpha * scaled) if log else torch.sigmoid(-alpha * scaled)


@dataclass
class RelationOutput:
    """h_prompt (or h^safe_prompt) (B, D), the attention (B, K, K) and w (B, K) or None."""

    summary: Tensor
    attention: Tensor
    weights: Tensor | None


class RelationalStructure(nn.Module):
    """Eq. 8-9 (relational structure induction) and eq. 10-11 (safety-aware reweighting).

    With `feasibility_weighting` the softmax uses the weighted logits of eq. 10 (form chosen by
    `weighting`); without it, the plain logits of eq. 8. See the module docstring.
    """

    def __init__(self, embed_dim: int, alpha: float = 1.0,
                 weighting: str = "multiplicative",
                 feasibility_weighting: bool = True) -> None:
        super().__init__()
        if weighting not in WEIGHTINGS:
            raise ValueError(f"weighting must be one of {WEIGHTINGS}, got {weighting!r}")
        self.embed_dim = embed_dim
        self.alpha = alpha
        self.weighting = weighting
        self.feasibility_weighting = feasibility_weighting
        self.query = nn.Linear(embed_dim, embed_dim, bias=False)
        self.key = nn.Linear(embed_dim, embed_dim, bias=False)
        self.value = nn.Linear(embed_dim, embed_dim, bias=False)

    def forward(self, z_geo: Tensor, prompt_mask: Tensor, costs_to_go: Tensor | None = None,
                cost_scale: Tensor | None = None) -> RelationOutput:
        """`z_geo` (B,K,D), `prompt_mask` (B,K) bool; costs (B,K) and kappa (B,) when weighting."""
        logits = self.query(z_geo) @ self.key(z_geo).transpose(1, 2) / math.sqrt(self.embed_dim)
        weights = None
        if self.feasibility_weighting:
            if costs_to_go is None or cost_scale is None:
                raise ValueError("feasibility weighting needs the prompt's costs-to-go and the "
                                 "cost scale kappa")
            weights = feasibility_weights(costs_to_go, cost_scale, self.alpha)
            if self.weighting == "multiplicative":
                logits = logits * (weights[:, :, None] * weights[:, None, :])
            else:
                log_w = feasibility_weights(costs_to_go, cost_scale, self.alpha, log=True)
                logits = logits + log_w[:, None, :]
        logits = logits.masked_fill(~prompt_mask[:, None, :], torch.finfo(logits.dtype).min)
        attention = torch.softmax(logits, dim=-1)
        h = attention @ self.value(z_geo)
        summary = masked_mean(h, prompt_mask[..., None], dim=1)
        return RelationOutput(summary=summary, attention=attention, weights=weights)


class PrototypeMemory(nn.Module):
    """Eq. 12: M learnable prototypes p_m in R^D retrieved by q = phi_q(h) with temperature 1/√D."""

    def __init__(self, n_prototypes: int, embed_dim: int) -> None:
        super().__init__()
        if n_prototypes < 2:
            raise ValueError(f"a prototype memory needs M >= 2 prototypes, got {n_prototypes} "
                             f"(use M = 0 to remove it)")
        self.embed_dim = embed_dim
        self.prototypes = nn.Parameter(torch.randn(n_prototypes, embed_dim))
        self.query = nn.Linear(embed_dim, embed_dim)

    def forward(self, summary: Tensor) -> tuple[Tensor, Tensor]:
        """(h_proto (B, D), beta (B, M)) for the prompt summary h^safe_prompt (B, D)."""
        logits = self.query(summary) @ self.prototypes.t() / math.sqrt(self.embed_dim)
        beta = torch.softmax(logits, dim=-1)
        return beta @ self.prototypes, beta


def prototype_balancing_loss(beta: Tensor, sample_mask: Tensor | None = None) -> Tensor:
    """Eq. 34-35: L_bal = sum_m beta_bar_m log beta_bar_m, beta_bar = mean over the batch of beta.

    This is minus the entropy of the mean usage: minimal (-log M) for even usage, 0 when every
    sample retrieves the same single prototype. `sample_mask` (B,) leaves out samples (e.g. with
    an empty prompt).
    """
    mask = torch.ones(beta.shape[0], dtype=torch.bool, device=beta.device) \
        if sample_mask is None else sample_mask
    mean_usage = masked_mean(beta, mask[:, None], dim=0)
    return (mean_usage * torch.log(mean_usage.clamp(min=1e-12))).sum()


@torch.no_grad()
def prototype_usage_stats(beta: Tensor) -> dict[str, Tensor]:
    """Detached usage statistics of beta (B, M) for logging.

    "entropy": mean per-sample entropy of beta (low = sharp retrieval); "usage_entropy": entropy
    of the batch-mean usage (low = few prototypes used; its maximum is log M); "max_usage": the
    largest mean usage of one prototype.
    """
    per_sample = -(beta * torch.log(beta.clamp(min=1e-12))).sum(-1).mean()
    usage = beta.mean(0)
    usage_entropy = -(usage * torch.log(usage.clamp(min=1e-12))).sum()
    return {"entropy": per_sample, "usage_entropy": usage_entropy, "max_usage": usage.max()}


@dataclass
class ContextOutput:
    """c_geo (B, D) of eq. 13 and what produced it, for logging."""

    c_geo: Tensor
    beta: Tensor | None
    attention: Tensor
    weights: Tensor | None


class GeometryAwareContext(nn.Module):
    """Eq. 7-13: from the prompt's geometric components to the context vector c_geo.

    Submodules: `encoder` (phi, eq. 7), `relation` (eq. 8-11), `prototypes` (eq. 12; absent when
    `n_prototypes == 0`), `mlp` (eq. 13, input [h^safe_prompt, h_proto] or h^safe_prompt alone).
    """

    def __init__(self, state_dim: int, embed_dim: int, n_prototypes: int = 8,
                 alpha: float = 1.0, weighting: str = "multiplicative",
                 feasibility_weighting: bool = True) -> None:
        super().__init__()
        if n_prototypes < 0:
            raise ValueError(f"n_prototypes must be >= 0, got {n_prototypes}")
        self.encoder = GeometricEncoder(state_dim, embed_dim)
        self.relation = RelationalStructure(embed_dim, alpha, weighting, feasibility_weighting)
        self.prototypes = PrototypeMemory(n_prototypes, embed_dim) if n_prototypes else None
        width = 2 * embed_dim if n_prototypes else embed_dim
        self.mlp = mlp(width, embed_dim, embed_dim)

    def forward(self, prompt_s_geo: Tensor, prompt_mask: Tensor,
                prompt_costs_to_go: Tensor | None = None,
                cost_scale: Tensor | None = None) -> ContextOutput:
        """`prompt_s_geo` (B,K,d), `prompt_mask` (B,K) bool, costs-to-go (B,K), kappa (B,)."""
        z_geo = self.encoder(prompt_s_geo)
        rel = self.relation(z_geo, prompt_mask, prompt_costs_to_go, cost_scale)
        beta = None
        features = rel.summary
        if self.prototypes is not None:
            h_proto, beta = self.prototypes(rel.summary)
            features = torch.cat([rel.summary, h_proto], dim=-1)
        return ContextOutput(c_geo=self.mlp(features), beta=beta, attention=rel.attention,
                             weights=rel.weights)
