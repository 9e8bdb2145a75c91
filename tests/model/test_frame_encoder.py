"""The frame encoder: token shapes, batch independence, gradients, input checks."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mapdream.model.config import FrameEncoderConfig
from mapdream.model.frame_encoder import FrameEncoder, resize_frames

D_MODEL = 48


def frames(batch: int, size: int = 96, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (batch, size, size, 3), generator=g, dtype=torch.uint8)


@pytest.fixture(scope="module")
def encoder() -> FrameEncoder:
    torch.manual_seed(0)
    return FrameEncoder(FrameEncoderConfig(), D_MODEL).eval()


def test_shapes(encoder):
    current, history = encoder(frames(5))
    assert current.shape == (5, 36, D_MODEL) and history.shape == (5, 9, D_MODEL)
    assert encoder.n_current_tokens == 36 and encoder.n_history_tokens == 9
    torch.manual_seed(0)
    cfg = FrameEncoderConfig(
        frame_size_px=64, channels=(8, 8, 16, 16), current_grid=4, history_grid=1
    )
    current, history = FrameEncoder(cfg, 32)(frames(2, 64))
    assert current.shape == (2, 16, 32) and history.shape == (2, 1, 32)


def test_position_embeddings_differ_per_cell(encoder):
    flat = torch.full((1, 96, 96, 3), 128, dtype=torch.uint8)  # every cell sees the same
    current, _ = encoder(flat)
    assert torch.cdist(current[0], current[0]).add(torch.eye(36)).min() > 1e-3


def test_batch_one_equals_batch_n(encoder):
    x = frames(6, seed=1)
    with torch.no_grad():
        current, history = encoder(x)
        for i in range(6):
            c1, h1 = encoder(x[i : i + 1])
            torch.testing.assert_close(c1[0], current[i], atol=1e-5, rtol=0)
            torch.testing.assert_close(h1[0], history[i], atol=1e-5, rtol=0)


def test_gradient_reaches_every_parameter():
    torch.manual_seed(0)
    enc = FrameEncoder(FrameEncoderConfig(), D_MODEL)
    current, history = enc(frames(2))
    (current.square().mean() + history.square().mean()).backward()
    for name, p in enc.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def test_bad_input_raises(encoder):
    good = frames(1)
    bad = {
        "dtype": good.float(),
        "shape": good.permute(0, 3, 1, 2).contiguous(),
        "size": frames(1, 64),
        "channels": good[..., :1],
        "ndim": good[0],
        "empty": good[:0],
    }
    for x in bad.values():
        with pytest.raises(ValueError, match="frames"):
            encoder(x)
    with pytest.raises(ValueError, match="torch.Tensor"):
        encoder(good.numpy())


def test_bad_config_raises():
    with pytest.raises(ValueError, match="channels"):
        FrameEncoder(FrameEncoderConfig(channels=(8, 16)), 16)
    with pytest.raises(ValueError, match="multiple of 16"):
        FrameEncoder(FrameEncoderConfig(frame_size_px=100), 16)
    with pytest.raises(ValueError, match="current_grid"):
        FrameEncoder(FrameEncoderConfig(current_grid=7), 16)


def test_resize_frames():
    rgb = np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    out = resize_frames(rgb, 96)
    assert out.shape == (1, 96, 96, 3) and out.dtype == np.uint8
    batch = resize_frames(np.stack([rgb, rgb]), 32)
    assert batch.shape == (2, 32, 32, 3) and np.array_equal(batch[0], batch[1])
    same = np.zeros((2, 96, 96, 3), np.uint8)
    assert np.array_equal(resize_frames(same, 96), same)
    with pytest.raises(ValueError, match="uint8"):
        resize_frames(rgb.astype(np.float32), 96)
    with pytest.raises(ValueError, match="uint8"):
        resize_frames(rgb[..., :2], 96)
