"""A small decoder-only transformer with a preallocated KV cache (nanoGPT's shape).

Both MapDream modules are this transformer over a fixed token layout (instruction, history
frames, current frame, then the generated tokens), so learned absolute positions suffice.
Padding (short instructions, missing history frames) is a key mask, never a shift of
positions. The cache is written in place, so a decode step costs one small forward per
layer with no concatenation: at these sizes the step is bound by operator dispatch, and the
fewer ops per layer the better.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from mapdream.model.config import TransformerConfig


@dataclass
class KVCache:
    """Keys and values of every layer, (L, B, H, T_max, Dh), plus the key mask (B, T_max)."""

    k: torch.Tensor
    v: torch.Tensor
    key_mask: torch.Tensor
    length: int = 0

    @classmethod
    def empty(
        cls, cfg: TransformerConfig, batch: int, device: torch.device, dtype: torch.dtype
    ) -> KVCache:
        dh = cfg.d_model // cfg.n_heads
        shape = (cfg.n_layers, batch, cfg.n_heads, cfg.max_len, dh)
        return cls(
            torch.zeros(shape, device=device, dtype=dtype),
            torch.zeros(shape, device=device, dtype=dtype),
            torch.zeros(batch, cfg.max_len, dtype=torch.bool, device=device),
        )


class SelfAttention(nn.Module):
    """Multi-head causal self-attention, optionally reading and writing a KV cache."""

    def __init__(self, cfg: TransformerConfig) -> None:
        super().__init__()
        self.n_heads = cfg.n_heads
        self.qkv = nn.Linear(cfg.d_model, 3 * cfg.d_model)
        self.proj = nn.Linear(cfg.d_model, cfg.d_model)

    def forward(
        self, x: torch.Tensor, mask: torch.Tensor, cache: KVCache | None, layer: int
    ) -> torch.Tensor:
        b, t, c = x.shape
        q, k, v = self.qkv(x).view(b, t, 3, self.n_heads, c // self.n_heads).permute(2, 0, 3, 1, 4)
        if cache is not None:  # write this chunk's keys/values, attend over everything so far
            start, end = cache.length, cache.length + t
            cache.k[layer, :, :, start:end] = k
            cache.v[layer, :, :, start:end] = v
            k, v = cache.k[layer, :, :, :end], cache.v[layer, :, :, :end]
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)  # (B, H, T, Dh)
        return self.proj(y.transpose(1, 2).reshape(b, t, c))


class Block(nn.Module):
    """Pre-norm transformer block."""

    def __init__(self, cfg: TransformerConfig) -> None:
        super().__init__()
        self.ln1 = nn.LayerNorm(cfg.d_model)
        self.attn = SelfAttention(cfg)
        self.ln2 = nn.LayerNorm(cfg.d_model)
        self.mlp = nn.Sequential(
            nn.Linear(cfg.d_model, cfg.mlp_ratio * cfg.d_model),
            nn.GELU(approximate="tanh"),
            nn.Linear(cfg.mlp_ratio * cfg.d_model, cfg.d_model),
        )

    def forward(
        self, x: torch.Tensor, mask: torch.Tensor, cache: KVCache | None, layer: int
    ) -> torch.Tensor:
        x = x + self.attn(self.ln1(x), mask, cache, layer)
        return x + self.mlp(self.ln2(x))


class Transformer(nn.Module):
    """Embeddings in, final hidden states out; positions are added here."""

    def __init__(self, cfg: TransformerConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.pos = nn.Parameter(torch.zeros(1, cfg.max_len, cfg.d_model))
        nn.init.normal_(self.pos, std=0.02)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layers))
        self.ln_f = nn.LayerNorm(cfg.d_model)

    def forward(
        self, x: torch.Tensor, key_mask: torch.Tensor, cache: KVCache | None = None
    ) -> torch.Tensor:
        """Run x (B, T, C) at positions [cache.length, cache.length + T).

        key_mask (B, T) marks real tokens of x. Without a cache, x is the whole sequence.
        Returns hidden states (B, T, C); the cache, if given, advances by T.
        """
        t = x.shape[1]
        start = 0 if cache is None else cache.length
        if start + t > self.cfg.max_len:
            raise ValueError(f"sequence of {start + t} tokens exceeds max_len {self.cfg.max_len}")
        x = x + self.pos[:, start : start + t]
        if cache is not None:
            cache.key_mask[:, start : start + t] = key_mask
            keys = cache.key_mask[:, : start + t]
        else:
            keys = key_mask
        if t == 1:  # a decode step: the one query sees every real key so far
            mask = keys[:, None, None, :]  # (B, 1, 1, T_keys)
        else:  # query i (absolute start + i) sees real keys at positions <= start + i
            causal = torch.ones(t, start + t, dtype=torch.bool, device=x.device).tril(start)
            mask = (causal[None] & keys[:, None, :])[:, None]  # (B, 1, T, T_keys)
        for i, block in enumerate(self.blocks):
            x = block(x, mask, cache, i)
        if cache is not None:
            cache.length = start + t
        return self.ln_f(x)


def init_weights(module: nn.Module) -> None:
    """GPT-2 style initialization."""
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Embedding):
            nn.init.normal_(m.weight, std=0.02)
