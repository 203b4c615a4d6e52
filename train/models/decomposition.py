"""Geometry–semantics decomposition and consistency learning (paper Section 4.1, eq. 3-6).

- `GeometrySemanticGate`: m_t = sigmoid(MLP(s_t)) (eq. 3); s_geo = m ⊙ s, s_sem = (1 - m) ⊙ s
  (eq. 4).
- `GeometryPredictor`: f_psi(s_geo^t, a_t) -> s_geo^{t+1} (eq. 5).
- `geometry_target`: the stop-gradient target sg(m_{t+1} ⊙ s_{t+1}).
- `geometry_consistency_loss`: eq. 6 on valid (t, t+1) pairs, normalized (see below).
- `decompose`: applies the gate, or the identity split when the decomposition is ablated.

Padded state dims. Inputs are zeroed on padded dims (`state_dim_mask` False) before the gate
MLP, the gate is forced to 0 there, and the loss ignores them; so values in padded dims never
reach any output or loss.

Gate collapse (REFERENCE §6, decision). Read literally, eq. 6 has a trivial minimizer: as the
gate closes (m -> 0), both s_geo^t and s_geo^{t+1} shrink and ||f(m s_t, a) - m' s_{t+1}||^2 goes
to 0 with them. Taking the target through a stop-gradient is not enough: it removes the gradient
through the target, but the target is still computed with the *current* gate, so the loss value
scales with m^2 and every drift of the gate toward 0 (pushed by the prediction side, where the
gradient does flow, or by the policy loss) is rewarded with a smaller L_geo. The fixed point
m = 0, f = 0 stays a global minimum. We therefore (1) stop the gradient through the target and
(2) normalize each sample's squared error by the mean squared magnitude of its own target
("magnitude", the default): the loss is then invariant to a common rescaling of prediction and
target, a predictor outputting zeros scores exactly 1 whatever the gate, and shrinking the gate
buys nothing. The normalization is per sample (per window of the batch): a ratio of sums over
the window's valid pairs and real dims, which is robust to single steps whose state is near 0.
An absolute `eps` (1e-8 per entry) keeps a window whose real successor states are all zero
finite; it is the only place where a closing gate could still pay, and only once
m^2 * mean(s^2) falls to ~1e-8 (m ~ 1e-4 for unit-scale states, a sigmoid logit near -9), a
regime the scale-invariant loss exerts no pull toward; `gate/mean` is logged to watch for it.
`normalization="none"` gives the paper's raw eq. 6 (used by tests to show the collapse).
The gate may still close *some* dims and keep the predictable ones open; that is the intended
selection of "stable dynamical structure", not a collapse.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import torch
from torch import Tensor, nn

from geodt.train.models.common import expand_dim_mask, masked_mean, mlp

__all__ = [
    "NORMALIZATIONS",
    "Decomposition",
    "GeometryPredictor",
    "GeometrySemanticGate",
    "decompose",
    "geometry_consistency_loss",
    "geometry_target",
]

NORMALIZATIONS = ("magnitude", "none")


def _mask_dims(states: Tensor, dim_mask: Tensor | None) -> Tensor:
    mask = expand_dim_mask(dim_mask, states)
    return states if mask is None else states * mask.to(states.dtype)


@dataclass
class Decomposition:
    """Output of eq. 3-4: both components and the gate (None when the gate is ablated)."""

    s_geo: Tensor
    s_sem: Tensor
    gate: Tensor | None


class GeometrySemanticGate(nn.Module):
    """Eq. 3-4: m = sigmoid(MLP(s)) in (0,1)^d, s_geo = m ⊙ s, s_sem = (1 - m) ⊙ s.

    The MLP has one hidden GELU layer of width `hidden_dim`; its output bias starts at 0, so the
    gate starts at 0.5 (an even split). Works on any (B, ..., d) input.
    """

    def __init__(self, state_dim: int, hidden_dim: int = 128) -> None:
        super().__init__()
        self.state_dim = state_dim
        self.mlp = mlp(state_dim, hidden_dim, state_dim)
        nn.init.zeros_(cast(nn.Linear, self.mlp[-1]).bias)  # `mlp` ends in a Linear

    def gate(self, states: Tensor, dim_mask: Tensor | None = None) -> Tensor:
        """m of eq. 3, exactly 0 on padded dims."""
        mask = expand_dim_mask(dim_mask, states)
        if mask is None:
            return torch.sigmoid(self.mlp(states))
        m = torch.sigmoid(self.mlp(states * mask.to(states.dtype)))
        return m * mask.to(m.dtype)

    def forward(self, states: Tensor, dim_mask: Tensor | None = None) -> Decomposition:
        states = _mask_dims(states, dim_mask)
        m = self.gate(states, dim_mask)
        return Decomposition(s_geo=m * states, s_sem=(1.0 - m) * states, gate=m)


def decompose(gate: GeometrySemanticGate | None, states: Tensor,
              dim_mask: Tensor | None = None) -> Decomposition:
    """Eq. 4 with `gate`, or s_geo = s_sem = s (padded dims zeroed) when `gate` is None."""
    if gate is not None:
        return gate(states, dim_mask)
    states = _mask_dims(states, dim_mask)
    return Decomposition(s_geo=states, s_sem=states, gate=None)


class GeometryPredictor(nn.Module):
    """f_psi of eq. 5: predicts s_geo^{t+1} from [s_geo^t, a_t] (MLP, two GELU hidden layers)."""

    def __init__(self, state_dim: int, act_dim: int, hidden_dim: int = 128) -> None:
        super().__init__()
        self.net = mlp(state_dim + act_dim, hidden_dim, state_dim, n_hidden=2)

    def forward(self, s_geo: Tensor, actions: Tensor, dim_mask: Tensor | None = None) -> Tensor:
        return _mask_dims(self.net(torch.cat([s_geo, actions], dim=-1)), dim_mask)


@torch.no_grad()
def geometry_target(gate: GeometrySemanticGate | None, next_states: Tensor,
                    dim_mask: Tensor | None = None) -> Tensor:
    """sg(m(s_{t+1}) ⊙ s_{t+1}): the geometric part of the successor state, without gradient."""
    return decompose(gate, next_states, dim_mask).s_geo.detach()


def geometry_consistency_loss(prediction: Tensor, target: Tensor, pair_mask: Tensor,
                              dim_mask: Tensor | None = None,
                              normalization: str = "magnitude",
                              eps: float = 1e-8) -> tuple[Tensor, dict[str, Tensor]]:
    """Eq. 6 over valid (t, t+1) pairs, with the gate-collapse guard of the module docstring.

    `prediction` = f_psi(s_geo^t, a_t) and `target` (detached here whatever the caller did) are
    (B, H, d); `pair_mask` (B, H) bool marks pairs whose both ends are real states of one
    episode (the trainer's `mask & next_valid`); `dim_mask` (B, d) marks real dims.

    Per sample b with at least one valid pair:
    "magnitude": L_b = sum ||pred - target||^2 / (sum ||target||^2 + eps * n_b), sums over its
    valid pairs and real dims, n_b their count; "none": L_b = sum ||pred - target||^2 / n_b.
    The loss is the mean of L_b over samples with a valid pair (0, still attached to the graph,
    when there is none). Returns (loss, stats) with detached stats "mse" (raw mean squared error
    per entry) and "target_power" (mean squared target entry).
    """
    if normalization not in NORMALIZATIONS:
        raise ValueError(f"normalization must be one of {NORMALIZATIONS}, got {normalization!r}")
    target = target.detach()
    entry_mask = pair_mask[..., None].to(prediction.dtype)
    dims = expand_dim_mask(dim_mask, prediction)
    if dims is not None:
        entry_mask = entry_mask * dims.to(prediction.dtype)
    entry_mask = entry_mask.expand_as(prediction)
    sq_err = (prediction - target).pow(2) * entry_mask
    sq_tgt = target.pow(2) * entry_mask
    count = entry_mask.flatten(1).sum(1)
    err_b = sq_err.flatten(1).sum(1)
    if normalization == "magnitude":
        per_sample = err_b / (sq_tgt.flatten(1).sum(1) + eps * count).clamp(min=eps)
    else:
        per_sample = err_b / count.clamp(min=1.0)
    has_pair = count > 0
    loss = masked_mean(per_sample, has_pair)
    stats = {
        "mse": (sq_err.sum() / count.sum().clamp(min=1.0)).detach(),
        "target_power": (sq_tgt.sum() / count.sum().clamp(min=1.0)).detach(),
    }
    return loss, stats
