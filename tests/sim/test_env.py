"""The MiniWorld simulator through its public contract (rendered small)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapdream.sim.bev import BEVSpec
from mapdream.sim.env import MiniWorldSimulator
from mapdream.sim.episode import Action, Episode
from mapdream.sim.expert import ShortestPathExpert
from mapdream.sim.house import load_scene
from mapdream.sim.motion import Pose
from mapdream.sim.navgrid import NavGrid
from mapdream.sim.r2r_format import read_episodes, reference_split_paths
from mapdream.sim.reference_stats import shipped_reference
from mapdream.sim.scene import heading_to_quaternion
from mapdream.sim.simulator import SceneUnavailableError, SimConfig

SCENE_ID = "mapdream/house_000001"


@pytest.fixture(scope="module")
def episode_and_gt():
    scene = load_scene(SCENE_ID)
    grid = NavGrid.from_scene(scene)
    start = grid.nearest_navigable(*scene.rooms[1].rect.center)
    goal = grid.nearest_navigable(*scene.rooms[-1].rect.center)
    field = grid.geodesic_field(*goal)
    gt, _ = ShortestPathExpert.toward(grid, *goal).trajectory(Pose(*start, 0.4))
    episode = Episode(
        episode_id=1,
        trajectory_id=1,
        scene_id=SCENE_ID,
        start_position=[start[0], 0.0, start[1]],
        start_rotation=heading_to_quaternion(0.4),
        goals=[{"position": [goal[0], 0.0, goal[1]], "radius": 3.0}],
        reference_path=[[start[0], 0.0, start[1]], [goal[0], 0.0, goal[1]]],
        instruction_text="walk to the far room",
        info={"geodesic_distance": field.at(*start), "landmark_object_ids": [0]},
    )
    return episode, gt


@pytest.fixture(scope="module")
def sim():
    s = MiniWorldSimulator(SimConfig(rgb_size_px=64, depth=True), bev_spec=BEVSpec())
    yield s
    s.close()


def test_reset_and_step_observations(sim, episode_and_gt):
    episode, _ = episode_and_gt
    obs = sim.reset(episode)
    assert obs.rgb.shape == (64, 64, 3) and obs.rgb.dtype == np.uint8
    assert obs.depth_m.shape == (64, 64) and np.isfinite(obs.depth_m).all()
    assert math.isclose(obs.pose.heading_rad, 0.4, abs_tol=1e-9) and obs.step_index == 0
    obs2 = sim.step(Action.TURN_LEFT)
    assert obs2.step_index == 1 and not obs2.episode_over
    assert not np.array_equal(obs.rgb, obs2.rgb)
    assert sim.ground_truth_bev().shape == (96, 96, 3)


def test_replaying_the_expert_reaches_the_goal_and_stop_ends(sim, episode_and_gt):
    episode, gt = episode_and_gt
    sim.reset(episode)
    for action in gt.actions:
        obs = sim.step(action)
    assert obs.episode_over and sim.distance_to_goal() <= 0.5
    with pytest.raises(ValueError, match="episode is over"):
        sim.step(Action.MOVE_FORWARD)


def test_same_actions_same_frames(sim, episode_and_gt):
    episode, gt = episode_and_gt
    runs = []
    for _ in range(2):
        sim.reset(episode)
        runs.append([sim.step(a).rgb for a in gt.actions[:6]])
    assert all(np.array_equal(a, b) for a, b in zip(*runs, strict=True))


def test_invalid_action_and_step_budget(episode_and_gt):
    episode, _ = episode_and_gt
    short = MiniWorldSimulator(SimConfig(rgb_size_px=32, max_steps=3))
    short.reset(episode)
    with pytest.raises(ValueError, match=r"invalid action 9; expected one of 0 \(STOP\)"):
        short.step(9)
    for _ in range(3):
        obs = short.step(Action.TURN_RIGHT)
    assert obs.episode_over
    with pytest.raises(RuntimeError, match="bev_spec"):
        short.ground_truth_bev()
    short.close()


def _real_episodes() -> list[Episode]:
    """An episode in each real R2R-CE val_unseen scene: the real files' first episode when
    they are here, and one per scene id of the shipped reference (a clone without
    ../shared), with made-up poses: the scene id alone decides whether it can run."""
    goal = [{"position": [1.0, 0.0, 1.0], "radius": 3.0}]
    origin, facing = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]
    episodes = [
        Episode(i, i, scene, origin, facing, goal, [origin], "walk to the door",
                info={"geodesic_distance": 1.0})
        for i, scene in enumerate(shipped_reference()["scene_ids"])
    ]  # fmt: skip
    try:
        path, _ = reference_split_paths("val_unseen")
    except FileNotFoundError:
        return episodes
    return [read_episodes(path)[0][0], *episodes]


def test_real_r2r_episodes_cannot_run_here():
    episodes = _real_episodes()
    assert len(episodes) >= 11  # the 11 Matterport3D scenes of val_unseen
    sim = MiniWorldSimulator(SimConfig(rgb_size_px=32))
    for real in episodes:
        with pytest.raises(SceneUnavailableError, match="not available here"):
            sim.reset(real)
    sim.close()


def test_config_is_validated():
    with pytest.raises(ValueError, match="rgb_size_px"):
        SimConfig(rgb_size_px=4)


def test_restore_continues_from_a_snapshot_exactly(sim, episode_and_gt):
    episode, gt = episode_and_gt
    sim.reset(episode)
    for a in gt.actions[:3]:
        sim.step(a)
    snap = sim.snapshot()
    bev_then = sim.ground_truth_bev()
    first = [sim.step(a).rgb for a in gt.actions[3:7]]
    pose_after, bev_after = sim.pose, sim.ground_truth_bev()
    sim.restore(snap)
    assert sim.pose == snap.pose and np.array_equal(sim.ground_truth_bev(), bev_then)
    again = [sim.step(a).rgb for a in gt.actions[3:7]]
    assert all(np.array_equal(a, b) for a, b in zip(first, again, strict=True))
    assert sim.pose == pose_after and np.array_equal(sim.ground_truth_bev(), bev_after)
    assert sim.snapshot().steps == 7


def test_a_snapshot_of_another_episode_is_refused(sim, episode_and_gt):
    episode, _ = episode_and_gt
    sim.reset(episode)
    other = sim.snapshot()
    other = type(other)(episode.episode_id + 1, other.pose, 0, False, None)
    with pytest.raises(ValueError, match="snapshot of the episode"):
        sim.restore(other)
    with pytest.raises(RuntimeError, match="reset"):
        MiniWorldSimulator(SimConfig(rgb=False)).snapshot()
