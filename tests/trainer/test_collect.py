"""`mapdream-trainer collect` and the sample format, on a tiny collection (2 houses)."""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
from collections import Counter

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file, save_file
from torch.utils.data import DataLoader

from mapdream.data.samples import MANIFEST, SampleShards, Shard, ShardWriter, StepSampleDataset
from mapdream.pipeline import history_slots
from mapdream.sim.bev import UNOBSERVED, BEVSpec, ViewTargets
from mapdream.sim.bev_maps import episode_bev_maps
from mapdream.sim.episode import Action
from mapdream.sim.expert import ShortestPathExpert
from mapdream.sim.house import load_scene
from mapdream.sim.motion import Pose, apply_action
from mapdream.sim.navgrid import NavGrid
from mapdream.sim.r2r_format import read_split
from mapdream.sim.scene import quaternion_to_heading
from mapdream_trainer.cli import main
from mapdream_trainer.collect import CollectConfig, collect

# 2 houses x 2 episodes, one DAgger rollout per episode: 8 rollouts in shards of 3, 3, 2
ARGS = ["--smoke", "--episodes-per-scene", "2", "--dagger-fraction", "0.5", "--shard-size", "3"]
CONFIG = CollectConfig(n_scenes=2, episodes_per_scene=2, dagger_fraction=0.5, shard_size=3)


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    out = tmp_path_factory.mktemp("samples")
    assert main(["collect", *ARGS, "--out", str(out), "--workers", "1", "--no-progress"]) == 0
    return out


@pytest.fixture(scope="module")
def shards(collected):
    return SampleShards(collected)


@pytest.fixture(scope="module")
def episodes(collected):
    episodes, gt, _ = read_split(collected / "episodes", "train")
    return {e.episode_id: (e, gt[e.episode_id]) for e in episodes}


def _rollouts(shards, kind):
    return [shards.rollout(i) for i in range(shards.n_rollouts) if _meta(shards, i)["kind"] == kind]


def _meta(shards, i):
    k, r = shards._locate_rollout(i)
    return shards.shard(k).rollouts[r]


def _same_shard(a, b) -> bool:
    """Equal tensors and rollouts (safetensors may order its header's keys differently)."""
    if Shard(a).rollouts != Shard(b).rollouts:
        return False
    ta, tb = load_file(str(a)), load_file(str(b))
    return ta.keys() == tb.keys() and all(np.array_equal(ta[k], tb[k]) for k in ta)


def _start(episode):
    x, _, z = episode.start_position
    return Pose(float(x), float(z), quaternion_to_heading(episode.start_rotation))


def test_smoke_collection_writes_consistent_shards_and_manifest(collected, shards):
    m = json.loads((collected / MANIFEST).read_text())
    assert m["complete"] and m["config"] == {**m["config"], **{"n_scenes": 2, "seed": 0}}
    assert [s["rollouts"] for s in m["shards"]] == [3, 3, 2]
    c = m["counts"]
    assert c["rollouts"] == shards.n_rollouts == 8 and c["oracle_rollouts"] == 4
    assert c["samples"] == len(shards) == c["oracle_samples"] + c["dagger_samples"]
    for entry in m["shards"]:
        shard = Shard(collected / entry["file"])
        assert len(shard) == entry["samples"] and len(shard.rollouts) == entry["rollouts"]
        kinds = Counter(r["kind"] for r in shard.rollouts)
        assert kinds["dagger"] == entry["dagger_rollouts"]
    assert not list(collected.glob(".*tmp*"))
    r = shards.rollout(0)
    assert r.frames.shape[1:] == (96, 96, 3) and r.bev.shape[1:] == (96, 96, 3)
    assert r.frames.dtype == np.uint8 and r.labels.shape[1] == 3
    assert shards.has_view and r.view.shape == r.bev.shape and r.view.dtype == np.uint8


def test_oracle_rollouts_replay_gt_and_are_labelled_with_its_next_3_actions(shards, episodes):
    oracle = _rollouts(shards, "oracle")
    assert len(oracle) == 4
    for r in oracle:
        episode, gt = episodes[r.meta["episode_id"]]
        assert r.actions.tolist() == gt.actions and r.meta["ended"] == "stop"
        padded = [*gt.actions, 0, 0, 0]
        assert r.labels.tolist() == [padded[t : t + 3] for t in range(len(gt.actions))]
        # the GT BEV maps equal the ones replayed without rendering (PNG is lossless)
        np.testing.assert_array_equal(r.bev, episode_bev_maps(episode, gt))


def test_dagger_rollouts_leave_the_path_and_are_labelled_by_the_expert(shards, episodes):
    dagger = _rollouts(shards, "dagger")
    assert len(dagger) == 4
    max_offsets = []
    for r in dagger:
        episode, gt = episodes[r.meta["episode_id"]]
        grid = NavGrid.from_scene(load_scene(episode.scene_id))
        gx, _, gz = episode.goal_position
        expert = ShortestPathExpert.toward(grid, gx, gz)
        poses, pose = [], _start(episode)
        for a in r.actions:  # replay in float64: the exact poses the labels were made at
            poses.append(pose)
            pose, _ = apply_action(grid, pose, Action(int(a)))
        stored = np.array([(p.x, p.z, p.heading_rad) for p in poses], np.float32)
        np.testing.assert_allclose(r.poses, stored, atol=1e-5)
        assert [int(expert.action(p)) for p in poses] == r.labels[:, 0].tolist()
        for t in range(0, len(poses), 7):  # the whole chunk: the expert rolled 3 steps on
            p, chunk = poses[t], []
            for _ in range(3):
                chunk.append(int(expert.action(p)) if not chunk or chunk[-1] else 0)
                p, _ = apply_action(grid, p, Action(chunk[-1]))
            assert r.labels[t].tolist() == chunk
        assert r.actions[-1] == 0 and r.labels[-1].tolist() == [0, 0, 0]
        assert (r.actions[:-1] != 0).all()  # STOP only where the expert says so
        path, p = [], _start(episode)
        for a in gt.actions:
            path.append((p.x, p.z))
            p, _ = apply_action(grid, p, Action(a))
        path = np.array(path)
        off = [np.hypot(*(path - (q.x, q.z)).T).min() for q in poses]
        max_offsets.append(max(off))
        assert len(r.actions) != len(gt.actions) or r.actions.tolist() != gt.actions
    assert max(max_offsets) > 0.5, max_offsets


def test_view_targets_are_each_states_own_view(shards, episodes):
    for i in (0, 1):  # an oracle and a DAgger rollout
        r = shards.rollout(i)
        episode, _ = episodes[r.meta["episode_id"]]
        scene = load_scene(episode.scene_id)
        views = ViewTargets(scene, NavGrid.from_scene(scene), BEVSpec())
        pose = _start(episode)
        for t, a in enumerate(r.actions):  # replay in float64: the exact poses of the views
            np.testing.assert_array_equal(r.view[t], views.render(pose))
            pose, _ = apply_action(views.grid, pose, Action(int(a)))
        # ids only where this view sees; the BEV's occupancy holds at least what the view sees
        seen = r.view[..., 0] != UNOBSERVED
        assert not r.view[..., 1:][~seen].any() and r.view[..., 2][seen].any()
        assert (r.bev[..., 0][seen] == r.view[..., 0][seen]).all()
        s = shards.sample(i, 1)
        np.testing.assert_array_equal(s["view"].numpy(), r.view[1])


def _as_format_1(src, dst):
    """A copy of a collected folder as the format-1 code wrote it: no view targets."""
    dst.mkdir()
    shutil.copytree(src / "episodes", dst / "episodes")
    m = json.loads((src / MANIFEST).read_text())
    for entry in m["shards"]:
        t = load_file(str(src / entry["file"]))
        t = {k: v for k, v in t.items() if not k.startswith("view_")}
        header = {
            "format": "mapdream-samples/1",
            "rollouts": json.dumps(Shard(src / entry["file"]).rollouts),
        }
        save_file(t, str(dst / entry["file"]), metadata=header)
    (dst / MANIFEST).write_text(json.dumps({**m, "format": "mapdream-samples/1"}))


def test_format_1_shards_still_read_without_view_targets(collected, shards, tmp_path):
    old_dir = tmp_path / "v1"
    _as_format_1(collected, old_dir)
    old = SampleShards(old_dir)
    assert len(old) == len(shards) and not old.has_view
    a, b = old.sample(1, 2), shards.sample(1, 2)
    assert "view" not in a and set(b) - set(a) == {"view"}
    assert all(torch.equal(a[k], b[k]) for k in a if isinstance(a[k], torch.Tensor))
    r = old.rollout(1)
    assert r.view is None and np.array_equal(r.frames, shards.rollout(1).frames)
    with pytest.raises(ValueError, match="no view targets"):
        old.shard(0).view(0, 0)
    with pytest.raises(SystemExit, match="format"):  # a format-1 folder is not resumed
        collect(CONFIG, old_dir, workers=1, progress=False)


def test_a_shard_holds_view_targets_for_all_its_rollouts_or_none(shards):
    r = shards.rollout(0)
    writer = ShardWriter()
    writer.add(r)
    with pytest.raises(ValueError, match="all have view targets, or none"):
        writer.add(dataclasses.replace(r, view=None))
    with pytest.raises(ValueError, match="expected the BEV's"):
        ShardWriter().add(dataclasses.replace(r, view=r.view[:, :48]))


def test_history_indices_are_the_pipelines(shards):
    r = shards.rollout(0)
    n = len(r.actions)
    for t in sorted({0, 1, 5, 8, 9, n // 2, n - 1}):
        s = shards.sample(0, t)
        slots = history_slots(t, 8)
        assert s["history_index"][: len(slots)].tolist() == slots
        assert s["history_mask"].tolist() == [True] * len(slots) + [False] * (8 - len(slots))
        np.testing.assert_array_equal(s["frame"].numpy(), r.frames[t])
        np.testing.assert_array_equal(s["history"][: len(slots)].numpy(), r.frames[slots])
        assert not s["history"][len(slots) :].any()
        np.testing.assert_array_equal(s["bev"].numpy(), r.bev[t])
        assert s["labels"].dtype == torch.long and s["labels"].tolist() == r.labels[t].tolist()
    assert shards[n]["rollout"].item() == 1 and shards[n]["t"].item() == 0


def _keys(loader):
    return [(int(r), int(t)) for b in loader for r, t in zip(b["rollout"], b["t"], strict=True)]


def test_dataset_with_two_workers_yields_every_sample_once_per_epoch(collected, shards):
    every = {(r, t) for r in range(shards.n_rollouts) for t in range(_meta(shards, r)["n_states"])}
    ds = StepSampleDataset(collected, buffer_size=64, seed=3)
    loader = DataLoader(ds, batch_size=32, num_workers=2)
    first = _keys(loader)
    assert len(first) == len(every) == len(ds) and set(first) == every
    assert first != sorted(first)  # shuffled
    batch = next(iter(DataLoader(ds, batch_size=4)))
    assert batch["history"].shape == (4, 8, 96, 96, 3) and batch["history_mask"].shape == (4, 8)
    assert batch["bev"].dtype == torch.uint8 and isinstance(batch["instruction"][0], str)
    assert set(batch["kind"]) <= {"oracle", "dagger"}
    # the order depends on the seed and the epoch only (fewer history frames: faster)
    light = StepSampleDataset(collected, history_frames=1, buffer_size=64, seed=3)
    loader = DataLoader(light, batch_size=32, num_workers=2)
    assert _keys(loader) == first
    light.set_epoch(1)
    second = _keys(loader)
    assert second != first and set(second) == every
    ranks = [StepSampleDataset(collected, 1, seed=3, rank=k, world_size=2) for k in (0, 1)]
    got = [_keys(DataLoader(d, batch_size=16, num_workers=2)) for d in ranks]
    assert not set(got[0]) & set(got[1]) and set(got[0]) | set(got[1]) == every
    assert [len(k) for k in got] == [len(d) for d in ranks]


def test_rerun_resumes_and_skips_finished_shards(collected, tmp_path):
    out = tmp_path / "samples"
    shutil.copytree(collected, out)
    manifest = (out / MANIFEST).read_bytes()
    times = {p.name: p.stat().st_mtime_ns for p in out.glob("shard-*")}
    assert collect(CONFIG, out, workers=1, progress=False)["complete"]
    assert (out / MANIFEST).read_bytes() == manifest
    assert {p.name: p.stat().st_mtime_ns for p in out.glob("shard-*")} == times
    # a crash in shard 1: its file was never renamed into place nor listed
    m = json.loads(manifest)
    m["shards"], m["complete"] = [s for s in m["shards"] if s["index"] != 1], False
    (out / MANIFEST).write_text(json.dumps(m))
    (out / "shard-00001.safetensors").unlink()
    (out / ".shard-00001.safetensors.tmp.123").write_bytes(b"partial")
    assert len(SampleShards(out)) < len(SampleShards(collected))  # only listed shards count
    m = collect(CONFIG, out, workers=1, progress=False)
    assert m["complete"] and [s["index"] for s in m["shards"]] == [0, 1, 2]
    assert _same_shard(out / "shard-00001.safetensors", collected / "shard-00001.safetensors")
    assert (out / "shard-00000.safetensors").stat().st_mtime_ns == times["shard-00000.safetensors"]
    assert not list(out.glob(".*tmp*"))


def test_conflicting_or_bad_runs_are_refused(collected, tmp_path, capsys):
    out = tmp_path / "samples"
    shutil.copytree(collected, out)
    with pytest.raises(SystemExit, match=r"seed 0 -> 1.*delete"):
        main(["collect", *ARGS, "--seed", "1", "--out", str(out), "--workers", "1"])
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("x")
    with pytest.raises(SystemExit, match="not empty"):
        collect(CONFIG, tmp_path / "other", workers=1, progress=False)
    with pytest.raises(SystemExit, match="unknown split"):
        main(["collect", "--split", "training", "--out", str(tmp_path / "x")])
    with pytest.raises(SystemExit, match="dagger-fraction"):
        main(["collect", "--dagger-fraction", "1.5", "--out", str(tmp_path / "x")])
    assert not (tmp_path / "x").exists()


def test_two_worker_processes_write_the_same_shards(collected, tmp_path):
    out = tmp_path / "samples"  # first house only: its first shard is the same 3 rollouts
    args = [*ARGS, "--scenes", "1", "--workers", "2", "--no-progress"]
    assert main(["collect", *args, "--out", str(out)]) == 0
    first = "shard-00000.safetensors"
    assert _same_shard(out / first, collected / first)


def test_sample_format_imports_no_gl():
    code = "import sys, mapdream.data; print(sorted(m for m in sys.modules if 'pyglet' in m or 'miniworld' in m or m == 'mapdream.sim.render'))"  # noqa: E501
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_a_dagger_round_of_the_learned_policy_drives_as_the_evaluator(tiny_model, tmp_path):
    from mapdream_trainer.evaluate import EvalConfig, Runner

    checkpoint = tmp_path / "checkpoint"
    tiny_model.save(checkpoint, "tiny-test", "test")
    out = tmp_path / "round"
    args = ["collect", "--smoke", "--episodes-per-scene", "1", "--dagger-fraction", "0.5",
            "--no-oracle", "--dagger-policy", "model", "--dagger-checkpoint", str(checkpoint),
            "--frame-size", "32", "--max-steps", "15", "--workers", "1", "--no-progress",
            "--out", str(out)]  # fmt: skip
    assert main(args) == 0
    shards = SampleShards(out)
    assert shards.n_rollouts == 2  # 2 houses x 1 episode, one DAgger rollout each, no oracle
    episodes, gt, _ = read_split(out / "episodes", "train")
    runner = Runner(EvalConfig(checkpoint=checkpoint, max_steps=15), tiny_model)
    try:
        for i, episode in enumerate(episodes):
            assert _meta(shards, i)["kind"] == "dagger"
            rollout = shards.rollout(i)
            record = runner.run(i, episode, gt[episode.episode_id]).record
            driven = [Action(a).name for a in rollout.actions]
            n = min(len(driven), len(record["actions"]))
            assert n >= 1 and driven[:n] == record["actions"][:n]
    finally:
        runner.close()


def test_a_dagger_round_refuses_a_checkpoint_of_another_frame_size(tiny_model, tmp_path):
    tiny_model.save(tmp_path / "checkpoint", "tiny-test", "test")
    args = ["collect", "--smoke", "--no-oracle", "--dagger-policy", "model"]
    args += ["--out", str(tmp_path / "round"), "--dagger-checkpoint", str(tmp_path / "checkpoint")]
    with pytest.raises(SystemExit, match="--frame-size 32"):
        main(args)
    with pytest.raises(SystemExit, match="--dagger-checkpoint"):
        main(["collect", "--smoke", "--dagger-policy", "model", "--out", str(tmp_path / "x")])


class _StopAgent:
    """An evaluator agent that stops at once, every time (counts its decisions)."""

    def __init__(self) -> None:
        self.decisions = 0

    def reset(self, episode, obs) -> None:
        pass

    def act(self, observations) -> list[int]:
        self.decisions += 1
        return [int(Action.STOP)] * 3


def test_stop_overrides_replace_the_first_wrong_stops_with_the_experts_action():
    from mapdream_trainer.collect_rollouts import ChunkAgentPolicy

    agent, pose = _StopAgent(), Pose(0.0, 0.0, 0.0)
    policy = ChunkAgentPolicy(agent, None, lambda p: int(Action.MOVE_FORWARD), stop_overrides=2)
    taken = [policy(pose, None) for _ in range(3)]
    assert taken == [int(Action.MOVE_FORWARD), int(Action.MOVE_FORWARD), int(Action.STOP)]
    assert policy.overridden == 2
    assert agent.decisions == 3  # each override drops the chunk's STOPs: a new decision


def test_stop_overrides_keep_a_stop_the_expert_would_make():
    from mapdream_trainer.collect_rollouts import ChunkAgentPolicy

    policy = ChunkAgentPolicy(_StopAgent(), None, lambda p: None, stop_overrides=2)
    assert policy(Pose(0.0, 0.0, 0.0), None) == int(Action.STOP)
    assert policy.overridden == 0


def test_a_stop_within_the_success_distance_is_not_corrected(episodes):
    from mapdream.sim.motion import MotionConfig
    from mapdream_trainer.collect_rollouts import ExpertLabeler

    episode, _ = next(iter(episodes.values()))
    grid = NavGrid.from_scene(load_scene(episode.scene_id))
    gx, _, gz = episode.goal_position
    labeler = ExpertLabeler(ShortestPathExpert.toward(grid, gx, gz), grid, MotionConfig())
    correction = labeler.correction(3.0)
    pose, seen = _start(episode), []
    for _ in range(500):  # the expert's walk: far, then within 3 m but moving, then STOP
        a = labeler.action(pose)
        seen.append((labeler.expert.field.at(pose.x, pose.z), a, correction(pose)))
        if a == int(Action.STOP):
            break
        pose, _ = apply_action(grid, pose, Action(a))
    far = [(a, c) for d, a, c in seen if d > 3.0]
    near_moving = [c for d, a, c in seen if d <= 3.0 and a != int(Action.STOP)]
    assert far and all(c == a for a, c in far)  # a wrong STOP: the expert's action instead
    assert near_moving and all(c is None for c in near_moving)  # a success: kept
    assert seen[-1][1:] == (int(Action.STOP), None)


def test_stop_overrides_need_the_model_policy():
    with pytest.raises(SystemExit, match="--stop-overrides goes with --dagger-policy model"):
        main(["collect", "--smoke", "--stop-overrides", "2", "--out", "unused"])
    with pytest.raises(SystemExit, match="--stop-overrides must be >= 0"):
        main(["collect", "--smoke", "--stop-overrides", "-1", "--out", "unused"])


def test_a_manifest_from_before_a_new_setting_still_resumes(collected, tmp_path):
    out = tmp_path / "old"
    shutil.copytree(collected, out)
    manifest = json.loads((out / MANIFEST).read_text())
    del manifest["config"]["stop_overrides"]  # written before the setting existed
    (out / MANIFEST).write_text(json.dumps(manifest))
    assert collect(CONFIG, out, workers=1, progress=False)["complete"]
