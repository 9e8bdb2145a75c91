"""What both modules condition on at step t: the instruction I, history O_t and frame o_t."""

from __future__ import annotations

import dataclasses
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
        """Rows `index` (e.g. repeat each context G times for a GRPO group); every field."""
        rows = {f.name: _rows(getattr(self, f.name), index) for f in dataclasses.fields(self)}
        return dataclasses.replace(self, **rows)

    @classmethod
    def cat(cls, parts: list[StepContext]) -> StepContext:
        """One batch of the rows of `parts`, in order; every field (None stays None)."""
        names = [f.name for f in dataclasses.fields(cls)]
        return cls(**{n: _cat([getattr(p, n) for p in parts]) for n in names})


def _rows(t: torch.Tensor | None, index: torch.Tensor) -> torch.Tensor | None:
    return None if t is None else t[index]


def _cat(parts: list[torch.Tensor | None]) -> torch.Tensor | None:
    return None if parts[0] is None else torch.cat(parts)
