"""The ONNX Runtime decode step against the eager one, on a tiny model (seeded weights)."""

from __future__ import annotations

import pytest
import torch

from mapdream.model.decoding import SamplingConfig, generate, gumbel_noise
from mapdream.model.transformer import KVCache
from mapdream.pipeline import stop_gate_bias
from mapdream.runtime.modules import KEEP_GRAPHS, OrtRuntime
from mapdream.runtime.ort_step import OrtConfig

SAMPLED = SamplingConfig(greedy=False, temperature=0.7)


@pytest.fixture(scope="module")
def runtime() -> OrtRuntime:
    return OrtRuntime()


def _map(model, ctx, runtime=None, **kw):
    step = {} if runtime is None else {"decode_step": runtime.decode_step(model.map_module.net)}
    with torch.inference_mode():
        return model.map_module.generate(ctx, **kw, **step)


def test_decode_step_matches_eager_token_by_token(tiny_model, runtime):
    """Padding in the middle, batch 1 and 4, caches left uninitialized (NaN) past the prefix."""
    net = tiny_model.map_module.net
    ours = runtime.decode_step(net)
    torch.manual_seed(2)
    c = net.cfg.d_model
    for b, p, n in [(1, 5, 2), (4, 17, 9)]:
        x = torch.randn(b, p, c)
        mask = torch.rand(b, p) > 0.3
        mask[:, 0] = True
        caches = []
        for _ in range(2):
            cache = KVCache.empty(net.cfg, b, x.device, x.dtype, p + n)
            cache.k.fill_(float("nan"))  # what the graph may not read as a number
            cache.v.fill_(float("nan"))
            with torch.no_grad():
                net.write_cache(x, mask, cache)
            cache.mark_real(n)
            caches.append(cache)
        eager_cache, ort_cache = caches
        for _ in range(n):
            token = torch.randn(b, 1, c)
            with torch.no_grad():
                expected = net.decode_step(token, eager_cache)
            got = ours(token, ort_cache)
            torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-5)
            assert ort_cache.length == eager_cache.length
        torch.testing.assert_close(ort_cache.k, eager_cache.k, atol=1e-5, rtol=1e-5, equal_nan=True)
        torch.testing.assert_close(ort_cache.v, eager_cache.v, atol=1e-5, rtol=1e-5, equal_nan=True)


@pytest.mark.parametrize("prompt_cache", [False, True])
def test_map_greedy_tokens_match_eager(tiny_model, tiny_ctx, runtime, prompt_cache):
    mm = tiny_model.map_module
    kv = mm.instruction_kv(tiny_ctx.instr_ids, tiny_ctx.instr_mask) if prompt_cache else None
    eager = _map(tiny_model, tiny_ctx, instruction_kv=kv)
    ours = _map(tiny_model, tiny_ctx, runtime, instruction_kv=kv)
    assert ours.tokens.shape == (3, mm.n_tokens)
    assert torch.equal(ours.tokens, eager.tokens)
    torch.testing.assert_close(ours.logprobs, eager.logprobs, atol=1e-5, rtol=0)


def test_map_sampled_logprobs_match_teacher_forced(tiny_model, tiny_ctx, runtime):
    mm = tiny_model.map_module
    kv = mm.instruction_kv(tiny_ctx.instr_ids, tiny_ctx.instr_mask)
    gen = torch.Generator().manual_seed(3)
    ours = _map(tiny_model, tiny_ctx, runtime, sampling=SAMPLED, generator=gen, instruction_kv=kv)
    with torch.no_grad():
        forced = mm.logprobs(tiny_ctx, ours.tokens, SAMPLED.temperature)
    assert (ours.logprobs < 0).all()
    assert (ours.logprobs - forced).abs().max().item() < 1e-4
    # and the same draws as the eager sampler from the same generator state
    gen = torch.Generator().manual_seed(3)
    eager = _map(tiny_model, tiny_ctx, sampling=SAMPLED, generator=gen, instruction_kv=kv)
    assert torch.equal(ours.tokens, eager.tokens)


@pytest.mark.parametrize("samples", [1, 3])
def test_map_gumbel_draws_match_eager(tiny_model, tiny_ctx, runtime, samples):
    """Gumbel draws, one map per context and three dreamed maps (a shared, expanded prefix)."""
    mm = tiny_model.map_module
    shape = (3 * samples, mm.n_tokens, mm.codes.weight.shape[0])
    noise = gumbel_noise(shape, torch.Generator().manual_seed(5))
    kw = dict(sampling=SAMPLED, gumbel=noise, samples=samples)
    eager = _map(tiny_model, tiny_ctx, **kw)
    ours = _map(tiny_model, tiny_ctx, runtime, **kw)
    assert torch.equal(ours.tokens, eager.tokens)
    torch.testing.assert_close(ours.logprobs, eager.logprobs, atol=1e-5, rtol=0)


def test_map_guidance_matches_eager(tiny_model, tiny_ctx, runtime):
    tiny_model.set_map_guidance(1.5)
    try:
        eager = _map(tiny_model, tiny_ctx)
        ours = _map(tiny_model, tiny_ctx, runtime)
    finally:
        tiny_model.set_map_guidance(0.0)
    assert torch.equal(ours.tokens, eager.tokens)
    torch.testing.assert_close(ours.logprobs, eager.logprobs, atol=1e-5, rtol=0)


def test_policy_with_gate_bias_matches_eager(tiny_model, tiny_ctx, runtime):
    model, pol = tiny_model, tiny_model.policy
    step = runtime.decode_step(pol.net)
    with torch.inference_mode():
        tokens = model.map_module.generate(tiny_ctx).tokens
        codes = model.bev_tokenizer.embed_codes(tokens)
    bias = stop_gate_bias(model, torch.tensor([0.1, 0.9, 0.3]))  # STOP forbidden in rows 0, 2
    kv = pol.instruction_kv(tiny_ctx.instr_ids, tiny_ctx.instr_mask)
    with torch.inference_mode():
        eager = pol.generate(tiny_ctx, codes, instruction_kv=kv, logit_bias=bias)
        ours = pol.generate(tiny_ctx, codes, instruction_kv=kv, logit_bias=bias, decode_step=step)
    assert torch.equal(ours.tokens, eager.tokens)
    stop = model.actions.action_ids[0]
    assert not (ours.tokens[[0, 2]] == stop).any()
    gen = torch.Generator().manual_seed(1)
    with torch.inference_mode():
        sampled = pol.generate(tiny_ctx, codes, SAMPLED, gen, kv, logit_bias=bias, decode_step=step)
    with torch.no_grad():
        forced = pol.logprobs(tiny_ctx, codes, sampled.tokens, SAMPLED.temperature, bias)
    assert (sampled.logprobs - forced).abs().max().item() < 1e-4


def test_runtime_rebuilds_when_weights_change(tiny_model, tiny_ctx):
    runtime = OrtRuntime(OrtConfig(threads=1))
    mm = tiny_model.map_module
    first = runtime.decode_step(mm.net)
    assert runtime.decode_step(mm.net) is first and runtime.exports == 1
    original = {k: v.clone() for k, v in mm.state_dict().items()}
    with torch.no_grad():  # an in-place update, as an optimizer step makes one
        mm.net.blocks[0].mlp[0].weight.mul_(3.0)
    changed = runtime.decode_step(mm.net)
    assert changed is not first and changed.weights_hash != first.weights_hash
    assert runtime.exports == 2
    eager = _map(tiny_model, tiny_ctx)
    assert torch.equal(_map(tiny_model, tiny_ctx, runtime).tokens, eager.tokens)
    mm.load_state_dict(original)  # back to the first weights: found by their hash
    assert runtime.decode_step(mm.net).weights_hash == first.weights_hash
    assert runtime.exports == 2


def test_runtime_keeps_a_bounded_number_of_graphs(tiny_model):
    runtime = OrtRuntime()
    net = tiny_model.map_module.net
    original = {k: v.clone() for k, v in net.state_dict().items()}
    try:
        for i in range(KEEP_GRAPHS + 2):  # RFT: new weights every update
            with torch.no_grad():
                net.ln_f.bias.add_(0.01 * (i + 1))
            runtime.decode_step(net)
        assert runtime.exports == KEEP_GRAPHS + 2 and len(runtime._graphs) == KEEP_GRAPHS
    finally:
        net.load_state_dict(original)


def test_bad_inputs_are_value_errors(tiny_model, runtime):
    net = tiny_model.map_module.net
    step = runtime.decode_step(net)
    c = net.cfg.d_model
    cache = KVCache.empty(net.cfg, 2, torch.device("cpu"), torch.float32, 6)
    with torch.no_grad():
        net.write_cache(torch.randn(2, 3, c), torch.ones(2, 3, dtype=torch.bool), cache)
    with pytest.raises(ValueError, match="mark it real"):
        step(torch.randn(2, 1, c), cache)
    cache.mark_real(3)
    with pytest.raises(ValueError, match="does not fit"):
        step(torch.randn(3, 1, c), cache)
    with pytest.raises(ValueError, match="float32"):
        step(torch.randn(2, 1, c, dtype=torch.float64), cache)
    with pytest.raises(ValueError, match="threads"):
        OrtConfig(threads=0)
    with pytest.raises(ValueError, match="optimization"):
        OrtConfig(optimization="max")


def test_generate_on_raw_embeddings_matches_eager(tiny_model, runtime):
    """`generate` with the ORT step on raw embeddings: padding in the middle, one token."""
    mm = tiny_model.map_module
    step = runtime.decode_step(mm.net)
    torch.manual_seed(2)
    c = mm.net.cfg.d_model
    for b, p, n in [(1, 5, 1), (4, 17, 9)]:
        prefix = torch.randn(b, p, c)
        mask = torch.rand(b, p) > 0.3
        mask[:, 0] = True
        with torch.no_grad():
            eager = generate(mm.net, prefix, mask, mm.bos, mm.codes, mm._head, n)
            ours = generate(mm.net, prefix, mask, mm.bos, mm.codes, mm._head, n, decode_step=step)
        assert torch.equal(ours.tokens, eager.tokens)
        torch.testing.assert_close(ours.logprobs, eager.logprobs, atol=1e-5, rtol=0)
