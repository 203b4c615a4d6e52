"""The causal transformer shared by GeoDT (eq. 16), CDT and Prompt-DT.

`CausalTransformer.forward` takes the per-step tokens already embedded, (B, H, n, D) with n
tokens per step in their order (GeoDT and CDT: R̂, Ĉ, x, a; Prompt-DT: R̂, s, a or R̂, Ĉ, s, a),
interleaves them step by step into a sequence of H * n tokens, adds a learned timestep embedding
to every token of a step, applies LayerNorm + dropout to the embedded sequence, and runs pre-LN
blocks (x + Attn(LN(x)), x + MLP(LN(x)), MLP width 4D, GELU) and a final LayerNorm. It returns
the outputs in the same (B, H, n, D) layout.

Acting. With `last` (a token index within a step), `forward` returns only that token's output at
the last step, and the final block computes just that position's query and MLP row: the same
result for less work (`geodt eval` reads its actions this way).

Masks. Attention is causal over the token sequence; keys on padded steps (`mask` False) are
hidden from every query. Every token may always attend to itself, so a padded query (which has no
visible key under left padding) gets a defined output instead of NaN; padded tokens are never
visible to real ones, so their values cannot reach real outputs.

Prefix. An optional prefix of P tokens (Prompt-DT's prompt, already embedded including its own
timestep embedding) is placed before the trajectory: every trajectory token may attend to every
valid prefix token; prefix tokens attend causally among themselves and never to the trajectory.
The prefix goes through the same LayerNorm + dropout.

CPU training path. Dropout on the attention weights sends torch's CPU
`scaled_dot_product_attention` to its slow unfused math kernel, and CPU dropout masks come from
`bernoulli_`, which is slow too (about 20 ms for a (64, 8, 80, 80) tensor). So on the CPU in
training mode with p > 0 (`uses_cpu_training_path`), attention is written out by hand
(`manual_attention`) with an additive 0 / -inf bias built once per forward and shared by all
layers, and every dropout (attention weights, residuals, embeddings) takes its mask from raw
random bits (`keep_mask`, several times cheaper than `bernoulli_`). The model is the same: the
same p in the same places, kept values scaled by 1 / (1 - p). On CUDA, where dropout is fast,
and whenever dropout is off (eval mode, p = 0), the fused `F.scaled_dot_product_attention` and
`nn.Dropout` run. Both paths take their randomness from torch's default generator, so runs stay
seeded and reproducible (the two paths draw different masks, so CPU and CUDA runs differ).
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["Block", "CausalSelfAttention", "CausalTransformer", "FastDropout", "additive_bias",
           "attention_mask", "keep_mask", "manual_attention", "uses_cpu_training_path"]


def uses_cpu_training_path(x: Tensor, training: bool, p: float) -> bool:
    """Whether the CPU training path (module docstring) applies to a tensor on x's device."""
    return training and 0 < p < 1 and x.device.type == "cpu"


def keep_mask(shape: tuple[int, ...], p: float, dtype: torch.dtype = torch.float32) -> Tensor:
    """Dropout keep mask of `shape` on the CPU, 1 to keep and 0 to drop: each element is dropped
    independently with probability exactly round(p * 2**16) / 2**16, within 2**-17 (about
    7.6e-6) of p (p = 0.1 drops with probability 0.1000061).

    Each element compares 16 uniformly random bits with a threshold (32 bits made masks 1.35-1.6x
    slower to draw, for a precision dropout does not need). The bits come from numpy's SFC64
    generator (about twice as fast per bit as torch's CPU generator), seeded with 126 bits drawn
    from torch's default generator, so `torch.manual_seed` fixes every mask and saved torch RNG
    states resume them. numpy writes the 0/1 result straight into the float tensor (torch's
    bool -> float cast is slow on the CPU).
    """
    n = math.prod(shape)
    seed = torch.empty(2, dtype=torch.int64).random_().tolist()  # two 63-bit draws
    bits = np.random.SFC64(seed).random_raw((n + 3) // 4).view(np.uint16)[:n]
    keep = torch.empty(shape, dtype=torch.float32)
    np.greater_equal(bits, round(p * 2**16), out=keep.numpy().reshape(-1), casting="unsafe")
    return keep.to(dtype)


class FastDropout(nn.Dropout):
    """`nn.Dropout` whose mask on the CPU in training comes from `keep_mask` (not `bernoulli_`).
    """

    def forward(self, x: Tensor) -> Tensor:
        if not uses_cpu_training_path(x, self.training, self.p):
            return super().forward(x)
        return x * keep_mask(x.shape, self.p, x.dtype).mul_(1.0 / (1.0 - self.p))


def attention_mask(valid: Tensor) -> Tensor:
    """(B, 1, L, L) boolean "query may attend to key": causal, valid keys, always itself."""
    L = valid.shape[1]
    causal = torch.ones(L, L, dtype=torch.bool, device=valid.device).tril()
    eye = torch.eye(L, dtype=torch.bool, device=valid.device)
    return ((causal[None] & valid[:, None, :]) | eye[None])[:, None]


def additive_bias(allowed: Tensor, dtype: torch.dtype) -> Tensor:
    """The boolean mask as an additive bias: 0 where allowed, -inf elsewhere."""
    return torch.zeros(allowed.shape, dtype=dtype, device=allowed.device)\
        .masked_fill_(~allowed, float("-inf"))


def manual_attention(q: Tensor, k: Tensor, v: Tensor, bias: Tensor, p: float) -> Tensor:
    """softmax(q k^T / sqrt(d) + bias) with dropout p on the weights, times v: what
    `F.scaled_dot_product_attention(q, k, v, bias, dropout_p=p)` computes, with masks from
    `keep_mask`. q, k, v (B, h, L, d); bias (B, 1, L, L) additive and causal (-inf above the
    diagonal, as `attention_mask` makes it).

    Causal attention is block lower-triangular: the first half of the queries sees no key of the
    second half, so those rows are computed against the first half of the keys only, a quarter
    less work on the L x L weights (their softmax is unchanged: the skipped keys weigh exactly 0).
    """
    half = q.shape[-2] // 2
    if half == 0:
        return _attend(q, k, v, bias, p)
    top = _attend(q[..., :half, :], k[..., :half, :], v[..., :half, :], bias[..., :half, :half], p)
    return torch.cat([top, _attend(q[..., half:, :], k, v, bias[..., half:, :], p)], dim=-2)


def _attend(q: Tensor, k: Tensor, v: Tensor, bias: Tensor, p: float) -> Tensor:
    weights = torch.softmax((q * q.shape[-1] ** -0.5) @ k.transpose(-2, -1) + bias, dim=-1)
    if p == 0:
        return weights @ v
    # The 1 / (1 - p) of the kept weights goes on the (smaller) output: the same product.
    return (weights * keep_mask(weights.shape, p, weights.dtype)) @ v * (1.0 / (1.0 - p))


class CausalSelfAttention(nn.Module):
    """Multi-head self-attention. `mask` (B, 1, L, L) is `attention_mask`'s boolean mask on the
    fused path, or its `additive_bias` on the CPU training path."""

    def __init__(self, embed_dim: int, n_heads: int, dropout: float) -> None:
        super().__init__()
        if embed_dim % n_heads:
            raise ValueError(f"embed_dim {embed_dim} is not divisible by n_heads {n_heads}")
        self.n_heads = n_heads
        self.dropout = dropout
        self.qkv = nn.Linear(embed_dim, 3 * embed_dim)
        self.proj = nn.Linear(embed_dim, embed_dim)

    def forward(self, x: Tensor, mask: Tensor, query: int | None = None) -> Tensor:
        """(B, L, D) outputs; with `query`, only that position's (B, 1, D) (see `Block`)."""
        if query is not None:
            return self._attend_one(x, mask, query)
        B, L, D = x.shape
        qkv = self.qkv(x).view(B, L, 3, self.n_heads, D // self.n_heads).permute(2, 0, 3, 1, 4)
        if mask.dtype != torch.bool:  # the CausalTransformer chose the CPU training path
            # One copy to contiguous q, k, v (B, h, L, d) saves several inside the matmuls.
            q, k, v = qkv.contiguous().unbind(0)
            out = manual_attention(q, k, v, mask, self.dropout)
        else:
            q, k, v = qkv.unbind(0)
            out = F.scaled_dot_product_attention(
                q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0)
        return self.proj(out.transpose(1, 2).reshape(B, L, D))

    def _attend_one(self, x: Tensor, mask: Tensor, query: int) -> Tensor:
        """Attention output of position `query` alone: its query against the keys up to it (the
        later ones are causally hidden, so leaving them out changes nothing)."""
        B, _, D = x.shape
        heads, L = self.n_heads, query + 1
        weight, bias = self.qkv.weight, self.qkv.bias
        q = F.linear(x[:, query:L], weight[:D], bias[:D])
        kv = F.linear(x[:, :L], weight[D:], bias[D:])
        q = q.view(B, 1, heads, D // heads).transpose(1, 2)
        k, v = kv.view(B, L, 2, heads, D // heads).permute(2, 0, 3, 1, 4).unbind(0)
        out = F.scaled_dot_product_attention(
            q, k, v, attn_mask=mask[..., query:L, :L],
            dropout_p=self.dropout if self.training else 0.0)
        return self.proj(out.transpose(1, 2).reshape(B, 1, D))


class Block(nn.Module):
    """Pre-LN transformer block."""

    def __init__(self, embed_dim: int, n_heads: int, dropout: float) -> None:
        super().__init__()
        self.ln1 = nn.LayerNorm(embed_dim)
        self.attn = CausalSelfAttention(embed_dim, n_heads, dropout)
        self.ln2 = nn.LayerNorm(embed_dim)
        self.mlp = nn.Sequential(nn.Linear(embed_dim, 4 * embed_dim), nn.GELU(),
                                 nn.Linear(4 * embed_dim, embed_dim))
        self.drop = FastDropout(dropout)

    def forward(self, x: Tensor, mask: Tensor, query: int | None = None) -> Tensor:
        """(B, L, D) outputs; with `query`, the (B, 1, D) output of that position alone: all
        positions still give keys and values, but one query and one MLP row are computed."""
        attended = self.drop(self.attn(self.ln1(x), mask, query))
        x = x + attended if query is None else x[:, query:query + 1] + attended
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
        self.dropout = dropout
        self.timestep_embedding = nn.Embedding(max_timestep, embed_dim)
        self.embed_ln = nn.LayerNorm(embed_dim)
        self.embed_drop = FastDropout(dropout)
        self.blocks = nn.ModuleList(Block(embed_dim, n_heads, dropout) for _ in range(n_layers))
        self.final_ln = nn.LayerNorm(embed_dim)

    def embed_timesteps(self, timesteps: Tensor, mask: Tensor) -> Tensor:
        """Timestep embedding (B, T, D); padded steps use timestep 0."""
        steps = timesteps.clamp(0, self.max_timestep - 1).masked_fill(~mask, 0)
        return self.timestep_embedding(steps)

    def forward(self, tokens: Tensor, timesteps: Tensor, mask: Tensor,
                prefix: Tensor | None = None, prefix_mask: Tensor | None = None,
                last: int | None = None) -> Tensor:
        """`tokens` (B,H,n,D), `timesteps` (B,H) long, `mask` (B,H) bool; prefix (B,P,D), (B,P).

        Returns (B,H,n,D); with `last` (a token index within a step), only the output of that
        token of the last step, (B,1,D): what acting needs. The final block then computes that one
        position's query and MLP row (keys and values still come from every position), so most of
        its work is skipped and the result is the same.
        """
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
        allowed = attention_mask(valid)
        if uses_cpu_training_path(x, self.training, self.dropout):
            allowed = additive_bias(allowed, x.dtype)  # once per forward, shared by the layers
        x = self.embed_drop(self.embed_ln(x))
        for block in self.blocks[:-1]:
            x = block(x, allowed)
        query = None if last is None else P + (H - 1) * n + last
        x = self.final_ln(self.blocks[-1](x, allowed, query))
        return x if last is not None else x[:, P:].reshape(B, H, n, D)

    def token_outputs(self, token: int, tokens: Tensor, timesteps: Tensor, mask: Tensor,
                      last_only: bool = False, prefix: Tensor | None = None,
                      prefix_mask: Tensor | None = None) -> Tensor:
        """The outputs of token `token` (an index within a step) at every step, (B,H,D), or with
        `last_only` at the last step alone, (B,1,D), computed with less work (`forward`'s `last`).
        """
        if last_only:
            return self.forward(tokens, timesteps, mask, prefix, prefix_mask, last=token)
        return self.forward(tokens, timesteps, mask, prefix, prefix_mask)[:, :, token]
