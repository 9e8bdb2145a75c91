"""Splits: determinism, disjoint houses, R2R-CE-like statistics, and the expert's ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from mapdream.sim.expert import ShortestPathExpert
from mapdream.sim.house import load_scene
from mapdream.sim.motion import Pose, apply_action
from mapdream.sim.navgrid import NavGrid
from mapdream.sim.scene import quaternion_to_heading
from mapdream.sim.splits import SPLITS, get_split, iter_scenes, iter_split, sample_geodesic_m


@pytest.fixture(scope="module")
def val_unseen_small():
    return list(iter_split(get_split("val_unseen", n_scenes=6, episodes_per_scene=5)))


def test_same_spec_same_episodes(val_unseen_small):
    again = list(iter_split(get_split("val_unseen", n_scenes=6, episodes_per_scene=5)))
    assert [e for e, _ in again] == [e for e, _ in val_unseen_small]
    assert [g for _, g in again] == [g for _, g in val_unseen_small]


def test_skipping_episodes_gives_the_rest_of_a_larger_split():
    whole = list(iter_split(get_split("val_unseen", n_scenes=3, episodes_per_scene=3)))
    rest = list(iter_split(get_split("val_unseen", n_scenes=3, episodes_per_scene=2), 1))
    # per house: whole = [a, b, c], rest = [b, c], same ids and paths
    assert [e for e, _ in rest] == [e for i, (e, _) in enumerate(whole) if i % 3]
    assert [g for _, g in rest] == [g for i, (_, g) in enumerate(whole) if i % 3]


def test_unseen_houses_are_disjoint_from_training_houses():
    train = {s.seed for s in iter_scenes(SPLITS["train"])}
    for name in ("val_unseen", "rxr_val_unseen"):
        assert not train & {s.seed for s in iter_scenes(get_split(name, n_scenes=20))}
    assert {s.seed for s in iter_scenes(SPLITS["val_seen"])} <= train


def test_val_seen_draws_new_episodes_in_training_houses():
    seen = [e for e, _ in iter_split(get_split("val_seen", n_scenes=2))]
    train = [e for e, _ in iter_split(get_split("train", n_scenes=2))]
    assert {e.scene_id for e in seen} == {e.scene_id for e in train}
    assert not {tuple(e.start_position) for e in seen} & {tuple(e.start_position) for e in train}


def test_episodes_are_well_formed_and_the_expert_reaches_every_goal(val_unseen_small):
    ids = [e.episode_id for e, _ in val_unseen_small]
    assert ids == list(range(1, len(ids) + 1))
    grids: dict[str, tuple] = {}
    for episode, gt in val_unseen_small:
        if episode.scene_id not in grids:
            scene = load_scene(episode.scene_id)
            grids[episode.scene_id] = (scene, NavGrid.from_scene(scene))
        scene, grid = grids[episode.scene_id]
        assert 15 <= len(episode.instruction_text.split()) <= 45
        assert set(episode.landmark_object_ids) <= {o.object_id for o in scene.objects}
        assert 4 <= len(episode.reference_path) <= 7
        assert episode.reference_path[-1] == episode.goal_position
        # replaying the ground-truth actions in the motion model ends at the goal
        pose = Pose(
            episode.start_position[0],
            episode.start_position[2],
            quaternion_to_heading(episode.start_rotation),
        )
        field = grid.geodesic_field(episode.goal_position[0], episode.goal_position[2])
        assert abs(field.at(pose.x, pose.z) - episode.geodesic_distance_m) < 1e-3
        for action in gt.actions[:-1]:
            pose, _ = apply_action(grid, pose, action)
        assert gt.actions[-1] == 0 and field.at(pose.x, pose.z) <= 0.5
        goal = episode.goal_position
        assert ShortestPathExpert.toward(grid, goal[0], goal[2]).action(pose) == 0


def test_rxr_like_split_is_longer():
    rxr = [e for e, _ in iter_split(get_split("rxr_val_unseen", n_scenes=3, episodes_per_scene=4))]
    assert all(60 <= len(e.instruction_text.split()) <= 150 for e in rxr)
    assert np.mean([e.geodesic_distance_m for e in rxr]) > 10.0
    assert all(e.info["dataset"] == "rxr" for e in rxr)


def test_geodesic_sampler_follows_r2r_deciles():
    rng = np.random.default_rng(0)
    draws = np.array([sample_geodesic_m(rng) for _ in range(20000)])
    assert abs(np.median(draws) - 8.4) < 0.1
    assert abs(np.mean(draws) - 8.9) < 0.4


def test_unknown_split_lists_the_valid_ones():
    with pytest.raises(ValueError, match="expected one of"):
        get_split("test_unseen")
