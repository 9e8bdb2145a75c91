"""Ground-truth BEV maps along expert paths, for the BEV tokenizer ("Map Supervision").

The maps come from the simulator itself, run without its renderer: it replays an episode's
expert actions and its BEV builder observes after reset and after every step, so these maps
are the ones every other caller sees.
"""

from __future__ import annotations

import sys

import numpy as np
from tqdm import tqdm

from mapdream.sim.bev import BEVSpec
from mapdream.sim.env import MiniWorldSimulator
from mapdream.sim.episode import Episode, EpisodeGT
from mapdream.sim.simulator import SimConfig
from mapdream.sim.splits import get_split, iter_split


def episode_bev_maps(
    episode: Episode,
    gt: EpisodeGT,
    spec: BEVSpec = BEVSpec(),
    every: int = 1,
    sim: MiniWorldSimulator | None = None,
) -> np.ndarray:
    """GT BEV maps at every `every`-th pose of the expert path: uint8 (T, S, S, 3).

    Pass `sim` (built with `bev_spec=spec`, `SimConfig(rgb=False)`) to reuse a house across
    its episodes.
    """
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    if sim is None:
        sim = MiniWorldSimulator(SimConfig(rgb=False), bev_spec=spec)
    sim.reset(episode)
    maps = [sim.ground_truth_bev()]
    for action in gt.actions:
        if sim.step(action).episode_over:
            break  # STOP: the last map is the one before it
        maps.append(sim.ground_truth_bev())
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
    sim = MiniWorldSimulator(SimConfig(rgb=False), bev_spec=spec)  # caches each house
    bar = tqdm(
        total=n_scenes * episodes_per_scene, desc=f"BEV {split_name}", unit="ep", file=sys.stderr
    )
    for episode, gt in iter_split(split):
        chunks.append(episode_bev_maps(episode, gt, spec, every, sim=sim))
        bar.update(1)
    bar.close()
    if not chunks:
        return np.zeros((0, size_px, size_px, 3), np.uint8)
    return np.concatenate(chunks)
