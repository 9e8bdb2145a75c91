"""Autoregressive decoding shared by the map module and the policy.

Both modules read a prefix of embeddings and then emit a fixed number of tokens. GRPO
(Stage 2) needs two views of the same distribution: the log-probabilities of tokens as they
were sampled (with a KV cache) and, later, teacher-forced log-probabilities of those same
tokens with gradients. Both use `log_softmax(logits / temperature)`; top-k only restricts
which tokens may be drawn, so the two views agree exactly (to float error).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from mapdream.model.transformer import KVCache, PrefixKV, Transformer

# The temperatures a sampler accepts. Below 1e-6 sampling is greedy in all but name (a logit
# gap of 1e-4 is a factor e^100) and ever nearer float32's overflow (issue 39: 1e-45 made
# inf - inf = NaN probabilities); above 100 every distribution is flat to float precision.
MIN_TEMPERATURE = 1e-6
MAX_TEMPERATURE = 100.0


@dataclass(frozen=True)
class SamplingConfig:
    """How tokens are chosen: greedy (argmax), or sampled with temperature and top-k."""

    greedy: bool = True
    temperature: float = 1.0  # in [MIN_TEMPERATURE, MAX_TEMPERATURE]
    top_k: int = 0  # 0: no restriction

    def __post_init__(self) -> None:
        if not MIN_TEMPERATURE <= self.temperature <= MAX_TEMPERATURE:  # False for NaN too
            raise ValueError(
                f"temperature must be in [{MIN_TEMPERATURE}, {MAX_TEMPERATURE}], "
                f"got {self.temperature}"
            )
        if self.top_k < 0:
            raise ValueError(f"top_k must be >= 0, got {self.top_k}")


GREEDY = SamplingConfig()


@dataclass
class Generated:
    """Tokens (B, n) and their log-probabilities (B, n) under the sampling distribution."""

    tokens: torch.Tensor
    logprobs: torch.Tensor


def gumbel_noise(shape: tuple[int, ...], generator: torch.Generator) -> torch.Tensor:
    """Standard Gumbel noise: argmax(log p + noise) is a draw from p (`generate(gumbel=)`)."""
    u = torch.rand(shape, generator=generator).clamp_(1e-10, 1.0 - 1e-7)
    return -torch.log(-torch.log(u))


Embed = Callable[[torch.Tensor], torch.Tensor]  # token ids (B, T) -> embeddings (B, T, C)
Head = Callable[[torch.Tensor], torch.Tensor]  # hidden (B, T, C) -> logits (B, T, V)
# one generated token x (B, 1, C) at cache.length -> its final hidden state (B, C)
DecodeStep = Callable[[torch.Tensor, KVCache], torch.Tensor]


def _choose(
    logits: torch.Tensor,
    sampling: SamplingConfig,
    generator: torch.Generator | None,
    gumbel: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """One token per row of logits (B, V), and its log-probability (`gumbel`: (B, V)
    Gumbel noise to sample with, the Gumbel-max trick, instead of drawing from `generator`)."""
    if sampling.temperature != 1.0:
        logits = logits / sampling.temperature
    # finite whatever the logits: an overflowing model must not turn into NaN probabilities
    logp = F.log_softmax(logits.nan_to_num(nan=0.0, posinf=1e30, neginf=-1e30), dim=-1)
    if sampling.greedy:
        token = logp.argmax(dim=-1)
    elif gumbel is not None:
        token = (logp + gumbel).argmax(dim=-1)
    else:
        weights = logp
        if sampling.top_k:
            kth = torch.topk(logp, min(sampling.top_k, logp.shape[-1]), dim=-1).values[:, -1:]
            weights = logp.masked_fill(logp < kth, float("-inf"))
        token = torch.multinomial(weights.exp(), 1, generator=generator).squeeze(-1)
    return token, logp.gather(-1, token[:, None]).squeeze(-1)


def choose_token(
    logits: torch.Tensor, sampling: SamplingConfig, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """One token per row of logits (B, V) and its log-prob, as every decoder here chooses
    (the backbones' own loops use it, so their log-probs mean what the compact ones do)."""
    return _choose(logits, sampling, generator)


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
    group: int = 1,
    gumbel: torch.Tensor | None = None,
    expand: int = 1,
    tail: tuple[torch.Tensor, torch.Tensor] | None = None,
    logit_bias: torch.Tensor | None = None,
    decode_step: DecodeStep | None = None,
) -> Generated:
    """Emit `n_tokens` after prefix (B, P, C) + bos (1, 1, C), with a KV cache.

    `start` holds the keys and values of tokens that come before `prefix` (the instruction,
    cached per episode); without it `prefix` is the whole sequence.

    `guidance` w > 0 (classifier-free guidance): the batch holds 2B rows, B conditional ones
    and then their B unconditional twins; each token is chosen from l_c + w (l_c - l_u) and
    fed to both twins. Tokens and log-probabilities (B, n) are the guided distribution's.

    `group` G > 1 (a mixture): the batch holds B groups of G consecutive rows (one input
    each, e.g. one per sampled map); each token is chosen from the mean of the group's G
    distributions and fed to all of them. Tokens and log-probabilities are (B, n), the
    mixture's.

    `gumbel` (B, n, V): Gumbel noise per row and token to sample with (a caller that must
    not depend on which rows share the batch brings its own); needs sampling, not greedy.

    `expand` E > 1: the prefix is read once per row and its keys and values shared by E
    continuations of it (E sampled maps of one context); the output has B * E rows, each
    row's E consecutive (B with `group` E). `tail`: embeddings (B * E, T, C) and mask that
    follow the shared prefix, one per continuation (the policy's E maps after its frames).

    `logit_bias` (B, V): added to every token's logits, per context (-inf forbids a token:
    the stop gate's veto of STOP); with `expand` or `group`, each context's rows share it.

    `decode_step`: what runs each generated token through the net, `net.decode_step` unless
    given (a runtime's: `mapdream.runtime.OrtRuntime.decode_step`); the prefix is eager.
    """
    if group < 1 or expand < 1 or (max(group, expand) > 1 and guidance):
        raise ValueError(
            f"group and expand must be >= 1 and exclude guidance, got {group}, {expand}, {guidance}"
        )
    if gumbel is not None and (sampling.greedy or sampling.top_k or guidance or group > 1):
        raise ValueError("gumbel noise needs plain sampling: not greedy, no top-k, guidance, group")
    b = prefix.shape[0]
    n_tail = 0 if tail is None else tail[0].shape[1]
    length = (0 if start is None else start.k.shape[3]) + prefix.shape[1] + n_tail + n_tokens
    if start is None:
        cache = KVCache.empty(net.cfg, b, prefix.device, prefix.dtype, length)
    else:
        cache = KVCache.starting_with(net.cfg, start, length)
    if expand > 1 or tail is not None:  # the shared prefix once, then each continuation's
        net.write_cache(prefix, prefix_mask, cache)  # its keys and values are all E need
        cache, b = cache.repeat_rows(expand), b * expand
        empty = (prefix[:, :0], prefix_mask[:, :0])
        prefix, prefix_mask = tail or tuple(t.repeat_interleave(expand, 0) for t in empty)
    x = torch.cat([prefix, bos.expand(b, 1, -1)], dim=1)
    mask = torch.cat([prefix_mask, prefix_mask.new_ones(b, 1)], dim=1)
    h = net.last_hidden(x, mask, cache)  # (B, C)
    cache.mark_real(n_tokens - 1)  # the generated tokens: decode steps write no mask
    bias = None
    if logit_bias is not None:  # one row per output row, repeated once, not per token
        rows = b // group // (2 if guidance else 1)
        bias = logit_bias.repeat_interleave(rows // len(logit_bias), 0)
    decode_step = decode_step or net.decode_step
    tokens, logprobs = [], []
    for i in range(n_tokens):
        logits = head(h)
        if guidance:
            cond, uncond = logits.chunk(2)
            logits = cond + guidance * (cond - uncond)
        if group > 1:  # the log of the mean of the group's distributions
            logp = F.log_softmax(logits, dim=-1).view(-1, group, logits.shape[-1])
            logits = logp.logsumexp(1) - math.log(group)
        if bias is not None:
            logits = logits + bias
        noise = None if gumbel is None else gumbel[:, i]
        token, lp = _choose(logits, sampling, generator, noise)
        tokens.append(token)
        logprobs.append(lp)
        if i + 1 < n_tokens:
            fed = torch.cat([token, token]) if guidance else token
            fed = fed.repeat_interleave(group) if group > 1 else fed
            h = decode_step(embed(fed[:, None]), cache)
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
    logit_bias: torch.Tensor | None = None,
) -> torch.Tensor:
    """log p(. | tokens before it, prefix) at every position, (B, n, V); one forward pass.

    `logit_bias` (B, V): added at every position, as `generate` adds it."""
    logits = teacher_forced_logits(net, prefix, prefix_mask, bos, embed, head, tokens)
    if logit_bias is not None:
        logits = logits + logit_bias[:, None]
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
    logit_bias: torch.Tensor | None = None,
) -> torch.Tensor:
    """log p(tokens | prefix) per token, (B, n), differentiable; one full forward pass."""
    logp = teacher_forced_log_softmax(
        net, prefix, prefix_mask, bos, embed, head, tokens, temperature, logit_bias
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
