"""Map module and policy: KV cache, log-probs, budgets, learning, and the action parser."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from mapdream.model.config import ModelConfig, with_bev_size, with_history
from mapdream.model.decoding import MAX_TEMPERATURE, MIN_TEMPERATURE, SamplingConfig, _choose
from mapdream.model.map_module import MapModule
from mapdream.model.policy import ActionVocab, Policy
from tests.tiny_models import random_context, tiny_config


def _no_cache_greedy(module: MapModule, ctx, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Reference decoding: rerun the whole sequence through the transformer per token."""
    prefix, mask = module.prefix(ctx)
    b = ctx.batch_size
    x = torch.cat([prefix, module.bos.expand(b, 1, -1)], dim=1)
    tokens, logps = [], []
    for _ in range(n):
        full_mask = torch.cat([mask, mask.new_ones(b, x.shape[1] - mask.shape[1])], dim=1)
        logp = torch.log_softmax(module._head(module.net(x, full_mask)[:, -1]), dim=-1)
        best = logp.argmax(dim=-1)
        tokens.append(best)
        logps.append(logp.gather(1, best[:, None]).squeeze(1))
        x = torch.cat([x, module.codes(best[:, None])], dim=1)
    return torch.stack(tokens, 1), torch.stack(logps, 1)


def test_kv_cache_decoding_equals_full_recompute(tokenizer):
    cfg = tiny_config(tokenizer.vocab_size)
    torch.manual_seed(0)
    module = MapModule(cfg).eval()
    ctx = random_context(cfg, batch=2)
    with torch.no_grad():
        got = module.generate(ctx)
        want_tokens, want_lp = _no_cache_greedy(module, ctx, module.n_tokens)
    assert torch.equal(got.tokens, want_tokens)
    assert torch.allclose(got.logprobs, want_lp, atol=1e-5)


def test_greedy_is_deterministic_and_sampling_is_seeded(tiny_model):
    ctx = random_context(tiny_model.config, batch=3)
    a = tiny_model.map_module.generate(ctx)
    b = tiny_model.map_module.generate(ctx)
    assert torch.equal(a.tokens, b.tokens)
    s = SamplingConfig(greedy=False, temperature=1.3, top_k=10)
    x = tiny_model.map_module.generate(ctx, s, torch.Generator().manual_seed(5))
    y = tiny_model.map_module.generate(ctx, s, torch.Generator().manual_seed(5))
    assert torch.equal(x.tokens, y.tokens)


@pytest.mark.parametrize("temperature", [0.0, 1e-45, 9e-7, 100.5, float("nan"), float("inf")])
def test_a_temperature_outside_the_decoders_range_is_refused(temperature):
    with pytest.raises(ValueError, match="temperature must be in"):
        SamplingConfig(greedy=False, temperature=temperature)


@pytest.mark.parametrize("temperature", [MIN_TEMPERATURE, MAX_TEMPERATURE])
def test_the_range_edges_sample_finite_tokens_even_from_overflowing_logits(tiny_model, temperature):
    ctx = random_context(tiny_model.config, batch=2, seed=3)
    s = SamplingConfig(greedy=False, temperature=temperature)
    out = tiny_model.map_module.generate(ctx, s, torch.Generator().manual_seed(1))
    assert out.logprobs.isfinite().all()
    assert ((out.tokens >= 0) & (out.tokens < tiny_model.config.bev.codebook_size)).all()
    huge = torch.tensor([[3e38, -3e38, float("inf"), float("nan")]])  # a model overflowing
    token, logp = _choose(huge, s, torch.Generator().manual_seed(0))
    assert logp.isfinite().all() and 0 <= int(token) < 4


@pytest.mark.parametrize("temperature,top_k", [(1.0, 0), (0.7, 5)])
def test_sampled_logprobs_equal_teacher_forced(tiny_model, temperature, top_k):
    ctx = random_context(tiny_model.config, batch=3, seed=1)
    s = SamplingConfig(greedy=False, temperature=temperature, top_k=top_k)
    gen = torch.Generator().manual_seed(0)
    m = tiny_model.map_module.generate(ctx, s, gen)
    tf = tiny_model.map_module.logprobs(ctx, m.tokens, temperature)
    assert torch.allclose(m.logprobs, tf, atol=1e-5)
    codes = tiny_model.bev_tokenizer.embed_codes(m.tokens)
    a = tiny_model.policy.generate(ctx, codes, s, gen)
    tf_a = tiny_model.policy.logprobs(ctx, codes, a.tokens, temperature)
    assert torch.allclose(a.logprobs, tf_a, atol=1e-5)
    assert tf.requires_grad and tf_a.requires_grad  # GRPO differentiates these


@pytest.mark.parametrize("size,tokens", [(96, 36), (192, 144), (384, 576)])
def test_token_budgets(tokenizer, size, tokens):
    cfg = with_bev_size(tiny_config(tokenizer.vocab_size), size)
    assert cfg.bev.n_tokens == tokens
    module = MapModule(cfg).eval()
    ctx = random_context(cfg, batch=1)
    given = torch.randint(0, cfg.bev.codebook_size, (1, tokens))
    assert module.logprobs(ctx, given).shape == (1, tokens)
    if tokens <= 144:  # decoding 576 tokens is the benchmark's job, not a unit test's
        out = module.generate(ctx)
        assert out.tokens.shape == (1, tokens) and out.logprobs.shape == (1, tokens)


def test_default_budgets_fit_the_default_layout():
    for size in (96, 192, 384):
        cfg = with_bev_size(ModelConfig(), size)
        MapModule(cfg)
        Policy(cfg, cfg.map_module.d_model, cfg.bev.code_dim)


@pytest.mark.parametrize("frames,grid", [(16, 1), (8, 2), (2, 2)])
def test_more_history_fits_the_layout_and_is_read(tokenizer, frames, grid):
    cfg = with_history(tiny_config(tokenizer.vocab_size), frames, grid)  # its trunk grid: 2
    assert cfg.history_frames == frames and cfg.frame.history_grid == grid
    module = MapModule(cfg).eval()
    ctx = random_context(cfg, batch=1)
    assert ctx.history.shape[1] == frames * grid**2  # every history token reaches the prefix
    assert module.generate(ctx).tokens.shape == (1, cfg.bev.n_tokens)
    Policy(cfg, cfg.map_module.d_model, cfg.bev.code_dim)


@pytest.mark.parametrize("frames,grid", [(16, 3), (8, 6)])
def test_more_history_fits_the_default_layout(frames, grid):
    cfg = with_history(ModelConfig(), frames, grid)
    MapModule(cfg)
    Policy(cfg, cfg.map_module.d_model, cfg.bev.code_dim)


def test_history_beyond_the_trunk_grid_is_refused():
    with pytest.raises(ValueError, match="grid in"):
        with_history(ModelConfig(), 8, 7)  # the trunk's grid is 6
    with pytest.raises(ValueError, match="history frames"):
        with_history(ModelConfig(), 0, 3)


def test_a_tiny_model_overfits_a_small_batch(tiny_model):
    torch.manual_seed(0)
    model = tiny_model.train()
    ctx = random_context(model.config, batch=4, seed=2)
    bev_tokens = torch.randint(0, model.config.bev.codebook_size, (4, model.config.bev.n_tokens))
    chunk = torch.tensor(
        [model.actions.encode([1, 1, 2])] * 2 + [model.actions.encode([3, 1, 0])] * 2
    )
    params = [*model.map_module.parameters(), *model.policy.parameters()]
    opt = torch.optim.AdamW(params, lr=3e-3)
    first = None
    for _ in range(40):
        codes = model.bev_tokenizer.embed_codes(bev_tokens)
        loss = model.map_module.loss(ctx, bev_tokens) + model.policy.loss(ctx, codes, chunk)
        opt.zero_grad()
        loss.backward()
        opt.step()
        first = loss.item() if first is None else first
    assert loss.item() < 0.3 * first


def test_action_parser_on_valid_and_malformed_outputs():
    vocab = ActionVocab((4, 5, 6, 7), end_id=8)
    assert vocab.parse(vocab.encode([1, 2, 0])).actions == (1, 2, 0)
    assert vocab.parse([5, 5, 6, 8]).valid
    assert vocab.parse([5, 5, 42, 8]) == vocab.parse([5, 5, 42, 8])
    bad_word = vocab.parse([5, 5, 42, 8])
    assert bad_word.actions == (1, 1) and not bad_word.valid
    assert not vocab.parse([5, 5, 6, 6]).valid  # no end token
    assert not vocab.parse([5, 5, 8, 8]).valid  # end too early
    assert vocab.parse([42, 5, 6, 8]).actions == ()
    with pytest.raises(ValueError, match="3 actions"):
        vocab.encode([1, 1])
    with pytest.raises(ValueError, match="distinct"):
        ActionVocab((4, 4, 6, 7), end_id=8)


def test_policy_without_map_needs_no_codes(tokenizer):
    cfg = tiny_config(tokenizer.vocab_size, use_map=False)
    policy = Policy(cfg, cfg.map_module.d_model, cfg.bev.code_dim).eval()
    out = policy.generate(random_context(cfg, batch=2), None)
    assert out.tokens.shape == (2, cfg.chunk_actions + 1)
    with pytest.raises(ValueError, match="pass map_codes"):
        Policy(tiny_config(tokenizer.vocab_size), 32, 8).generate(random_context(cfg, 1), None)


def test_default_modules_implement_the_backbone_interfaces(tiny_model):
    from mapdream.model.interfaces import BEVCodec, MapGenerator, NavPolicy

    assert isinstance(tiny_model.map_module, MapGenerator)
    assert isinstance(tiny_model.policy, NavPolicy)
    assert isinstance(tiny_model.bev_tokenizer, BEVCodec)


def test_a_cached_instruction_gives_what_the_whole_prefix_gives(tiny_model):
    """The prompt cache: the instruction's keys/values computed once, the rest after them."""
    ctx = random_context(tiny_model.config, batch=3, seed=2)  # half-padded instructions
    map_module, policy = tiny_model.map_module, tiny_model.policy
    with torch.no_grad():
        whole = map_module.generate(ctx)
        cached = map_module.generate(
            ctx, instruction_kv=map_module.instruction_kv(ctx.instr_ids, ctx.instr_mask)
        )
        codes = tiny_model.bev_tokenizer.embed_codes(whole.tokens)
        act_whole = policy.generate(ctx, codes)
        act_cached = policy.generate(
            ctx, codes, instruction_kv=policy.instruction_kv(ctx.instr_ids, ctx.instr_mask)
        )
    assert torch.equal(whole.tokens, cached.tokens)
    assert torch.allclose(whole.logprobs, cached.logprobs, atol=1e-5)
    assert torch.equal(act_whole.tokens, act_cached.tokens)
    assert torch.allclose(act_whole.logprobs, act_cached.logprobs, atol=1e-5)


def _no_cache_guided(module: MapModule, ctx, w: float) -> torch.Tensor:
    """Reference guidance: both sequences rerun whole per token, the instruction masked in
    the second; each token the argmax of l_c + w (l_c - l_u)."""
    cond = module.prefix(ctx)
    bare = cond[1].clone()
    bare[:, : ctx.instr_ids.shape[1]] = False
    b = ctx.batch_size
    xs = [torch.cat([cond[0], module.bos.expand(b, 1, -1)], dim=1)] * 2
    tokens = []
    for _ in range(module.n_tokens):
        logits = []
        for x, mask in zip(xs, (cond[1], bare), strict=True):
            full = torch.cat([mask, mask.new_ones(b, x.shape[1] - mask.shape[1])], dim=1)
            logits.append(module._head(module.net(x, full)[:, -1]))
        best = (logits[0] + w * (logits[0] - logits[1])).argmax(-1)
        tokens.append(best)
        xs = [torch.cat([x, module.codes(best[:, None])], dim=1) for x in xs]
    return torch.stack(tokens, 1)


def test_guided_decoding_amplifies_the_instruction(tiny_model):
    ctx = random_context(tiny_model.config, batch=3, seed=4)
    module = tiny_model.map_module
    with torch.no_grad():
        plain, off = module.generate(ctx), module.generate(ctx, guidance=0.0)
        guided = module.generate(ctx, guidance=3.0)
        cached = module.generate(
            ctx, instruction_kv=module.instruction_kv(ctx.instr_ids, ctx.instr_mask), guidance=3.0
        )
        want = _no_cache_guided(module, ctx, 3.0)
    assert torch.equal(plain.tokens, off.tokens)
    assert torch.equal(guided.tokens, want) and torch.equal(cached.tokens, want)
    assert torch.allclose(guided.logprobs, cached.logprobs, atol=1e-5)
    assert guided.tokens.shape == plain.tokens.shape
    assert not torch.equal(guided.tokens, plain.tokens)  # w = 3 changes a random model's map
    with pytest.raises(ValueError, match="guidance must be >= 0"):
        module.generate(ctx, guidance=-1.0)
    with pytest.raises(ValueError, match="map_guidance must be >= 0"):
        MapModule(dataclasses.replace(tiny_model.config, map_guidance=-0.5))
