"""`mapdream-trainer spt --init-from <janus checkpoint>`: a smoke run through the CLI on
`init-backbone --size tiny` and a tiny collected sample set, and its refusals."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("transformers")

from mapdream.backbones.janus.model import JanusBackboneModel
from mapdream.backbones.registry import backbone_of, load_model
from mapdream.model.context import history_slots
from mapdream_trainer.cli import main
from mapdream_trainer.sample_table import SampleTable
from mapdream_trainer.spt_janus import JanusSamples, janus_checkpoint
from tests.trainer.test_spt import write_samples

STEPS = ["--map-steps", "4", "--policy-steps", "6", "--batch-size", "2"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("janus") / "tiny"
    assert main(["init-backbone", "--backbone", "janus", "--size", "tiny", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def samples(tmp_path_factory) -> Path:
    # rollouts of 12 states: the last ones show 9 of their frames, not all
    return write_samples(tmp_path_factory.mktemp("samples"), shards=1, rollouts=2, states=12)


def _spt(tiny: Path, samples: Path, out: Path, *extra: str) -> int:
    argv = ["spt", "--init-from", str(tiny), "--data", str(samples), "--out", str(out)]
    return main([*argv, "--smoke", *STEPS, *extra])


@pytest.fixture(scope="module")
def run(tiny, samples, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "spt"
    return out, _spt(tiny, samples, out)


def _records(out: Path, stage: str) -> list[dict]:
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    return [r for r in rows if r["stage"] == stage]


def test_the_smoke_run_writes_a_verified_janus_checkpoint_with_trained_weights(run, tiny):
    out, rc = run
    assert rc == 0
    ckpt = out / "checkpoint"
    assert backbone_of(ckpt) == "janus"
    trained, init = load_model(ckpt), JanusBackboneModel.load(tiny)
    assert isinstance(trained, JanusBackboneModel)
    assert trained.version == "spt-janus-tiny-seed0"
    before, after = init.state_dict(), trained.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert any(k.startswith("map_module.janus.model.language_model.") for k in changed)
    assert any(k.startswith("policy.net.llm.") for k in changed)
    assert any(k.startswith("policy.net.vision_tower.") for k in changed)
    # Janus's VQ model is frozen: the GT maps' ids and the frames' ids stay what they were
    assert not any(".vqmodel." in k for k in changed)
    assert (out / "plots" / "janus_loss.png").is_file()


def test_both_losses_fall_each_for_its_own_steps_and_the_answers_are_checked(run):
    out, _ = run
    rows = _records(out, "janus")
    assert [r["step"] for r in rows] == list(range(1, 7))
    values = [v for r in rows for k, v in r.items() if k != "stage"]
    assert all(math.isfinite(v) for v in values)
    maps = [r["map_loss"] for r in rows if "map_loss" in r]
    actions = [r["action_loss"] for r in rows]
    assert len(maps) == 4 and maps[-1] < maps[0] and actions[-1] < actions[0], (maps, actions)
    assert all(r["lr_map"] == 0.0 for r in rows[4:]) and rows[-1]["lr_action"] > 0
    (answers,) = _records(out, "answers")
    assert answers["samples"] == 8 and 0.0 <= answers["valid_frac"] <= 1.0


def test_a_sample_is_what_the_served_step_shows(samples, tiny):
    table, model = SampleTable(str(samples), 1, False), JanusBackboneModel.load(tiny)
    data = JanusSamples(table, model)
    last = 11  # rollout 0's last state: 12 frames so far, 9 shown, first and current kept
    rows = data.frame_rows(last)
    assert rows == history_slots(12, 9) and rows[0] == 0 and rows[-1] == last
    assert data.frame_rows(0) == [0]
    first, s = data.batch(torch.tensor([0, last]))
    assert len(first.frames) == 1 and len(s.frames) == 9
    assert np.array_equal(s.frames[-1], table.index.frame(0, last))
    assert s.gt_bev.shape == (96, 96, 3) and s.instruction == table.instruction(last)
    labels = [int(a) for a in table.labels[last]]
    cut = labels.index(0) + 1 if 0 in labels else len(labels)  # up to the first STOP
    assert list(s.expert) == labels[:cut]
    # the ids kept for the frozen VQ model are the ones the served step computes
    entries, _ = model.encode_frames(s.frames)
    assert torch.equal(s.frame_ids, torch.stack([e.vq_ids for e in entries]))
    assert torch.equal(s.map_ids, model.bev_tokenizer.encode(torch.from_numpy(s.gt_bev[None]))[0])
    assert torch.equal(first.frame_ids[0], s.frame_ids[0])  # frame 0, once computed


def test_init_from_finds_a_janus_checkpoint_or_a_janus_run(run, tiny, tmp_path):
    out, _ = run
    assert janus_checkpoint(str(tiny)) == tiny
    assert janus_checkpoint(str(out)) == out / "checkpoint"
    assert janus_checkpoint(str(tmp_path)) is None  # not a janus checkpoint: compact SPT's


@pytest.mark.parametrize(
    ("flag", "named"),
    [
        (["--no-map"], "--no-map"),
        (["--gt-maps"], "--gt-maps"),
        (["--goal-loss-weight", "0.5"], "--goal-loss-weight"),
        (["--until", "map"], "--until"),
        (["--resume"], "--resume"),
        (["--policy-from", "x"], "--policy-from"),
    ],
)
def test_a_compact_only_flag_is_a_one_line_error(tiny, samples, tmp_path, flag, named):
    with pytest.raises(SystemExit) as err:
        _spt(tiny, samples, tmp_path / "out", *flag)
    message = str(err.value)
    assert message.startswith(f"error: {named} is a compact SPT option") and "\n" not in message
    assert not (tmp_path / "out").exists()  # refused before anything is written


def test_bad_runs_are_one_line_errors(run, tiny, samples, tmp_path):
    out, _ = run
    with pytest.raises(SystemExit, match="holds a run"):
        _spt(tiny, samples, out)
    with pytest.raises(SystemExit, match="--policy-steps must be >= 1"):
        _spt(tiny, samples, tmp_path / "a", "--policy-steps", "0")
    with pytest.raises(SystemExit, match="manifest.json"):
        _spt(tiny, tmp_path / "no-samples", tmp_path / "b")
    odd = tmp_path / "odd"
    shutil.copytree(tiny, odd)
    config = json.loads((odd / "config.json").read_text())
    (odd / "config.json").write_text(json.dumps({**config, "backbone": "llava"}))
    with pytest.raises(SystemExit, match="unknown backbone 'llava'"):
        _spt(odd, samples, tmp_path / "c")


def test_a_bf16_smoke_run_trains_in_autocast_and_writes_a_float32_checkpoint(
    tiny, samples, tmp_path
):
    out = tmp_path / "bf16"
    steps = ["--map-steps", "2", "--policy-steps", "2", "--batch-size", "2"]
    argv = ["spt", "--init-from", str(tiny), "--data", str(samples), "--out", str(out)]
    assert main([*argv, "--smoke", *steps, "--precision", "bf16"]) == 0
    (config,) = _records(out, "config")
    assert config["spt"]["precision"] == "bf16"
    rows = _records(out, "janus")
    assert [r["step"] for r in rows] == [1, 2]
    for key in ("loss", "map_loss", "action_loss", "grad_norm"):
        assert all(math.isfinite(r[key]) for r in rows), key
    # fp32 master weights: what trained under autocast is written, and loads, in float32
    trained, init = load_model(out / "checkpoint"), JanusBackboneModel.load(tiny)
    assert {p.dtype for p in trained.parameters()} == {torch.float32}
    before, after = init.state_dict(), trained.state_dict()
    assert not torch.equal(
        before["policy.net.llm.model.layers.0.mlp.up_proj.weight"],
        after["policy.net.llm.model.layers.0.mlp.up_proj.weight"],
    )


def test_a_bad_precision_is_a_one_line_error_for_either_backbone(tiny, samples, tmp_path):
    with pytest.raises(SystemExit) as err:
        _spt(tiny, samples, tmp_path / "a", "--precision", "fp16")
    assert str(err.value) == "error: --precision must be one of fp32, bf16, got 'fp16'"
    assert not (tmp_path / "a").exists()
    # the compact SPT (no janus --init-from) refuses bf16 by name, before reading anything
    argv = ["spt", "--data", str(samples), "--out", str(tmp_path / "b"), "--precision", "bf16"]
    with pytest.raises(SystemExit) as err:
        main(argv)
    message = str(err.value)
    assert "janus backbone only" in message and "compact" in message and "\n" not in message
    assert not (tmp_path / "b").exists()
