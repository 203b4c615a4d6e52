"""The causal transformer shared by GeoDT (eq. 16), CDT and Prompt-DT.

`CausalTransformer.forward` takes the per-step tokens already embedded, (B, H, n, D) with n
tokens per step in their order (GeoDT and CDT: R̂, Ĉ, x, a; Prompt-DT: R̂, s, a or R̂, Ĉ, s, a),
interleaves them step by step into a sequence of H * n tokens, adds a learned timestep embedding
to every token of a step, applies LayerNorm + dropout to the embedded sequence, and runs pre-LN
blocks (x + Attn(LN(x)), x + MLP(LN(x)), MLP width 4D, GELU) and a final LayerNorm. It returns
the outputs in the same (B, H, n, D) layout.

Masks. Attention is causal over the token sequence; keys on padded steps (`mask` False) are
hidden from every query. Every token may always attend to itself, so a padded query (which has no
visible key under left padding) gets a defined output instead of NaN; padded tokens are never
visible to real ones, so their values cannot reach real outputs.

Prefix. An optional prefix of P tokens (Prompt-DT's prompt, already embedded including its own
timestep embedding) is placed before the trajectory: every trajectory token may attend to every
valid prefix token; prefix tokens attend causally among themselves and never to the trajectory.
The prefix goes through the same LayerNorm + dropout.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["Block", "CausalSelfAttention", "CausalTransformer"]


class CausalSelfAttention(nn.Module):
    """Multi-head self-attention with a boolean (B, L, L) "may attend" mask."""

    def __init__(self, embed_dim: int, n_heads: int, dropout: float) -> None:
        super().__init__()
        if embed_dim % n_heads:
            raise ValueError(f"embed_dim {embed_dim} is not divisible by n_heads {n_heads}")
        self.n_heads = n_heads
        self.dropout = dropout
        self.qkv = nn.Linear(embed_dim, 3 * embed_dim)
        self.proj = nn.Linear(embed_dim, embed_dim)

    def forward(self, x: Tensor, allowed: Tensor) -> Tensor:
        B, L, D = x.shape
        q, k, v = self.qkv(x).view(B, L, 3, self.n_heads, D // self.n_heads).unbind(2)
        out = F.scaled_dot_product_attention(
            q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2), attn_mask=allowed[:, None],
            dropout_p=self.dropout if self.training else 0.0)
        return self.proj(out.transpose(1, 2).reshape(B, L, D))


class Block(nn.Module):
    """Pre-LN transformer block."""

    def __init__(self, embed_dim: int, n_heads: int, dropout: float) -> None:
        super().__init__()
        self.ln1 = nn.LayerNorm(embed_dim)
        self.attn = CausalSelfAttention(embed_dim, n_heads, dropout)
        self.ln2 = nn.LayerNorm(embed_dim)
        self.mlp = nn.Sequential(nn.Linear(embed_dim, 4 * embed_dim), nn.GELU(),
                                 nn.Linear(4 * embed_dim, embed_dim))
        self.drop = nn.Dropout(dropout)

    def forward(self, x: Tensor, allowed: Tensor) -> Tensor:
        x = x + self.drop(self.attn(self.ln1(x), allowed))
        return x + self.drop(self.mlp(self.ln2(x)))


class CausalTransformer(nn.Module):
    """Decision-Transformer backbone over interleaved per-step tokens (see module docstring).

    Timesteps are clamped into [0, max_timestep) and zeroed on padded steps (padding carries no
    meaning); use `ModelBatch.validate` to catch real timesteps out of range.
    """

    def __init__(self, embed_dim: int, n_layers: int, n_heads: int, dropout: float,
                 max_timestep: int) -> None:
        super().__init__()
        self.max_timestep = max_timestep
        self.timestep_embedding = nn.Embedding(max_timestep, embed_dim)
        self.embed_ln = nn.LayerNorm(embed_dim)
        self.embed_drop = nn.Dropout(dropout)
        self.blocks = nn.ModuleList(Block(embed_dim, n_heads, dropout) for _ in range(n_layers))
        self.final_ln = nn.LayerNorm(embed_dim)

    def embed_timesteps(self, timesteps: Tensor, mask: Tensor) -> Tensor:
        """Timestep embedding (B, T, D); padded steps use timestep 0."""
        steps = timesteps.clamp(0, self.max_timestep - 1).masked_fill(~mask, 0)
        return self.timestep_embedding(steps)

    def forward(self, tokens: Tensor, timesteps: Tensor, mask: Tensor,
                prefix: Tensor | None = None, prefix_mask: Tensor | None = None) -> Tensor:
        """`tokens` (B,H,n,D), `timesteps` (B,H) long, `mask` (B,H) bool; prefix (B,P,D), (B,P)."""
        B, H, n, D = tokens.shape
        x = (tokens + self.embed_timesteps(timesteps, mask)[:, :, None, :]).reshape(B, H * n, D)
        valid = mask[:, :, None].expand(B, H, n).reshape(B, H * n)
        P = 0
        if prefix is not None:
            if prefix_mask is None:
                raise ValueError("a prefix needs its prefix_mask")
            P = prefix.shape[1]
            x = torch.cat([prefix, x], dim=1)
            valid = torch.cat([prefix_mask, valid], dim=1)
        L = x.shape[1]
        causal = torch.ones(L, L, dtype=torch.bool, device=x.device).tril()
        eye = torch.eye(L, dtype=torch.bool, device=x.device)
        allowed = (causal[None] & valid[:, None, :]) | eye[None]
        x = self.embed_drop(self.embed_ln(x))
        for block in self.blocks:
            x = block(x, allowed)
        x = self.final_ln(x)
        return x[:, P:].reshape(B, H, n, D)
