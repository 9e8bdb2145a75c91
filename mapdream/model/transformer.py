"""A small decoder-only transformer with a preallocated KV cache (nanoGPT's shape).

Both MapDream modules are this transformer over a fixed token layout (instruction, history
frames, current frame, then the generated tokens), so learned absolute positions suffice.
Padding (short instructions, missing history frames) is a key mask, never a shift of
positions. The cache is written in place, so a decode step costs one small forward per
layer with no concatenation: at these sizes the step is bound by operator dispatch, and the
fewer ops per layer the better.

Because attention is causal and the instruction comes first, the instruction's keys and
values do not depend on anything after it: `prefix_kv` computes them once per episode
(`PrefixKV`), and `KVCache.starting_with` lets every later step start from them (a prompt
cache; at 16 sessions it saves a third of the step).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from mapdream.model.config import TransformerConfig


@dataclass
class PrefixKV:
    """Keys and values of a sequence's first T tokens, (L, B, H, T, Dh) each, and their key
    mask (B, T): what a later forward can start from instead of recomputing them."""

    k: torch.Tensor
    v: torch.Tensor
    key_mask: torch.Tensor

    def row(self, i: int) -> PrefixKV:
        """Sequence i alone (batch 1), as its own storage (a session keeps it)."""
        return PrefixKV(
            self.k[:, i : i + 1].clone(), self.v[:, i : i + 1].clone(), self.key_mask[i : i + 1]
        )

    @staticmethod
    def cat(parts: list[PrefixKV]) -> PrefixKV:
        """Batch the sequences of `parts` (equal T)."""
        return PrefixKV(
            torch.cat([p.k for p in parts], dim=1),
            torch.cat([p.v for p in parts], dim=1),
            torch.cat([p.key_mask for p in parts], dim=0),
        )


@dataclass
class KVCache:
    """Keys and values of every layer, (L, B, H, T_max, Dh), plus the key mask (B, T_max)."""

    k: torch.Tensor
    v: torch.Tensor
    key_mask: torch.Tensor
    length: int = 0

    @classmethod
    def empty(
        cls,
        cfg: TransformerConfig,
        batch: int,
        device: torch.device,
        dtype: torch.dtype,
        length: int | None = None,
    ) -> KVCache:
        """Room for `length` positions (default `cfg.max_len`); nothing is read before it
        is written, so the keys and values are left uninitialized (no zero-fill)."""
        dh = cfg.d_model // cfg.n_heads
        length = cfg.max_len if length is None else length
        shape = (cfg.n_layers, batch, cfg.n_heads, length, dh)
        return cls(
            torch.empty(shape, device=device, dtype=dtype),
            torch.empty(shape, device=device, dtype=dtype),
            torch.zeros(batch, length, dtype=torch.bool, device=device),
        )

    @classmethod
    def starting_with(
        cls, cfg: TransformerConfig, prefix: PrefixKV, length: int | None = None
    ) -> KVCache:
        """A cache of `length` positions that already holds `prefix` at [0, T)."""
        _, batch, _, t, _ = prefix.k.shape
        cache = cls.empty(cfg, batch, prefix.k.device, prefix.k.dtype, length)
        cache.k[:, :, :, :t] = prefix.k
        cache.v[:, :, :, :t] = prefix.v
        cache.key_mask[:, :t] = prefix.key_mask
        cache.length = t
        return cache

    def repeat_rows(self, times: int) -> KVCache:
        """Each sequence `times` times, consecutively: continuations of one shared prefix."""
        return KVCache(
            self.k.repeat_interleave(times, 1),
            self.v.repeat_interleave(times, 1),
            self.key_mask.repeat_interleave(times, 0),
            self.length,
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
        if cache is not None and start + t > cache.k.shape[3]:
            raise ValueError(
                f"sequence of {start + t} tokens exceeds the cache's {cache.k.shape[3]}"
            )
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

    def prefix_kv(self, x: torch.Tensor, key_mask: torch.Tensor) -> PrefixKV:
        """The keys and values of x (B, T, C) at positions [0, T), for `KVCache.starting_with`."""
        b, t, _ = x.shape
        cache = KVCache.empty(self.cfg, b, x.device, x.dtype, t)
        self(x, key_mask, cache)
        return PrefixKV(
            cache.k[:, :, :, :t].clone(), cache.v[:, :, :, :t].clone(), key_mask.clone()
        )


def init_weights(module: nn.Module) -> None:
    """GPT-2 style initialization."""
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Embedding):
            nn.init.normal_(m.weight, std=0.02)
