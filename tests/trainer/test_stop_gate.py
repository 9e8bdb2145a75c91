"""`mapdream-trainer stop-gate` on a tiny collection: its labels, its scores, the room-gated
checkpoint it writes, resuming, a gate given as it is, and the refusals."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from mapdream.model.mapdream_model import MapDreamModel, build_model
from mapdream.model.stop_gate import StopGate
from mapdream.pipeline import new_session, step
from mapdream.sim.r2r_format import read_split
from mapdream.sim.scene import ROOM_TYPES
from mapdream_trainer.cli import main
from mapdream_trainer.collect import CollectConfig, collect
from mapdream_trainer.sample_table import SampleTable
from mapdream_trainer.stop_gate import StopGateConfig, build_gate, run
from mapdream_trainer.stop_gate_data import goal_distances, held_out, room_labels
from mapdream_trainer.stop_gate_scores import reach_scores
from tests.tiny_models import tiny_config


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    """2 houses x 1 episode, an oracle replay and a noisy-expert rollout each."""
    out = tmp_path_factory.mktemp("samples")
    cfg = CollectConfig(n_scenes=2, episodes_per_scene=1, dagger_fraction=0.5, shard_size=2)
    collect(cfg, out, workers=1, progress=False)
    return out


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, tokenizer):
    path = tmp_path_factory.mktemp("ckpt") / "model"
    build_model(tiny_config(tokenizer.vocab_size), tokenizer, seed=0).save(path)
    return path


def _config(collected, checkpoint, out, **overrides) -> StopGateConfig:
    base = dict(checkpoint=str(checkpoint), data=str(collected), out=str(out), steps=6,
                batch_size=4, checkpoint_every=3, log_every=1, val_houses=0, threads=1)  # fmt: skip
    return StopGateConfig(**{**base, **overrides})


def test_labels_are_the_geodesic_distance_to_the_goal(collected, tmp_path):
    table = SampleTable(str(collected), 4, progress=False)
    distance = goal_distances(table, [str(tmp_path)], progress=False)
    assert distance.shape == (len(table),)
    episodes, _, _ = read_split(collected / "episodes", "train")
    by_id = {e.episode_id: e for e in episodes}
    for r, meta in enumerate(table.metas):
        rows = torch.nonzero(table.rollout == r).squeeze(1)
        first, last = distance[rows[0]].item(), distance[rows[-1]].item()
        assert first == pytest.approx(by_id[meta["episode_id"]].geodesic_distance_m, abs=0.3)
        if meta["kind"] == "oracle":  # the reference path ends at the goal
            assert last < 1.0
    assert any((tmp_path / "goal_distance").iterdir())  # cached: the second call reads it
    torch.testing.assert_close(goal_distances(table, [str(tmp_path)], progress=False), distance)


def test_scores_count_pairs_and_the_thresholds_verdicts():
    reach = torch.tensor([0.1, 0.4, 0.35, 0.8])
    near = torch.tensor([False, False, True, True])
    s = reach_scores(reach, near, 0.5)
    assert s["auc"] == pytest.approx(0.75)  # 3 of the 4 near-far pairs in order
    assert s["far_vetoed"] == 1.0 and s["near_allowed"] == 0.5 and s["near_share"] == 0.5
    assert reach_scores(torch.tensor([0.5, 0.5]), torch.tensor([True, False]), 0.5)["auc"] == 0.5
    with pytest.raises(ValueError, match="both near and far"):
        reach_scores(reach, torch.ones(4, dtype=torch.bool), 0.5)


def test_a_run_writes_a_gated_checkpoint_and_resumes(collected, checkpoint, tmp_path):
    cfg = _config(collected, checkpoint, tmp_path / "run", threshold=0.7)
    summary = run(cfg, progress=False)
    model = MapDreamModel.load(tmp_path / "run" / "checkpoint")
    assert model.stop_gate is not None and model.config.stop_gate_threshold == 0.7
    assert model.version.endswith("+room-gate") and summary["train_states"] > 0
    assert model.config.stop_gate_room_types == len(ROOM_TYPES)
    plain = MapDreamModel.load(checkpoint)
    for name in ("frame_encoder", "map_module", "policy"):  # only the gate is new
        a, b = plain.components()[name].state_dict(), model.components()[name].state_dict()
        assert all(torch.equal(a[k], b[k]) for k in a)
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").open()]
    assert [r["step"] for r in rows] == list(range(1, 7))
    assert all(np.isfinite(r["loss"]) for r in rows)
    (result,) = step(
        model, [new_session(model, "go to the kitchen")], [[np.zeros((96, 96, 3), np.uint8)]]
    )
    assert 0.0 <= result.goal_reach <= 1.0
    with pytest.raises(ValueError, match="--resume"):
        run(cfg, progress=False)
    with pytest.raises(ValueError, match=r"other settings.*steps"):
        run(dataclasses.replace(cfg, resume=True, steps=8), progress=False)
    run(dataclasses.replace(cfg, resume=True), progress=False)  # finished: the same gate again
    again = MapDreamModel.load(tmp_path / "run" / "checkpoint")
    for k, v in model.stop_gate.state_dict().items():
        assert torch.equal(v, again.stop_gate.state_dict()[k])


def test_a_gated_checkpoint_gets_the_new_gate_instead_of_its_own(collected, checkpoint, tmp_path):
    # a one-logit reach gate, as the checkpoints of that negative result carry
    plain = MapDreamModel.load(checkpoint)
    plain.add_stop_gate(StopGate(plain.config, plain.config.map_module.d_model).eval(), 0.5)
    plain.save(tmp_path / "reach", plain.version + "+stop-gate")
    first = MapDreamModel.load(tmp_path / "reach")
    assert first.stop_gate.head.out_features == 1
    again = _config(collected, tmp_path / "reach", tmp_path / "b")
    assert run(again, progress=False)["replaced_gate"]
    model = MapDreamModel.load(tmp_path / "b" / "checkpoint")
    assert model.version == MapDreamModel.load(checkpoint).version + "+room-gate"
    assert model.config.stop_gate_room_types > 0 and model.stop_gate.head.out_features > 1
    for name in ("frame_encoder", "map_module", "policy"):
        a, b = first.components()[name].state_dict(), model.components()[name].state_dict()
        assert all(torch.equal(a[k], b[k]) for k in a)


def test_held_out_houses_are_scored(collected, checkpoint, tmp_path):
    table = SampleTable(str(collected), 4, progress=False)
    split = [v for v in range(1, 10) if 0 < held_out(table, v).sum() < len(table)]
    assert split, "the 2 houses hash alike"  # a stable hash: true for this collection
    cfg = _config(collected, checkpoint, tmp_path / "run", val_houses=split[0], val_states=10**6)
    summary = run(cfg, progress=False)
    assert summary["val"]["states"] == int(held_out(table, split[0]).sum())
    assert summary["train_states"] + summary["val"]["states"] == len(table)
    assert 0.0 <= summary["val"]["auc"] <= 1.0
    acc = summary["room_accuracy"]
    assert all(0.0 <= acc[k] <= 1.0 for k in ("here", "goal", "match", "match_share"))


def test_bad_runs_are_refused(collected, checkpoint, tmp_path, tokenizer):
    wide = tiny_config(tokenizer.vocab_size)
    wide = dataclasses.replace(wide, policy=dataclasses.replace(wide.policy, d_model=48))
    build_model(wide, tokenizer).save(tmp_path / "wide")
    with pytest.raises(ValueError, match="--reader"):
        run(_config(collected, checkpoint, tmp_path / "c", reader=str(tmp_path / "wide")))
    with pytest.raises(ValueError, match="--val-houses must be in 0..9"):
        _config(collected, checkpoint, tmp_path / "d", val_houses=10)
    with pytest.raises(SystemExit, match=r"--threshold must be in \[0, 1\]"):
        main(["stop-gate", "--threshold", "2", "--out", str(tmp_path / "e")])


def test_eval_sets_the_gate_of_a_gated_checkpoint(collected, checkpoint, tmp_path):
    from mapdream_trainer.evaluate import EvalConfig, load_model

    run(_config(collected, checkpoint, tmp_path / "run"), progress=False)
    model = load_model(EvalConfig(checkpoint=tmp_path / "run" / "checkpoint"))
    assert (model.config.stop_gate_threshold, model.config.stop_gate_force) == (0.5, None)
    cfg = EvalConfig(checkpoint=tmp_path / "run" / "checkpoint", stop_gate_threshold=0.0)
    assert load_model(cfg).config.stop_gate_threshold == 0.0
    with pytest.raises(ValueError, match="no stop gate"):
        load_model(EvalConfig(checkpoint=checkpoint, stop_gate_threshold=0.3))
    with pytest.raises(ValueError, match="needs the model agent"):
        EvalConfig(agent="expert", stop_gate_threshold=0.3)
    with pytest.raises(ValueError, match=r"--stop-gate-threshold must be in \[0, 1\]"):
        EvalConfig(stop_gate_threshold=1.5)


def test_room_labels_are_the_rooms_of_the_state_and_of_the_goal(collected, tmp_path):
    from mapdream.sim.house import load_scene

    table = SampleTable(str(collected), 4, progress=False)
    labels = room_labels(table, [str(tmp_path)], progress=False)
    assert labels.shape == (len(table), 2) and labels.dtype == torch.long
    episodes, _, _ = read_split(collected / "episodes", "train")
    by_id = {e.episode_id: e for e in episodes}
    for r, meta in enumerate(table.metas):
        episode = by_id[meta["episode_id"]]
        scene = load_scene(episode.scene_id)
        gx, _, gz = episode.goal_position
        rows = torch.nonzero(table.rollout == r).squeeze(1)
        assert (labels[rows, 1] == ROOM_TYPES.index(scene.nearest_room(gx, gz).room_type)).all()
        x, z, _ = table.poses[int(rows[0])]
        start = scene.nearest_room(float(x), float(z)).room_type
        assert labels[rows[0], 0] == ROOM_TYPES.index(start)
        if meta["kind"] == "oracle":  # the reference path ends in the goal's room
            assert labels[rows[-1], 0] == labels[rows[-1], 1]
    assert any((tmp_path / "room_labels").iterdir())
    torch.testing.assert_close(room_labels(table, [str(tmp_path)], progress=False), labels)


def test_only_the_room_gate_is_trained(collected, checkpoint, tmp_path):
    for gone in ("rooms", "reach", "room-near"):  # the other gates were negative results
        with pytest.raises(ValueError, match="--target must be one of room, got"):
            _config(collected, checkpoint, tmp_path / "x", target=gone)
    for flag in (["--stop-share", "0.5"], ["--init-gate", "x"]):
        with pytest.raises(SystemExit, match="2"):
            main(["stop-gate", *flag])


def test_a_gate_from_another_checkpoint_is_given_as_it_is(
    collected, checkpoint, tmp_path, tokenizer
):
    run(_config(collected, checkpoint, tmp_path / "a", target="room"), progress=False)
    donor = MapDreamModel.load(tmp_path / "a" / "checkpoint")
    twin = build_model(tiny_config(tokenizer.vocab_size, use_map=False), tokenizer, seed=3)
    twin.frame_encoder.load_state_dict(donor.frame_encoder.state_dict())
    twin.save(tmp_path / "twin", "twin")
    cfg = _config(checkpoint=tmp_path / "twin", collected=collected, out=tmp_path / "b",
                  gate_from=str(tmp_path / "a" / "checkpoint"))  # fmt: skip
    summary = run(cfg, progress=False)
    gated = MapDreamModel.load(tmp_path / "b" / "checkpoint")
    assert gated.version == "twin+room-gate" and not gated.config.use_map
    assert summary["model_version"] == "twin+room-gate" and "steps" not in summary["config"]
    assert json.loads((tmp_path / "b" / "summary.json").read_text()) == summary
    for k, v in donor.stop_gate.state_dict().items():
        assert torch.equal(gated.stop_gate.state_dict()[k], v)
    other = build_model(tiny_config(tokenizer.vocab_size), tokenizer, seed=4)
    other.save(tmp_path / "other", "other")
    with pytest.raises(ValueError, match="frame encoder is not"):
        run(dataclasses.replace(cfg, checkpoint=str(tmp_path / "other"), out=str(tmp_path / "c")))
    with pytest.raises(ValueError, match="has no stop gate"):
        run(dataclasses.replace(cfg, gate_from=str(checkpoint), out=str(tmp_path / "d")))
    # a room-near gate (a negative result no longer trained) still loads, transplants, serves
    near = build_gate(donor, donor, 0, len(ROOM_TYPES), near=True)
    donor.add_stop_gate(near.eval(), 0.5)
    donor.save(tmp_path / "near", "donor+room-near-gate")
    run(dataclasses.replace(cfg, gate_from=str(tmp_path / "near"), out=str(tmp_path / "e")))
    gated = MapDreamModel.load(tmp_path / "e" / "checkpoint")
    assert gated.version == "twin+room-near-gate" and gated.config.stop_gate_near
    (result,) = step(
        gated, [new_session(gated, "go to the kitchen")], [[np.zeros((96, 96, 3), np.uint8)]]
    )
    assert 0.0 <= result.goal_reach <= 1.0
