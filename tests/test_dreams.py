"""Acting on several dreamed maps (config.map_samples): the mixture decoding, its noise,
and the step that serves it."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mapdream.model.decoding import SamplingConfig, gumbel_noise
from mapdream.model.mapdream_model import build_model
from mapdream.pipeline import new_session, step, step_context
from tests.tiny_models import tiny_config


def _frames(n: int, seed: int, size: int = 48) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for _ in range(n)]


@pytest.fixture()
def dreaming(tokenizer):
    """A tiny model that acts on 4 maps dreamed at temperature 1."""
    cfg = tiny_config(tokenizer.vocab_size, map_samples=4, map_temperature=1.0)
    return build_model(cfg, tokenizer, seed=0).eval()


def _context(model, seed: int = 0):
    s = new_session(model, "walk past the blue sofa")
    step(model, [s], [_frames(2, seed)])
    return step_context(model, [s])


def test_gumbel_noise_samples_the_distribution():
    p = torch.tensor([0.5, 0.3, 0.15, 0.05])
    noise = gumbel_noise((20000, 4), torch.Generator().manual_seed(0))
    freq = torch.bincount((p.log() + noise).argmax(-1), minlength=4).float() / 20000
    assert torch.allclose(freq, p, atol=0.015)


def test_a_group_of_identical_rows_decodes_as_one_row(tiny_model):
    ctx = _context(tiny_model)
    codes = tiny_model.bev_tokenizer.embed_codes(torch.arange(36)[None] % 64)
    one = tiny_model.policy.generate(ctx, codes)
    group = tiny_model.policy.generate(ctx, codes.expand(3, -1, -1), group=3)
    assert torch.equal(one.tokens, group.tokens)
    torch.testing.assert_close(one.logprobs, group.logprobs, atol=1e-5, rtol=0)


def test_each_token_is_chosen_from_the_mean_of_the_groups_distributions(tiny_model):
    ctx = _context(tiny_model)
    maps = torch.stack([torch.arange(36) % 64, (torch.arange(36) * 7 + 3) % 64])
    codes = tiny_model.bev_tokenizer.embed_codes(maps)
    pair = ctx.select(torch.zeros(2, dtype=torch.long))
    mixed = tiny_model.policy.generate(ctx, codes, group=2)
    # each map's own probability of the chosen chunk, token by token, then their mean
    each = tiny_model.policy.logprobs(pair, codes, mixed.tokens.expand(2, -1))
    first = math.log(each[:, 0].detach().exp().mean())
    assert mixed.tokens.shape == (1, tiny_model.config.chunk_actions + 1)
    assert mixed.logprobs[0, 0].item() == pytest.approx(first, abs=1e-5)
    with pytest.raises(ValueError, match="group"):
        tiny_model.policy.generate(ctx, codes, group=0)


def test_at_a_temperature_near_zero_the_dreams_are_the_greedy_map(tiny_model, tokenizer):
    cfg = tiny_config(tokenizer.vocab_size, map_samples=3, map_temperature=1e-6)
    cold = build_model(cfg, tokenizer, seed=0).eval()
    frames = _frames(2, 3)
    greedy = step(tiny_model, [new_session(tiny_model, "go to the kitchen")], [frames])[0]
    dreamt = step(cold, [new_session(cold, "go to the kitchen")], [frames])[0]
    assert np.array_equal(greedy.bev_tokens, dreamt.bev_tokens)
    assert np.array_equal(greedy.bev, dreamt.bev)  # the mean of 3 equal maps
    assert greedy.action_tokens == dreamt.action_tokens


def test_a_sessions_dreams_depend_on_its_seed_not_on_its_batch(dreaming):
    texts = ["walk past the blue sofa", "exit the bedroom and turn left"]
    frames = [_frames(2, 10), _frames(1, 11)]
    alone = [
        step(dreaming, [new_session(dreaming, t, seed=i)], [f])[0]
        for i, (t, f) in enumerate(zip(texts, frames, strict=True))
    ]
    sessions = [new_session(dreaming, t, seed=i) for i, t in enumerate(texts)]
    together = step(dreaming, sessions, frames)
    for a, b in zip(alone, together, strict=True):
        assert np.array_equal(a.bev_tokens, b.bev_tokens) and np.array_equal(a.bev, b.bev)
        assert a.action_tokens == b.action_tokens
    other = step(dreaming, [new_session(dreaming, texts[0], seed=7)], [frames[0]])[0]
    assert not np.array_equal(other.bev_tokens, alone[0].bev_tokens)


def test_the_served_map_is_the_mean_of_the_dreams(dreaming):
    r = step(dreaming, [new_session(dreaming, "go to the kitchen")], [_frames(1, 5)])[0]
    first = dreaming.bev_tokenizer.decode(torch.from_numpy(r.bev_tokens)[None])[0].numpy()
    assert r.bev.shape == first.shape and r.bev.dtype == np.uint8
    assert r.bev_tokens.shape == (dreaming.config.bev.n_tokens,)
    assert r.map_logprobs.shape == r.bev_tokens.shape
    assert not np.array_equal(r.bev, first)  # 4 untrained dreams at temperature 1 differ


def test_the_gt_map_override_dreams_nothing(dreaming):
    tokens = torch.zeros(1, dreaming.config.bev.n_tokens, dtype=torch.long)
    s = new_session(dreaming, "go to the kitchen")
    r = step(dreaming, [s], [_frames(1, 6)], map_tokens_override=tokens)[0]
    assert (r.bev_tokens == 0).all() and r.map_logprobs is None


def test_bad_dream_settings_are_refused(tiny_model, tokenizer):
    with pytest.raises(ValueError, match="map_samples"):
        tiny_model.set_map_dreams(0)
    with pytest.raises(ValueError, match="map_temperature"):
        tiny_model.set_map_dreams(2, 0.0)
    guided = tiny_config(tokenizer.vocab_size, map_samples=2, map_guidance=1.0)
    with pytest.raises(ValueError, match="exclude"):
        build_model(guided, tokenizer)
    with pytest.raises(ValueError, match="gumbel"):
        ctx = _context(tiny_model)
        tiny_model.map_module.generate(ctx, SamplingConfig(), gumbel=torch.zeros(1, 36, 64))
    tiny_model.set_map_dreams(3, 0.5)
    assert (tiny_model.config.map_samples, tiny_model.config.map_temperature) == (3, 0.5)


def test_dreams_read_their_shared_prefix_once_and_come_out_the_same(dreaming):
    ctx = _context(dreaming)
    rows = torch.zeros(3, dtype=torch.long)
    noise = gumbel_noise((3, 36, 64), torch.Generator().manual_seed(1))
    hot = SamplingConfig(greedy=False)
    each = dreaming.map_module.generate(ctx.select(rows), hot, gumbel=noise)
    shared = dreaming.map_module.generate(ctx, hot, gumbel=noise, samples=3)
    assert torch.equal(each.tokens, shared.tokens)
    torch.testing.assert_close(each.logprobs, shared.logprobs, atol=1e-5, rtol=0)
