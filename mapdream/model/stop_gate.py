"""The stop gate: is the goal within reach, judged from the instruction and the frames alone?

Why: a policy taught on GT maps stops where its map says the goal is, and on the states the
agent visits itself the generated map draws the goal nowhere in particular (issue 17's
`probe --drive`), so most failed episodes end in a STOP far from the goal. The gate reads
what the policy reads except the map, I, O_t (with poses) and o_t, and gives the
probability that the goal lies within the success radius. `pipeline.step` forbids the
policy's STOP token wherever that probability is below `ModelConfig.stop_gate_threshold`;
every other decision is the policy's own. Its reader is a no-map policy's transformer (it
starts from one: `mapdream-trainer stop-gate`), with one logit read at BOS.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn

from mapdream.model.config import ModelConfig
from mapdream.model.context import StepContext
from mapdream.model.policy import Policy
from mapdream.model.transformer import PrefixKV


class StopGate(nn.Module):
    """(I, O_t, o_t) -> the logit of "the goal is within reach", (B,)."""

    def __init__(self, cfg: ModelConfig, d_frame: int) -> None:
        super().__init__()
        self.reader = Policy(dataclasses.replace(cfg, use_map=False), d_frame, cfg.bev.code_dim)
        self.head = nn.Linear(cfg.policy.d_model, 1)

    def forward(self, ctx: StepContext, instruction_kv: PrefixKV | None = None) -> torch.Tensor:
        """The reach logits (B,), differentiable (`instruction_kv`: as the policy's)."""
        return self.head(self.reader.bos_hidden(ctx, None, instruction_kv)).squeeze(-1)

    def instruction_kv(self, instr_ids: torch.Tensor, instr_mask: torch.Tensor) -> PrefixKV:
        """The instruction's keys and values, cached per episode like the policy's."""
        return self.reader.instruction_kv(instr_ids, instr_mask)
