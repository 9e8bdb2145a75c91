"""`mapdream-trainer probe-instruction`: its targets on hand-built episodes, the reader, the CLI."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest
import torch

from mapdream.model.mapdream_model import build_model
from mapdream.sim.episode import Episode
from mapdream.sim.scene import heading_to_quaternion
from mapdream_trainer import instruction_probe as ip
from mapdream_trainer.cli import main
from tests.tiny_models import tiny_config


def _episode(heading: float, path: list[tuple[float, float]], scene: str = "s0") -> Episode:
    return Episode(
        episode_id=1,
        trajectory_id=1,
        scene_id=scene,
        start_position=[path[0][0], 0.0, path[0][1]],
        start_rotation=heading_to_quaternion(heading),
        goals=[{"position": [path[-1][0], 0.0, path[-1][1]], "radius": 3.0}],
        reference_path=[[x, 0.0, z] for x, z in path],
        instruction_text="turn left and stop",
    )


@pytest.mark.parametrize(
    ("heading", "point", "expected"),
    [
        (0.0, (0.0, -2.0), (0.0, 2.0)),  # heading 0 faces -z
        (0.0, (3.0, 0.0), (3.0, 0.0)),  # +x is to its right
        (math.pi / 2, (-1.0, 0.0), (0.0, 1.0)),  # a quarter turn left faces -x
        (math.pi / 2, (0.0, -1.0), (1.0, 0.0)),
    ],
)
def test_points_are_seen_from_the_start_pose(heading, point, expected):
    ep = _episode(heading, [(0.0, 0.0), (1.0, 1.0)])
    assert ip.in_start_frame(ep, *point) == pytest.approx(expected, abs=1e-9)


def test_point_along_walks_the_polyline_and_stops_at_its_end():
    path = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, -3.0]]
    assert ip.point_along(path, 0.5) == pytest.approx((0.5, 0.0))
    assert ip.point_along(path, 2.0) == pytest.approx((1.0, -1.0))
    assert ip.point_along(path, 10.0) == pytest.approx((1.0, -3.0))


def test_targets_are_the_first_leg_and_the_goal_as_unit_vectors():
    # faces -z; walks 1 m right (+x), then 5 m ahead (-z): 2 m along is 45 deg right
    ep = _episode(0.0, [(0.0, 0.0), (1.0, 0.0), (1.0, -5.0)])
    t = ip.targets(ep)
    s = math.sqrt(0.5)
    assert t[0] == pytest.approx([s, s], abs=1e-6)
    assert t[1] == pytest.approx([1 / math.sqrt(26), 5 / math.sqrt(26)], abs=1e-6)
    assert ip.targets(_episode(0.0, [(0.0, 0.0), (0.0, 0.0)]))[1] == pytest.approx([0.0, 1.0])


def test_first_per_scene_keeps_file_order():
    eps = [
        dataclasses.replace(_episode(0.0, [(0, 0), (1, 1)], s), episode_id=i)
        for i, s in enumerate(["a", "a", "b", "a", "b", "b"])
    ]
    assert [e.episode_id for e in ip.first_per_scene(eps, 2)] == [0, 1, 2, 4]
    assert len(ip.first_per_scene(eps, None)) == 6


def test_hits_and_blind_baselines():
    target = torch.tensor([[[0.0, 1.0], [1.0, 0.0]], [[-1.0, 0.0], [1.0, 0.0]]])
    pred = torch.tensor([[[0.1, 1.0], [0.0, 1.0]], [[1.0, 0.0], [1.0, 0.2]]])
    assert ip.hits(pred, target) == {"first_leg": 0.5, "goal": 0.5}
    base = ip.baselines(target, target)
    assert base["straight_ahead"] == {"first_leg": 0.5, "goal": 0.0}
    assert base["mean_direction"]["goal"] == 1.0  # both goals lie right


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, tokenizer):
    model = build_model(tiny_config(tokenizer.vocab_size), tokenizer, seed=0)
    return model.eval().save(tmp_path_factory.mktemp("ip") / "checkpoint", version="tiny")


@pytest.mark.parametrize("frozen", [False, True])
def test_the_reader_trains_and_the_cli_reports(tmp_path, data_dir, checkpoint, frozen, capsys):
    split = str(data_dir / "val_unseen.json.gz")
    args = [
        "probe-instruction",
        "--train",
        split,
        "--val",
        split,
        "--checkpoint",
        str(checkpoint),
        "--steps",
        "3",
        "--batch",
        "4",
        "--out",
        str(tmp_path),
        "--no-progress",
    ] + (["--frozen"] if frozen else [])
    assert main(args) == 0
    assert "| reader |" in capsys.readouterr().out
    report = json.loads((tmp_path / "instruction_probe.json").read_text())
    assert report["train_instructions"] == report["val_instructions"] == 2
    assert report["config"]["frozen"] is frozen
    assert (tmp_path / ip.READER_FILE).is_file() is not frozen  # a start for spt's map stage
    for hits in (report["val_hits"], *report["val_baselines"].values()):
        assert set(hits) == set(ip.TARGETS) and all(0 <= v <= 1 for v in hits.values())


def _frozen_reader(checkpoint):
    any_file = checkpoint / "config.json"  # build_reader reads no episodes
    cfg = ip.InstructionProbeConfig(any_file, any_file, checkpoint, frozen=True)
    return ip.build_reader(cfg)


def test_frozen_reader_trains_only_its_head(checkpoint):
    reader, _, _ = _frozen_reader(checkpoint)
    trainable = {n for n, p in reader.named_parameters() if p.requires_grad}
    assert trainable and all(n.startswith("head.") for n in trainable)


def test_bad_input_is_a_clear_error(tmp_path, checkpoint):
    base = ["probe-instruction", "--checkpoint", str(checkpoint), "--val", str(tmp_path / "v")]
    with pytest.raises(SystemExit, match="no episode file"):
        main([*base, "--train", str(tmp_path / "missing.json.gz")])
    with pytest.raises(SystemExit, match="--steps"):
        main([*base, "--train", str(tmp_path / "t"), "--steps", "0"])
    with pytest.raises(SystemExit, match="--per-scene"):
        main([*base, "--train", str(tmp_path / "t"), "--per-scene", "0"])


def test_features_are_those_the_map_module_computes_for_its_instruction(checkpoint):
    reader, tokenizer, max_tokens = _frozen_reader(checkpoint)
    ids, mask = tokenizer.encode_batch(["turn left", "walk past the sofa and stop"], max_tokens)
    full = reader.net(reader.text(ids), mask)  # the map module's first max_tokens positions
    last = mask.sum(1) - 1
    with torch.no_grad():
        assert torch.allclose(reader.features(ids, mask), full[torch.arange(2), last], atol=1e-5)
