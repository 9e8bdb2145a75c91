"""How well a stop gate tells the states within reach of the goal: its validation scores.

`reach_scores`: the AUC of reach probabilities against near/far labels and the shares of
far states vetoed and near states let through at a threshold (the probe scores its gates
with it too). `validate`: a room gate on held-out states, as a reach gate (all of them,
and their DAgger states) and by its room types (`room_accuracy`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from mapdream.model.mapdream_model import MapDreamModel
from mapdream.model.stop_gate import StopGate

if TYPE_CHECKING:
    from mapdream_trainer.stop_gate import StopGateConfig


def reach_scores(reach: torch.Tensor, near: torch.Tensor, threshold: float) -> dict[str, float]:
    """How well reach probabilities (N,) tell near states (N,) bool: the AUC (ties count half),
    the shares of far states vetoed and of near states let through at `threshold`."""
    if near.all() or not near.any():
        raise ValueError("scoring the gate needs both near and far states")
    ranks = torch.from_numpy(_average_ranks(reach.double().numpy()))
    n_near = int(near.sum())
    auc = (ranks[near].sum() - n_near * (n_near + 1) / 2) / (n_near * (len(near) - n_near))
    allowed = reach >= threshold
    return {
        "auc": float(auc),
        "far_vetoed": float((~allowed[~near]).double().mean()),
        "near_allowed": float(allowed[near].double().mean()),
        "near_share": float(near.double().mean()),
    }


def _average_ranks(x: np.ndarray) -> np.ndarray:
    """1-based ranks of x, ties given their mean rank."""
    order = np.argsort(x, kind="stable")
    ranks = np.empty(len(x))
    ranks[order] = np.arange(1, len(x) + 1)
    values, inverse = np.unique(x, return_inverse=True)
    sums = np.bincount(inverse, weights=ranks, minlength=len(values))
    return (sums / np.bincount(inverse, minlength=len(values)))[inverse]


@torch.no_grad()
def room_logits(
    gate: StopGate, model: MapDreamModel, table, features, rows: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """A room gate's `StopGate.room_logits` at `rows` (here, the goal's), in eval mode."""
    was = gate.training
    gate.eval()
    parts = [gate.room_logits(features.context(model, table, c, "cpu")) for c in rows.split(256)]
    gate.train(was)
    here, goal = zip(*parts, strict=True)
    return torch.cat(here), torch.cat(goal)


def validate(
    gate: StopGate,
    model: MapDreamModel,
    table,
    features,
    near: torch.Tensor,
    rooms: torch.Tensor,
    rows: torch.Tensor,
    cfg: StopGateConfig,
) -> dict:
    """A room gate's scores on up to `val_states` of the held-out `rows`: as a reach gate
    against `near`, on all of them ("val") and their DAgger states ("val_dagger"; a set
    that is all near or all far is left out), and the accuracy of both room types against
    `rooms` ("room_accuracy")."""
    if len(rows) == 0:
        return {}
    pick = torch.randperm(len(rows), generator=torch.Generator().manual_seed(cfg.seed))
    rows = rows[pick[: cfg.val_states]]
    here, goal = room_logits(gate, model, table, features, rows)
    reach = StopGate.reach(here, goal, None)
    dagger = torch.tensor([table.kinds[int(table.rollout[i])] == "dagger" for i in rows])
    out = {}
    for name, keep in (("val", torch.ones_like(dagger)), ("val_dagger", dagger)):
        labels = near[rows][keep]
        if labels.any() and not labels.all():
            out[name] = reach_scores(reach[keep], labels, cfg.threshold) | {
                "states": int(keep.sum())
            }
    out["room_accuracy"] = room_accuracy(here, goal, rooms[rows])
    return out


def room_accuracy(here: torch.Tensor, goal: torch.Tensor, labels: torch.Tensor) -> dict[str, float]:
    """How often a room gate's most likely room types (`here`, `goal`: its logits, (N, K))
    are right against `labels` (N, 2): where the agent stands ("here"), where the goal lies
    ("goal"), and whether the two match ("match", the room match at 0.5 against the labels')."""
    same = labels[:, 0] == labels[:, 1]
    return {
        "here": float((here.argmax(-1) == labels[:, 0]).double().mean()),
        "goal": float((goal.argmax(-1) == labels[:, 1]).double().mean()),
        "match": float(((StopGate.match(here, goal) >= 0.5) == same).double().mean()),
        "match_share": float(same.double().mean()),
    }
