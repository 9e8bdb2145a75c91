"""Dense pretraining heads of the frame encoder: shapes, targets, loss, accuracy, input checks."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from mapdream.model.config import FrameEncoderConfig
from mapdream.model.frame_encoder import FrameEncoder
from mapdream.model.frame_pretrain import (
    N_CLASSES,
    TARGETS,
    FrameTargetConfig,
    FrameTargetHeads,
    foreground,
    pixel_accuracy,
    predict,
    pretrain_loss,
    view_classes,
)
from mapdream.sim.bev_codes import OBSERVED_BLOCKED, OBSERVED_FREE, UNOBSERVED

TINY = FrameEncoderConfig(channels=(8, 8, 16, 16))


def _batch(n: int = 4, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Random frames and structured view targets (8 px blocks, codes of every channel)."""
    g = torch.Generator().manual_seed(seed)
    frames = torch.randint(0, 256, (n, 96, 96, 3), generator=g, dtype=torch.uint8)
    codes = torch.tensor([OBSERVED_BLOCKED, UNOBSERVED, OBSERVED_FREE], dtype=torch.uint8)
    occ = codes[torch.randint(0, 3, (n, 12, 12), generator=g)]
    cat = torch.randint(0, N_CLASSES["category"], (n, 12, 12), generator=g, dtype=torch.uint8)
    room = torch.randint(0, N_CLASSES["room"], (n, 12, 12), generator=g, dtype=torch.uint8)
    view = torch.stack([occ, cat, room], -1).repeat_interleave(8, 1).repeat_interleave(8, 2)
    return frames, view


def _models(seed: int = 0) -> tuple[FrameEncoder, FrameTargetHeads]:
    torch.manual_seed(seed)
    encoder = FrameEncoder(TINY, 16)
    return encoder, FrameTargetHeads.for_encoder(encoder, FrameTargetConfig(hidden=16))


def test_shapes_of_logits_targets_and_loss():
    encoder, heads = _models()
    frames, view = _batch(3)
    logits, targets = predict(encoder, heads, frames, view)
    for t in TARGETS:
        assert logits[t].shape == (3, N_CLASSES[t], 24, 24)
        assert targets[t].shape == (3, 24, 24) and targets[t].dtype == torch.long
    loss, parts = pretrain_loss(encoder, heads, frames, view)
    assert set(parts) == {*TARGETS, "total"} and loss.ndim == 0
    assert torch.allclose(loss, sum(parts[t] for t in TARGETS))
    assert (
        heads.grid(6) == 24
        and FrameTargetHeads(16, FrameTargetConfig(upsample_stages=1)).grid(6) == 12
    )


def test_targets_are_the_codes_pooled_by_their_mode():
    view = torch.zeros(1, 8, 8, 3, dtype=torch.uint8)
    view[..., 0] = UNOBSERVED
    view[0, :4, :4, 0] = OBSERVED_FREE  # top-left 4x4 block: free
    view[0, :1, :4, 0] = OBSERVED_BLOCKED  # ... with a wall on 4 of its 16 pixels
    view[0, 4:, 4:, 1] = 5  # bottom-right block: category 5 on 8 of 16, none on the rest
    view[0, 4:6, 4:, 1] = 0
    view[0, 4:, :4, 2] = 3
    got = view_classes(view, 2)
    assert got["occupancy"].tolist() == [[[2, 1], [1, 1]]]
    assert got["category"].tolist() == [[[0, 0], [0, 0]]]  # a tie goes to the lower id
    assert got["room"].tolist() == [[[0, 0], [3, 0]]]


def test_loss_decreases_on_a_fixed_batch():
    encoder, heads = _models()
    frames, view = _batch(4)
    opt = torch.optim.Adam([*encoder.parameters(), *heads.parameters()], lr=1e-2)
    first = None
    for _ in range(25):
        loss, _ = pretrain_loss(encoder, heads, frames, view)
        first = loss.item() if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    # chance is log 3 + log 19 + log 9 = 6.2 nats: below it, the batch is being fitted
    assert loss.item() < min(first, 6.2) - 0.5, (first, loss.item())
    assert encoder.stages[0].down.weight.grad is not None  # the trunk itself learns


def test_accuracy_of_a_perfect_prediction_is_one():
    _, view = _batch(2)
    targets = view_classes(view, 24)
    logits = {t: F.one_hot(targets[t], N_CLASSES[t]).permute(0, 3, 1, 2).float() for t in TARGETS}
    acc = pixel_accuracy(logits, targets)
    assert acc == {k: 1.0 for t in TARGETS for k in (t, f"{t}_fg")}
    wrong = {t: -v for t, v in logits.items()}
    assert all(v == 0.0 for v in pixel_accuracy(wrong, targets).values())


def test_mismatched_inputs_raise_value_error():
    encoder, heads = _models()
    frames, view = _batch(2)
    with pytest.raises(ValueError, match="2 targets for 1 frames"):
        pretrain_loss(encoder, heads, frames[:1], view)
    with pytest.raises(ValueError, match="not a multiple"):
        pretrain_loss(encoder, heads, frames, view[:, :90, :90])
    with pytest.raises(ValueError, match="uint8"):
        pretrain_loss(encoder, heads, frames, view.float())
    with pytest.raises(ValueError, match="frames"):
        pretrain_loss(encoder, heads, frames[:, :64, :64], view)
    bad = view.clone()
    bad[0, 0, 0, 0] = 7  # not an occupancy code
    with pytest.raises(ValueError, match="occupancy channel"):
        pretrain_loss(encoder, heads, frames, bad)
    bad = view.clone()
    bad[0, 0, 0, 2] = N_CLASSES["room"]
    with pytest.raises(ValueError, match="room channel"):
        view_classes(bad, 24)
    logits, targets = predict(encoder, heads, frames, view)
    with pytest.raises(ValueError, match="do not match"):
        pixel_accuracy(logits, {**targets, "room": targets["room"][:, :12]})
    with pytest.raises(ValueError, match="missing 'category'"):
        heads.loss({k: v for k, v in logits.items() if k != "category"}, targets)
    with pytest.raises(ValueError, match="feat"):
        heads(torch.zeros(2, 8, 6, 6))


def test_foreground_weight_reweights_the_cells_with_something_there():
    _, view = _batch(2)
    targets = view_classes(view, 24)
    g = torch.Generator().manual_seed(1)
    logits = {t: torch.randn(2, N_CLASSES[t], 24, 24, generator=g) for t in TARGETS}
    plain = FrameTargetHeads(16, FrameTargetConfig(foreground_weight=1.0)).loss(logits, targets)
    weighted = FrameTargetHeads(16, FrameTargetConfig(foreground_weight=4.0)).loss(logits, targets)
    for t in TARGETS:
        ce = F.cross_entropy(logits[t], targets[t], reduction="none")
        assert torch.allclose(plain[t], ce.mean())
        w = 1.0 + 3.0 * foreground(t, targets[t])
        assert torch.allclose(weighted[t], (ce * w).sum() / w.sum())
    with pytest.raises(ValueError, match="foreground_weight > 0"):
        FrameTargetConfig(foreground_weight=0.0)
