"""`mapdream-bench sim`: simulator steps/s (128 px RGB) and BEV maps/s (96 px) on one core.

The house is the first 6-room house of the val_unseen seed range; the agent replays expert
actions over a few episodes, so timings include rendering, collision checks and bookkeeping
but not the expert. Reported figures are medians over `runs`.
"""

from __future__ import annotations

import itertools
import statistics
import time

import numpy as np

from mapdream.sim.bev import BEVBuilder, BEVSpec
from mapdream.sim.env import MiniWorldSimulator
from mapdream.sim.house import generate_house
from mapdream.sim.navgrid import NavGrid
from mapdream.sim.simulator import SimConfig
from mapdream.sim.splits import get_split, sample_episode


def run_sim_bench(steps: int = 600, runs: int = 3, rgb_px: int = 128, bev_px: int = 96) -> dict:
    """Measure env steps/s and BEV maps/s; returns the figures as a dict."""
    spec = get_split("val_unseen")
    scene = next(
        s
        for s in (generate_house(seed) for seed in itertools.count(spec.scene_seed_start))
        if len(s.rooms) == 6
    )
    grid = NavGrid.from_scene(scene)
    rng = np.random.default_rng(0)
    pairs = [p for p in (sample_episode(rng, scene, grid, spec, i) for i in range(1, 9)) if p]
    sim = MiniWorldSimulator(SimConfig(rgb_size_px=rgb_px))
    sim.reset(pairs[0][0])  # warm up: GL context, textures, display list
    step_rates, bev_rates = [], []
    for _ in range(runs):
        elapsed, done, poses = 0.0, 0, []
        for episode, truth in itertools.cycle(pairs):
            sim.reset(episode)
            t0 = time.perf_counter()
            for action in truth.actions:
                if done == steps:
                    break
                obs = sim.step(action)
                poses.append((episode, obs.pose))
                done += 1
            elapsed += time.perf_counter() - t0
            if done == steps:
                break
        step_rates.append(done / elapsed)
        bev_rates.append(_bev_rate(scene, grid, poses, BEVSpec(size_px=bev_px)))
    sim.close()
    return {
        "steps_per_s": round(statistics.median(step_rates), 1),
        "bev_per_s": round(statistics.median(bev_rates), 1),
        "steps_per_s_runs": [round(r, 1) for r in step_rates],
        "bev_per_s_runs": [round(r, 1) for r in bev_rates],
        "rgb_size_px": rgb_px,
        "bev_size_px": bev_px,
        "scene_id": scene.scene_id,
        "rooms": len(scene.rooms),
        "objects": len(scene.objects),
        "steps_per_run": steps,
        "runs": runs,
    }


def _bev_rate(scene, grid: NavGrid, poses: list, spec: BEVSpec) -> float:
    """BEV maps/s: observe + render at every pose, one builder per episode (field precomputed)."""
    fields = {}
    for episode, _ in poses:
        if episode.episode_id not in fields:
            gx, _, gz = episode.goal_position
            fields[episode.episode_id] = grid.geodesic_field(gx, gz)
    builder, current = None, None
    t0 = time.perf_counter()
    for episode, pose in poses:
        if episode.episode_id != current:
            current = episode.episode_id
            builder = BEVBuilder(scene, grid, fields[current], episode.landmark_object_ids, spec)
        builder.observe(pose)
        builder.render(pose)
    return len(poses) / (time.perf_counter() - t0)
