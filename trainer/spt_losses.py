"""The loss of each SPT stage: the BEV tokenizer's, L_Map (with scheduled sampling, the
pixel loss and the goal terms), L_Action, and `StageLoss`, which picks one per stage."""

from __future__ import annotations

import dataclasses

import torch
import torch.nn.functional as F
from torch import nn

from mapdream.model.context import StepContext
from mapdream.model.frame_encoder import resize_frames
from mapdream.model.frame_pretrain import pretrain_loss
from mapdream.model.mapdream_model import MapDreamModel
from mapdream_trainer.goal_head import (
    GoalHead,
    goal_hits,
    goal_loss,
    goal_targets,
    soft_goal_direction,
)
from mapdream_trainer.sample_table import SampleTable, TrunkFeatures
from mapdream_trainer.spt_config import SPTConfig


def tokenizer_loss(model: MapDreamModel, bev: torch.Tensor) -> torch.Tensor:
    """BEV tokenizer loss on GT maps (left-right flipped at random: still a valid map)."""
    flip = torch.rand(bev.shape[0]) < 0.5
    bev = torch.where(flip.to(bev.device)[:, None, None, None], bev.flip(2), bev)
    return model.bev_tokenizer.loss(bev)[0]


def map_loss(
    model: MapDreamModel,
    ctx: StepContext,
    targets: torch.Tensor,
    bev: torch.Tensor,
    cfg: SPTConfig,
    generator: torch.Generator | None = None,
    goal_head: GoalHead | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """L_Map (cross-entropy over the GT codes) with scheduled sampling, plus the pixel loss,
    the auxiliary goal-direction loss (with `goal_head`) and the loss on the goal direction
    the free-running map draws (`map_goal_weight`)."""
    mm, tok = model.map_module, model.bev_tokenizer
    if cfg.map_drop_instruction > 0:
        drop = torch.rand(ctx.batch_size, generator=generator) < cfg.map_drop_instruction
        mask = ctx.instr_mask & ~drop.to(ctx.instr_mask.device)[:, None]
        ctx = dataclasses.replace(ctx, instr_mask=mask)
    inputs = targets
    if cfg.scheduled_sampling > 0:
        with torch.no_grad():
            own = mm.logits(ctx, targets).argmax(-1)
        swap = torch.rand(targets.shape, generator=generator) < cfg.scheduled_sampling
        inputs = torch.where(swap.to(targets.device), own, targets)
    h = mm.hidden(ctx, inputs)
    logits = mm.code_logits(h)  # (B, n, K)
    ce = F.cross_entropy(logits.flatten(0, 1), targets.flatten())
    parts = {"map_ce": ce.item()}
    total = ce
    head_on = goal_head is not None and cfg.goal_loss_weight > 0
    if head_on or cfg.map_goal_weight > 0:
        want, valid = goal_targets(bev)
    if head_on:
        pred = goal_head(h[:, 0])
        goal = goal_loss(pred, want, valid)
        total = total + cfg.goal_loss_weight * goal
        parts |= {"map_goal": goal.item(), "map_goal_hits": goal_hits(pred, want, valid)}
    if cfg.pixel_loss_weight > 0:
        pixel, _ = tok.planes_loss(tok.decode_expected(logits), bev, cfg.map_distance_weight)
        total = total + cfg.pixel_loss_weight * pixel
        parts["map_pixel"] = pixel.item()
    if cfg.map_goal_weight > 0:
        # on the module's own free-running map: teacher forced, the GT tokens above the
        # agent already give the distance gradient near it (95% of the drawn directions were
        # right on training batches, 75% of the generated ones on val_unseen)
        with torch.no_grad():
            free = mm.generate(ctx).tokens
        drawn_planes = tok.decode_expected(mm.logits(ctx, free))
        drawn = soft_goal_direction(torch.sigmoid(drawn_planes[:, 3]), bev[..., 1] > 0)
        goal = goal_loss(drawn, want, valid)
        total = total + cfg.map_goal_weight * goal
        parts |= {
            "map_drawn_goal": goal.item(),
            "map_drawn_goal_hits": goal_hits(drawn, want, valid),
        }
    return total, parts


def policy_loss(
    model: MapDreamModel, ctx: StepContext, labels: torch.Tensor, map_tokens: torch.Tensor | None
) -> torch.Tensor:
    """L_Action: cross-entropy over the expert's N actions + <END>; frame encoder frozen."""
    codes = None if map_tokens is None else model.bev_tokenizer.embed_codes(map_tokens)
    chunk = torch.tensor([model.actions.encode(a) for a in labels.tolist()])
    return model.policy.loss(ctx, codes, chunk.to(ctx.current.device))


class StageLoss(nn.Module):
    """The loss of one stage as a module, so DDP can wrap it (frozen parts need no grad)."""

    def __init__(
        self,
        model: MapDreamModel,
        stage: str,
        cfg: SPTConfig,
        table: SampleTable,
        features: TrunkFeatures | None = None,
        maps: torch.Tensor | None = None,
        gt_tokens: torch.Tensor | None = None,
        heads: nn.Module | None = None,
    ) -> None:
        super().__init__()
        self.model, self.stage, self.cfg, self.table = model, stage, cfg, table
        self.features, self.maps, self.gt_tokens, self.heads = features, maps, gt_tokens, heads
        self.parts: dict[str, float] = {}

    def forward(self, idx: torch.Tensor) -> torch.Tensor:
        """The stage's loss on the samples `idx`."""
        model, table = self.model, self.table
        device = next(model.parameters()).device
        if self.stage == "tokenizer":
            return tokenizer_loss(model, table.bev()[idx].to(device))
        if self.stage == "frame":
            size = model.config.frame.frame_size_px
            frames = torch.from_numpy(resize_frames(table.frames(idx), size)).to(device)
            views = torch.from_numpy(table.views(idx)).to(device)
            loss, parts = pretrain_loss(model.frame_encoder, self.heads, frames, views)
            self.parts = {f"frame_{k}": v.item() for k, v in parts.items() if k != "total"}
            return loss
        if self.stage == "map":
            ctx = self.features.context(model, table, idx, device)
            targets = self.gt_tokens[idx].to(device)
            g = torch.Generator().manual_seed(int(idx.sum()))
            loss, self.parts = map_loss(
                model, ctx, targets, table.bev()[idx].to(device), self.cfg, g, self.heads
            )
            return loss
        tokens = None
        with torch.no_grad():
            ctx = self.features.context(model, table, idx, device)
            all_gt = self.cfg.variant == "map" and self.cfg.policy_gt_share >= 1  # no map cache
            if self.cfg.variant == "gt-maps" or all_gt:
                tokens = self.gt_tokens[idx].to(device)
            elif self.cfg.variant == "map":
                tokens = self.maps[idx].to(device)
                if (tokens < 0).any():  # generated_maps caches only the rows drawn
                    raise RuntimeError("a policy batch drew a sample whose map is not cached")
                if self.cfg.policy_gt_share > 0:
                    g = torch.Generator().manual_seed(int(idx.sum()))
                    gt = torch.rand(len(idx), generator=g) < self.cfg.policy_gt_share
                    tokens = torch.where(
                        gt.to(device)[:, None], self.gt_tokens[idx].to(device), tokens
                    )
        return policy_loss(model, ctx, table.labels[idx], tokens)
