"""The stop gate: is the goal within reach, judged from the instruction and the frames alone?

Why: a policy taught on GT maps stops where its map says the goal is, and on the states the
agent visits itself the generated map draws the goal nowhere in particular (issue 17's
`probe --drive`), so most failed episodes end in a STOP far from the goal. The gate reads
what the policy reads except the map, I, O_t (with poses) and o_t, and gives the
probability that the goal lies within the success radius. `pipeline.step` forbids the
policy's STOP token wherever that probability is below `ModelConfig.stop_gate_threshold`;
every other decision is the policy's own. Its reader is a no-map policy's transformer (it
starts from one: `mapdream-trainer stop-gate`), with one logit read at BOS.

A room gate (`ModelConfig.stop_gate_room_types` K > 0) reads two distributions at BOS
instead: the room type the agent stands in and the room type the instruction's goal lies
in, and its reach is the chance that they are the same. Why: most wrong STOPs of the
learned agents end in a room of another type than the goal's (docs/training.md, "A room
gate"), rooms of a type share one look, and both are facts the data labels at every state,
where "within 3 m" taught a one-logit gate little that told a wrong STOP from a right one.

A room-near gate (`ModelConfig.stop_gate_near`) multiplies a room gate's reach by a third
head's P(the goal within reach | the agent is in a room of the goal's type), trained only on
such states. Why: most wrong STOPs the room gate lets through end in the goal's room or one
of its type, far from the goal (docs/training.md, "A room-near gate"); the instruction names
what to stop by, a fact about the room's inside that the room type cannot carry. It did
no better closed loop than the room gate, which ships without one.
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
        self.room_types = cfg.stop_gate_room_types
        self.head = nn.Linear(cfg.policy.d_model, 2 * self.room_types or 1)
        self.near_head = nn.Linear(cfg.policy.d_model, 1) if cfg.stop_gate_near else None

    def forward(self, ctx: StepContext, instruction_kv: PrefixKV | None = None) -> torch.Tensor:
        """The reach logits (B,), differentiable (`instruction_kv`: as the policy's)."""
        if not self.room_types:
            return self.head(self.reader.bos_hidden(ctx, None, instruction_kv)).squeeze(-1)
        return torch.logit(self.reach(*self.heads(ctx, instruction_kv)), eps=1e-6)

    @staticmethod
    def reach(here: torch.Tensor, goal: torch.Tensor, near: torch.Tensor | None) -> torch.Tensor:
        """A room gate's reach probabilities (B,) from its `heads`: the room match, times the
        near head's probability where there is one."""
        match = StopGate.match(here, goal)
        return match if near is None else match * torch.sigmoid(near)

    @staticmethod
    def match(here: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """The chance that the two room types agree, (B,), from their logits (B, K) each."""
        return (here.softmax(-1) * goal.softmax(-1)).sum(-1)

    def room_logits(
        self, ctx: StepContext, instruction_kv: PrefixKV | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """A room gate's logits over the room types (B, K) each: where the agent stands, and
        where the instruction's goal lies."""
        here, goal, _ = self.heads(ctx, instruction_kv)
        return here, goal

    def heads(
        self, ctx: StepContext, instruction_kv: PrefixKV | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """A room gate's room logits (B, K) here and at the goal, and its near head's logit
        (B,) of "within reach, given a room of the goal's type" (None without one)."""
        if not self.room_types:
            raise ValueError("this gate reads no room types (stop_gate_room_types is 0)")
        hidden = self.reader.bos_hidden(ctx, None, instruction_kv)
        out = self.head(hidden)
        near = None if self.near_head is None else self.near_head(hidden).squeeze(-1)
        return out[:, : self.room_types], out[:, self.room_types :], near

    def instruction_kv(self, instr_ids: torch.Tensor, instr_mask: torch.Tensor) -> PrefixKV:
        """The instruction's keys and values, cached per episode like the policy's."""
        return self.reader.instruction_kv(instr_ids, instr_mask)
