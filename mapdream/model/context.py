"""What both modules condition on at step t: the instruction I, history O_t and frame o_t."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

from mapdream.model.poses import N_POSE_FEATURES, Pose, relative_features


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


def history_slots(n_previous: int, n_slots: int) -> list[int]:
    """Indices of the previous frames O_t shows: uniform over the episode, first and last kept."""
    if n_previous <= n_slots:
        return list(range(n_previous))
    return np.linspace(0, n_previous - 1, n_slots).round().astype(int).tolist()


def pack_history(
    histories: list[list[torch.Tensor]],
    n_slots: int,
    tokens_per_frame: int,
    dim: int,
    device: torch.device | str = "cpu",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per row, previous frames' tokens (each (Gh^2, C)) -> O_t slots (B, Hs, C) and mask.

    The one layout of O_t: the step and the trainers both build contexts with it.
    """
    shape = (len(histories), n_slots * tokens_per_frame)
    history = torch.zeros(*shape, dim, device=device)
    history_mask = torch.zeros(shape, dtype=torch.bool, device=device)
    frames, cells = [], []  # every shown frame, and its (row, slot) as row * n_slots + slot
    for i, past in enumerate(histories):
        slots = history_slots(len(past), n_slots)
        frames += [past[j] for j in slots]
        cells += range(i * n_slots, i * n_slots + len(slots))
    if frames:  # one copy for the whole batch, not two per slot (issue 42)
        index = torch.tensor(cells, device=device)
        packed = torch.stack(frames).to(device=device, dtype=history.dtype)
        history.view(-1, tokens_per_frame, dim).index_copy_(0, index, packed)
        history_mask.view(-1, tokens_per_frame)[index] = True
    return history, history_mask


def pack_poses(
    past_poses: list[list[Pose]],
    current_poses: list[Pose],
    n_slots: int,
    tokens_per_frame: int,
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """Per row, the previous frames' poses and the current one -> (B, Hs, 5) pose features
    laid out as `pack_history` lays out the tokens (empty slots zero)."""
    out = torch.zeros(len(past_poses), n_slots * tokens_per_frame, N_POSE_FEATURES)
    for i, (past, current) in enumerate(zip(past_poses, current_poses, strict=True)):
        slots = history_slots(len(past), n_slots)
        feats = relative_features([past[j] for j in slots], current, [len(past) - j for j in slots])
        out[i, : len(slots) * tokens_per_frame] = feats.repeat_interleave(tokens_per_frame, 0)
    return out.to(device)
