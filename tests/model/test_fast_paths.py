"""The step's fast paths (issue 42) compute what the plain forward computes.

`Transformer.last_hidden` / `write_cache` skip the last layer's work for positions nobody
reads, `decode_step` is one generated token in fewer operators, `gelu_tanh` is the MLP's
GELU in a faster form, and `pack_history` packs O_t in one copy: each is checked against
the plain computation, on a small seeded transformer.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from mapdream.model.config import TransformerConfig
from mapdream.model.context import history_slots, pack_history
from mapdream.model.transformer import KVCache, Transformer, gelu_tanh

CFG = TransformerConfig(d_model=32, n_layers=3, n_heads=4, max_len=40)


@pytest.fixture
def net() -> Transformer:
    torch.manual_seed(0)
    return Transformer(CFG).eval()


def _chunk(b: int, t: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(b, t, CFG.d_model, generator=g)
    mask = torch.rand(b, t, generator=g) > 0.3
    mask[:, -1] = True  # the last position (BOS) is real, as every caller's is
    return x, mask


def _cache_after_start(net: Transformer, b: int) -> KVCache:
    """A cache holding a padded 5-token start (an instruction's prompt cache)."""
    x, mask = _chunk(b, 5, seed=1)
    cache = KVCache.empty(CFG, b, x.device, x.dtype, 30)
    net(x, mask, cache)
    return cache


def _copy(cache: KVCache) -> KVCache:
    return KVCache(cache.k.clone(), cache.v.clone(), cache.key_mask.clone(), cache.length)


@torch.no_grad()
def test_last_hidden_is_the_forward_last_position(net: Transformer) -> None:
    x, mask = _chunk(3, 9, seed=2)
    torch.testing.assert_close(net.last_hidden(x, mask), net(x, mask)[:, -1])
    plain, fast = _cache_after_start(net, 3), None
    fast = _copy(plain)
    want = net(x, mask, plain)[:, -1]
    torch.testing.assert_close(net.last_hidden(x, mask, fast), want)
    assert fast.length == plain.length == 14
    torch.testing.assert_close(fast.k[:, :, :, :14], plain.k[:, :, :, :14])
    torch.testing.assert_close(fast.v[:, :, :, :14], plain.v[:, :, :, :14])
    assert torch.equal(fast.key_mask, plain.key_mask)


@torch.no_grad()
def test_write_cache_writes_what_forward_writes(net: Transformer) -> None:
    x, mask = _chunk(2, 7, seed=3)
    plain = KVCache.empty(CFG, 2, x.device, x.dtype, 10)
    fast = KVCache.empty(CFG, 2, x.device, x.dtype, 10)
    net(x, mask, plain)
    assert net.write_cache(x, mask, fast) is None
    assert fast.length == 7
    torch.testing.assert_close(fast.k[:, :, :, :7], plain.k[:, :, :, :7])
    torch.testing.assert_close(fast.v[:, :, :, :7], plain.v[:, :, :, :7])
    prefix = net.prefix_kv(x, mask)
    torch.testing.assert_close(prefix.k, plain.k[:, :, :, :7])


@torch.no_grad()
def test_decode_steps_match_forward_token_by_token(net: Transformer) -> None:
    plain = _cache_after_start(net, 4)
    fast = _copy(plain)
    fast.mark_real(6)
    ones = torch.ones(4, 1, dtype=torch.bool)
    g = torch.Generator().manual_seed(4)
    for _ in range(6):
        tok = torch.randn(4, 1, CFG.d_model, generator=g)
        torch.testing.assert_close(net.decode_step(tok, fast), net(tok, ones, plain)[:, -1])
    assert fast.length == plain.length == 11
    torch.testing.assert_close(fast.k[:, :, :, :11], plain.k[:, :, :, :11])
    assert torch.equal(fast.key_mask[:, :11], plain.key_mask[:, :11])


@torch.no_grad()
def test_decode_step_needs_marked_positions(net: Transformer) -> None:
    cache = _cache_after_start(net, 2)
    tok = torch.zeros(2, 1, CFG.d_model)
    with pytest.raises(ValueError, match="mark it real first"):
        net.decode_step(tok, cache)
    cache.mark_real(1)
    net.decode_step(tok, cache)
    with pytest.raises(ValueError, match="mark it real first"):  # only one was marked
        net.decode_step(tok, cache)
    with pytest.raises(ValueError, match="exceed the cache's 30"):
        cache.mark_real(25)


@torch.no_grad()
def test_a_chunk_after_mark_real_invalidates_its_mask(net: Transformer) -> None:
    cache = _cache_after_start(net, 2)
    cache.mark_real(3)
    x, mask = _chunk(2, 2, seed=5)
    net(x, mask, cache)  # a chunk with padding, written over the marked positions
    with pytest.raises(ValueError, match="mark it real first"):
        net.decode_step(torch.zeros(2, 1, CFG.d_model), cache)


def test_gelu_tanh_is_the_tanh_gelu() -> None:
    x = torch.randn(64, 768, generator=torch.Generator().manual_seed(6)) * 3
    with torch.no_grad():
        torch.testing.assert_close(gelu_tanh(x), F.gelu(x, approximate="tanh"), atol=1e-6, rtol=0)
    small = x[:2]  # below the size where the faster form pays: the fused kernel itself
    assert torch.equal(gelu_tanh(small), F.gelu(small, approximate="tanh"))
    w = x.clone().requires_grad_()  # with gradients: autograd's own GELU, exactly
    y = gelu_tanh(w)
    assert torch.equal(y, F.gelu(w, approximate="tanh"))
    y.sum().backward()
    assert w.grad is not None and torch.isfinite(w.grad).all()


def _pack_reference(histories: list[list[torch.Tensor]], n_slots: int, per: int, dim: int):
    history = torch.zeros(len(histories), n_slots * per, dim)
    mask = torch.zeros(len(histories), n_slots * per, dtype=torch.bool)
    for i, past in enumerate(histories):
        for slot, j in enumerate(history_slots(len(past), n_slots)):
            history[i, slot * per : (slot + 1) * per] = past[j]
            mask[i, slot * per : (slot + 1) * per] = True
    return history, mask


def test_pack_history_matches_slot_by_slot_packing() -> None:
    g = torch.Generator().manual_seed(7)
    histories = [[torch.randn(9, 16, generator=g) for _ in range(n)] for n in (0, 1, 5, 8, 13)]
    got = pack_history(histories, 8, 9, 16)
    want = _pack_reference(histories, 8, 9, 16)
    assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
    empty = pack_history([[], []], 8, 9, 16)
    assert not empty[1].any() and not empty[0].any()


def test_pack_history_passes_gradients_to_the_frames() -> None:
    g = torch.Generator().manual_seed(8)
    frames = [torch.randn(4, 8, generator=g, requires_grad=True) for _ in range(3)]
    history, _ = pack_history([frames, frames[:1]], 2, 4, 8)  # 2 slots: frame 1 unshown
    (history * torch.arange(history.numel()).view_as(history)).sum().backward()
    ref = [f.detach().clone().requires_grad_() for f in frames]
    want, _ = _pack_reference([ref, ref[:1]], 2, 4, 8)
    (want * torch.arange(want.numel()).view_as(want)).sum().backward()
    assert frames[1].grad is None and ref[1].grad is None
    for f, r in ((frames[0], ref[0]), (frames[2], ref[2])):
        assert f.grad is not None and r.grad is not None
        assert torch.equal(f.grad, r.grad)


def test_pack_history_refuses_frames_of_another_shape() -> None:
    with pytest.raises(RuntimeError):
        pack_history([[torch.zeros(9, 16), torch.zeros(4, 16)]], 8, 9, 16)


def test_bos_hidden_is_the_full_forward_at_bos(tokenizer) -> None:
    import numpy as np

    from mapdream.model.mapdream_model import build_model
    from mapdream.model.transformer import KVCache
    from mapdream.pipeline import new_session, step, step_context
    from tests.tiny_models import tiny_config

    model = build_model(tiny_config(tokenizer.vocab_size, stop_gate=True), tokenizer, seed=0)
    model.eval()
    rng = np.random.default_rng(9)
    sessions = [new_session(model, text) for text in ("go to the kitchen", "stop by the sofa")]
    for _ in range(3):
        step(model, sessions, [[rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)] for _ in "ab"])
    ctx = step_context(model, sessions)
    reader = model.stop_gate.reader  # a Policy: the gate reads BOS through Policy.bos_hidden
    kv = reader.instruction_kv(ctx.instr_ids, ctx.instr_mask)
    with torch.no_grad():
        for start in (None, kv):
            prefix, mask = reader.prefix(ctx, None, with_instruction=start is None)
            x = torch.cat([prefix, reader.bos.expand(len(prefix), 1, -1)], dim=1)
            mask = torch.cat([mask, mask.new_ones(len(prefix), 1)], dim=1)
            cache = None
            if start is not None:
                cache = KVCache.starting_with(reader.net.cfg, start, start.k.shape[3] + x.shape[1])
            want = reader.net(x, mask, cache)[:, -1]  # every layer over every position
            torch.testing.assert_close(reader.bos_hidden(ctx, None, start), want)
    hidden = model.stop_gate.reader.bos_hidden(ctx, None)  # the gate's trainer backpropagates it
    hidden.sum().backward()
    assert reader.net.blocks[-1].attn.qkv.weight.grad is not None
