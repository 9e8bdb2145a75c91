"""BEV VQ tokenizer: token budgets, code space, gradients, overfitting, metrics, input checks."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mapdream.model.bev_tokenizer import BEVTokenizer, codebook_usage, reconstruction_metrics
from mapdream.model.config import BEVTokenizerConfig
from mapdream.sim.bev import BEVSpec
from mapdream.sim.bev_maps import episode_bev_maps
from mapdream.sim.splits import get_split, iter_split


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """One intra-op thread: tiny tensors on a shared 2-core box only lose to thread sync."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def tiny(size: int = 96, warmup: int = 10) -> BEVTokenizer:
    """A small, seeded tokenizer (same architecture, fewer channels)."""
    torch.manual_seed(0)
    cfg = BEVTokenizerConfig(
        bev_size_px=size,
        codebook_size=64,
        code_dim=8,
        channels=(16, 16, 32, 32),
        bottleneck_blocks=1,
        restart_after=5,
        vq_warmup_steps=warmup,
    )
    return BEVTokenizer(cfg)


def random_bev(b: int, size: int, seed: int = 0) -> torch.Tensor:
    """A random batch in the GT code space: uint8 (b, size, size, 3)."""
    g = torch.Generator().manual_seed(seed)
    occ = torch.tensor([0, 128, 255], dtype=torch.uint8)[
        torch.randint(0, 3, (b, size, size), generator=g)
    ]
    dist = torch.randint(0, 256, (b, size, size), generator=g).to(torch.uint8)
    lm = (torch.rand(b, size, size, generator=g) < 0.05).to(torch.uint8) * 255
    return torch.stack([occ, dist, lm], dim=-1)


@pytest.fixture(scope="module")
def real_maps() -> torch.Tensor:
    """A few GT maps along one train episode's expert path (no rendering)."""
    episode, gt = next(iter_split(get_split("train", n_scenes=1, episodes_per_scene=1)))
    maps = episode_bev_maps(episode, gt, BEVSpec(size_px=96), every=4)
    assert maps.dtype == np.uint8 and maps.shape[1:] == (96, 96, 3) and len(maps) >= 4
    pick = np.linspace(0, len(maps) - 1, 4).astype(int)  # spread along the path
    return torch.from_numpy(maps[pick])


@pytest.mark.parametrize(("size", "n_tokens"), [(96, 36), (192, 144), (384, 576)])
def test_token_budgets_and_shapes(size, n_tokens):
    model = tiny(size).eval()
    bev = random_bev(2, size)
    tokens = model.encode(bev)
    assert model.n_tokens == n_tokens
    assert tokens.shape == (2, n_tokens) and tokens.dtype == torch.long
    assert model.embed_codes(tokens).shape == (2, n_tokens, 8)
    assert model.decode(tokens).shape == (2, size, size, 3)


def test_decode_is_in_the_gt_code_space():
    model = tiny().eval()
    out = model.decode(torch.randint(0, 64, (3, 36)))
    assert out.dtype == torch.uint8
    assert set(out[..., 0].unique().tolist()) <= {0, 128, 255}
    assert set(out[..., 2].unique().tolist()) <= {0, 255}
    # distance: 0 = not traversable, else 1..255 (uint8 bounds the top)
    assert out[..., 1].min() >= 0


def test_encode_decode_round_trip_runs_and_is_deterministic():
    model = tiny().eval()
    bev = random_bev(4, 96, seed=1)
    t1, t2 = model.encode(bev), model.encode(bev)
    assert torch.equal(t1, t2)
    rec = model.decode(t1)
    m = reconstruction_metrics(rec, bev)
    assert 0.0 <= m["occupancy_accuracy"] <= 1.0 and 0.0 <= m["landmark_iou"] <= 1.0
    assert 0.0 < model.codebook_usage(t1) <= 1.0


def test_straight_through_gradients_reach_the_encoder():
    model = tiny(warmup=0).train()  # quantized from the first step
    out, tokens, _ = model(random_bev(2, 96))
    assert bool(model.quantizer.initialized) and tokens.shape == (2, 36)
    out.square().mean().backward()  # decoder output only: no commitment term
    first = model.encoder.net[0].weight.grad
    assert first is not None and torch.isfinite(first).all() and first.abs().sum() > 0
    assert not any(b.requires_grad for b in model.quantizer.buffers())  # EMA, not gradient


def test_eval_does_not_move_the_codebook():
    model = tiny().eval()
    before = model.quantizer.codebook.clone()
    model.loss(random_bev(2, 96))
    assert torch.equal(before, model.quantizer.codebook)


def test_tiny_tokenizer_overfits_a_handful_of_maps(real_maps):
    model = tiny().train()
    opt = torch.optim.Adam(model.parameters(), lr=5e-3)
    losses = []
    for _ in range(80):
        loss, parts = model.loss(real_maps)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert set(parts) >= {"occupancy", "distance", "traversable", "landmark_bce", "commit"}
    assert np.mean(losses[-5:]) < 0.4 * np.mean(losses[:3])
    model.eval()
    m = reconstruction_metrics(model.decode(model.encode(real_maps)), real_maps)
    assert m["occupancy_accuracy"] > 0.85 and m["distance_mae"] < 30


def test_metrics_perfect():
    bev = random_bev(2, 16)
    m = reconstruction_metrics(bev, bev)
    assert m["occupancy_accuracy"] == 1.0 and m["distance_mae"] == 0.0
    assert m["landmark_iou"] == 1.0 and m["traversable_accuracy"] == 1.0


def test_metrics_hand_computed():
    target = torch.zeros(1, 4, 4, 3, dtype=torch.uint8)
    target[..., 0] = 128
    target[0, 0, :, 1] = 100  # 4 traversable pixels, grey 100
    target[0, 3, 0:2, 2] = 255  # landmark on 2 pixels
    pred = target.clone()
    pred[0, 1, :, 0] = 255  # 4 of 16 occupancy pixels wrong -> 0.75
    pred[0, 0, 0, 1] = 110  # +10
    pred[0, 0, 1, 1] = 0  # predicted not traversable: error 100
    pred[0, 2, 2, 1] = 50  # target not traversable: not in the MAE
    pred[..., 2] = 0
    pred[0, 3, 1:3, 2] = 255  # landmark: overlap 1, union 3
    m = reconstruction_metrics(pred, target)
    assert m["occupancy_accuracy"] == pytest.approx(0.75)
    assert m["distance_mae"] == pytest.approx((10 + 100) / 4)
    assert m["traversable_accuracy"] == pytest.approx(14 / 16)
    assert m["landmark_iou"] == pytest.approx(1 / 3)
    assert codebook_usage(torch.tensor([[1, 1, 3]]), 4) == 0.5


def test_landmark_iou_is_one_when_both_empty():
    bev = random_bev(1, 16)
    bev[..., 2] = 0
    other = bev.clone()
    other[..., 0] = 0
    assert reconstruction_metrics(other, bev)["landmark_iou"] == 1.0


def test_bad_input_raises_clear_errors():
    model = tiny()
    bev = random_bev(1, 96)
    with pytest.raises(ValueError, match="uint8"):
        model.encode(bev.float())
    with pytest.raises(ValueError, match="96x96"):
        model.encode(random_bev(1, 64))
    with pytest.raises(ValueError, match=r"\(B, S, S, 3\)"):
        model.encode(torch.zeros(1, 96, 96, 4, dtype=torch.uint8))
    with pytest.raises(ValueError, match=r"\(B, S, S, 3\)"):
        model.encode(torch.zeros(96, 96, 3, dtype=torch.uint8))
    with pytest.raises(ValueError, match="torch.Tensor"):
        model.encode(bev.numpy())
    with pytest.raises(ValueError, match=r"\(B, 36\)"):
        model.decode(torch.zeros(1, 35, dtype=torch.long))
    with pytest.raises(ValueError, match="LongTensor"):
        model.decode(torch.zeros(1, 36, dtype=torch.int32))
    with pytest.raises(ValueError, match=r"\[0, 64\)"):
        model.decode(torch.full((1, 36), 64, dtype=torch.long))
    with pytest.raises(ValueError, match="shapes differ"):
        reconstruction_metrics(random_bev(1, 16), random_bev(2, 16))
    with pytest.raises(ValueError, match="4 stride-2 stages"):
        BEVTokenizer(BEVTokenizerConfig(channels=(8, 16, 32)))


def test_a_left_out_channel_carries_no_information():
    """Channel ablation: maps that differ only in left-out channels get the same tokens."""
    bev = random_bev(2, 96)
    other = random_bev(2, 96, seed=1)
    other[..., 0] = bev[..., 0]  # same occupancy, other distance and landmarks
    torch.manual_seed(0)
    occupancy_only = BEVTokenizer(tiny().config, ("occupancy",))
    assert torch.equal(occupancy_only.encode(bev), occupancy_only.encode(other))
    kept = occupancy_only.keep_channels(bev)
    assert torch.equal(kept[..., 0], bev[..., 0])
    assert (kept[..., 1] == 0).all() and (kept[..., 2] == 0).all()
    assert torch.isfinite(occupancy_only.loss(bev)[0])
    full = tiny()
    assert not torch.equal(full.encode(bev), full.encode(other))
    with pytest.raises(ValueError, match="map_channels"):
        BEVTokenizer(tiny().config, ("occupancy", "colour"))
    with pytest.raises(ValueError, match="map_channels"):
        BEVTokenizer(tiny().config, ())


def test_the_distance_weight_of_the_planes_loss_can_be_overridden():
    model = tiny()
    bev = random_bev(2, 96)
    out = torch.randn(2, 6, 96, 96)
    base, parts = model.planes_loss(out, bev)
    heavier, _ = model.planes_loss(out, bev, distance_weight=model.config.distance_weight + 10)
    assert parts["distance"] > 0
    assert heavier.item() == pytest.approx(base.item() + 10 * parts["distance"], rel=1e-5)
