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

A decoder reads only the last position's output of a prefix (the BOS that predicts the
first token), and the other positions only as keys and values. So `last_hidden` and
`write_cache` stop the last layer early for them: it computes their keys and values (the
cache needs them), not their attention output or MLP, a quarter of a 3-layer prefix's
FLOPs (issue 42). `decode_step` is the lean path of one generated token.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from mapdream.model.config import TransformerConfig

# GELU (tanh form) as x * sigmoid(2u), u = sqrt(2/pi) (x + 0.044715 x^3): the same function
# (0.5 (1 + tanh(u)) = sigmoid(2u)); ATen's tanh-GELU kernel ran 2.5x slower than this on
# the 2-core EPYC at prefix sizes (872 x 768), within 5e-7 of it (issue 42)
_GELU_C1 = 2.0 * math.sqrt(2.0 / math.pi)
_GELU_C3 = _GELU_C1 * 0.044715
_FAST_GELU_MIN_NUMEL = 32768  # below it (decode steps) the fused kernel's one op wins


def gelu_tanh(x: torch.Tensor) -> torch.Tensor:
    """`F.gelu(x, approximate="tanh")`, as 5 in-place ops on large inputs without grad."""
    if x.numel() < _FAST_GELU_MIN_NUMEL or (torch.is_grad_enabled() and x.requires_grad):
        return F.gelu(x, approximate="tanh")
    y = x * x
    return y.mul_(_GELU_C3).add_(_GELU_C1).mul_(x).sigmoid_().mul_(x)


def attention_bias(visible: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """A boolean attention mask as the additive float mask SDPA would make of it (0 where
    visible, -inf elsewhere), built once per forward instead of once per layer."""
    return torch.zeros(visible.shape, dtype=dtype, device=visible.device).masked_fill_(
        ~visible, float("-inf")
    )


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
    """Keys and values of every layer, (L, B, H, T_max, Dh), plus the key mask (B, T_max).

    `bias` / `real_until`: after `mark_real`, the additive attention mask (B, T_max) of
    positions [0, real_until), which `Transformer.decode_step` reads without writing a mask.
    """

    k: torch.Tensor
    v: torch.Tensor
    key_mask: torch.Tensor
    length: int = 0
    bias: torch.Tensor | None = None
    real_until: int = 0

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
        bias = None if self.bias is None else self.bias.repeat_interleave(times, 0)
        return KVCache(
            self.k.repeat_interleave(times, 1),
            self.v.repeat_interleave(times, 1),
            self.key_mask.repeat_interleave(times, 0),
            self.length,
            bias,
            self.real_until,
        )

    def mark_real(self, n: int) -> None:
        """Mark the next n positions [length, length + n) real keys ahead of their tokens
        (generated tokens always are), and keep the additive mask of everything up to them:
        `Transformer.decode_step` then writes no mask per token."""
        end = self.length + n
        if end > self.k.shape[3]:
            raise ValueError(f"{end} positions exceed the cache's {self.k.shape[3]}")
        self.key_mask[:, self.length : end] = True
        self.bias = attention_bias(self.key_mask[:, :end], self.k.dtype)
        self.real_until = end


class SelfAttention(nn.Module):
    """Multi-head causal self-attention, optionally reading and writing a KV cache."""

    def __init__(self, cfg: TransformerConfig) -> None:
        super().__init__()
        self.n_heads = cfg.n_heads
        self.qkv = nn.Linear(cfg.d_model, 3 * cfg.d_model)
        self.proj = nn.Linear(cfg.d_model, cfg.d_model)

    def forward(
        self,
        x: torch.Tensor,
        mask: torch.Tensor,
        cache: KVCache | None,
        layer: int,
        rows: int | None = None,
    ) -> torch.Tensor | None:
        """Attention output (B, T, C) of x (B, T, C); `rows` 1: of the last position only
        (B, 1, C); 0: none (None), only this chunk's keys and values written to the cache.
        `mask`: (B, 1, T, T_keys) or (B, 1, 1, T_keys), boolean or additive."""
        b, t, c = x.shape
        q, k, v = self.qkv(x).view(b, t, 3, self.n_heads, c // self.n_heads).permute(2, 0, 3, 1, 4)
        if cache is not None:  # write this chunk's keys/values, attend over everything so far
            start, end = cache.length, cache.length + t
            cache.k[layer, :, :, start:end] = k
            cache.v[layer, :, :, start:end] = v
            if rows == 0:
                return None
            k, v = cache.k[layer, :, :, :end], cache.v[layer, :, :, :end]
        if rows == 1 and t > 1:  # only the last query: its output is all the caller reads
            q, mask = q[:, :, -1:], mask[:, :, -1:]
            t = 1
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

    def feed_forward(self, x: torch.Tensor) -> torch.Tensor:
        """mlp(x) with the faster GELU of the same function (`gelu_tanh`); `self.mlp` stays
        the module an exporter traces."""
        return self.mlp[2](gelu_tanh(self.mlp[0](x)))

    def forward(
        self,
        x: torch.Tensor,
        mask: torch.Tensor,
        cache: KVCache | None,
        layer: int,
        rows: int | None = None,
    ) -> torch.Tensor | None:
        """x (B, T, C) -> (B, T, C); `rows` as `SelfAttention.forward`'s (1: (B, 1, C))."""
        a = self.attn(self.ln1(x), mask, cache, layer, rows)
        if a is None:
            return None
        x = (x[:, -1:] if rows == 1 else x) + a
        return x + self.feed_forward(self.ln2(x))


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
        return self._run(x, key_mask, cache, None)

    def last_hidden(
        self, x: torch.Tensor, key_mask: torch.Tensor, cache: KVCache | None = None
    ) -> torch.Tensor:
        """`forward(x, key_mask, cache)[:, -1]`, (B, C), without the last layer's attention
        output and MLP of the other positions (their keys and values are still cached)."""
        return self._run(x, key_mask, cache, 1)[:, -1]

    def write_cache(self, x: torch.Tensor, key_mask: torch.Tensor, cache: KVCache) -> None:
        """Run x (B, T, C) only for its keys and values: the cache advances by T and no
        output is computed (the last layer stops at its keys and values)."""
        self._run(x, key_mask, cache, 0)

    def _run(
        self, x: torch.Tensor, key_mask: torch.Tensor, cache: KVCache | None, rows: int | None
    ) -> torch.Tensor | None:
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
            cache.bias, cache.real_until = None, 0  # a mark_real mask may be stale now
            keys = cache.key_mask[:, : start + t]
        else:
            keys = key_mask
        if t == 1:  # a decode step: the one query sees every real key so far
            visible = keys[:, None, None, :]  # (B, 1, 1, T_keys)
        else:  # query i (absolute start + i) sees real keys at positions <= start + i
            causal = torch.ones(t, start + t, dtype=torch.bool, device=x.device).tril(start)
            visible = (causal[None] & keys[:, None, :])[:, None]  # (B, 1, T, T_keys)
        mask = attention_bias(visible, x.dtype)
        last = len(self.blocks) - 1
        for i, block in enumerate(self.blocks):
            x = block(x, mask, cache, i, rows if i == last else None)
        if cache is not None:
            cache.length = start + t
        return None if x is None else self.ln_f(x)

    def decode_step(self, x: torch.Tensor, cache: KVCache) -> torch.Tensor:
        """The final hidden state (B, C) of one real token per row, x (B, 1, C), at position
        `cache.length`, which `cache.mark_real` has marked; the cache advances by one.

        The same math as `forward` with an all-true key mask, in fewer operators (no mask
        write or conversion per token, no module calls): a decode step is dispatch-bound.
        """
        p = cache.length
        if p >= cache.real_until or cache.bias is None:
            raise ValueError(f"decode_step at position {p}: mark it real first (KVCache.mark_real)")
        b, _, c = x.shape
        h_, dh = self.cfg.n_heads, c // self.cfg.n_heads
        x = x + self.pos[:, p : p + 1]
        mask = cache.bias[:, None, None, : p + 1]  # (B, 1, 1, p + 1)
        for i, block in enumerate(self.blocks):
            ln1, attn, ln2, mlp = block.ln1, block.attn, block.ln2, block.mlp
            h = F.layer_norm(x, ln1.normalized_shape, ln1.weight, ln1.bias, ln1.eps)
            qkv = F.linear(h, attn.qkv.weight, attn.qkv.bias).view(b, 3, h_, 1, dh)
            cache.k[i, :, :, p : p + 1] = qkv[:, 1]
            cache.v[i, :, :, p : p + 1] = qkv[:, 2]
            k, v = cache.k[i, :, :, : p + 1], cache.v[i, :, :, : p + 1]
            y = F.scaled_dot_product_attention(qkv[:, 0], k, v, attn_mask=mask)  # (B, H, 1, Dh)
            x = x + F.linear(y.reshape(b, 1, c), attn.proj.weight, attn.proj.bias)
            h = F.layer_norm(x, ln2.normalized_shape, ln2.weight, ln2.bias, ln2.eps)
            h = F.gelu(F.linear(h, mlp[0].weight, mlp[0].bias), approximate="tanh")
            x = x + F.linear(h, mlp[2].weight, mlp[2].bias)
        cache.length = p + 1
        ln_f = self.ln_f
        return F.layer_norm(x[:, 0], ln_f.normalized_shape, ln_f.weight, ln_f.bias, ln_f.eps)

    def prefix_kv(self, x: torch.Tensor, key_mask: torch.Tensor) -> PrefixKV:
        """The keys and values of x (B, T, C) at positions [0, T), for `KVCache.starting_with`."""
        b, t, _ = x.shape
        cache = KVCache.empty(self.cfg, b, x.device, x.dtype, t)
        self.write_cache(x, key_mask, cache)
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
