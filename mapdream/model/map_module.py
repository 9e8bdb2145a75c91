"""The map module G(O_t, o_t, I): generates the BEV tokens M_t autoregressively.

Paper: "Pre-training the Map Module", L_Map = -sum_t log p(y_t | y_<t, O_t, o_t, I). The
sequence is [instruction | history frames | current frame | BOS | y_1 .. y_n]; the BEV
tokens are codes of the VQ tokenizer (36 at 96 px). Its output embedding is tied to its
input embedding of BEV codes.
"""

from __future__ import annotations

import torch
from torch import nn

from mapdream.model.config import ModelConfig
from mapdream.model.context import StepContext
from mapdream.model.decoding import (
    GREEDY,
    DecodeStep,
    Generated,
    SamplingConfig,
    generate,
    teacher_forced_hidden,
    teacher_forced_log_softmax,
)
from mapdream.model.poses import PoseEmbedding
from mapdream.model.transformer import PrefixKV, Transformer, init_weights


class MapModule(nn.Module):
    """Decoder-only transformer from (I, O_t, o_t) to BEV tokens."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        tc = cfg.map_module
        self.n_tokens = cfg.bev.n_tokens
        self.text = nn.Embedding(cfg.text_vocab_size, tc.d_model)
        self.codes = nn.Embedding(cfg.bev.codebook_size, tc.d_model)
        self.bos = nn.Parameter(torch.zeros(1, 1, tc.d_model))
        self.pose = PoseEmbedding(tc.d_model) if cfg.use_poses else None
        if cfg.map_guidance < 0:
            raise ValueError(f"map_guidance must be >= 0, got {cfg.map_guidance}")
        check_dreams(cfg.map_samples, cfg.map_temperature, cfg.map_guidance)
        self.guidance = cfg.map_guidance  # generate's default
        self.net = Transformer(tc)
        init_weights(self)
        needed = cfg.instruction_max_tokens + _frame_slots(cfg) + self.n_tokens
        if needed > tc.max_len:
            raise ValueError(
                f"map_module.max_len {tc.max_len} < the {needed} tokens its layout needs"
            )

    def prefix(
        self, ctx: StepContext, with_instruction: bool = True
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The embeddings (B, T, C) before BOS and their key mask (B, T): [instruction |
        history frames (+ poses) | current frame]; without the instruction when its keys
        and values come from a prompt cache (`instruction_kv`)."""
        parts = [with_poses(ctx.history, ctx, self.pose), ctx.current]
        current_mask = ctx.instr_mask.new_ones(ctx.current.shape[:2])
        masks = [ctx.history_mask, current_mask]
        if with_instruction:
            parts.insert(0, self.text(ctx.instr_ids))
            masks.insert(0, ctx.instr_mask)
        return torch.cat(parts, dim=1), torch.cat(masks, dim=1)

    def instruction_kv(self, instr_ids: torch.Tensor, instr_mask: torch.Tensor) -> PrefixKV:
        """The instruction's keys and values (the sequence's first tokens), for `generate`."""
        return self.net.prefix_kv(self.text(instr_ids), instr_mask)

    def _head(self, h: torch.Tensor) -> torch.Tensor:
        return h @ self.codes.weight.T  # (..., codebook_size)

    def generate(
        self,
        ctx: StepContext,
        sampling: SamplingConfig = GREEDY,
        generator: torch.Generator | None = None,
        instruction_kv: PrefixKV | None = None,
        guidance: float | None = None,
        gumbel: torch.Tensor | None = None,
        samples: int = 1,
        decode_step: DecodeStep | None = None,
    ) -> Generated:
        """BEV tokens (B, n) and their log-probs, with a KV cache.

        `instruction_kv`: `instruction_kv(ctx.instr_ids, ctx.instr_mask)` computed earlier
        (the step caches it per episode); the same tokens as without it, to float error.
        `guidance` w > 0: each token from l + w (l - l_no_instruction), the instruction's
        effect amplified; "no instruction" is every instruction token masked (positions
        kept), as `spt --map-drop-instruction` trains it. None: the model's
        `config.map_guidance`. `samples` K > 1: K maps of each context (B * K rows, each
        context's consecutive; its prefix read once); `gumbel` (B * K, n, codebook_size):
        the noise to sample them with (`decoding.generate`). `decode_step`: what runs each
        generated token (a runtime's, `mapdream.runtime`; default the net's eager step).
        """
        guidance = self.guidance if guidance is None else guidance
        if guidance < 0:
            raise ValueError(f"guidance must be >= 0, got {guidance}")
        prefix, mask = self.prefix(ctx, with_instruction=instruction_kv is None)
        if guidance:
            if instruction_kv is None:
                bare = mask.clone()
                bare[:, : ctx.instr_ids.shape[1]] = False
            else:
                bare = mask
                blind = PrefixKV(
                    instruction_kv.k, instruction_kv.v, instruction_kv.key_mask & False
                )
                instruction_kv = PrefixKV.cat([instruction_kv, blind])
            prefix, mask = torch.cat([prefix, prefix]), torch.cat([mask, bare])
        return generate(
            self.net,
            prefix,
            mask,
            self.bos,
            self.codes,
            self._head,
            self.n_tokens,
            sampling,
            generator,
            instruction_kv,
            guidance,
            gumbel=gumbel,
            expand=samples,
            decode_step=decode_step,
        )

    def log_softmax(
        self, ctx: StepContext, tokens: torch.Tensor, temperature: float = 1.0
    ) -> torch.Tensor:
        """Teacher-forced log-distribution over the codes at each of tokens' positions,
        (B, n, codebook_size), differentiable (its argmax is the teacher-forced guess)."""
        prefix, mask = self.prefix(ctx)
        return teacher_forced_log_softmax(
            self.net, prefix, mask, self.bos, self.codes, self._head, tokens, temperature
        )

    def logprobs(
        self, ctx: StepContext, tokens: torch.Tensor, temperature: float = 1.0
    ) -> torch.Tensor:
        """Teacher-forced log p(tokens), (B, n), differentiable."""
        logp = self.log_softmax(ctx, tokens, temperature)
        return logp.gather(-1, tokens[..., None]).squeeze(-1)

    def hidden(self, ctx: StepContext, inputs: torch.Tensor) -> torch.Tensor:
        """Final hidden states (B, n, d_model) of the map positions given `inputs` (B, n)
        before them; position 0 has read only (I, O_t, o_t) (auxiliary heads read it)."""
        prefix, mask = self.prefix(ctx)
        return teacher_forced_hidden(self.net, prefix, mask, self.bos, self.codes, inputs)

    def logits(self, ctx: StepContext, inputs: torch.Tensor) -> torch.Tensor:
        """Logits (B, n, codebook) of every map position given `inputs` (B, n) before it."""
        return self.code_logits(self.hidden(ctx, inputs))

    def code_logits(self, h: torch.Tensor) -> torch.Tensor:
        """Logits over the codes from hidden states (the tied output embedding)."""
        return self._head(h)

    def loss(self, ctx: StepContext, tokens: torch.Tensor) -> torch.Tensor:
        """L_Map: mean cross-entropy over the GT BEV tokens."""
        return -self.logprobs(ctx, tokens).mean()


def check_dreams(samples: int, temperature: float, guidance: float) -> None:
    """Raise ValueError unless K dreamed maps at this temperature can be decoded."""
    if samples < 1 or temperature <= 0:
        raise ValueError(
            f"map_samples must be >= 1 and map_temperature > 0, got {samples}, {temperature}"
        )
    if samples > 1 and guidance:
        raise ValueError("map_samples > 1 and map_guidance exclude each other")


def with_poses(history: torch.Tensor, ctx: StepContext, pose: PoseEmbedding | None) -> torch.Tensor:
    """History tokens plus their frames' pose embeddings, when the module reads poses."""
    if pose is None:
        return history
    if ctx.history_pose is None:
        raise ValueError("this model reads poses: the context needs history_pose (B, Hs, 5)")
    return history + pose(ctx.history_pose)


def _frame_slots(cfg: ModelConfig) -> int:
    """Tokens the history and current frame take in the sequence."""
    return cfg.history_frames * cfg.frame.history_grid**2 + cfg.frame.current_grid**2
