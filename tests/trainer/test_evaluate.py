"""`mapdream-trainer eval`: closed-loop episodes, records, agents and the execution policy."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

import mapdream.pipeline
from mapdream.model.mapdream_model import build_model
from mapdream.sim.bev import BEVSpec
from mapdream.sim.env import MiniWorldSimulator
from mapdream.sim.episode import Action
from mapdream.sim.metrics import METRIC_UUIDS, read_records
from mapdream.sim.simulator import SimConfig
from mapdream_trainer import evaluate as ev
from mapdream_trainer.cli import main
from mapdream_trainer.evaluate import EvalConfig, ModelAgent, evaluate, run_episode
from tests.tiny_models import tiny_config

STOP, FORWARD, LEFT, RIGHT = (int(a) for a in Action)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, tokenizer) -> Path:
    """A saved tiny model (frames at 32 px)."""
    model = build_model(tiny_config(tokenizer.vocab_size), tokenizer, seed=0).eval()
    return model.save(tmp_path_factory.mktemp("ckpt") / "checkpoint", version="tiny-test")


def cfg_for(data_dir: Path, out: Path, **overrides) -> EvalConfig:
    """An EvalConfig on the tiny split (short episodes)."""
    values = {"episodes": 2, "data_dir": data_dir, "out": out, "max_steps": 60} | overrides
    return EvalConfig(**values)


def test_model_agent_writes_valid_records_and_summary(data_dir, checkpoint, tmp_path):
    out = tmp_path / "eval"
    summary = evaluate(cfg_for(data_dir, out, checkpoint=checkpoint, pictures=1), progress=False)
    records = read_records(out / "episodes.jsonl")
    assert [r["episode_id"] for r in records] == [1, 2]
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk == summary and summary["episodes"] == 2
    assert summary["split"] == "val_unseen" and summary["agent"] == "model"
    assert summary["checkpoint"] == str(checkpoint) and summary["model_version"] == "tiny-test"
    assert 0.0 <= summary["format_valid_rate"] <= 1.0 and summary["step_latency_ms"] > 0
    for r in records:
        assert r["steps"] == len(r["actions"]) <= 60
        for key in ("osr", "sr", "spl", "ndtw", "sdtw"):
            assert 0.0 <= r[key] <= 1.0
    for key in METRIC_UUIDS:
        assert summary[key] == pytest.approx(np.mean([r[key] for r in records]), abs=1e-6)
    assert (out / "pictures" / "episode_1_topdown.png").stat().st_size > 0
    assert (out / "pictures" / "episode_1_bev.png").stat().st_size > 0
    assert not (out / "pictures" / "episode_2_topdown.png").exists()


def test_expert_reaches_every_goal(data_dir, tmp_path):
    summary = evaluate(cfg_for(data_dir, tmp_path, agent="expert", max_steps=500), progress=False)
    assert summary["sr"] == 1.0 and summary["spl"] > 0.9 and summary["checkpoint"] is None


def test_generated_split_matches_the_written_one(data_dir, tmp_path):
    read = evaluate(cfg_for(data_dir, tmp_path / "a", agent="expert"), progress=False)
    made = evaluate(cfg_for(None, tmp_path / "b", agent="expert"), progress=False)
    assert read_records(tmp_path / "a" / "episodes.jsonl") == read_records(
        tmp_path / "b" / "episodes.jsonl"
    )
    assert read["sr"] == made["sr"]


def test_skip_episodes_evaluates_the_episodes_after_the_first_k(data_dir, tmp_path):
    both = evaluate(cfg_for(data_dir, tmp_path / "both", agent="random"), progress=False)
    later = evaluate(
        cfg_for(data_dir, tmp_path / "later", agent="random", skip_episodes=1), progress=False
    )
    records = read_records(tmp_path / "both" / "episodes.jsonl")
    # seeded per episode id: the second episode's record does not depend on the first's
    assert read_records(tmp_path / "later" / "episodes.jsonl") == records[1:]
    assert (both["skip_episodes"], later["skip_episodes"], later["episodes"]) == (0, 1, 1)
    with pytest.raises(ValueError, match="no episodes after its first 2"):
        evaluate(cfg_for(data_dir, tmp_path / "none", agent="random", skip_episodes=2))
    with pytest.raises(ValueError, match="--skip-episodes must be >= 0"):
        EvalConfig(skip_episodes=-1)


def test_random_agent_is_seeded(data_dir, tmp_path):
    runs = {}
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        evaluate(cfg_for(data_dir, tmp_path / name, agent="random", seed=seed), progress=False)
        runs[name] = read_records(tmp_path / name / "episodes.jsonl")
    assert runs["a"] == runs["b"]
    assert runs["a"] != runs["c"]


def test_workers_give_the_same_records(data_dir, checkpoint, tmp_path):
    for agent in ("random", "model"):
        for workers in (1, 2):
            cfg = cfg_for(data_dir, tmp_path / f"{agent}{workers}", agent=agent, workers=workers)
            evaluate(cfg if agent == "random" else _with_ckpt(cfg, checkpoint), progress=False)
        one = read_records(tmp_path / f"{agent}1" / "episodes.jsonl")
        assert one == read_records(tmp_path / f"{agent}2" / "episodes.jsonl")


def _with_ckpt(cfg: EvalConfig, checkpoint: Path) -> EvalConfig:
    import dataclasses

    return dataclasses.replace(cfg, checkpoint=checkpoint)


class ScriptedAgent:
    """Returns fixed chunks and remembers how many observations each decision got."""

    def __init__(self, chunks: list[list[int]]) -> None:
        self.chunks, self.seen = chunks, []

    def reset(self, episode, obs) -> None:
        self.calls = iter(self.chunks)
        self.seen = []

    def act(self, observations) -> list[int]:
        self.seen.append(len(observations))
        return next(self.calls, [])


@pytest.mark.parametrize(
    ("chunks", "max_steps", "actions", "seen"),
    [
        ([[]], 500, [STOP], [1]),  # a malformed (empty) chunk is STOP
        ([[LEFT, FORWARD, RIGHT], [RIGHT]], 500, [LEFT, FORWARD, RIGHT, RIGHT, STOP], [1, 3, 1]),
        ([[LEFT, STOP, FORWARD]], 500, [LEFT, STOP], [1]),  # stops early at STOP
        ([[LEFT, LEFT, LEFT], [LEFT, LEFT, LEFT]], 4, [LEFT] * 4, [1, 3]),  # and at max_steps
    ],
)
def test_execution_policy(pairs, chunks, max_steps, actions, seen):
    episode, gt = pairs[0]
    sim = MiniWorldSimulator(SimConfig(rgb=False, max_steps=max_steps))
    agent = ScriptedAgent(chunks)
    record, decisions = run_episode(sim, agent, episode, gt)
    assert record["actions"] == [Action(a).name for a in actions]
    assert agent.seen == seen and decisions == len(seen)
    assert len(record["positions"]) == len(actions) + 1


def test_model_agent_sends_every_frame_and_gt_maps(monkeypatch, pairs, tiny_model):
    real_step, calls = mapdream.pipeline.step, []

    def scripted_step(
        model, sessions, new_frames, sampling, generator, return_bev, override, new_poses,
        reach_override=None,
    ):  # fmt: skip
        assert reach_override is None  # no --oracle-gate
        calls.append((len(new_frames[0]), override))
        assert [len(p) for p in new_poses] == [len(f) for f in new_frames]  # the sim's poses
        (result,) = real_step(
            model, sessions, new_frames, sampling, generator, return_bev, override,
            new_poses=new_poses,
        )  # fmt: skip
        result.actions = (LEFT, FORWARD, RIGHT) if len(calls) < 3 else ()
        return [result]

    monkeypatch.setattr(mapdream.pipeline, "step", scripted_step)
    episode, gt = pairs[0]
    sim = MiniWorldSimulator(SimConfig(rgb_size_px=32), bev_spec=BEVSpec(size_px=96))
    agent = ModelAgent(tiny_model, sim, gt_maps=True, seed=0)
    record, decisions = run_episode(sim, agent, episode, gt)
    sim.close()
    assert record["actions"] == ["TURN_LEFT", "MOVE_FORWARD", "TURN_RIGHT"] * 2 + ["STOP"]
    assert [n for n, _ in calls] == [1, 3, 3] and decisions == 3
    assert agent.session.frames_seen == 7 and len(agent.session.history) == 7
    n_tokens = tiny_model.bev_tokenizer.n_tokens
    assert all(o is not None and o.shape == (1, n_tokens) for _, o in calls)


def test_gt_maps_run_end_to_end(data_dir, checkpoint, tmp_path):
    cfg = cfg_for(data_dir, tmp_path, checkpoint=checkpoint, gt_maps=True, episodes=1)
    assert evaluate(cfg, progress=False)["gt_maps"] is True


def test_cli_table_and_errors(data_dir, tmp_path, monkeypatch, capsys):
    argv = ["eval", "--agent", "expert", "--episodes", "1"]
    assert main([*argv, "--data-dir", str(data_dir), "--out", str(tmp_path / "e")]) == 0
    printed = capsys.readouterr()
    assert "sr" in printed.out
    assert "eval expert" not in printed.err  # no progress bar where stderr is no terminal
    monkeypatch.setattr(ev, "DEFAULT_CHECKPOINT", tmp_path / "missing")
    with pytest.raises(SystemExit, match="not there.*mapdream-trainer spt"):
        main(["eval", "--episodes", "1", "--out", str(tmp_path / "m")])
    with pytest.raises(SystemExit, match="not there"):
        main(["eval", "--checkpoint", str(tmp_path / "nope"), "--out", str(tmp_path / "m")])
    with pytest.raises(SystemExit, match="unknown split"):
        main(["eval", "--agent", "random", "--split", "val_nowhere"])
    with pytest.raises(SystemExit, match="--episodes must be >= 1"):
        main(["eval", "--agent", "random", "--episodes", "0"])
    with pytest.raises(ValueError, match="--gt-maps needs the model agent"):
        EvalConfig(agent="expert", gt_maps=True)


def test_batched_lock_step_episodes_equal_one_at_a_time(data_dir, tmp_path):
    """The shipped model (the tiny one stops at once) on short episodes: same records."""
    records = {}
    for batch in (1, 2):
        cfg = cfg_for(data_dir, tmp_path / f"b{batch}", checkpoint=ev.DEFAULT_CHECKPOINT,
                      max_steps=24, batch=batch, pictures=1)  # fmt: skip
        summary = evaluate(cfg, progress=False)
        assert summary["episodes"] == 2 and summary["format_valid_rate"] is not None
        records[batch] = read_records(tmp_path / f"b{batch}" / "episodes.jsonl")
        assert (tmp_path / f"b{batch}" / "pictures" / "episode_1_topdown.png").is_file()
    assert [r["actions"] for r in records[1]] == [r["actions"] for r in records[2]]
    assert all(len(r["actions"]) > 3 for r in records[1])  # the episodes did move


def test_batch_needs_the_model_agent(tmp_path):
    with pytest.raises(ValueError, match="batch"):
        EvalConfig(agent="expert", batch=4)
    with pytest.raises(ValueError, match="batch"):
        EvalConfig(batch=0)


def _stopper(tokenizer, tmp_path: Path) -> Path:
    """A tiny model whose policy says STOP first, then FORWARD, whatever it sees."""
    model = build_model(tiny_config(tokenizer.vocab_size), tokenizer, seed=0).eval()
    stop, forward = model.actions.action_ids[STOP], model.actions.action_ids[FORWARD]
    with torch.no_grad():  # a constant final hidden state e_0, read by column 0 of the head
        model.policy.net.ln_f.weight.zero_()
        model.policy.net.ln_f.bias.zero_()
        model.policy.net.ln_f.bias[0] = 1.0
        model.policy.text.weight[:, 0] = 0.0
        model.policy.text.weight[stop, 0], model.policy.text.weight[forward, 0] = 10.0, 5.0
    return model.save(tmp_path / "stopper")


def test_the_oracle_gate_lets_the_agent_stop_only_near_the_goal(data_dir, tokenizer, tmp_path):
    ckpt = _stopper(tokenizer, tmp_path)
    free = evaluate(cfg_for(data_dir, tmp_path / "free", checkpoint=ckpt), progress=False)
    assert free["steps"] == 1.0  # it stops at once
    cfg = cfg_for(data_dir, tmp_path / "gated", checkpoint=ckpt, oracle_gate=True, batch=2)
    gated = evaluate(cfg, progress=False)
    records = read_records(tmp_path / "gated" / "episodes.jsonl")
    assert gated["oracle_gate"] and gated["steps"] > 1 and gated["stop_gate_force"] is None
    for r in records:  # a STOP only within the success distance, else out of steps
        assert not r["stop_called"] or r["distance_final_m"] <= 3.0
    with pytest.raises(ValueError, match="--oracle-gate needs the model agent"):
        EvalConfig(agent="expert", oracle_gate=True)


def test_a_cut_off_evaluation_resumes_where_it_stopped(data_dir, tmp_path, monkeypatch):
    whole = tmp_path / "whole"
    evaluate(cfg_for(data_dir, whole, agent="random"), progress=False)  # the tiny split's 2
    out, ran = tmp_path / "cut", []
    run_many = ev.Runner.run_many

    def cut_after_one(self, jobs):
        if ran:
            raise KeyboardInterrupt  # the machine went away mid-run
        ran.extend(index for index, _, _ in jobs)
        return run_many(self, jobs)

    monkeypatch.setattr(ev.Runner, "run_many", cut_after_one)
    with pytest.raises(KeyboardInterrupt):
        evaluate(cfg_for(data_dir, out, agent="random"), progress=False)
    assert not (out / "episodes.jsonl").exists()
    assert len((out / "progress.jsonl").read_text().splitlines()) == 1 + 1  # header, episode 1

    with pytest.raises(ValueError, match="differs in seed.*--fresh"):
        evaluate(cfg_for(data_dir, out, agent="random", seed=5), progress=False)
    ran.clear()
    monkeypatch.setattr(ev.Runner, "run_many", lambda self, jobs: ran.extend(jobs) or
                        run_many(self, jobs))  # fmt: skip
    summary = evaluate(cfg_for(data_dir, out, agent="random"), progress=False)
    assert [index for index, _, _ in ran] == [1]  # only the episode that had not finished
    assert summary["resumed_episodes"] == 1 and summary["episodes"] == 2
    assert read_records(out / "episodes.jsonl") == read_records(whole / "episodes.jsonl")
    assert not (out / "progress.jsonl").exists()


def test_fresh_discards_a_cut_off_run_and_a_torn_line_runs_again(data_dir, tmp_path):
    out = tmp_path / "e"
    evaluate(cfg_for(data_dir, out, agent="random"), progress=False)
    first = read_records(out / "episodes.jsonl")
    progress = out / "progress.jsonl"
    progress.write_text("not json\n")
    with pytest.raises(ValueError, match="not an evaluation's progress file.*--fresh"):
        evaluate(cfg_for(data_dir, out, agent="random"), progress=False)
    summary = evaluate(cfg_for(data_dir, out, agent="random", fresh=True), progress=False)
    assert summary["resumed_episodes"] == 0 and read_records(out / "episodes.jsonl") == first

    header = json.dumps({"identity": ev.identity(cfg_for(data_dir, out, agent="random"))})
    line = json.dumps({"index": 0, "result": {"record": first[0], "decisions": 1}})
    progress.write_text(f"{header}\n{line}\n{line[:20]}")  # killed while writing episode 2
    summary = evaluate(cfg_for(data_dir, out, agent="random"), progress=False)
    assert summary["resumed_episodes"] == 1 and read_records(out / "episodes.jsonl") == first


def test_the_checkpoint_limits_come_from_the_environment(
    data_dir, checkpoint, tmp_path, monkeypatch
):
    """A paper-size janus checkpoint is evaluated with the server's raised limits; here a
    limit below the tiny model's size shows that the evaluator reads them."""
    from mapdream.model.checkpoint import CheckpointError

    monkeypatch.setenv("MAPDREAM_MAX_CHECKPOINT_PARAMETERS", "1000")
    with pytest.raises(CheckpointError, match="accepts at most 1,000"):
        ev.load_model(cfg_for(data_dir, tmp_path / "eval", checkpoint=checkpoint))
    monkeypatch.setenv("MAPDREAM_MAX_CHECKPOINT_PARAMETERS", "many")
    with pytest.raises(ValueError, match="MAPDREAM_MAX_CHECKPOINT_PARAMETERS must be an integer"):
        ev.load_model(cfg_for(data_dir, tmp_path / "eval", checkpoint=checkpoint))
