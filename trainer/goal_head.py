"""An auxiliary target for the map stage that only the instruction can explain.

The probe found the map module ignoring the instruction even on its training episodes
(swapping it changes the GT map's NLL by +0.04 nats): what the instruction decides in a map
(which way the goal lies, which objects are landmarks) is a small part of the 36 codes'
cross-entropy, so the trunk learns the visual part first and stops there. This head reads
the map module's hidden state at BOS, which has seen (I, O_t, o_t) and no map token, and
regresses the goal direction that the GT map's distance channel gives (the probe's
definition): a dense, direct gradient from "where does the instruction lead" into the
instruction and frame tokens. It is a training aid: the checkpoint does not keep it (the
run keeps it beside, for `probe --goal-head`).

`soft_goal_direction` is the probe's goal direction made differentiable, so that a loss can
ask the generated map itself for it (`spt --map-goal-weight`).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file
from torch import nn

from mapdream.sim.bev import BEVSpec
from mapdream_trainer.probe_metrics import GOAL_RADIUS_M, goal_direction_deg

SOFT_GOAL_TEMPERATURE = 0.01  # in units of the distance plane's 0..1 range: 0.25 m of it


class GoalHead(nn.Module):
    """Hidden state (B, d_model) -> goal direction as a 2-vector (right, ahead)."""

    def __init__(self, d_model: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(d_model, d_model), nn.GELU(), nn.Linear(d_model, 2))

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.net(h)

    def degrees(self, h: torch.Tensor) -> torch.Tensor:
        """The predicted goal direction in degrees from straight ahead (+ right), (B,)."""
        right, ahead = self(h).unbind(-1)
        return torch.rad2deg(torch.atan2(right, ahead))


def load_goal_head(path: Path, d_model: int) -> GoalHead:
    """The head `spt` wrote beside a run's checkpoint (goal_head.safetensors), checked
    against the map module's width."""
    if not Path(path).is_file():
        raise FileNotFoundError(
            f"--goal-head: no file {path} (a map stage with --goal-loss-weight writes one)"
        )
    head = GoalHead(d_model)
    try:
        head.load_state_dict(load_file(path))
    except RuntimeError as err:
        first = str(err).splitlines()[0]
        raise ValueError(
            f"--goal-head {path}: not a goal head of this map module: {first}"
        ) from None
    return head.eval()


def goal_targets(bev: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit (right, ahead) vectors of the GT maps' goal direction (B, 2), and which maps have
    one (B,) bool (none where no traversable pixel lies near the agent)."""
    m_per_px = BEVSpec(size_px=bev.shape[1]).m_per_px
    distance = bev[..., 1].cpu().numpy()
    out = np.zeros((len(distance), 2), np.float32)
    valid = np.zeros(len(distance), bool)
    for i, d in enumerate(distance):
        deg = goal_direction_deg(d, m_per_px)
        if deg is not None:
            a = math.radians(deg)
            out[i], valid[i] = (math.sin(a), math.cos(a)), True
    return torch.from_numpy(out).to(bev.device), torch.from_numpy(valid).to(bev.device)


def goal_loss(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean 1 - cos(angle between prediction and target) over the maps with a target."""
    if not valid.any():
        return pred.sum() * 0
    cos = F.cosine_similarity(pred[valid], target[valid], dim=-1)
    return (1 - cos).mean()


def goal_hits(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> float:
    """Share of the maps with a target whose predicted direction is within 45 deg."""
    if not valid.any():
        return float("nan")
    cos = F.cosine_similarity(pred[valid], target[valid], dim=-1)
    return float((cos >= math.cos(math.radians(45))).float().mean())


def soft_goal_direction(distance: torch.Tensor, traversable: torch.Tensor) -> torch.Tensor:
    """The goal direction that a distance plane draws, differentiably: (B, S, S) values in
    0..1 (higher = nearer the goal) and where the agent can stand -> (B, 2) (right, ahead).

    The probe's direction (`goal_direction_deg`) is the centroid of the brightest
    traversable pixels within GOAL_RADIUS_M of the agent (image centre, facing up); this
    is its soft version, the centroid under a softmax of those pixels' values.
    """
    s = distance.shape[-1]
    centre = torch.arange(s, device=distance.device) + 0.5 - s / 2
    right, ahead = centre[None, :].expand(s, s), -centre[:, None].expand(s, s)
    m_per_px = BEVSpec(size_px=s).m_per_px
    near = torch.hypot(right, ahead) * m_per_px <= GOAL_RADIUS_M
    logits = (distance / SOFT_GOAL_TEMPERATURE).masked_fill(~(near & traversable), -1e9)
    w = logits.flatten(1).softmax(-1).view_as(distance)
    return torch.stack([(w * right).sum((1, 2)), (w * ahead).sum((1, 2))], -1)
