"""The stop gate: the step forbids STOP where the gate judges the goal out of reach, and
changes nothing else."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from mapdream.model.decoding import generate
from mapdream.model.mapdream_model import MapDreamModel, build_model
from mapdream.pipeline import new_session, step, step_context
from tests.tiny_models import tiny_config

INSTRUCTION = "walk past the blue sofa and stop next to the fridge in the kitchen"


def _frames(n: int, seed: int, size: int = 32) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for _ in range(n)]


def _gated(tokenizer, reach_logit: float, threshold: float = 0.5) -> MapDreamModel:
    """A tiny gated model whose gate says `reach_logit` whatever it reads, and whose policy
    is the ungated model's (seed 0) with STOP made its greedy first action."""
    model = build_model(tiny_config(tokenizer.vocab_size, stop_gate=True), tokenizer, seed=0)
    model.set_stop_gate_threshold(threshold)
    with torch.no_grad():
        model.stop_gate.head.weight.zero_()
        model.stop_gate.head.bias.fill_(reach_logit)
    return model.eval()


def _prefer_stop(model: MapDreamModel) -> int:
    """Make STOP the policy's greedy first token on the test's first step; the token it
    would choose otherwise."""
    s = new_session(model, INSTRUCTION)
    (first,) = step(model, [s], [_frames(1, 0)])
    best = first.action_tokens[0]
    stop = model.actions.action_ids[0]
    with torch.no_grad():  # a larger copy of the best token's output row outscores it
        model.policy.text.weight[stop] = 4.0 * model.policy.text.weight[best]
    return best


def _run(model: MapDreamModel, steps: int = 2):
    s = new_session(model, INSTRUCTION)
    return [step(model, [s], [_frames(1, t)])[0] for t in range(steps)]


def test_a_gate_that_sees_no_goal_vetoes_stop(tokenizer):
    model = _gated(tokenizer, reach_logit=-8.0)
    best = _prefer_stop(model)
    stop = model.actions.action_ids[0]
    model.set_stop_gate_threshold(0.0)  # never vetoes: the policy stops
    (free,) = _run(model, 1)
    assert free.action_tokens[0] == stop
    model.set_stop_gate_threshold(0.5)
    (gated,) = _run(model, 1)
    assert gated.action_tokens[0] == best and stop not in gated.action_tokens[:3]
    assert gated.goal_reach == pytest.approx(torch.sigmoid(torch.tensor(-8.0)).item())


def test_a_gate_that_sees_the_goal_changes_nothing(tokenizer):
    plain = build_model(tiny_config(tokenizer.vocab_size), tokenizer, seed=0).eval()
    _prefer_stop(plain)
    gated = _gated(tokenizer, reach_logit=8.0)
    with torch.no_grad():
        gated.policy.load_state_dict(plain.policy.state_dict())
    for a, b in zip(_run(plain, 3), _run(gated, 3), strict=True):
        assert a.action_tokens == b.action_tokens and a.goal_reach is None
        np.testing.assert_allclose(a.action_logprobs, b.action_logprobs, atol=1e-6)
        assert b.goal_reach > 0.99


def test_reach_is_the_gate_on_the_steps_context_and_batching_changes_nothing(tokenizer):
    model = build_model(tiny_config(tokenizer.vocab_size, stop_gate=True), tokenizer, seed=0)
    model.eval()
    alone = []
    for seed in (0, 1):
        s = new_session(model, INSTRUCTION if seed == 0 else "go down the hallway")
        step(model, [s], [_frames(2, seed)])
        (r,) = step(model, [s], [_frames(1, seed + 5)])  # the second step reads a cached prefix
        with torch.no_grad():
            want = torch.sigmoid(model.stop_gate(step_context(model, [s]))).item()
        assert r.goal_reach == pytest.approx(want, abs=1e-5)
        alone.append(r)
    pair = [new_session(model, INSTRUCTION), new_session(model, "go down the hallway")]
    step(model, pair, [_frames(2, 0), _frames(2, 1)])
    batched = step(model, pair, [_frames(1, 5), _frames(1, 6)])
    for a, b in zip(alone, batched, strict=True):
        assert a.action_tokens == b.action_tokens
        assert a.goal_reach == pytest.approx(b.goal_reach, abs=1e-5)


def test_a_logit_bias_forbids_a_token_and_renormalizes(tiny_model):
    s = new_session(tiny_model, INSTRUCTION)
    step(tiny_model, [s], [_frames(1, 0)])
    ctx = step_context(tiny_model, [s])
    policy = tiny_model.policy
    prefix, mask = policy.prefix(
        ctx, tiny_model.bev_tokenizer.embed_codes(torch.zeros(1, 36).long())
    )
    args = (policy.net, prefix, mask, policy.bos, policy.text, policy._head, 1)
    free = generate(*args)
    bias = torch.zeros(1, tiny_model.config.text_vocab_size)
    bias[0, free.tokens[0, 0]] = float("-inf")
    banned = generate(*args, logit_bias=bias)
    logits = policy._head(
        policy.bos_hidden(ctx, tiny_model.bev_tokenizer.embed_codes(torch.zeros(1, 36).long()))
    )
    want = torch.log_softmax(logits + bias, -1).max(-1)
    assert banned.tokens[0, 0] == want.indices[0] != free.tokens[0, 0]
    torch.testing.assert_close(banned.logprobs[0, 0], want.values[0], atol=1e-5, rtol=0)


def test_the_gate_and_its_threshold_survive_a_checkpoint(tokenizer, tmp_path):
    model = _gated(tokenizer, reach_logit=1.5, threshold=0.8)
    model.save(tmp_path / "gated")
    loaded = MapDreamModel.load(tmp_path / "gated")
    assert loaded.config.stop_gate and loaded.config.stop_gate_threshold == 0.8
    assert (tmp_path / "gated" / "stop_gate.safetensors").is_file()
    torch.testing.assert_close(loaded.stop_gate.head.bias, model.stop_gate.head.bias)
    plain = build_model(tiny_config(tokenizer.vocab_size), tokenizer, seed=0)
    plain.save(tmp_path / "plain")
    assert MapDreamModel.load(tmp_path / "plain").stop_gate is None
    assert not (tmp_path / "plain" / "stop_gate.safetensors").exists()


def test_bad_gate_settings_are_refused(tokenizer, tiny_model):
    with pytest.raises(ValueError, match="no stop gate"):
        tiny_model.set_stop_gate_threshold(0.5)
    model = _gated(tokenizer, reach_logit=0.0)
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        model.set_stop_gate_threshold(1.5)
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        tiny_config(tokenizer.vocab_size, stop_gate=True, stop_gate_threshold=-0.1)


def test_a_gate_sure_of_the_goal_stops_the_episode_at_force(tokenizer):
    model = _gated(tokenizer, reach_logit=8.0)
    (free,) = _run(model, 1)
    assert 0 not in free.actions[:1]  # this tiny policy does not stop by itself
    model.set_stop_gate_threshold(0.5, force=0.9)
    (forced,) = _run(model, 1)
    assert forced.actions in ((0,), (0, 0), (0, 0, 0), ())  # STOP, or an empty chunk (= STOP)
    model.set_stop_gate_threshold(0.5, force=1.0)  # out of reach of this gate's 0.9997
    (unforced,) = _run(model, 1)
    assert unforced.action_tokens == free.action_tokens
    with pytest.raises(ValueError, match=r"stop_gate_force must be in \(0, 1\]"):
        model.set_stop_gate_threshold(0.5, force=0.0)


def test_a_reach_override_gates_any_model_and_a_bad_one_changes_nothing(tokenizer):
    model = build_model(tiny_config(tokenizer.vocab_size), tokenizer, seed=0).eval()
    best = _prefer_stop(model)
    s = new_session(model, INSTRUCTION)
    (r,) = step(model, [s], [_frames(1, 0)], reach_override=torch.tensor([0.0]))
    assert r.action_tokens[0] == best and r.goal_reach == 0.0
    s = new_session(model, INSTRUCTION)
    with pytest.raises(ValueError, match=r"reach_override: expected 1 probabilities in \[0, 1\]"):
        step(model, [s], [_frames(1, 0)], reach_override=torch.tensor([0.0, 1.0]))
    for bad in (1.5, float("nan")):
        with pytest.raises(ValueError, match="reach_override"):
            step(model, [s], [_frames(1, 0)], reach_override=torch.tensor([bad]))
    assert s.steps == 0 and s.history == []
    (r,) = step(model, [s], [_frames(1, 0)], reach_override=torch.tensor([1.0]))
    assert r.action_tokens[0] == model.actions.action_ids[0]


def test_a_room_gate_reaches_where_the_two_room_types_agree(tokenizer, tmp_path):
    model = build_model(
        tiny_config(tokenizer.vocab_size, stop_gate=True, stop_gate_room_types=3), tokenizer, 0
    ).eval()
    gate = model.stop_gate
    s = new_session(model, INSTRUCTION)
    (result,) = step(model, [s], [_frames(1, 0)])
    ctx = step_context(model, [s])
    with torch.no_grad():
        here, goal = gate.room_logits(ctx)
    assert here.shape == goal.shape == (1, 3)
    same = (here.softmax(-1) * goal.softmax(-1)).sum(-1)
    with torch.no_grad():
        torch.testing.assert_close(torch.sigmoid(gate(ctx)), same, atol=1e-5, rtol=0)
    assert result.goal_reach == pytest.approx(float(same), abs=1e-4)
    with torch.no_grad():  # sure it stands in type 0 and the goal lies in type 2: no reach
        gate.head.weight.zero_()
        gate.head.bias.copy_(torch.tensor([9.0, 0, 0, 0, 0, 9.0]))
        assert float(torch.sigmoid(gate(ctx))) < 1e-3
    model.save(tmp_path / "room")
    loaded = MapDreamModel.load(tmp_path / "room")
    assert loaded.config.stop_gate_room_types == 3 and loaded.stop_gate.room_types == 3
    torch.testing.assert_close(loaded.stop_gate.head.bias, gate.head.bias)


def test_a_room_near_gate_reaches_by_the_room_match_times_its_near_head(tokenizer, tmp_path):
    cfg = tiny_config(tokenizer.vocab_size, stop_gate=True, stop_gate_room_types=3)
    model = build_model(dataclasses.replace(cfg, stop_gate_near=True), tokenizer, 0).eval()
    gate = model.stop_gate
    s = new_session(model, INSTRUCTION)
    (result,) = step(model, [s], [_frames(1, 0)])
    ctx = step_context(model, [s])
    with torch.no_grad():
        here, goal, near = gate.heads(ctx)
        expected = gate.match(here, goal) * torch.sigmoid(near)
        torch.testing.assert_close(torch.sigmoid(gate(ctx)), expected, atol=1e-5, rtol=0)
    assert result.goal_reach == pytest.approx(float(expected), abs=1e-4)
    with torch.no_grad():  # the same room type for sure, but the goal is not near: no reach
        gate.head.weight.zero_()
        gate.head.bias.copy_(torch.tensor([9.0, 0, 0, 9.0, 0, 0]))
        gate.near_head.weight.zero_()
        gate.near_head.bias.fill_(-9.0)
        assert float(torch.sigmoid(gate(ctx))) < 1e-3
        gate.near_head.bias.fill_(9.0)
        assert float(torch.sigmoid(gate(ctx))) > 0.99
    model.save(tmp_path / "near")
    loaded = MapDreamModel.load(tmp_path / "near")
    assert loaded.config.stop_gate_near and loaded.stop_gate.near_head is not None
    torch.testing.assert_close(loaded.stop_gate.near_head.bias, gate.near_head.bias)
    loaded.remove_stop_gate()
    assert not loaded.config.stop_gate_near
    with pytest.raises(ValueError, match="stop_gate_near needs a room gate"):
        tiny_config(tokenizer.vocab_size, stop_gate=True, stop_gate_near=True)


def test_a_reach_gate_has_no_room_types_and_bad_counts_are_refused(tokenizer):
    model = _gated(tokenizer, reach_logit=0.0)
    s = new_session(model, INSTRUCTION)
    step(model, [s], [_frames(1, 0)])
    with pytest.raises(ValueError, match="reads no room types"):
        model.stop_gate.room_logits(step_context(model, [s]))
    for bad in (-1, 1):
        with pytest.raises(ValueError, match="0 or >= 2"):
            tiny_config(tokenizer.vocab_size, stop_gate=True, stop_gate_room_types=bad)
