"""The ONNX Runtime decode loop against the eager one, on a tiny model (seeded weights)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from mapdream.model.decoding import SamplingConfig, generate, gumbel_noise
from mapdream.pipeline import stop_gate_bias
from mapdream.runtime.export import export_decoder
from mapdream.runtime.modules import OrtRuntime, map_generate, policy_generate
from mapdream.runtime.ort_decoder import OrtConfig, OrtDecoder

SAMPLED = SamplingConfig(greedy=False, temperature=0.7)


@pytest.fixture(scope="module")
def runtime() -> OrtRuntime:
    return OrtRuntime()


def _eager_map(model, ctx, **kw):
    with torch.inference_mode():
        return model.map_module.generate(ctx, **kw)


@pytest.mark.parametrize("prompt_cache", [False, True])
def test_map_greedy_tokens_match_eager(tiny_model, tiny_ctx, runtime, prompt_cache):
    mm = tiny_model.map_module
    kv = mm.instruction_kv(tiny_ctx.instr_ids, tiny_ctx.instr_mask) if prompt_cache else None
    eager = _eager_map(tiny_model, tiny_ctx, instruction_kv=kv)
    ours = map_generate(runtime, mm, tiny_ctx, instruction_kv=kv)
    assert ours.tokens.shape == (3, mm.n_tokens)
    assert torch.equal(ours.tokens, eager.tokens)
    torch.testing.assert_close(ours.logprobs, eager.logprobs, atol=1e-5, rtol=0)


def test_map_sampled_logprobs_match_teacher_forced(tiny_model, tiny_ctx, runtime):
    mm = tiny_model.map_module
    kv = mm.instruction_kv(tiny_ctx.instr_ids, tiny_ctx.instr_mask)
    gen = torch.Generator().manual_seed(3)
    ours = map_generate(runtime, mm, tiny_ctx, SAMPLED, gen, instruction_kv=kv)
    with torch.no_grad():
        forced = mm.logprobs(tiny_ctx, ours.tokens, SAMPLED.temperature)
    assert (ours.logprobs < 0).all()
    assert (ours.logprobs - forced).abs().max().item() < 1e-4
    # and the same draws as the eager sampler from the same generator state
    eager = _eager_map(
        tiny_model, tiny_ctx, sampling=SAMPLED, generator=torch.Generator().manual_seed(3),
        instruction_kv=kv,
    )  # fmt: skip
    assert torch.equal(ours.tokens, eager.tokens)


def test_map_gumbel_draws_match_eager(tiny_model, tiny_ctx, runtime):
    mm = tiny_model.map_module
    shape = (3, mm.n_tokens, mm.codes.weight.shape[0])
    noise = gumbel_noise(shape, torch.Generator().manual_seed(5))
    eager = _eager_map(tiny_model, tiny_ctx, sampling=SAMPLED, gumbel=noise)
    ours = map_generate(runtime, mm, tiny_ctx, SAMPLED, gumbel=noise)
    assert torch.equal(ours.tokens, eager.tokens)
    torch.testing.assert_close(ours.logprobs, eager.logprobs, atol=1e-5, rtol=0)


def test_policy_with_gate_bias_matches_eager(tiny_model, tiny_ctx, runtime):
    model, pol = tiny_model, tiny_model.policy
    with torch.inference_mode():
        tokens = model.map_module.generate(tiny_ctx).tokens
        codes = model.bev_tokenizer.embed_codes(tokens)
    bias = stop_gate_bias(model, torch.tensor([0.1, 0.9, 0.3]))  # STOP forbidden in rows 0, 2
    kv = pol.instruction_kv(tiny_ctx.instr_ids, tiny_ctx.instr_mask)
    with torch.inference_mode():
        eager = pol.generate(tiny_ctx, codes, instruction_kv=kv, logit_bias=bias)
    ours = policy_generate(runtime, pol, tiny_ctx, codes, instruction_kv=kv, logit_bias=bias)
    assert torch.equal(ours.tokens, eager.tokens)
    stop = model.actions.action_ids[0]
    assert not (ours.tokens[[0, 2]] == stop).any()
    gen = torch.Generator().manual_seed(1)
    sampled = policy_generate(runtime, pol, tiny_ctx, codes, SAMPLED, gen, kv, logit_bias=bias)
    with torch.no_grad():
        forced = pol.logprobs(tiny_ctx, codes, sampled.tokens, SAMPLED.temperature, bias)
    assert (sampled.logprobs - forced).abs().max().item() < 1e-4


def test_runtime_rebuilds_when_weights_change(tiny_model, tiny_ctx):
    runtime = OrtRuntime(OrtConfig(threads=1))
    mm = tiny_model.map_module
    first = runtime.decoder(mm.net, mm.codes)
    assert runtime.decoder(mm.net, mm.codes) is first and runtime.exports == 1
    original = {k: v.clone() for k, v in mm.state_dict().items()}
    with torch.no_grad():  # an in-place update, as an optimizer step makes one
        mm.net.blocks[0].mlp[0].weight.mul_(3.0)
    changed = runtime.decoder(mm.net, mm.codes)
    assert changed is not first and changed.weights_hash != first.weights_hash
    assert runtime.exports == 2
    eager = _eager_map(tiny_model, tiny_ctx)
    assert torch.equal(map_generate(runtime, mm, tiny_ctx).tokens, eager.tokens)
    mm.load_state_dict(original)  # back to the first weights: found by their hash
    assert runtime.decoder(mm.net, mm.codes).weights_hash == first.weights_hash
    assert runtime.exports == 2


def test_cache_folder_reuses_and_repairs(tiny_model, tmp_path):
    mm = tiny_model.map_module
    built = export_decoder(mm.net, mm.codes, tmp_path)
    assert built.exported == 1
    folder = tmp_path / built.weights_hash
    assert sorted(p.name for p in folder.iterdir()) == ["prefix.onnx", "step.onnx"]
    again = export_decoder(mm.net, mm.codes, tmp_path)
    assert again.exported == 0 and again.step == built.step
    (folder / "step.onnx").write_bytes(b"not an onnx model")
    repaired = export_decoder(mm.net, mm.codes, tmp_path)
    assert repaired.exported == 1 and (folder / "step.onnx").read_bytes() == built.step


def test_bad_inputs_are_value_errors(tiny_model, tiny_ctx, runtime):
    mm = tiny_model.map_module
    decoder = runtime.decoder(mm.net, mm.codes)
    prefix, mask = mm.prefix(tiny_ctx)
    with pytest.raises(ValueError, match="do not fit"):
        decoder.generate(prefix, mask[:, 1:], mm.bos, 4)
    with pytest.raises(ValueError, match="max_len"):
        decoder.generate(prefix, mask, mm.bos, mm.net.cfg.max_len)
    with pytest.raises(ValueError, match="n_tokens"):
        decoder.generate(prefix, mask, mm.bos, 0)
    with pytest.raises(ValueError, match="gumbel"):
        decoder.generate(prefix, mask, mm.bos, 4, gumbel=torch.zeros(3, 4, 2))
    with pytest.raises(ValueError, match="logit_bias"):
        decoder.generate(prefix, mask, mm.bos, 4, logit_bias=torch.zeros(3, 7))
    with pytest.raises(ValueError, match="threads"):
        OrtConfig(threads=0)
    with pytest.raises(ValueError, match="optimization"):
        OrtConfig(optimization="max")
    tiny_model.set_map_guidance(1.0)
    try:
        with pytest.raises(ValueError, match="guidance"):
            map_generate(runtime, mm, tiny_ctx)
    finally:
        tiny_model.set_map_guidance(0.0)


def test_plain_generate_parity_with_odd_lengths(tiny_model):
    """The decoder alone on raw embeddings: padding in the middle, one token, batch 1."""
    mm = tiny_model.map_module
    decoder = OrtDecoder(export_decoder(mm.net, mm.codes), OrtConfig(threads=1))
    torch.manual_seed(2)
    c = mm.net.cfg.d_model
    for b, p, n in [(1, 5, 1), (4, 17, 9)]:
        prefix = torch.randn(b, p, c)
        mask = torch.rand(b, p) > 0.3
        mask[:, 0] = True
        with torch.no_grad():
            eager = generate(mm.net, prefix, mask, mm.bos, mm.codes, mm._head, n)
        ours = decoder.generate(prefix, mask, mm.bos, n)
        assert torch.equal(ours.tokens, eager.tokens)
        torch.testing.assert_close(ours.logprobs, eager.logprobs, atol=1e-5, rtol=0)
    assert dataclasses.is_dataclass(decoder.config)
