"""Autoregressive decoding shared by the map module and the policy.

Both modules read a prefix of embeddings and then emit a fixed number of tokens. GRPO
(Stage 2) needs two views of the same distribution: the log-probabilities of tokens as they
were sampled (with a KV cache) and, later, teacher-forced log-probabilities of those same
tokens with gradients. Both use `log_softmax(logits / temperature)`; top-k only restricts
which tokens may be drawn, so the two views agree exactly (to float error).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from mapdream.model.transformer import KVCache, PrefixKV, Transformer


@dataclass(frozen=True)
class SamplingConfig:
    """How tokens are chosen: greedy (argmax), or sampled with temperature and top-k."""

    greedy: bool = True
    temperature: float = 1.0
    top_k: int = 0  # 0: no restriction

    def __post_init__(self) -> None:
        if self.temperature <= 0:
            raise ValueError(f"temperature must be > 0, got {self.temperature}")
        if self.top_k < 0:
            raise ValueError(f"top_k must be >= 0, got {self.top_k}")


GREEDY = SamplingConfig()


@dataclass
class Generated:
    """Tokens (B, n) and their log-probabilities (B, n) under the sampling distribution."""

    tokens: torch.Tensor
    logprobs: torch.Tensor


Embed = Callable[[torch.Tensor], torch.Tensor]  # token ids (B, T) -> embeddings (B, T, C)
Head = Callable[[torch.Tensor], torch.Tensor]  # hidden (B, T, C) -> logits (B, T, V)


def _choose(
    logits: torch.Tensor, sampling: SamplingConfig, generator: torch.Generator | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """One token per row of logits (B, V), and its log-probability."""
    if sampling.temperature != 1.0:
        logits = logits / sampling.temperature
    logp = F.log_softmax(logits, dim=-1)
    if sampling.greedy:
        token = logp.argmax(dim=-1)
    else:
        weights = logp
        if sampling.top_k:
            kth = torch.topk(logp, min(sampling.top_k, logp.shape[-1]), dim=-1).values[:, -1:]
            weights = logp.masked_fill(logp < kth, float("-inf"))
        token = torch.multinomial(weights.exp(), 1, generator=generator).squeeze(-1)
    return token, logp.gather(-1, token[:, None]).squeeze(-1)


@torch.no_grad()
def generate(
    net: Transformer,
    prefix: torch.Tensor,
    prefix_mask: torch.Tensor,
    bos: torch.Tensor,
    embed: Embed,
    head: Head,
    n_tokens: int,
    sampling: SamplingConfig = GREEDY,
    generator: torch.Generator | None = None,
    start: PrefixKV | None = None,
    guidance: float = 0.0,
) -> Generated:
    """Emit `n_tokens` after prefix (B, P, C) + bos (1, 1, C), with a KV cache.

    `start` holds the keys and values of tokens that come before `prefix` (the instruction,
    cached per episode); without it `prefix` is the whole sequence.

    `guidance` w > 0 (classifier-free guidance): the batch holds 2B rows, B conditional ones
    and then their B unconditional twins; each token is chosen from l_c + w (l_c - l_u) and
    fed to both twins. Tokens and log-probabilities (B, n) are the guided distribution's.
    """
    b = prefix.shape[0]
    length = (0 if start is None else start.k.shape[3]) + prefix.shape[1] + n_tokens  # + bos - 1
    if start is None:
        cache = KVCache.empty(net.cfg, b, prefix.device, prefix.dtype, length)
    else:
        cache = KVCache.starting_with(net.cfg, start, length)
    x = torch.cat([prefix, bos.expand(b, 1, -1)], dim=1)
    mask = torch.cat([prefix_mask, prefix_mask.new_ones(b, 1)], dim=1)
    h = net(x, mask, cache)[:, -1]  # (B, C)
    ones = prefix_mask.new_ones(b, 1)
    tokens, logprobs = [], []
    for i in range(n_tokens):
        logits = head(h)
        if guidance:
            cond, uncond = logits.chunk(2)
            logits = cond + guidance * (cond - uncond)
        token, lp = _choose(logits, sampling, generator)
        tokens.append(token)
        logprobs.append(lp)
        if i + 1 < n_tokens:
            fed = torch.cat([token, token]) if guidance else token
            h = net(embed(fed[:, None]), ones, cache)[:, -1]
    return Generated(torch.stack(tokens, 1), torch.stack(logprobs, 1))


def teacher_forced_log_softmax(
    net: Transformer,
    prefix: torch.Tensor,
    prefix_mask: torch.Tensor,
    bos: torch.Tensor,
    embed: Embed,
    head: Head,
    tokens: torch.Tensor,
    temperature: float = 1.0,
) -> torch.Tensor:
    """log p(. | tokens before it, prefix) at every position, (B, n, V); one forward pass."""
    logits = teacher_forced_logits(net, prefix, prefix_mask, bos, embed, head, tokens)
    return F.log_softmax(logits / temperature, dim=-1)


def teacher_forced_logprobs(
    net: Transformer,
    prefix: torch.Tensor,
    prefix_mask: torch.Tensor,
    bos: torch.Tensor,
    embed: Embed,
    head: Head,
    tokens: torch.Tensor,
    temperature: float = 1.0,
) -> torch.Tensor:
    """log p(tokens | prefix) per token, (B, n), differentiable; one full forward pass."""
    logp = teacher_forced_log_softmax(
        net, prefix, prefix_mask, bos, embed, head, tokens, temperature
    )
    return logp.gather(-1, tokens[..., None]).squeeze(-1)


def teacher_forced_hidden(
    net: Transformer,
    prefix: torch.Tensor,
    prefix_mask: torch.Tensor,
    bos: torch.Tensor,
    embed: Embed,
    inputs: torch.Tensor,
) -> torch.Tensor:
    """Final hidden states (B, n, C) of the n positions that predict `inputs` (B, n).

    Position i reads inputs[:, :i]; the last input is never read. Usually inputs are the
    targets (teacher forcing); scheduled sampling feeds some of the model's own predictions.
    Position 0 (BOS) reads the prefix alone.
    """
    b, n = inputs.shape
    x = torch.cat([prefix, bos.expand(b, 1, -1), embed(inputs[:, :-1])], dim=1)
    mask = torch.cat([prefix_mask, prefix_mask.new_ones(b, n)], dim=1)
    return net(x, mask)[:, prefix.shape[1] :]  # position P + i predicts token i


def teacher_forced_logits(
    net: Transformer,
    prefix: torch.Tensor,
    prefix_mask: torch.Tensor,
    bos: torch.Tensor,
    embed: Embed,
    head: Head,
    inputs: torch.Tensor,
) -> torch.Tensor:
    """Logits (B, n, V) of each of n positions given `inputs` (B, n) before it
    (`teacher_forced_hidden` through `head`)."""
    return head(teacher_forced_hidden(net, prefix, prefix_mask, bos, embed, inputs))
