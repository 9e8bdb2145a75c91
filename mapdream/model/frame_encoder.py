"""The frame encoder: one small CNN trunk turning an RGB frame into current and history tokens.

Why one trunk for both: the map module and the policy see the current frame o_t as a fine grid
of tokens and each history frame of O_t as a coarse one. Both come from the same feature map
in one pass, so the caller encodes each new frame once and caches its history tokens for the
rest of the episode instead of re-encoding O_t at every step.
Why GroupNorm: normalization per sample makes batch-1 inference (the robot, the server) give
what batch-N training gives; BatchNorm would not.
Frames arrive as uint8 RGB (B, H, W, 3) already at frame_size_px x frame_size_px (the
simulator renders at that size; `resize_frames` squashes any other camera image to it, keeping
the whole field of view); `forward` raises ValueError on any other dtype or shape.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from mapdream.model.config import FrameEncoderConfig

N_STAGES = 4  # stride-2 stages: the trunk downsamples 16x
RESIDUAL_STAGES = (2, 3)  # an extra conv at 12x12 and 6x6 (96 px): depth where it is cheap
RGB_MEAN, RGB_STD = 0.45, 0.25  # rough indoor-image statistics, to centre the input


def _groups(channels: int) -> int:
    """GroupNorm groups: 8 channels per group where possible."""
    return max(1, channels // 8) if channels % 8 == 0 else 1


class Stage(nn.Module):
    """Stride-2 3x3 conv, optionally a residual 3x3 conv; GroupNorm + GELU after each conv."""

    def __init__(self, c_in: int, c_out: int, residual: bool) -> None:
        super().__init__()
        self.down = nn.Conv2d(c_in, c_out, 3, stride=2, padding=1, bias=False)
        self.norm1 = nn.GroupNorm(_groups(c_out), c_out)
        self.conv = nn.Conv2d(c_out, c_out, 3, padding=1, bias=False) if residual else None
        self.norm2 = nn.GroupNorm(_groups(c_out), c_out) if residual else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.gelu(self.norm1(self.down(x)))  # (B, C_out, H/2, W/2)
        if self.conv is not None:
            x = x + F.gelu(self.norm2(self.conv(x)))
        return x


class GridTokens(nn.Module):
    """Average-pool a feature map to grid x grid, project each cell to d_model, add 2D positions."""

    def __init__(self, channels: int, grid: int, d_model: int) -> None:
        super().__init__()
        self.grid = grid
        self.norm = nn.LayerNorm(channels)
        self.proj = nn.Linear(channels, d_model)
        self.row = nn.Parameter(torch.randn(grid, d_model) * 0.02)  # row position embedding
        self.col = nn.Parameter(torch.randn(grid, d_model) * 0.02)  # column position embedding

    def position(self) -> torch.Tensor:
        """The 2D position embedding of every cell, row-major: (grid*grid, d_model)."""
        return (self.row[:, None, :] + self.col[None, :, :]).reshape(self.grid**2, -1)

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        x = F.adaptive_avg_pool2d(feat, self.grid)  # (B, C, g, g)
        x = x.flatten(2).transpose(1, 2)  # (B, g*g, C), row-major cells
        return self.proj(self.norm(x)) + self.position()  # (B, g*g, d_model)


class FrameEncoder(nn.Module):
    """uint8 RGB frames (B, H, W, 3) -> current tokens (B, Gc^2, d) and history (B, Gh^2, d)."""

    def __init__(self, config: FrameEncoderConfig, d_model: int) -> None:
        super().__init__()
        size, channels = config.frame_size_px, tuple(config.channels)
        if len(channels) != N_STAGES:
            raise ValueError(f"FrameEncoderConfig.channels: expected {N_STAGES}, got {channels}")
        if size % 2**N_STAGES:
            raise ValueError(f"frame_size_px must be a multiple of {2**N_STAGES}, got {size}")
        feat = size // 2**N_STAGES
        for name in ("current_grid", "history_grid"):
            grid = getattr(config, name)
            if not 1 <= grid <= feat:
                raise ValueError(f"{name} must be in [1, {feat}] at {size} px, got {grid}")
        self.config = config
        self.d_model = d_model
        c_in = (3, *channels[:-1])
        self.stages = nn.Sequential(
            *(
                Stage(a, b, i in RESIDUAL_STAGES)
                for i, (a, b) in enumerate(zip(c_in, channels, strict=True))
            )
        )
        self.current = GridTokens(channels[-1], config.current_grid, d_model)
        self.history = GridTokens(channels[-1], config.history_grid, d_model)

    @property
    def n_current_tokens(self) -> int:
        return self.config.current_grid**2

    @property
    def n_history_tokens(self) -> int:
        return self.config.history_grid**2

    def check_frames(self, frames: torch.Tensor) -> None:
        """Raise ValueError unless frames is a uint8 tensor (B, S, S, 3), S = frame_size_px."""
        size = self.config.frame_size_px
        if not isinstance(frames, torch.Tensor):
            raise ValueError(f"frames: expected a torch.Tensor, got {type(frames).__name__}")
        if frames.dtype != torch.uint8:
            raise ValueError(f"frames: expected dtype torch.uint8 (RGB 0..255), got {frames.dtype}")
        if frames.ndim != 4 or tuple(frames.shape[1:]) != (size, size, 3):
            raise ValueError(
                f"frames: expected shape (B, {size}, {size}, 3), got {tuple(frames.shape)}"
                f" (resize with mapdream.model.frame_encoder.resize_frames)"
            )
        if frames.shape[0] == 0:
            raise ValueError("frames: empty batch")

    def trunk(self, frames: torch.Tensor) -> torch.Tensor:
        """The CNN feature map of checked frames: (B, C, S/16, S/16)."""
        # (B, 3, S, S); NCHW-contiguous: on CPU, GroupNorm and GELU backward in channels-last
        # memory take twice as long
        x = frames.permute(0, 3, 1, 2).contiguous().float()
        x = (x / 255.0 - RGB_MEAN) / RGB_STD
        return self.stages(x)

    def forward(self, frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Both token sets from one trunk pass: current (B, Gc^2, d), history (B, Gh^2, d)."""
        self.check_frames(frames)
        feat = self.trunk(frames)  # (B, C, S/16, S/16)
        return self.current(feat), self.history(feat)


def resize_frames(frames: np.ndarray, size_px: int) -> np.ndarray:
    """uint8 RGB (H, W, 3) or (B, H, W, 3) squashed to (B, size_px, size_px, 3), area filter."""
    frames = np.asarray(frames)
    if frames.dtype != np.uint8 or frames.ndim not in (3, 4) or frames.shape[-1] != 3:
        raise ValueError(
            f"frames: expected uint8 (H, W, 3) or (B, H, W, 3), got {frames.dtype} {frames.shape}"
        )
    batch = frames[None] if frames.ndim == 3 else frames
    if batch.shape[1:3] == (size_px, size_px):
        return np.ascontiguousarray(batch)
    out = [cv2.resize(f, (size_px, size_px), interpolation=cv2.INTER_AREA) for f in batch]
    return np.stack(out)
