"""RFT on the janus backbone: the expert's chunk as the policy's text, the replayed log-probs,
and `mapdream-trainer rft` end to end on `init-backbone --size tiny`."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

pytest.importorskip("transformers")

from mapdream.backbones.janus.model import JanusBackboneModel
from mapdream.backbones.nvila.text_actions import STOP, format_text_actions, parse_text_actions
from mapdream.backbones.registry import load_model
from mapdream.sim.env import MiniWorldSimulator
from mapdream.sim.simulator import SimConfig
from mapdream.sim.splits import get_split
from mapdream_trainer.cli import main
from mapdream_trainer.data import first_episodes
from mapdream_trainer.rft import JointLogprobs, RFTConfig
from mapdream_trainer.rft_rollouts import RolloutSettings, sample_group
from mapdream_trainer.rft_update import to_device


@pytest.fixture(scope="module")
def init_dir(tmp_path_factory):
    """`mapdream-trainer init-backbone --size tiny`: random weights, verified on load."""
    out = tmp_path_factory.mktemp("janus-rft") / "init"
    assert main(["init-backbone", "--size", "tiny", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def model(init_dir) -> JanusBackboneModel:
    return JanusBackboneModel.load(init_dir)


def _expert_like_chunks(n: int, length: int, seed: int) -> list[list[int]]:
    """Chunks as the expert labels them: moves, then STOP-padded after a STOP."""
    rng = np.random.default_rng(seed)
    chunks = []
    for _ in range(n):
        chunk = rng.choice([1, 1, 1, 2, 3, STOP], size=length).tolist()
        if STOP in chunk:
            at = chunk.index(STOP)
            chunk = chunk[:at] + [STOP] * (length - at)
        chunks.append(chunk)
    return [*chunks, [1] * length, [2] * length, [STOP] * length, [1, 2, 3] * (length // 3)]


def test_the_expert_chunk_as_text_reads_back_to_the_same_primitive_actions(model):
    n = model.config.chunk_actions
    assert n == 9  # the janus policy's answers hold up to 3 segments of 3 steps
    for chunk in _expert_like_chunks(200, n, seed=0):
        expert = model.encode_actions(chunk)
        k = len(expert.actions)
        assert 1 <= k <= n and list(expert.actions) == chunk[:k]  # a prefix of a*
        assert STOP not in expert.actions[:-1]  # "stop" ends the answer: no padding kept
        text = format_text_actions(expert.actions)
        assert expert.tokens == model.policy_tokenizer.encode_answer(text)
        # the policy's own parser (what the step runs on its answers) gives them back
        assert tuple(model.actions.parse(expert.tokens)) == (expert.actions, True)
        assert parse_text_actions(text).actions == expert.actions
        assert model.answer_length([*expert.tokens, 0, 0]) == len(expert.tokens)
        if k < n and expert.actions[-1] != STOP:  # cut only where a 4th segment would start
            with pytest.raises(ValueError, match="segments"):
                format_text_actions(chunk[: k + 1])


def test_an_empty_or_unknown_chunk_is_a_clear_error(model):
    with pytest.raises(ValueError, match="no answer"):
        model.encode_actions([])
    with pytest.raises(ValueError, match="no answer"):
        model.encode_actions([7, 1, 1])


@pytest.fixture(scope="module")
def rollouts(model):
    """One start state, 3 rollouts of 2 decisions: up to two groups of 3 rows, concatenated
    as `rft` concatenates groups (answers of different lengths padded); the first rollout
    follows a*."""
    episode = first_episodes(get_split("train", n_scenes=1), None, 1)[0]
    cfg = RolloutSettings(group_size=3, rollout_steps=2, map_temperature=0.7, expert_in_group=1.0)
    sim = MiniWorldSimulator(SimConfig(rgb_size_px=model.config.frame.frame_size_px))
    try:
        rng, gen = np.random.default_rng(3), torch.Generator().manual_seed(3)
        return sample_group(model, sim, *episode, cfg, rng, gen)
    finally:
        sim.close()


def test_a_janus_rollouts_sampled_log_probs_are_what_the_update_replays(model, rollouts, init_dir):
    batch = rollouts
    n = len(batch)
    assert n % 3 == 0 and batch.sample_mask[:3].all()
    assert batch.map_tokens.shape == (n, 36) and batch.action_tokens.shape[0] == n
    lengths = [model.answer_length(row) for row in batch.action_tokens.tolist()]
    assert batch.action_mask.sum(1).tolist() == lengths
    # the first rollout of every group answered with a*'s text: all of it right, well-formed
    guided = batch.action_tokens[::3]
    for row, reward in zip(guided.tolist(), batch.action_reward[::3].tolist(), strict=True):
        parsed = model.actions.parse(row[: model.answer_length(row)])
        assert parsed.valid and reward == len(parsed.actions)
    assert (batch.format_reward[::3] == 1).all()
    rft = RFTConfig(init=str(init_dir), map_temperature=0.7)
    with torch.no_grad():
        policy_lp, map_lp = JointLogprobs(model, rft)(batch)
    mask = batch.action_mask.float()
    # teacher forcing (one pass, all groups and decisions batched) reproduces the sampling
    # log-probs, so GRPO's ratio starts at 1
    torch.testing.assert_close(policy_lp * mask, batch.action_logp_old, atol=1e-5, rtol=0)
    torch.testing.assert_close(map_lp, batch.map_logp_old, atol=1e-5, rtol=0)
    assert torch.isfinite(batch.action_logp_old).all() and torch.isfinite(map_lp).all()


def test_every_module_rft_trains_gets_a_gradient_and_nothing_else(init_dir, rollouts):
    model = JanusBackboneModel.load(init_dir).requires_grad_(False)
    trained = [m for modules in model.rft_modules().values() for m in modules]
    for module in trained:
        module.requires_grad_(True)
    rft = RFTConfig(init=str(init_dir), map_temperature=0.7)
    policy_lp, map_lp = JointLogprobs(model, rft)(rollouts)
    (policy_lp.sum() + map_lp.sum()).backward()
    # DDP without find_unused_parameters needs a gradient for every trained parameter
    missing = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert not missing, missing[:5]
    assert all(p.grad is None for p in model.policy.net.vision_tower.parameters())


def test_a_janus_batch_moves_to_a_device_with_its_context(rollouts):
    moved = to_device(rollouts, torch.device("meta"))
    assert moved.action_tokens.is_meta and moved.ctx.frame_ids.is_meta
    assert all(f.is_meta for f in moved.ctx.policy_frames)
    assert moved.ctx.instructions == rollouts.ctx.instructions


def _trained_and_frozen(model: JanusBackboneModel) -> tuple[dict, dict]:
    janus = model.map_module.janus
    trained = {
        "map LM": janus.model.language_model,
        "generation head": janus.model.generation_head,
        "policy LM": model.policy.net.llm,
    }
    frozen = {
        "VQ model": janus.model.vqmodel,
        "understanding tower": janus.model.vision_model,
        "SigLIP tower": model.policy.net.vision_tower,
        "projector": model.policy.net.mm_projector,
    }
    return trained, frozen


def test_rft_runs_on_the_tiny_janus_checkpoint_and_resumes(init_dir, tmp_path):
    out = tmp_path / "run"
    flags = [
        "rft", "--init", str(init_dir), "--out", str(out), "--group-size", "2",
        "--rollout-steps", "1", "--expert-in-group", "1", "--scenes", "1", "--lr", "1e-3",
        "--val-every", "0", "--checkpoint-every", "1",
    ]  # fmt: skip
    assert main([*flags, "--steps", "1"]) == 0
    assert main([*flags, "--steps", "2", "--resume"]) == 0  # from the saved state
    trained = load_model(out / "checkpoint")
    assert isinstance(trained, JanusBackboneModel)
    assert trained.version == "janus-tiny-random-seed0+rft-seed0-step00002"
    start = JanusBackboneModel.load(init_dir)
    (now_trained, now_frozen), (was_trained, was_frozen) = map(
        _trained_and_frozen, (trained, start)
    )
    for name, module in now_trained.items():
        before = dict(was_trained[name].named_parameters())
        changed = [k for k, p in module.named_parameters() if not torch.equal(p, before[k])]
        assert changed, f"RFT left the {name} unchanged"
    for name, module in now_frozen.items():
        before = was_frozen[name].state_dict()
        assert all(torch.equal(v, before[k]) for k, v in module.state_dict().items()), name
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    steps = [r for r in rows if r["stage"] == "rft"]
    assert [r["step"] for r in steps] == [1, 2]
    for key in ("reward", "action_reward", "format_valid_rate", "policy_entropy",
                "map_entropy", "approx_kl", "ratio_mean", "loss", "grad_norm"):  # fmt: skip
        assert all(np.isfinite(r[key]) for r in steps), key
    assert all(r["samples"] == 4 and r["action_reward"] > 0 for r in steps)  # a* in each group


def test_bf16_autocast_leaves_weights_float32_and_the_vq_codec_in_float32(model):
    from mapdream_trainer.train_utils import autocast

    layer = torch.nn.Linear(4, 4)
    with autocast("bf16", "cpu"):
        assert layer(torch.ones(2, 4)).dtype == torch.bfloat16
    assert layer.weight.dtype == torch.float32
    with autocast("fp32", "cpu"):
        assert layer(torch.ones(2, 4)).dtype == torch.float32
    with pytest.raises(ValueError, match="one of fp32, bf16"):
        autocast("fp16", "cpu")
    # the frozen codec's ids and decoded maps are the float32 step's under a bf16 trainer
    images = torch.from_numpy(np.random.default_rng(0).integers(0, 256, (3, 96, 96, 3), np.uint8))
    ids = model.map_module.tokenize(images)
    with autocast("bf16", "cpu"):
        assert torch.equal(model.map_module.tokenize(images), ids)
        decoded = model.map_module.detokenize(ids)
    assert torch.equal(decoded, model.map_module.detokenize(ids))


def test_a_bf16_rft_step_on_the_tiny_janus_checkpoint_keeps_float32_weights(init_dir, tmp_path):
    out = tmp_path / "bf16"
    flags = [
        "rft", "--init", str(init_dir), "--out", str(out), "--group-size", "2",
        "--rollout-steps", "1", "--expert-in-group", "1", "--scenes", "1", "--lr", "1e-3",
        "--val-every", "0", "--checkpoint-every", "1", "--steps", "1", "--precision", "bf16",
    ]  # fmt: skip
    assert main(flags) == 0
    trained = load_model(out / "checkpoint")
    assert isinstance(trained, JanusBackboneModel)
    assert {p.dtype for p in trained.parameters()} == {torch.float32}
    (now_trained, _), (was_trained, _) = map(
        _trained_and_frozen, (trained, JanusBackboneModel.load(init_dir))
    )
    before = dict(was_trained["policy LM"].named_parameters())
    assert any(
        not torch.equal(p, before[k]) for k, p in now_trained["policy LM"].named_parameters()
    )
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert next(r for r in rows if r["stage"] == "config")["rft"]["precision"] == "bf16"
    (step,) = [r for r in rows if r["stage"] == "rft"]
    for key in ("reward", "approx_kl", "ratio_mean", "loss", "grad_norm", "map_entropy"):
        assert np.isfinite(step[key]), key
    # the replay under autocast is the sampled log-probs' to bf16 rounding: rho starts near 1
    assert step["first_ratio_dev_max"] < 1e-2, step["first_ratio_dev_max"]


def test_a_bad_or_compact_bf16_rft_is_a_one_line_error(init_dir, tmp_path):
    base = ["rft", "--out", str(tmp_path / "out"), "--steps", "1", "--val-every", "0"]
    with pytest.raises(SystemExit) as err:
        main([*base, "--init", str(init_dir), "--precision", "fp16"])
    assert str(err.value) == "error: --precision must be one of fp32, bf16, got 'fp16'"
    with pytest.raises(SystemExit) as err:  # the shipped compact checkpoint
        main([*base, "--precision", "bf16"])
    message = str(err.value)
    assert "janus backbone only" in message and "compact" in message and "\n" not in message
    assert not (tmp_path / "out").exists()


def test_peak_memory_is_reported_for_a_cuda_device_only(monkeypatch):
    from mapdream_trainer.train_utils import peak_memory

    assert peak_memory(torch.device("cpu")) == {} and peak_memory(torch.device("meta")) == {}
    seen = []
    monkeypatch.setattr(torch.cuda, "max_memory_allocated", lambda d: seen.append(d) or 3 * 2**30)
    assert peak_memory(torch.device("cuda", 1)) == {"cuda_peak_gib": 3.0}
    assert seen == [torch.device("cuda", 1)]
