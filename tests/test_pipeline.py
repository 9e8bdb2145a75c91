"""The step pipeline: one encoding per new frame, history cache, batching, state safety."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from mapdream.pipeline import history_slots, new_session, observe, step, step_context


def _frames(n: int, seed: int, size: int = 48) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for _ in range(n)]


def test_step_outputs(tiny_model):
    s = new_session(tiny_model, "walk past the blue sofa")
    r = step(tiny_model, [s], [_frames(1, 0)])[0]
    cfg = tiny_model.config
    assert r.bev.shape == (cfg.bev.bev_size_px,) * 2 + (3,) and r.bev.dtype == np.uint8
    assert r.bev_tokens.shape == (cfg.bev.n_tokens,)
    assert len(r.action_tokens) == cfg.chunk_actions + 1 and len(r.actions) <= cfg.chunk_actions
    assert set(r.timings_ms) == {"encode_ms", "map_ms", "policy_ms", "bev_decode_ms", "total_ms"}
    assert s.steps == 1 and s.frames_seen == 1 and len(s.history) == 1


def test_each_frame_is_encoded_once(tiny_model):
    seen = []
    hook = tiny_model.frame_encoder.register_forward_hook(
        lambda m, i, o: seen.append(i[0].shape[0])
    )
    s = new_session(tiny_model, "go to the kitchen")
    step(tiny_model, [s], [_frames(3, 1)])
    step(tiny_model, [s], [_frames(1, 2)])
    step(tiny_model, [s], [_frames(2, 3)])
    hook.remove()
    assert seen == [3, 1, 2] and len(s.history) == 6 and s.frames_seen == 6


def test_batched_sessions_equal_one_by_one(tiny_model):
    texts = ["walk past the blue sofa", "exit the bedroom and turn left"]
    frames = [_frames(2, 10), _frames(1, 11)]
    alone = []
    for text, f in zip(texts, frames, strict=True):
        alone.append(step(tiny_model, [new_session(tiny_model, text)], [f])[0])
    sessions = [new_session(tiny_model, t) for t in texts]
    together = step(tiny_model, sessions, frames)
    for a, b in zip(alone, together, strict=True):
        assert np.array_equal(a.bev_tokens, b.bev_tokens)
        assert a.action_tokens == b.action_tokens
        np.testing.assert_allclose(a.action_logprobs, b.action_logprobs, atol=1e-5)


def test_a_failing_step_changes_no_session(tiny_model):
    s = new_session(tiny_model, "go to the kitchen")
    step(tiny_model, [s], [_frames(1, 4)])
    before = copy.deepcopy(s)
    bad = np.zeros((48, 48), np.uint8)  # no channel axis
    with pytest.raises(ValueError, match="uint8"):
        step(tiny_model, [s], [[bad]])
    with pytest.raises(ValueError, match="at least one new frame"):
        step(tiny_model, [s], [[]])
    assert s.steps == before.steps and len(s.history) == len(before.history)
    assert all(torch.equal(a, b) for a, b in zip(s.history, before.history, strict=True))


def test_map_override_feeds_the_policy_given_tokens(tiny_model):
    s = new_session(tiny_model, "go to the kitchen")
    tokens = torch.zeros(1, tiny_model.config.bev.n_tokens, dtype=torch.long)
    r = step(tiny_model, [s], [_frames(1, 5)], map_tokens_override=tokens)[0]
    assert (r.bev_tokens == 0).all() and r.map_logprobs is None


def test_history_slots_are_uniform_and_keep_first_and_last():
    assert history_slots(3, 8) == [0, 1, 2]
    picks = history_slots(40, 8)
    assert len(picks) == 8 and picks[0] == 0 and picks[-1] == 39
    assert picks == sorted(set(picks))


def test_empty_instruction_is_refused(tiny_model):
    with pytest.raises(ValueError, match="instruction is empty"):
        new_session(tiny_model, "   ")


def test_observed_frames_count_as_if_they_came_with_the_next_step(tiny_model):
    frames = _frames(4, 20)
    text = "go down the hallway"
    at_once = step(tiny_model, [new_session(tiny_model, text)], [frames])[0]
    s = new_session(tiny_model, text)
    observe(tiny_model, [s], [frames[:3]])
    assert s.steps == 0 and s.frames_seen == 3 and len(s.history) == 3
    later = step(tiny_model, [s], [frames[3:]])[0]
    assert later.action_tokens == at_once.action_tokens
    np.testing.assert_array_equal(later.bev_tokens, at_once.bev_tokens)
    np.testing.assert_allclose(later.action_logprobs, at_once.action_logprobs, atol=1e-6)
    assert s.frames_seen == 4 and len(s.history) == 4


def test_step_context_replays_the_steps_log_probs(tiny_model):
    """Teacher forcing on `step_context` gives the log-probs the step sampled with (RFT's
    old log-probs), for sampled maps and actions at their own temperatures."""
    from mapdream.model.decoding import SamplingConfig

    sessions = [new_session(tiny_model, t) for t in ("walk past the sofa", "exit the bedroom")]
    step(tiny_model, sessions, [_frames(2, 30), _frames(1, 31)])
    pol, mp = SamplingConfig(False, 1.0), SamplingConfig(False, 0.7)
    gen = torch.Generator().manual_seed(0)
    results = step(tiny_model, sessions, [_frames(3, 32), _frames(1, 33)], pol, gen, False,
                   map_sampling=mp)  # fmt: skip
    ctx = step_context(tiny_model, sessions)
    maps = torch.as_tensor(np.stack([r.bev_tokens for r in results]))
    actions = torch.tensor([r.action_tokens for r in results])
    with torch.no_grad():
        map_lp = tiny_model.map_module.logprobs(ctx, maps, 0.7)
        codes = tiny_model.bev_tokenizer.embed_codes(maps)
        policy_lp = tiny_model.policy.logprobs(ctx, codes, actions, 1.0)
    expected_map = np.stack([r.map_logprobs for r in results])
    np.testing.assert_allclose(map_lp.numpy(), expected_map, atol=1e-4)
    expected_policy = np.stack([r.action_logprobs for r in results])
    np.testing.assert_allclose(policy_lp.numpy(), expected_policy, atol=1e-4)
    with pytest.raises(ValueError, match="taken a step"):
        step_context(tiny_model, [new_session(tiny_model, "go")])


def test_forked_sessions_go_their_own_way(tiny_model):
    s = new_session(tiny_model, "walk past the blue sofa")
    step(tiny_model, [s], [_frames(2, 40)])
    a, b = s.fork(), s.fork()
    step(tiny_model, [a], [_frames(3, 41)])
    assert len(a.history) == 5 and len(b.history) == 2 and len(s.history) == 2
    assert a.steps == 2 and b.steps == 1


class _Counting:
    """Wraps a module's `instruction_kv`: how many instructions it was run on."""

    def __init__(self, fn) -> None:
        self.fn, self.rows = fn, 0

    def __call__(self, ids, mask):
        self.rows += ids.shape[0]
        return self.fn(ids, mask)


def _uncached(session):
    fresh = copy.deepcopy(session)
    fresh.instruction_kv = {}
    return fresh


def test_the_instruction_runs_once_per_episode_until_the_weights_change(tiny_model):
    counters = {}
    for name in ("map_module", "policy"):
        module = getattr(tiny_model, name)
        counters[name] = _Counting(module.instruction_kv)
        module.instruction_kv = counters[name]
    a, b = new_session(tiny_model, "go to the kitchen"), new_session(tiny_model, "turn left")
    for i in range(3):
        step(tiny_model, [a, b], [_frames(1, 20 + i), _frames(1, 30 + i)])
    assert {n: c.rows for n, c in counters.items()} == {"map_module": 2, "policy": 2}

    with torch.no_grad():  # an optimizer step, in place: the cached keys/values are stale now
        for p in tiny_model.policy.parameters():
            p.mul_(1.5)
    reference = step(tiny_model, [_uncached(a)], [_frames(1, 40)])[0]
    before = {n: c.rows for n, c in counters.items()}
    got = step(tiny_model, [a], [_frames(1, 40)])[0]
    assert counters["policy"].rows == before["policy"] + 1  # recomputed: its weights changed
    assert counters["map_module"].rows == before["map_module"]  # still valid
    assert got.action_tokens == reference.action_tokens
    np.testing.assert_allclose(got.action_logprobs, reference.action_logprobs, atol=1e-5)


def test_a_backbone_without_a_prompt_cache_reads_the_whole_prefix(tiny_model):
    s = new_session(tiny_model, "exit the bedroom and turn left")
    step(tiny_model, [s], [_frames(2, 50)])
    cached = step(tiny_model, [copy.deepcopy(s)], [_frames(1, 51)])[0]
    tiny_model.map_module.instruction_kv = None  # as a module with no such method
    tiny_model.policy.instruction_kv = None
    whole = step(tiny_model, [_uncached(s)], [_frames(1, 51)])[0]
    assert np.array_equal(cached.bev_tokens, whole.bev_tokens)
    assert cached.action_tokens == whole.action_tokens
    np.testing.assert_allclose(cached.action_logprobs, whole.action_logprobs, atol=1e-5)
    np.testing.assert_allclose(cached.map_logprobs, whole.map_logprobs, atol=1e-5)


@pytest.fixture(scope="module")
def posed_model(tokenizer):
    """The tiny model reading history poses."""
    from mapdream.model.mapdream_model import build_model
    from tests.tiny_models import tiny_config

    return build_model(tiny_config(tokenizer.vocab_size, use_poses=True), tokenizer, 0).eval()


def test_relative_pose_features_are_egocentric():
    from mapdream.model.poses import AGE_SCALE, OFFSET_SCALE_M, relative_features

    # facing -z (heading 0): a frame taken 2 m behind (+z) and 1 m to the right (+x)
    f = relative_features([(1.0, 2.0, np.pi / 2)], (0.0, 0.0, 0.0), [3])[0]
    want = [-2 / OFFSET_SCALE_M, 1 / OFFSET_SCALE_M, 1.0, 0.0, 3 / AGE_SCALE]
    np.testing.assert_allclose(f.numpy(), want, atol=1e-6)
    # the same layout turned by 90 deg left: forward is now -x
    f = relative_features([(2.0, 1.0, np.pi)], (0.0, 0.0, np.pi / 2), [1])[0]
    np.testing.assert_allclose(f[:2].numpy(), [-2 / OFFSET_SCALE_M, -1 / OFFSET_SCALE_M], atol=1e-6)


def test_dead_reckoning_follows_the_issued_actions():
    from mapdream.model.poses import FORWARD_M, TURN_RAD, dead_reckon

    poses = dead_reckon((0.0, 0.0, 0.0), [1, 2, 1, 3, 0])
    np.testing.assert_allclose(poses[0], (0.0, -FORWARD_M, 0.0), atol=1e-9)
    np.testing.assert_allclose(poses[1], (0.0, -FORWARD_M, TURN_RAD), atol=1e-9)
    x, z = -FORWARD_M * np.sin(TURN_RAD), -FORWARD_M - FORWARD_M * np.cos(TURN_RAD)
    np.testing.assert_allclose(poses[2], (x, z, TURN_RAD), atol=1e-9)
    np.testing.assert_allclose(poses[4], (x, z, 0.0), atol=1e-9)  # STOP does not move


def test_odometry_reaches_the_context_and_changes_the_output(posed_model):
    m = posed_model
    frames = _frames(3, 20)
    a, b = new_session(m, "walk past the sofa"), new_session(m, "walk past the sofa")
    step(m, [a, b], [frames[:2], frames[:2]], new_poses=[[(0, 0, 0), (0, -1, 0)], None])
    ra, rb = step(m, [a, b], [frames[2:], frames[2:]], new_poses=[[(0.5, -3, 1.0)], None])
    ctx = step_context(m, [a, b])
    assert ctx.history_pose.shape == (2, ctx.history.shape[1], 5)
    assert not torch.equal(ctx.history_pose[0], ctx.history_pose[1])
    assert a.poses == [(0.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.5, -3.0, 1.0)]
    assert b.poses[0] == (0.0, 0.0, 0.0)  # dead reckoning: the episode starts at the origin
    assert not np.array_equal(ra.action_logprobs, rb.action_logprobs)


def test_without_odometry_the_step_dead_reckons_its_own_actions(posed_model):
    m = posed_model
    s = new_session(m, "go to the kitchen")
    (r,) = step(m, [s], [_frames(1, 21)])
    step(m, [s], [_frames(len(r.actions) or 1, 22)])
    from mapdream.model.poses import dead_reckon

    want = [(0.0, 0.0, 0.0), *dead_reckon((0.0, 0.0, 0.0), r.actions)]
    np.testing.assert_allclose(np.array(s.poses[: len(want)]), np.array(want), atol=1e-9)


def test_bad_odometry_is_refused_and_changes_no_session(posed_model):
    s = new_session(posed_model, "go to the kitchen")
    step(posed_model, [s], [_frames(1, 23)])
    before = copy.deepcopy(s)
    for bad in ([(0, 0, 0)] * 2, [(0, float("nan"), 0)], [(0, 0)]):
        with pytest.raises(ValueError, match="odometry"):
            step(posed_model, [s], [_frames(1, 24)], new_poses=[bad])
    assert s.poses == before.poses and s.steps == before.steps
