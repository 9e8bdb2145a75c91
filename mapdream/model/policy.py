"""The VLN policy pi(O_t, o_t, M_t, I): emits the next N = 3 actions as text tokens.

Paper: "Pre-training the VLN Policy", L_Action = -log pi(a*_{t:t+N-1} | O_t, o_t, M_t, I).
Actions are special tokens of the instruction vocabulary and the output head spans that
whole vocabulary, so a malformed chunk (a word, too few actions, no end token) is possible
and the format reward of Stage 2 has something to shape. The map enters only as the BEV
tokens' code vectors: it is the sole spatial information passed from the map module.
"""

from __future__ import annotations

from dataclasses import dataclass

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
    teacher_forced_logprobs,
)
from mapdream.model.map_module import with_poses
from mapdream.model.poses import PoseEmbedding
from mapdream.model.transformer import KVCache, PrefixKV, Transformer, init_weights


@dataclass(frozen=True)
class ParsedChunk:
    """Actions read from a policy output, and whether the output was well-formed."""

    actions: tuple[int, ...]  # habitat ids, at most N; the prefix up to the first non-action
    valid: bool  # exactly N action tokens, then the end token


class ActionVocab:
    """Which text-token ids are actions (habitat order 0..3) and which ends a chunk."""

    def __init__(self, action_ids: tuple[int, ...], end_id: int, chunk: int = 3) -> None:
        if len(action_ids) != 4 or len(set(action_ids) | {end_id}) != 5:
            raise ValueError(
                f"need 4 distinct action ids and a distinct end id, got {action_ids}, {end_id}"
            )
        self.action_ids = tuple(action_ids)
        self.end_id = end_id
        self.chunk = chunk
        self._to_action = {t: a for a, t in enumerate(action_ids)}

    def encode(self, actions: list[int] | tuple[int, ...]) -> list[int]:
        """A valid output for `actions` (N habitat ids): their tokens, then the end token."""
        if len(actions) != self.chunk:
            raise ValueError(f"a chunk has {self.chunk} actions, got {len(actions)}")
        return [self.action_ids[a] for a in actions] + [self.end_id]

    def parse(self, tokens: list[int] | tuple[int, ...]) -> ParsedChunk:
        """Read actions from output tokens; valid only for N actions then the end token."""
        actions = []
        for t in tokens[: self.chunk]:
            if t not in self._to_action:
                break
            actions.append(self._to_action[t])
        valid = (
            len(actions) == self.chunk
            and len(tokens) == self.chunk + 1
            and tokens[self.chunk] == self.end_id
        )
        return ParsedChunk(tuple(actions), valid)


class Policy(nn.Module):
    """Transformer from (I, O_t, o_t, M_t) to N action tokens and an end token."""

    def __init__(self, cfg: ModelConfig, d_frame: int, d_code: int) -> None:
        super().__init__()
        tc = cfg.policy
        self.use_map = cfg.use_map
        self.n_out = cfg.chunk_actions + 1
        self.text = nn.Embedding(cfg.text_vocab_size, tc.d_model)  # also the output head
        self.frame_proj = nn.Linear(d_frame, tc.d_model)
        self.map_proj = nn.Linear(d_code, tc.d_model)
        self.map_pos = nn.Parameter(torch.zeros(1, cfg.bev.n_tokens, tc.d_model))
        self.bos = nn.Parameter(torch.zeros(1, 1, tc.d_model))
        self.pose = PoseEmbedding(tc.d_model) if cfg.use_poses else None
        self.net = Transformer(tc)
        init_weights(self)
        frames = cfg.history_frames * cfg.frame.history_grid**2 + cfg.frame.current_grid**2
        needed = cfg.instruction_max_tokens + frames + cfg.bev.n_tokens * cfg.use_map + self.n_out
        if needed > tc.max_len:
            raise ValueError(f"policy.max_len {tc.max_len} < the {needed} tokens its layout needs")

    def prefix(
        self,
        ctx: StepContext,
        map_codes: torch.Tensor | None,
        with_instruction: bool = True,
        with_map: bool = True,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The embeddings (B, T, C) before BOS and their key mask (B, T): [instruction |
        history frames (+ poses) | current frame | map codes (B, n, code_dim) projected];
        `with_instruction` False: the instruction comes from a prompt cache; `with_map`
        False: the map is left out (`generate(group=)` appends each map after it)."""
        history = with_poses(self.frame_proj(ctx.history), ctx, self.pose)
        parts = [history, self.frame_proj(ctx.current)]
        masks = [ctx.history_mask, ctx.instr_mask.new_ones(ctx.current.shape[:2])]
        if with_instruction:
            parts.insert(0, self.text(ctx.instr_ids))
            masks.insert(0, ctx.instr_mask)
        if self.use_map and with_map:
            part, mask = self._map_part(map_codes)
            parts.append(part)
            masks.append(mask)
        return torch.cat(parts, dim=1), torch.cat(masks, dim=1)

    def _map_part(self, map_codes: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        if map_codes is None:
            raise ValueError("this policy reads the map: pass map_codes (B, n, code_dim)")
        mask = torch.ones(map_codes.shape[:2], dtype=torch.bool, device=map_codes.device)
        return self.map_proj(map_codes) + self.map_pos, mask

    def _head(self, h: torch.Tensor) -> torch.Tensor:
        return h @ self.text.weight.T

    def generate(
        self,
        ctx: StepContext,
        map_codes: torch.Tensor | None,
        sampling: SamplingConfig = GREEDY,
        generator: torch.Generator | None = None,
        instruction_kv: PrefixKV | None = None,
        group: int = 1,
        logit_bias: torch.Tensor | None = None,
        decode_step: DecodeStep | None = None,
    ) -> Generated:
        """Output tokens (B, N + 1) and their log-probs (`instruction_kv`, `decode_step`: as
        the map module's).

        `group` G > 1: G maps per context, `map_codes` (B * G, n, code_dim) for B contexts
        (each context's consecutive); the frames are read once per context, each map after
        them, and every token is chosen from the mean of the G distributions: (B, N + 1).
        `logit_bias` (B, V): added to every output token's logits (the stop gate's veto).
        """
        if group < 1:
            raise ValueError(f"group must be >= 1, got {group}")
        if group > 1:
            if not self.use_map:
                raise ValueError("group: this policy reads no map to act on several of")
            prefix, mask = self.prefix(ctx, None, instruction_kv is None, with_map=False)
            return generate(
                self.net, prefix, mask, self.bos, self.text, self._head, self.n_out, sampling,
                generator, instruction_kv, group=group, expand=group,
                tail=self._map_part(map_codes), logit_bias=logit_bias, decode_step=decode_step,
            )  # fmt: skip
        prefix, mask = self.prefix(ctx, map_codes, with_instruction=instruction_kv is None)
        return generate(
            self.net,
            prefix,
            mask,
            self.bos,
            self.text,
            self._head,
            self.n_out,
            sampling,
            generator,
            instruction_kv,
            logit_bias=logit_bias,
            decode_step=decode_step,
        )

    def bos_hidden(
        self,
        ctx: StepContext,
        map_codes: torch.Tensor | None,
        instruction_kv: PrefixKV | None = None,
    ) -> torch.Tensor:
        """The final hidden state at BOS (B, C): what the first action is read from, having
        seen the whole prefix (`instruction_kv`: as `generate`'s), differentiable."""
        prefix, mask = self.prefix(ctx, map_codes, with_instruction=instruction_kv is None)
        b = prefix.shape[0]
        x = torch.cat([prefix, self.bos.expand(b, 1, -1)], dim=1)
        mask = torch.cat([mask, mask.new_ones(b, 1)], dim=1)
        cache = None
        if instruction_kv is not None:
            length = instruction_kv.k.shape[3] + x.shape[1]
            cache = KVCache.starting_with(self.net.cfg, instruction_kv, length)
        return self.net.last_hidden(x, mask, cache)  # the last layer skips unread rows

    def instruction_kv(self, instr_ids: torch.Tensor, instr_mask: torch.Tensor) -> PrefixKV:
        """The instruction's keys and values (the sequence's first tokens), for `generate`."""
        return self.net.prefix_kv(self.text(instr_ids), instr_mask)

    def logprobs(
        self,
        ctx: StepContext,
        map_codes: torch.Tensor | None,
        tokens: torch.Tensor,
        temperature: float = 1.0,
        logit_bias: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Teacher-forced log pi(tokens), (B, N + 1), differentiable; `logit_bias` (B, V) as
        in `generate` (the stop gate's veto)."""
        prefix, mask = self.prefix(ctx, map_codes)
        return teacher_forced_logprobs(
            self.net, prefix, mask, self.bos, self.text, self._head, tokens, temperature,
            logit_bias,
        )  # fmt: skip

    def loss(
        self, ctx: StepContext, map_codes: torch.Tensor | None, tokens: torch.Tensor
    ) -> torch.Tensor:
        """L_Action: cross-entropy over the expert's chunk (N actions and the end token)."""
        return -self.logprobs(ctx, map_codes, tokens).mean()
