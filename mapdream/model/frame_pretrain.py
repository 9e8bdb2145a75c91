"""Dense pretraining of the frame encoder's trunk on the targets the simulator gives for free.

Why (issue 17, item 2): the paper's vision towers come pretrained; ours is a small CNN trained
from nothing, whose history features were found to carry almost nothing. Before the map
module and the policy train, the trunk learns to predict, from one RGB frame, what that view
alone shows in bird's-eye view (`mapdream.sim.bev.ViewTargets`, stored per state as the
samples' `view`): its occupancy (blocked / unobserved / free), the furniture category and
the room type of every cell it sees. Its feature map can then be cached once per frame and
the later stages train on the cache.

Targets: the 96 x 96 view image is pooled to the heads' grid (24 x 24 at 96 px frames: 0.4 m
cells) by the mode of each 4 x 4 block, ties to the lower id (blocked before unobserved before
free; "none" before any object or room). The mode keeps thin walls and small objects that
nearest sampling would drop or keep by where a block's sample happens to fall.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from mapdream.model.frame_encoder import FrameEncoder, _groups
from mapdream.sim.bev_codes import (
    OBSERVED_BLOCKED,
    OBSERVED_FREE,
    UNOBSERVED,
    VIEW_CATEGORIES,
    VIEW_ROOM_TYPES,
)

TARGETS = ("occupancy", "category", "room")  # the view's channels 0, 1, 2, in order
OCCUPANCY_CODES = (OBSERVED_BLOCKED, UNOBSERVED, OBSERVED_FREE)  # class 0, 1, 2
_UNOBSERVED_CLASS = OCCUPANCY_CODES.index(UNOBSERVED)
N_CLASSES = {
    "occupancy": len(OCCUPANCY_CODES),
    "category": len(VIEW_CATEGORIES) + 1,  # 0: no object, or unseen
    "room": len(VIEW_ROOM_TYPES) + 1,  # 0: no room (walls, doors), or unseen
}


@dataclass(frozen=True)
class FrameTargetConfig:
    """The decoder heads on the trunk's feature map, and the loss weights."""

    hidden: int = 64  # decoder channels
    upsample_stages: int = 2  # x2 each: the 6 x 6 feature map of 96 px frames -> 24 x 24
    occupancy_weight: float = 1.0
    category_weight: float = 1.0
    room_weight: float = 1.0
    # a foreground cell's weight in each cross-entropy, relative to 1 for the rest (seen
    # cells for occupancy, objects / rooms for the others): ~90% of a view's cells are unseen
    # and ~99% hold no object, so plain cross-entropy (1.0) first learns "nothing there";
    # 5 learned room types on seen cells where 1.0 did not yet (150 steps of 3 houses)
    foreground_weight: float = 5.0

    def __post_init__(self) -> None:
        if self.hidden < 1 or self.upsample_stages < 0 or self.foreground_weight <= 0:
            raise ValueError(
                "hidden >= 1, upsample_stages >= 0 and foreground_weight > 0, got "
                f"{self.hidden}, {self.upsample_stages}, {self.foreground_weight}"
            )

    def weight(self, target: str) -> float:
        """The loss weight of one of TARGETS."""
        return getattr(self, f"{target}_weight")


class _Up(nn.Module):
    """x2 nearest upsampling, 3x3 conv, GroupNorm + GELU (no checkerboard, unlike ConvT)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.norm = nn.GroupNorm(_groups(channels), channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.interpolate(x, scale_factor=2, mode="nearest")  # (B, C, 2H, 2W)
        return F.gelu(self.norm(self.conv(x)))


class FrameTargetHeads(nn.Module):
    """Trunk feature map (B, C, F, F) -> per-target logits (B, n_classes, G, G), G = F * 2^k."""

    def __init__(self, in_channels: int, config: FrameTargetConfig = FrameTargetConfig()) -> None:
        super().__init__()
        self.config = config
        h = config.hidden
        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, h, 1, bias=False), nn.GroupNorm(_groups(h), h), nn.GELU()
        )
        self.up = nn.Sequential(*(_Up(h) for _ in range(config.upsample_stages)))
        self.heads = nn.ModuleDict({t: nn.Conv2d(h, N_CLASSES[t], 1) for t in TARGETS})

    @classmethod
    def for_encoder(
        cls, encoder: FrameEncoder, config: FrameTargetConfig = FrameTargetConfig()
    ) -> FrameTargetHeads:
        """Heads sized for `encoder`'s trunk (its last stage's channels)."""
        return cls(encoder.config.channels[-1], config)

    def grid(self, feature_px: int) -> int:
        """The heads' output grid for a feature map of `feature_px` x `feature_px`."""
        return feature_px * 2**self.config.upsample_stages

    def forward(self, feat: torch.Tensor) -> dict[str, torch.Tensor]:
        """Logits of every target: {name: (B, N_CLASSES[name], G, G)}."""
        if feat.ndim != 4 or feat.shape[1] != self.stem[0].in_channels:
            raise ValueError(
                f"feat: expected (B, {self.stem[0].in_channels}, F, F), got {tuple(feat.shape)}"
            )
        x = self.up(self.stem(feat))  # (B, hidden, G, G)
        return {t: head(x) for t, head in self.heads.items()}

    def loss(
        self, logits: dict[str, torch.Tensor], targets: dict[str, torch.Tensor]
    ) -> dict[str, torch.Tensor]:
        """Per-target cross-entropy over all cells (foreground cells weighted by
        `foreground_weight`), and "total", their sum weighted by the targets' weights."""
        _check_pairs(logits, targets)
        parts = {}
        for t in TARGETS:
            ce = F.cross_entropy(logits[t], targets[t], reduction="none")  # (B, G, G)
            w = torch.where(foreground(t, targets[t]), self.config.foreground_weight, 1.0)
            parts[t] = (ce * w).sum() / w.sum()
        parts["total"] = sum(self.config.weight(t) * parts[t] for t in TARGETS)
        return parts


def _mode_pool(ids: torch.Tensor, n_classes: int, grid: int) -> torch.Tensor:
    """(B, V, V) class ids -> (B, grid, grid): the most frequent id of each block."""
    b, v, _ = ids.shape
    k = v // grid
    counts = F.one_hot(ids, n_classes).view(b, grid, k, grid, k, n_classes).sum((2, 4))
    return counts.argmax(-1)  # first maximum: ties go to the lower id


def view_classes(view_uint8: torch.Tensor, grid: int) -> dict[str, torch.Tensor]:
    """View targets uint8 (B, V, V, 3) -> class ids {target: (B, grid, grid) int64}.

    Raises ValueError on another dtype or shape, V not a multiple of `grid`, or a value
    outside the view's codes.
    """
    v = view_uint8
    if v.dtype != torch.uint8 or v.ndim != 4 or v.shape[-1] != 3 or v.shape[1] != v.shape[2]:
        raise ValueError(f"view: expected uint8 (B, V, V, 3), got {v.dtype} {tuple(v.shape)}")
    if grid < 1 or v.shape[1] % grid:
        raise ValueError(f"view: {v.shape[1]} px is not a multiple of the heads' grid {grid}")
    codes = torch.full((256,), -1, dtype=torch.long, device=v.device)
    codes[list(OCCUPANCY_CODES)] = torch.arange(len(OCCUPANCY_CODES), device=v.device)
    ids = {"occupancy": codes[v[..., 0].long()], "category": v[..., 1].long()}
    ids["room"] = v[..., 2].long()
    for t, x in ids.items():
        if x.min() < 0 or x.max() >= N_CLASSES[t]:
            raise ValueError(f"view: {t} channel holds values outside its {N_CLASSES[t]} classes")
    return {t: _mode_pool(x, N_CLASSES[t], grid) for t, x in ids.items()}


def pretrain_loss(
    encoder: FrameEncoder,
    heads: FrameTargetHeads,
    frames_uint8: torch.Tensor,
    view_uint8: torch.Tensor,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The pretraining loss of a batch: (weighted total, {target: cross-entropy, "total"}).

    frames_uint8: (B, S, S, 3) RGB, normalized by `encoder.trunk` itself; view_uint8:
    (B, V, V, 3) the frames' view targets, on the same device.
    """
    logits, targets = predict(encoder, heads, frames_uint8, view_uint8)
    parts = heads.loss(logits, targets)
    return parts["total"], parts


def predict(
    encoder: FrameEncoder,
    heads: FrameTargetHeads,
    frames_uint8: torch.Tensor,
    view_uint8: torch.Tensor,
) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """The heads' logits on a batch and its pooled targets (for `pixel_accuracy`)."""
    encoder.check_frames(frames_uint8)
    if view_uint8.shape[0] != frames_uint8.shape[0]:
        raise ValueError(f"view: {view_uint8.shape[0]} targets for {frames_uint8.shape[0]} frames")
    logits = heads(encoder.trunk(frames_uint8))
    grid = next(iter(logits.values())).shape[-1]
    return logits, view_classes(view_uint8, grid)


@torch.no_grad()
def pixel_accuracy(
    logits: dict[str, torch.Tensor], targets: dict[str, torch.Tensor]
) -> dict[str, float]:
    """Per-target share of cells whose argmax is the target, and "<target>_fg": the same on
    the foreground cells (occupancy: seen, category: an object, room: a room; NaN where the
    batch has none), since unseen, object-less cells make most of a view."""
    _check_pairs(logits, targets)
    out = {}
    for t in TARGETS:
        hit = logits[t].argmax(1) == targets[t]  # (B, G, G)
        fg = foreground(t, targets[t])
        out[t] = hit.float().mean().item()
        out[f"{t}_fg"] = hit[fg].float().mean().item() if fg.any() else float("nan")
    return out


def foreground(target: str, ids: torch.Tensor) -> torch.Tensor:
    """The foreground cells of a target's class ids: seen (occupancy), an object or a room."""
    return ids != _UNOBSERVED_CLASS if target == "occupancy" else ids > 0


def _check_pairs(logits: dict[str, torch.Tensor], targets: dict[str, torch.Tensor]) -> None:
    """Raise ValueError unless every target has logits (B, n, G, G) and ids (B, G, G)."""
    for t in TARGETS:
        if t not in logits or t not in targets:
            raise ValueError(f"expected logits and targets for each of {TARGETS}, missing {t!r}")
        lg, tg = logits[t], targets[t]
        if lg.ndim != 4 or lg.shape[1] != N_CLASSES[t] or tg.shape != (lg.shape[0], *lg.shape[2:]):
            raise ValueError(
                f"{t}: logits {tuple(lg.shape)} and targets {tuple(tg.shape)} do not match: "
                f"expected (B, {N_CLASSES[t]}, G, G) and (B, G, G)"
            )
