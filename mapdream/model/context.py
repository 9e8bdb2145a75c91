"""What both modules condition on at step t: the instruction I, history O_t and frame o_t."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class StepContext:
    """A batch of step inputs, already embedded where embedding is shared.

    The frame encoder runs once per new frame; history embeddings come from the session's
    cache, sampled to a fixed number of slots (missing slots are masked).
    """

    instr_ids: torch.Tensor  # (B, L) long, padded with 0
    instr_mask: torch.Tensor  # (B, L) bool
    history: torch.Tensor  # (B, Hs, C) history-frame tokens (Hs = frames x tokens each)
    history_mask: torch.Tensor  # (B, Hs) bool
    current: torch.Tensor  # (B, K, C) tokens of the current frame
    # (B, Hs, 5) each history token's frame pose seen from the current frame, and its age
    # (mapdream.model.poses); None: the model reads no poses
    history_pose: torch.Tensor | None = None

    @property
    def batch_size(self) -> int:
        return self.instr_ids.shape[0]

    def select(self, index: torch.Tensor) -> StepContext:
        """Rows `index` (e.g. repeat each context G times for a GRPO group)."""
        return StepContext(
            self.instr_ids[index],
            self.instr_mask[index],
            self.history[index],
            self.history_mask[index],
            self.current[index],
            None if self.history_pose is None else self.history_pose[index],
        )
