"""Where each history frame was taken: its pose relative to the current frame, and its age.

Why: most of what a GT map shows was seen only in earlier frames (67% of its observed
occupancy, issue 17), and a frame's content lands in the map only through where the camera
stood when it was taken. The robot sends odometry with its frames (any fixed origin: only
differences are used); without it the step dead-reckons from the actions it issued.

A pose is (x, z, heading_rad) in habitat's frame (y up, heading 0 faces -z, x right). The
features of a history frame, in the current frame's egocentric axes: forward and rightward
offset in metres, the heading change as sine and cosine, and its age in frames.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

Pose = tuple[float, float, float]  # x (m), z (m), heading (rad)
N_POSE_FEATURES = 5
OFFSET_SCALE_M = 4.0  # offsets are divided by this (most history lies within ~8 m)
AGE_SCALE = 64.0  # ages in frames are divided by this
FORWARD_M, TURN_RAD = 0.25, math.radians(15.0)  # R2R-CE's action sizes, for dead reckoning


def egocentric_offset(
    dx: float | torch.Tensor, dz: float | torch.Tensor, heading_rad: float
) -> tuple[float | torch.Tensor, float | torch.Tensor]:
    """(forward, right) metres of a floor offset (dx, dz) seen by an agent of that heading
    (floats or tensors); its forward is (-sin h, -cos h), its right (cos h, -sin h)."""
    s, c = math.sin(heading_rad), math.cos(heading_rad)
    return -dx * s - dz * c, dx * c - dz * s


def relative_features(past: Sequence[Pose], current: Pose, ages: Sequence[int]) -> torch.Tensor:
    """Features (len(past), 5) of poses `past` seen from `current`; `ages` in frames."""
    if len(past) != len(ages):
        raise ValueError(f"{len(past)} poses but {len(ages)} ages")
    if not past:
        return torch.zeros(0, N_POSE_FEATURES)
    p = torch.tensor(past, dtype=torch.float64)
    x, z, h = current
    forward, right = egocentric_offset(p[:, 0] - x, p[:, 1] - z, h)
    dh = p[:, 2] - h
    age = torch.tensor(ages, dtype=torch.float64)
    feats = [forward / OFFSET_SCALE_M, right / OFFSET_SCALE_M, dh.sin(), dh.cos(), age / AGE_SCALE]
    return torch.stack(feats, dim=1).float()


def dead_reckon(start: Pose, actions: Sequence[int]) -> list[Pose]:
    """The pose after each action from `start`, as if no move were blocked (habitat ids)."""
    x, z, h = start
    out = []
    for a in actions:
        if a == 1:
            x, z = x - FORWARD_M * math.sin(h), z - FORWARD_M * math.cos(h)
        elif a in (2, 3):
            h = h + (TURN_RAD if a == 2 else -TURN_RAD)  # left is counter-clockwise
        out.append((x, z, h))
    return out


class PoseEmbedding(nn.Module):
    """Pose features (..., 5) -> an embedding added to the frame's tokens (..., d)."""

    def __init__(self, d_model: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(N_POSE_FEATURES, d_model), nn.GELU(), nn.Linear(d_model, d_model)
        )

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.net(features)
