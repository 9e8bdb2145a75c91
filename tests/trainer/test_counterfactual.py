"""`mapdream-trainer counterfactual` and counterfactual rows in `SampleTable` and `spt`."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from mapdream.data.samples import SampleShards, Shard, decode_png
from mapdream.sim.r2r_format import read_split
from mapdream_trainer.cli import main
from mapdream_trainer.counterfactual import FILE, Counterfactuals, relabel_shard
from mapdream_trainer.sample_table import SampleTable
from mapdream_trainer.spt import SMOKE, SPTConfig, run_spt

# 2 houses x 2 episodes, one DAgger rollout per episode: 8 rollouts
COLLECT = ["--smoke", "--episodes-per-scene", "2", "--dagger-fraction", "0.5", "--shard-size", "4"]


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    out = tmp_path_factory.mktemp("samples")
    assert main(["collect", *COLLECT, "--out", str(out), "--workers", "1", "--no-progress"]) == 0
    assert main(["counterfactual", "--data", str(out), "--workers", "1", "--no-progress"]) == 0
    return out


@pytest.fixture(scope="module")
def episodes(collected):
    return {e.episode_id: e for e in read_split(collected / "episodes", "train")[0]}


@pytest.fixture(scope="module")
def rows(collected):
    return Counterfactuals(collected, SampleShards(collected).fingerprint())


def _metas(shards: SampleShards) -> list[dict]:
    return [m for k in range(len(shards.shards)) for m in shards.shard(k).rollouts]


def test_every_state_takes_another_episode_of_its_own_house(collected, episodes, rows):
    shards = SampleShards(collected)
    assert len(rows) == len(shards)
    metas = _metas(shards)
    own = np.repeat([m["episode_id"] for m in metas], [m["n_states"] for m in metas])
    assert (rows.episode != own).all() and (rows.episode >= 0).all()
    for alt, mine in zip(rows.episode.tolist(), own.tolist(), strict=True):
        assert episodes[alt].scene_id == episodes[mine].scene_id
    assert rows.instructions[0] == episodes[int(rows.episode[0])].instruction_text


def test_the_map_keeps_what_was_seen_and_takes_the_other_goal_and_landmarks(collected, rows):
    shards = SampleShards(collected)
    starts = shards.rollout_rows()
    occupancy_same, distance_same, labels_same = [], [], []
    for i in range(0, len(rows), 7):
        r = int(np.searchsorted(starts, i, side="right") - 1)
        mine, theirs = shards.bev(r, i - int(starts[r])), rows.bev(i)
        occupancy_same.append(np.array_equal(mine[..., 0], theirs[..., 0]))
        distance_same.append(np.mean(mine[..., 1] == theirs[..., 1]))
        labels_same.append(np.array_equal(shards.sample(r, i - int(starts[r]))["labels"].numpy(),
                                          rows.labels[i]))  # fmt: skip
    assert all(occupancy_same)
    assert np.mean(distance_same) < 0.9  # another goal: another distance gradient
    assert np.mean(labels_same) < 0.9  # and often other actions


def test_relabelled_for_a_copy_of_its_own_episode_a_state_gets_its_own_labels_and_map(
    collected, episodes
):
    shards = SampleShards(collected)
    path = str(shards.shards[0]["path"])
    shard = Shard(path)
    meta = shard.rollouts[0]
    own = episodes[meta["episode_id"]]
    twin = dataclasses.replace(own, episode_id=10_000)  # same goal and landmarks, another id
    got = relabel_shard(path, {meta["scene_id"]: [own, twin]}, 0, 96, 3)
    n = meta["n_states"]
    assert (got["episode"][:n] == 10_000).all()
    assert np.mean((got["labels"][:n] == shard._t["labels"][:n]).all(1)) > 0.95
    offsets = np.concatenate([[0], np.cumsum(got["bev_lengths"])])
    for t in range(0, n, 5):
        bev = decode_png(got["bev_png"][offsets[t] : offsets[t + 1]])
        assert np.mean(bev == shard.bev(0, t)) > 0.99


def test_the_table_mixes_counterfactual_rows_into_draws_on_request(collected, rows):
    plain = SampleTable(str(collected), 4, progress=False)
    table = SampleTable(str(collected), 4, progress=False, counterfactual=True)
    n = table.n_real
    assert len(plain) == n and len(table) == 2 * n
    assert torch.equal(table.draw(16, 0, 2, 5, 0), plain.draw(16, 0, 2, 5, 0))  # share 0: as ever
    idx = torch.cat([table.draw(64, 0, 2, s, 0, counterfactual=0.5) for s in range(10)])
    assert 0.35 < (idx >= n).float().mean() < 0.65
    i = n + 11
    assert table.instruction(i) == rows.instructions[11] != table.instruction(11)
    assert torch.equal(table.labels[i], torch.from_numpy(rows.labels[11]).long())
    assert table.history_rows(i) == table.history_rows(11)
    assert table.past_poses(i) == table.past_poses(11)
    assert int(table.frame_row(torch.tensor([i]))) == 11
    assert torch.equal(table.bev()[i], torch.from_numpy(rows.bev(11)))
    real, cf = table.parts(counterfactual=True)  # one directory: its rows, then its counterfactuals
    assert [p.fingerprint for p in plain.parts(counterfactual=True)] == [real.fingerprint]
    assert cf.fingerprint != real.fingerprint and cf.rows == range(n, 2 * n)
    with pytest.raises(ValueError, match="counterfactual=True"):
        plain.draw(4, 0, 2, 0, 0, counterfactual=0.5)


def test_spt_trains_on_counterfactual_rows(collected, tmp_path):
    cfg = SPTConfig(data=str(collected), out=str(tmp_path / "run"), counterfactual=0.5,
                    **{**_smoke(), "map_steps": 6, "policy_steps": 6})  # fmt: skip
    model = run_spt(cfg)
    assert model is not None and (tmp_path / "run" / "checkpoint").is_dir()


def test_spt_refuses_a_bad_share_or_missing_rows(collected, tmp_path):
    with pytest.raises(ValueError, match="--counterfactual"):
        run_spt(SPTConfig(data=str(collected), out=str(tmp_path / "a"), counterfactual=1.0))
    bare = tmp_path / "bare"
    bare.mkdir()
    for f in collected.iterdir():
        if f.name != FILE:
            (bare / f.name).symlink_to(f)
    with pytest.raises(FileNotFoundError, match="mapdream-trainer counterfactual --data"):
        run_spt(SPTConfig(data=str(bare), out=str(tmp_path / "b"), counterfactual=0.5, **_smoke()))


def test_rows_written_for_other_samples_are_refused(collected, tmp_path):
    with pytest.raises(ValueError, match="other samples"):
        Counterfactuals(collected, "not-this-fingerprint")


def test_the_command_reports_bad_input(tmp_path, capsys):
    assert main(["counterfactual", "--data", str(tmp_path / "nothing"), "--no-progress"]) == 2
    assert "error:" in capsys.readouterr().err


def _smoke() -> dict:
    return {**SMOKE, "tokenizer_steps": 4, "frame_steps": 4, "map_steps": 4, "policy_steps": 4}
