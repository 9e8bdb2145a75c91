"""`mapdream-trainer stop-gate` on a tiny collection: its labels, its scores, the gated
checkpoint it writes, resuming and the refusals."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch

from mapdream.model.mapdream_model import MapDreamModel, build_model
from mapdream.pipeline import new_session, step
from mapdream.sim.r2r_format import read_split
from mapdream_trainer.cli import main
from mapdream_trainer.collect import CollectConfig, collect
from mapdream_trainer.sample_table import SampleTable
from mapdream_trainer.stop_gate import (
    StopGateConfig,
    goal_distances,
    held_out,
    policy_stops,
    reach_scores,
    room_labels,
    run,
)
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
    assert distance.shape == (table.n_real,)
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
    assert model.version.endswith("+stop-gate") and summary["train_states"] > 0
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
    assert 0.0 < result.goal_reach < 1.0
    with pytest.raises(ValueError, match="--resume"):
        run(cfg, progress=False)
    with pytest.raises(ValueError, match=r"other settings.*steps"):
        run(dataclasses.replace(cfg, resume=True, steps=8), progress=False)
    run(dataclasses.replace(cfg, resume=True), progress=False)  # finished: the same gate again
    again = MapDreamModel.load(tmp_path / "run" / "checkpoint")
    for k, v in model.stop_gate.state_dict().items():
        assert torch.equal(v, again.stop_gate.state_dict()[k])


def test_a_gated_checkpoint_gets_the_new_gate_instead_of_its_own(collected, checkpoint, tmp_path):
    run(_config(collected, checkpoint, tmp_path / "a"), progress=False)
    first = MapDreamModel.load(tmp_path / "a" / "checkpoint")
    again = _config(collected, tmp_path / "a" / "checkpoint", tmp_path / "b", target="room")
    assert run(again, progress=False)["replaced_gate"]
    model = MapDreamModel.load(tmp_path / "b" / "checkpoint")
    assert model.version == MapDreamModel.load(checkpoint).version + "+room-gate"
    assert model.config.stop_gate_room_types > 0 and model.stop_gate.head.out_features > 1
    assert first.stop_gate.head.out_features == 1
    for name in ("frame_encoder", "map_module", "policy"):
        a, b = first.components()[name].state_dict(), model.components()[name].state_dict()
        assert all(torch.equal(a[k], b[k]) for k in a)


def test_held_out_houses_are_scored(collected, checkpoint, tmp_path):
    table = SampleTable(str(collected), 4, progress=False)
    split = [v for v in range(1, 10) if 0 < held_out(table, v).sum() < table.n_real]
    assert split, "the 2 houses hash alike"  # a stable hash: true for this collection
    cfg = _config(collected, checkpoint, tmp_path / "run", val_houses=split[0], val_states=10**6)
    summary = run(cfg, progress=False)
    assert summary["val"]["states"] == int(held_out(table, split[0]).sum())
    assert summary["train_states"] + summary["val"]["states"] == table.n_real
    assert 0.0 <= summary["val"]["auc"] <= 1.0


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
    cfg = EvalConfig(checkpoint=tmp_path / "run" / "checkpoint", stop_gate_force=0.95)
    model = load_model(cfg)
    assert (model.config.stop_gate_threshold, model.config.stop_gate_force) == (0.5, 0.95)
    cfg = EvalConfig(checkpoint=tmp_path / "run" / "checkpoint", stop_gate_threshold=0.0)
    assert load_model(cfg).config.stop_gate_threshold == 0.0
    with pytest.raises(ValueError, match="no stop gate"):
        load_model(EvalConfig(checkpoint=checkpoint, stop_gate_threshold=0.3))
    with pytest.raises(ValueError, match="need the model agent"):
        EvalConfig(agent="expert", stop_gate_threshold=0.3)
    with pytest.raises(ValueError, match="--stop-gate-force in"):
        EvalConfig(stop_gate_force=1.5)


def test_the_stops_of_a_learned_policy_are_drawn_for_their_share(collected, checkpoint, tmp_path):
    table = SampleTable(str(collected), 4, progress=False)
    assert len(policy_stops(table)) == 0  # a noisy expert drove these DAgger rollouts
    with pytest.raises(ValueError, match="--stop-share: no learned policy's STOP"):
        run(_config(collected, checkpoint, tmp_path / "a", stop_share=0.5), progress=False)
    driven = tmp_path / "driven"  # the same rollouts, as if a model had driven the DAgger ones
    shutil.copytree(collected, driven)
    manifest = json.loads((driven / "manifest.json").read_text())
    manifest["config"]["dagger_policy"] = "model"
    (driven / "manifest.json").write_text(json.dumps(manifest))
    table = SampleTable(str(driven), 4, progress=False)
    rows = policy_stops(table)
    ends = [r for r, m in enumerate(table.metas) if m["kind"] == "dagger" and m["ended"] == "stop"]
    assert len(rows) == len(ends) > 0
    for row, r in zip(rows.tolist(), ends, strict=True):  # each its rollout's last state
        assert int(table.rollout[row]) == r and int(table.t[row]) == table.metas[r]["n_states"] - 1
    summary = run(_config(driven, checkpoint, tmp_path / "b", stop_share=0.5), progress=False)
    assert summary["train_policy_stops"] == len(rows)


def test_room_labels_are_the_rooms_of_the_state_and_of_the_goal(collected, tmp_path):
    from mapdream.sim.house import load_scene
    from mapdream.sim.scene import ROOM_TYPES

    table = SampleTable(str(collected), 4, progress=False)
    labels = room_labels(table, [str(tmp_path)], progress=False)
    assert labels.shape == (table.n_real, 2) and labels.dtype == torch.long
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


def test_a_room_run_writes_a_room_gate_and_scores_its_room_types(collected, checkpoint, tmp_path):
    from mapdream.sim.scene import ROOM_TYPES

    table = SampleTable(str(collected), 4, progress=False)
    split = [v for v in range(1, 10) if 0 < held_out(table, v).sum() < table.n_real]
    cfg = _config(collected, checkpoint, tmp_path / "run", target="room", val_houses=split[0])
    summary = run(cfg, progress=False)
    model = MapDreamModel.load(tmp_path / "run" / "checkpoint")
    assert model.config.stop_gate_room_types == len(ROOM_TYPES)
    assert model.version.endswith("+room-gate")
    acc = summary["room_accuracy"]
    assert all(0.0 <= acc[k] <= 1.0 for k in ("here", "goal", "match", "match_share"))
    (result,) = step(
        model, [new_session(model, "go to the kitchen")], [[np.zeros((96, 96, 3), np.uint8)]]
    )
    assert 0.0 <= result.goal_reach <= 1.0
    with pytest.raises(ValueError, match="--target must be one of reach, room"):
        _config(collected, checkpoint, tmp_path / "x", target="rooms")


def test_a_room_near_run_starts_from_a_room_gate_and_scores_both(collected, checkpoint, tmp_path):
    table = SampleTable(str(collected), 4, progress=False)
    split = [v for v in range(1, 10) if 0 < held_out(table, v).sum() < table.n_real]
    run(_config(collected, checkpoint, tmp_path / "room", target="room"), progress=False)
    room = MapDreamModel.load(tmp_path / "room" / "checkpoint")
    start = str(tmp_path / "room" / "checkpoint")
    cfg = _config(collected, checkpoint, tmp_path / "near", target="room-near", steps=1,
                  init_gate=start, val_houses=split[0], lr=1e-9)  # fmt: skip
    summary = run(cfg, progress=False)
    model = MapDreamModel.load(tmp_path / "near" / "checkpoint")
    assert model.version.endswith("+room-near-gate") and model.config.stop_gate_near
    for k, v in room.stop_gate.state_dict().items():  # started from it; an LR of 1e-9 kept it
        torch.testing.assert_close(model.stop_gate.state_dict()[k], v, atol=1e-6, rtol=0)
    assert set(summary["init_gate"]) >= {"room_accuracy"}
    assert summary["init_gate"]["room_accuracy"] == pytest.approx(summary["room_accuracy"])
    if "val_near_in_room" in summary:  # both near and far states in the goal's room type
        assert 0.0 <= summary["val_near_in_room"]["auc"] <= 1.0


def test_a_room_near_gate_is_refused_a_start_it_cannot_take(collected, checkpoint, tmp_path):
    run(_config(collected, checkpoint, tmp_path / "reach"), progress=False)
    reach = str(tmp_path / "reach" / "checkpoint")
    with pytest.raises(ValueError, match="shaped unlike --target"):
        run(_config(collected, checkpoint, tmp_path / "a", target="room-near", init_gate=reach))
    with pytest.raises(ValueError, match="has no stop gate"):
        run(_config(collected, checkpoint, tmp_path / "b", target="room-near",
                    init_gate=str(checkpoint)))  # fmt: skip
    run(_config(collected, checkpoint, tmp_path / "near", target="room-near"), progress=False)
    with pytest.raises(ValueError, match="has other heads"):  # a room gate has no near head
        run(_config(collected, checkpoint, tmp_path / "e", target="room",
                    init_gate=str(tmp_path / "near" / "checkpoint")))  # fmt: skip
    with pytest.raises(ValueError, match="--init-gate starts the reader itself"):
        _config(collected, checkpoint, tmp_path / "c", init_gate=reach, reader=reach)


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
