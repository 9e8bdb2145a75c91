"""Ground-truth BEV maps along expert paths, for the BEV tokenizer ("Map Supervision").

No rendering: the maps come from `BEVBuilder` replaying an episode's expert actions from its
start pose, exactly as the simulator does (observe at reset, then after every non-STOP step).
"""

from __future__ import annotations

import sys

import numpy as np
from tqdm import tqdm

from mapdream.sim.bev import BEVBuilder, BEVSpec
from mapdream.sim.episode import Action, Episode, EpisodeGT
from mapdream.sim.house import load_scene
from mapdream.sim.motion import MotionConfig, Pose, apply_action
from mapdream.sim.navgrid import NavGrid
from mapdream.sim.scene import Scene, quaternion_to_heading
from mapdream.sim.splits import get_split, iter_split


def episode_bev_maps(
    episode: Episode,
    gt: EpisodeGT,
    spec: BEVSpec = BEVSpec(),
    every: int = 1,
    scene: Scene | None = None,
    grid: NavGrid | None = None,
) -> np.ndarray:
    """GT BEV maps at every `every`-th pose of the expert path: uint8 (T, S, S, 3).

    `scene` and `grid` may be passed to reuse a house across its episodes.
    """
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    if scene is None:
        scene = load_scene(episode.scene_id)
    if grid is None:
        grid = NavGrid.from_scene(scene)
    gx, _, gz = episode.goal_position
    field = grid.geodesic_field(gx, gz)
    builder = BEVBuilder(scene, grid, field, episode.landmark_object_ids, spec)
    x, _, z = episode.start_position
    pose = Pose(float(x), float(z), quaternion_to_heading(episode.start_rotation))
    # the expert's rollout used the default motion (sliding on), so replay with it
    motion = MotionConfig()
    builder.observe(pose)
    maps = [builder.render(pose)]
    for a in gt.actions:
        if a == Action.STOP:
            break
        pose, _ = apply_action(grid, pose, Action(a), motion)
        builder.observe(pose)
        maps.append(builder.render(pose))
    return np.stack(maps[::every])  # (T, S, S, 3)


def collect_bev_maps(
    split_name: str,
    n_scenes: int,
    episodes_per_scene: int,
    size_px: int = 96,
    every: int = 1,
) -> np.ndarray:
    """GT BEV maps of the first `n_scenes` x `episodes_per_scene` episodes of a split."""
    spec = BEVSpec(size_px=size_px)
    split = get_split(split_name, n_scenes=n_scenes, episodes_per_scene=episodes_per_scene)
    chunks: list[np.ndarray] = []
    cache: tuple[str, Scene, NavGrid] | None = None
    bar = tqdm(
        total=n_scenes * episodes_per_scene, desc=f"BEV {split_name}", unit="ep", file=sys.stderr
    )
    for episode, gt in iter_split(split):
        if cache is None or cache[0] != episode.scene_id:
            scene = load_scene(episode.scene_id)
            cache = (episode.scene_id, scene, NavGrid.from_scene(scene))
        chunks.append(episode_bev_maps(episode, gt, spec, every, scene=cache[1], grid=cache[2]))
        bar.update(1)
    bar.close()
    if not chunks:
        return np.zeros((0, size_px, size_px, 3), np.uint8)
    return np.concatenate(chunks)
