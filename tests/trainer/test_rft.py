"""Stage 2 (RFT): grouped rollouts through the step, the job end to end, resume, CLI errors."""

from __future__ import annotations

import dataclasses
import json
import os
import socket
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp
from safetensors.torch import load_file, save_file

from mapdream.model.mapdream_model import MapDreamModel, build_model
from mapdream.sim.env import MiniWorldSimulator
from mapdream.sim.episode import Action
from mapdream.sim.simulator import SimConfig
from mapdream.sim.splits import get_split
from mapdream_trainer.cli import main
from mapdream_trainer.data import first_episodes
from mapdream_trainer.evaluate import DEFAULT_CHECKPOINT
from mapdream_trainer.rft import JointLogprobs, RFTConfig, run_rft, validate
from mapdream_trainer.rft_rollouts import (
    GOAL_WINDOW,
    RolloutSettings,
    roll_in_length,
    sample_group,
)
from tests.server.conftest import decisive
from tests.tiny_models import tiny_config


@pytest.fixture(scope="module")
def init_checkpoint(tmp_path_factory, tokenizer):
    """A tiny 'SPT' checkpoint whose policy answers full chunks (32 px frames)."""
    model = build_model(tiny_config(tokenizer.vocab_size), tokenizer, seed=0).eval()
    return decisive(model).save(tmp_path_factory.mktemp("rft") / "spt", "spt-tiny", "test")


@pytest.fixture(scope="module")
def episode():
    return first_episodes(get_split("train", n_scenes=1), None, 1)[0]


def _one_group(model: MapDreamModel, episode, cfg: RolloutSettings, seed: int):
    """`sample_group` from one start state of `episode` in a fresh simulator."""
    sim = MiniWorldSimulator(SimConfig(rgb_size_px=32))
    try:
        rng, gen = np.random.default_rng(seed), torch.Generator().manual_seed(seed)
        return sample_group(model, sim, *episode, cfg, rng, gen)
    finally:
        sim.close()


def test_a_group_is_g_rollouts_from_one_state_scored_against_the_expert(init_checkpoint, episode):
    model = MapDreamModel.load(init_checkpoint)
    cfg = RolloutSettings(group_size=4, rollout_steps=3)
    batch = _one_group(model, episode, cfg, seed=0)
    n = len(batch)
    assert n % 4 == 0 and 4 <= n <= 12 and batch.group_size == 4
    assert batch.sample_mask[:4].all()  # every rollout takes its first decision
    n_tokens = model.config.bev.n_tokens
    assert batch.map_tokens.shape == (n, n_tokens) and batch.action_tokens.shape == (n, 4)
    assert ((batch.action_reward >= 0) & (batch.action_reward <= 3)).all()
    assert set(batch.format_reward.tolist()) <= {0.0, 1.0}
    # the stored contexts replay the sampling distribution: every ratio starts at 1
    rft = RFTConfig(init=str(init_checkpoint), map_temperature=cfg.map_temperature)
    with torch.no_grad():
        policy_lp, map_lp = JointLogprobs(model, rft)(batch)
    torch.testing.assert_close(policy_lp, batch.action_logp_old, atol=1e-4, rtol=0)
    torch.testing.assert_close(map_lp, batch.map_logp_old, atol=1e-4, rtol=0)


def test_an_expert_in_the_group_follows_a_star_and_replays_its_log_probs(init_checkpoint, episode):
    model = MapDreamModel.load(init_checkpoint)
    cfg = RolloutSettings(group_size=3, rollout_steps=2, expert_in_group=1.0)
    batch = _one_group(model, episode, cfg, seed=1)
    firsts = batch.action_tokens[:: cfg.group_size]
    action_ids = set(model.actions.action_ids)
    for tokens in firsts.tolist():  # a* as a well-formed chunk: three actions, then the end
        assert set(tokens[:3]) <= action_ids and tokens[3] == model.actions.end_id
    assert (batch.action_reward[:: cfg.group_size] == 3).all()  # a* matches itself
    assert (batch.format_reward[:: cfg.group_size] == 1).all()
    rft = RFTConfig(init=str(init_checkpoint), map_temperature=cfg.map_temperature)
    with torch.no_grad():
        policy_lp, _ = JointLogprobs(model, rft)(batch)
    torch.testing.assert_close(policy_lp, batch.action_logp_old, atol=1e-4, rtol=0)


def _groups_by(model, episode, seed: int, name: str, values, **settings) -> list:
    """One group per value of the rollout setting `name`, each drawn with the same seeds."""
    sim = MiniWorldSimulator(SimConfig(rgb_size_px=32))
    try:
        groups = []
        for v in values:
            cfg = RolloutSettings(**settings, **{name: v})
            rng, gen = np.random.default_rng(seed), torch.Generator().manual_seed(seed)
            groups.append(sample_group(model, sim, *episode, cfg, rng, gen))
        return groups
    finally:
        sim.close()


def test_the_progress_term_adds_the_chunks_geodesic_progress_and_nothing_else(
    init_checkpoint, episode
):
    model = MapDreamModel.load(init_checkpoint)
    off, on = _groups_by(model, episode, 2, "progress_coef", (0.0, 0.5), group_size=3,
                         rollout_steps=2, expert_in_group=1.0)  # fmt: skip
    assert (off.progress_reward == 0).all()
    # the term reads the simulator only: the same samples, action and format rewards
    assert torch.equal(off.action_tokens, on.action_tokens)
    assert torch.equal(off.action_reward, on.action_reward)
    torch.testing.assert_close(on.rewards, on.action_reward + on.format_reward + on.progress_reward)
    assert ((on.progress_reward >= -0.5) & (on.progress_reward <= 0.5)).all()
    forward = model.actions.action_ids[Action.MOVE_FORWARD]
    moved = (on.action_tokens[:, :3] == forward).any(1)
    assert (on.progress_reward[~moved] == 0).all()  # turns and STOP do not move the agent
    experts = on.progress_reward[::3][moved[::3]]  # a* walks the shortest path
    assert len(experts) and (experts > 0).all()


def test_the_progress_term_must_not_be_negative(tmp_path) -> None:
    with pytest.raises(ValueError, match="--progress-coef"):
        RFTConfig(out=str(tmp_path / "o"), progress_coef=-1.0).validate()


def _cfg(init, out, **kw) -> RFTConfig:
    """A few small steps. The training tests start from the shipped SPT model: an untrained
    tiny policy's chunks are all malformed, so every reward (and advantage) would be 0."""
    values = dict(
        init=str(init), out=str(out), steps=4, group_size=4, rollout_steps=2, groups_per_step=1,
        scenes=1, lr=1e-4, warmup_steps=1, checkpoint_every=2, keep_checkpoints=1, val_every=0,
        threads=1,
    )  # fmt: skip
    return RFTConfig(**(values | kw))


def test_the_job_writes_a_verified_checkpoint_metrics_and_plots(init_checkpoint, tmp_path):
    cfg = _cfg(DEFAULT_CHECKPOINT, tmp_path / "run")
    model = run_rft(cfg, progress=False)
    out = tmp_path / "run"
    loaded = MapDreamModel.load(out / "checkpoint")
    start = MapDreamModel.load(DEFAULT_CHECKPOINT)
    assert loaded.version == model.version == f"{start.version}+rft-seed0-step00004"
    moved = any(
        not torch.equal(a, b)
        for a, b in zip(loaded.policy.parameters(), start.policy.parameters(), strict=True)
    )
    assert moved  # the policy was trained
    for name in ("frame_encoder", "bev_tokenizer"):  # frozen in stage 2
        a, b = getattr(loaded, name).state_dict(), getattr(start, name).state_dict()
        assert all(torch.equal(a[k], b[k]) for k in a)
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    steps = [r for r in rows if r["stage"] == "rft"]
    assert [r["step"] for r in steps] == [1, 2, 3, 4]
    for key in ("reward", "action_reward", "format_valid_rate", "clip_frac", "approx_kl",
                "policy_entropy", "map_entropy", "progress_reward"):  # fmt: skip
        assert all(np.isfinite(r[key]) for r in steps), key
    assert [p.name for p in sorted((out / "checkpoints").iterdir())] == ["step-00002"]
    assert {p.name for p in (out / "plots").iterdir()} >= {"rft_reward.png", "rft_ratio.png"}


def test_validation_runs_the_evaluator_on_the_subset(init_checkpoint, tmp_path):
    cfg = _cfg(init_checkpoint, tmp_path / "v", val_episodes=2, val_split="val_seen")
    record = validate(MapDreamModel.load(init_checkpoint), init_checkpoint, cfg, 7)
    assert record["stage"] == "val" and record["step"] == 7
    assert 0 <= record["sr"] <= 100 and record["ne"] >= 0
    summary = json.loads((tmp_path / "v" / "val" / "step-00007" / "summary.json").read_text())
    assert summary["episodes"] == 2 and summary["split"] == "val_seen"


def test_a_resumed_run_equals_an_uninterrupted_one(tmp_path):
    run_rft(_cfg(DEFAULT_CHECKPOINT, tmp_path / "a", steps=3), progress=False)
    run_rft(_cfg(DEFAULT_CHECKPOINT, tmp_path / "b", steps=2), progress=False)
    run_rft(_cfg(DEFAULT_CHECKPOINT, tmp_path / "b", steps=3, resume=True), progress=False)
    a = load_file(tmp_path / "a" / "checkpoint" / "policy.safetensors")
    b = load_file(tmp_path / "b" / "checkpoint" / "policy.safetensors")
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_freezing_a_module_leaves_it_unchanged(init_checkpoint, tmp_path):
    model = run_rft(_cfg(init_checkpoint, tmp_path / "p", steps=2, freeze_map=True), False)
    start = MapDreamModel.load(init_checkpoint)
    a, b = model.map_module.state_dict(), start.map_module.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--group-size", "1"], "group-size must be >= 2"),
        (["--freeze-map", "--freeze-policy"], "nothing to train"),
        (["--steps", "0"], "steps must be >= 1"),
        (["--stop-radius-m", "3.5"], "stop-radius-m"),
        (["--goal-start-frac", "1.5"], "goal-start-frac"),
        (["--expert-in-group", "-0.1"], "expert-in-group"),
    ],
)
def test_bad_flags_are_clear_errors(init_checkpoint, tmp_path, flags, message):
    with pytest.raises(SystemExit, match=message):
        main(["rft", "--init", str(init_checkpoint), "--out", str(tmp_path / "x"), *flags])


def test_a_missing_init_or_a_used_out_dir_is_a_clear_error(init_checkpoint, tmp_path):
    with pytest.raises(SystemExit, match="error: .*missing"):
        main(["rft", "--init", str(tmp_path / "missing"), "--out", str(tmp_path / "y")])
    used = tmp_path / "used"
    (used / "checkpoint").mkdir(parents=True)
    with pytest.raises(SystemExit, match="holds a run"):
        main(["rft", "--init", str(init_checkpoint), "--out", str(used)])


def test_smoke_settings_and_push_flags_reach_the_config():
    from mapdream_trainer.cli import build_parser
    from mapdream_trainer.rft import config_from_args

    args = build_parser().parse_args(
        ["rft", "--smoke", "--push", "http://a:1", "--push", "zenoh", "--steps", "3"]
    )
    cfg = config_from_args(args)
    assert cfg.push == "http://a:1,zenoh" and cfg.steps == 3 and cfg.group_size == 4
    assert dataclasses.asdict(cfg)["val_episodes"] == 1


def _ddp_worker(rank: int, port: int, out: str) -> None:
    env = {"RANK": str(rank), "WORLD_SIZE": "2", "LOCAL_RANK": str(rank)}
    os.environ.update({**env, "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    model = run_rft(_cfg(DEFAULT_CHECKPOINT, Path(out), steps=2), progress=False)
    tensors = {f"policy.{k}": v for k, v in model.policy.state_dict().items()}
    tensors |= {f"map_module.{k}": v for k, v in model.map_module.state_dict().items()}
    save_file(tensors, Path(out) / f"weights{rank}.safetensors")


def test_ddp_two_cpu_ranks_keep_identical_parameters(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    mp.spawn(_ddp_worker, args=(port, str(tmp_path)), nprocs=2, join=True)
    w0, w1 = (load_file(tmp_path / f"weights{r}.safetensors") for r in (0, 1))
    assert w0.keys() == w1.keys()
    assert all(torch.equal(w0[k], w1[k]) for k in w0)
    start = MapDreamModel.load(DEFAULT_CHECKPOINT).policy.state_dict()
    assert any(not torch.equal(w0[f"policy.{k}"], v) for k, v in start.items())
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["samples"] > 0 for r in rows if r["stage"] == "rft"] == [True, True]


def test_start_states_cover_the_whole_path_and_the_goal_region_on_demand():
    rng = np.random.default_rng(0)
    anywhere = [roll_in_length(50, 0.0, rng) for _ in range(2000)]
    assert min(anywhere) == 0 and max(anywhere) == 49  # 49 moves: the STOP state included
    near = [roll_in_length(50, 1.0, rng) for _ in range(500)]
    assert min(near) == 49 - GOAL_WINDOW and max(near) == 49
    assert roll_in_length(1, 0.5, rng) == 0  # a path that is only STOP


def test_a_guided_map_module_trains_only_frozen(tokenizer, tmp_path):
    config = dataclasses.replace(tiny_config(tokenizer.vocab_size), map_guidance=1.5)
    model = build_model(config, tokenizer, seed=0).eval()
    guided = decisive(model).save(tmp_path / "guided", "spt-guided", "test")
    assert MapDreamModel.load(guided).map_module.guidance == 1.5  # the config keeps it
    with pytest.raises(SystemExit, match="guidance 1.5: RFT can train its map module only"):
        main(["rft", "--init", str(guided), "--out", str(tmp_path / "x")])


def test_a_dreaming_model_trains_on_one_map_and_is_saved_dreaming(init_checkpoint, tmp_path):
    model = MapDreamModel.load(init_checkpoint)
    model.set_map_dreams(4, 0.5)
    dreaming = model.save(tmp_path / "dreaming", "spt-dreams", "test")
    cfg = dataclasses.replace(_cfg(dreaming, tmp_path / "run"), steps=2, checkpoint_every=1)
    trained = run_rft(cfg, progress=False)
    assert trained.config.map_samples == 1  # GRPO's log-probs are of one sampled map a step
    for path in (tmp_path / "run" / "checkpoint", tmp_path / "run" / "checkpoints" / "step-00001"):
        saved = MapDreamModel.load(path).config
        assert (saved.map_samples, saved.map_temperature) == (4, 0.5)


def test_a_gated_init_keeps_its_gate_and_rolls_out_ungated(init_checkpoint, episode, tmp_path):
    from mapdream.model.stop_gate import StopGate

    model = MapDreamModel.load(init_checkpoint)
    gate = StopGate(model.config, model.config.map_module.d_model)
    model.add_stop_gate(gate.eval(), threshold=0.7)
    model.save(tmp_path / "gated", "gated", "test")
    run_rft(_cfg(tmp_path / "gated", tmp_path / "run", steps=2), progress=False)
    loaded = MapDreamModel.load(tmp_path / "run" / "checkpoint")
    assert loaded.config.stop_gate and loaded.config.stop_gate_threshold == 0.7
    for k, v in gate.state_dict().items():  # RFT trains the map and policy, not the gate
        assert torch.equal(loaded.stop_gate.state_dict()[k], v)
    # the rollouts ran ungated (GRPO's log-probs replay no veto): a gate that acts is refused
    with pytest.raises(ValueError, match="RFT rolls out ungated"):
        _one_group(model, episode, RolloutSettings(group_size=2, rollout_steps=1), seed=0)


def test_the_cli_has_the_products_flags_only(capsys):
    with pytest.raises(SystemExit):
        main(["rft", "--help"])
    flags = [line.split()[0].rstrip(",") for line in capsys.readouterr().out.splitlines()
             if line.startswith("  -")]  # fmt: skip
    assert len(flags) <= 32  # issue 40's bound (30, -h included), --precision, --runtime
    assert {"--steps", "--expert-in-group", "--progress-coef", "--push", "--smoke"} <= set(flags)
    assert not set(flags) & {"--updates-per-batch", "--warmup-steps", "--admin-token"}
    for gone in (["--gated-rollouts"], ["--wrong-stop-penalty", "1"], ["--skip-start-val"]):
        with pytest.raises(SystemExit, match="2"):
            main(["rft", *gone])


def test_rollouts_on_onnx_runtime_give_the_eager_run(init_checkpoint, tmp_path):
    """--runtime ort decodes the rollouts' tokens on ONNX Runtime, re-exported after every
    update: the same sampled tokens (same generator draws), so the same rewards and nearly
    the same weights as eager torch's run."""
    runs = {}
    for runtime in ("torch", "ort"):
        out = tmp_path / runtime
        run_rft(_cfg(init_checkpoint, out, steps=2, runtime=runtime), progress=False)
        rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
        runs[runtime] = (
            [(r["reward"], r["action_reward"]) for r in rows if r["stage"] == "rft"],
            load_file(out / "checkpoint" / "policy.safetensors"),
        )
    assert runs["ort"][0] == runs["torch"][0]
    for k, v in runs["torch"][1].items():
        torch.testing.assert_close(runs["ort"][1][k], v, rtol=0, atol=1e-5)
