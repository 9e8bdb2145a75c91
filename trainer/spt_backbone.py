"""Stage 1's two losses for a transformers backbone (the janus model), on its own interfaces.

Paper, "Supervised Pre-training": L_Map = -sum_t log p(y_t | y_<t, O_t, o_t, I) over the GT
map's tokens (here Janus's VQ ids of the GT BEV image), and L_Action = -log pi(a* | O_t,
o_t, M_t, I) over the expert chunk written in the authors' text format
(`format_text_actions`), the policy reading the GT map. Both are the teacher-forced
log-probs the GRPO update uses too, so what SPT trains is what RFT later scores.
The compact model keeps its own stages (`spt_stage`); these losses read nothing of it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from mapdream.backbones.nvila.text_actions import format_text_actions


@dataclass
class BackboneSample:
    """One supervised state: the frames so far (the last is o_t), I, the GT map, a*; and,
    where a trainer keeps them, the frozen VQ model's ids of its frames and of its GT map
    (they never change while the VQ model is frozen, so need not be recomputed)."""

    frames: list[np.ndarray]  # uint8 RGB (H, W, 3), oldest first, at least one
    instruction: str
    gt_bev: np.ndarray  # uint8 (S, S, 3), the map module's size
    expert: Sequence[int]  # the expert's next actions (habitat ids)
    frame_ids: torch.Tensor | None = None  # (len(frames), 36) long: the frames' VQ ids
    map_ids: torch.Tensor | None = None  # (36,) long: the GT map's VQ ids


@dataclass
class _Row:
    instruction: str
    instr_ids: torch.Tensor
    instr_mask: torch.Tensor


def _entries(model, samples: list[BackboneSample]) -> list[list]:
    """Each sample's frame entries as `model.encode_frames` makes them; where every sample
    has its `frame_ids`, only the policy's features (differentiable) are computed, for all
    the batch's frames in one pass of the vision tower."""
    if any(s.frame_ids is None for s in samples):
        return [model.encode_frames(list(s.frames))[0] for s in samples]
    from mapdream.backbones.janus.model import JanusFrame
    from mapdream.backbones.janus.modeling import centre_crops

    for s in samples:
        if len(s.frame_ids) != len(s.frames):
            raise ValueError(f"{len(s.frame_ids)} frame ids for {len(s.frames)} frames")
    frames = [f for s in samples for f in s.frames]
    crops = torch.from_numpy(centre_crops(frames, model.config.policy.image_size))
    feats = model.policy.net.encode_frames(crops)
    out, k = [], 0
    for s in samples:
        out.append([JanusFrame(i, feats[k + j]) for j, i in enumerate(s.frame_ids)])
        k += len(s.frames)
    return out


def context(model, samples: list[BackboneSample]):
    """The model's context of a batch of samples, built as the step builds it (the
    policy's frame features keep their gradients)."""
    if any(not s.frames for s in samples):
        raise ValueError("a sample needs at least its current frame")
    rows, currents, histories = [], [], []
    for s, entries in zip(samples, _entries(model, samples), strict=True):
        ids, mask = model.encode_instruction(s.instruction)
        rows.append(_Row(s.instruction, ids, mask))
        currents.append(entries[-1])
        histories.append(list(entries[:-1]))
    return model.build_context(rows, currents, histories, None)


def spt_losses(
    model, samples: list[BackboneSample], parts: Sequence[str] = ("map", "action")
) -> dict[str, torch.Tensor]:
    """{"map": L_Map, "action": L_Action, "total": their sum}, each a mean per token; only
    the losses named in `parts` are computed (and summed)."""
    unknown = set(parts) - {"map", "action"}
    if unknown or not parts:
        raise ValueError(f"parts must be some of ('map', 'action'), got {tuple(parts)}")
    ctx = context(model, samples)
    gt = torch.from_numpy(np.stack([s.gt_bev for s in samples]))
    out: dict[str, torch.Tensor] = {}
    if "map" in parts:
        if all(s.map_ids is not None for s in samples):
            map_ids = torch.stack([s.map_ids for s in samples])
        else:
            with torch.no_grad():  # Janus's VQ model is frozen: the GT map's ids are labels
                map_ids = model.bev_tokenizer.encode(gt)
        out["map"] = -model.map_module.logprobs(ctx, map_ids, 1.0).mean()
    if "action" in parts:
        tok = model.policy_tokenizer
        answers = [tok.encode_answer(format_text_actions(s.expert)) for s in samples]
        width = max(len(a) for a in answers)
        tokens = torch.tensor([a + [tok.pad_id] * (width - len(a)) for a in answers])
        lengths = torch.tensor([len(a) for a in answers], dtype=torch.float32)
        logp = model.policy.logprobs(ctx, gt, tokens, 1.0)  # (B, T), 0 after each answer's end
        out["action"] = -(logp.sum(1) / lengths.to(logp.device)).mean()
    out["total"] = sum(out.values())
    return out
