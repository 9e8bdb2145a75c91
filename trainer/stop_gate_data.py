"""The stop gate's labels and its held-out houses, per collected state.

`goal_distances`: every state's geodesic distance to its episode's goal (the room gate is
scored as a reach gate against "within `radius_m`"); `room_labels`: the room type the
agent stands in and the goal's, what the room gate's two heads learn. Both are computed
once per collected directory from its episodes file and cached (`sample_table.Part`).
`held_out`: the validation's houses, by a stable hash of the house id.
"""

from __future__ import annotations

import functools
import hashlib
import json
from pathlib import Path

import torch
from torch import nn
from tqdm import tqdm

from mapdream.sim.scene import ROOM_TYPES
from mapdream_trainer.sample_table import Part, SampleTable, load_or_compute_parts

GOAL_DISTANCE = "goal_distance"  # a file per collected directory (`sample_table.Part`)
ROOM_LABELS = "room_labels"  # the same, (N, 2): the room type here and the goal's


def goal_distances(table: SampleTable, dirs: list[str], progress: bool = True) -> torch.Tensor:
    """Every sample's geodesic distance (m) to its episode's goal, (N,) float32, each collected
    directory's computed once from its episodes file and cached (`load_or_compute_parts`)."""
    from mapdream.sim.house import load_scene
    from mapdream.sim.navgrid import NavGrid

    grid = functools.lru_cache(maxsize=1)(lambda scene_id: NavGrid.from_scene(load_scene(scene_id)))

    def per_episode(episode):
        gx, _, gz = episode.goal_position
        return grid(episode.scene_id).geodesic_field(gx, gz).at

    return _state_labels(GOAL_DISTANCE, table, dirs, per_episode, torch.float32, progress)


def room_labels(table: SampleTable, dirs: list[str], progress: bool = True) -> torch.Tensor:
    """Every sample's room type index (`ROOM_TYPES`) where the agent stands and where its
    episode's goal lies, (N, 2) int64 (a doorway belongs to the nearest room), cached like
    `goal_distances`."""
    from mapdream.sim.house import load_scene

    scene_of = functools.lru_cache(maxsize=1)(load_scene)

    def per_episode(episode):
        scene, (gx, _, gz) = scene_of(episode.scene_id), episode.goal_position
        goal = ROOM_TYPES.index(scene.nearest_room(gx, gz).room_type)
        return lambda x, z: (ROOM_TYPES.index(scene.nearest_room(x, z).room_type), goal)

    labels = _state_labels(ROOM_LABELS, table, dirs, per_episode, torch.long, progress)
    return labels.reshape(-1, 2)


def _state_labels(name, table: SampleTable, dirs, per_episode, dtype, progress) -> torch.Tensor:
    """`per_episode(episode)(x, z)` at every sample's pose, concatenated over the collected
    directories, each computed once from its episodes file and cached under `name`."""
    from mapdream.sim.r2r_format import read_episodes

    parts = table.parts()
    where = dict(zip((p.fingerprint for p in parts), table.index.directories, strict=True))

    def compute(part: Part) -> torch.Tensor:
        directory = Path(where[part.fingerprint])
        split = json.loads((directory / "manifest.json").read_text())["config"]["split"]
        episodes = read_episodes(directory / "episodes" / f"{split}.json.gz")[0]
        by_id = {e.episode_id: e for e in episodes}
        out, label, episode_id = [], None, None
        for i in tqdm(part.rows, desc=f"{name} {directory}", disable=not progress):
            episode = by_id[table.metas[int(table.rollout[i])]["episode_id"]]
            if episode.episode_id != episode_id:
                label, episode_id = per_episode(episode), episode.episode_id
            x, z, _ = table.poses[i]
            out.append(label(float(x), float(z)))
        return torch.tensor(out, dtype=dtype)

    return load_or_compute_parts(name, nn.Module(), parts, dirs, compute)


def held_out(table: SampleTable, val_houses: int) -> torch.Tensor:
    """Which rows belong to the held-out houses (a stable hash of the house id), (N,) bool."""
    house = [m["scene_id"] for m in table.metas]
    held = torch.tensor([_house_hash(h) % 10 < val_houses for h in house], dtype=torch.bool)
    return held[table.rollout]


def _house_hash(house: str) -> int:
    return int.from_bytes(hashlib.sha256(house.encode()).digest()[:8], "little")
