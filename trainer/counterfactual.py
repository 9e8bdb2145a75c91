"""`mapdream-trainer counterfactual`: every collected state, relabelled for another episode of
its house.

Why (issue 17): on collected rollouts, where the agent has been already says where it is
going (the probe: "the goal is straight ahead" is right in 73% of states), so neither module
needs the instruction, and neither reads it: swapping it changes the map module's NLL by
+0.03 nats and the policy's by +0.004. A counterfactual sample keeps a state's frames,
history and pose and takes another episode of the same house: its instruction, the
expert's next 3 actions toward its goal, and the GT BEV map with that goal's distance
channel and that instruction's landmarks (the occupancy channel is what this rollout has
seen, unchanged). The inputs are the same and the answers differ, so only the instruction
can tell them apart. `spt --counterfactual P` mixes them into the map and policy stages.

The file, `DIR/counterfactual.safetensors` beside a collection's shards (one row per sample,
in `SampleShards` order):

| tensor | dtype, shape | content |
| --- | --- | --- |
| `episode` | int64 (N,) | the other episode's id; -1 where the house has no other |
| `labels` | int8 (N, 3) | the expert's next 3 actions toward its goal from the state |
| `bev_png`, `bev_offsets` | uint8, int64 (N+1,) | one PNG per row: the GT BEV map for it |

Its metadata holds the episodes' instructions (`instructions`, JSON by episode id) and the
collection's fingerprint (`key`), so a file left from other samples is refused.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from safetensors import safe_open
from safetensors.numpy import save_file
from tqdm import tqdm

from mapdream.data.samples import SampleShards, Shard, decode_png, encode_pngs, read_manifest
from mapdream.sim.episode import Episode

FILE = "counterfactual.safetensors"
FORMAT = "mapdream-counterfactual/1"


def relabel_shard(
    path: str, episodes: dict[str, list[Episode]], seed: int, bev_px: int, chunk: int
) -> dict[str, np.ndarray]:
    """The counterfactual rows of one shard: another episode of each rollout's house (drawn
    per state), the expert's chunk toward its goal and its GT BEV map at the state's pose."""
    from mapdream.sim.bev import BEVSpec
    from mapdream.sim.env import MiniWorldSimulator
    from mapdream.sim.expert import ShortestPathExpert
    from mapdream.sim.motion import Pose
    from mapdream.sim.simulator import SimConfig
    from mapdream_trainer.collect_rollouts import ExpertLabeler

    shard = Shard(path)
    sim = MiniWorldSimulator(SimConfig(rgb=False), bev_spec=BEVSpec(size_px=bev_px))
    per_episode: dict[int, tuple] = {}  # the current house's episodes: (BEV builder, labeler)
    house = None
    ids, labels, maps, same = [], [], [], 0
    for r, meta in enumerate(shard.rollouts):
        scene = meta["scene_id"]
        if scene != house:
            house, per_episode = scene, {}
            for ep in episodes.get(scene, []):
                sim.reset(ep)
                gx, _, gz = ep.goal_position
                expert = ShortestPathExpert.toward(sim.grid, gx, gz, motion=sim.motion)
                per_episode[ep.episode_id] = (sim.bev, ExpertLabeler(expert, sim.grid, sim.motion))
        others = sorted(e for e in per_episode if e != int(meta["episode_id"]))
        first = int(shard.offsets[r])
        rng = np.random.default_rng([seed, *map(int, meta.get("seed", [])), r])
        for t in range(meta["n_states"]):
            original = shard.bev(r, t)
            if not others:
                ids.append(-1)
                labels.append(np.zeros(chunk, np.int8))
                maps.append(original)
                continue
            alt = others[int(rng.integers(len(others)))]
            builder, labeler = per_episode[alt]
            x, z, heading = map(float, shard._t["poses"][first + t])
            pose = Pose(x, z, heading)
            bev = builder.render(pose)
            bev[..., 0] = original[..., 0]  # occupancy: what this rollout has seen
            ids.append(alt)
            labels.append(labeler.chunk(pose, chunk))
            maps.append(bev)
            same += bool((labels[-1] == shard._t["labels"][first + t]).all())
    blobs = encode_pngs(np.stack(maps), 1)
    return {
        "episode": np.array(ids, np.int64),
        "labels": np.stack(labels).astype(np.int8),
        "bev_png": np.frombuffer(b"".join(blobs), np.uint8),
        "bev_lengths": np.array([len(b) for b in blobs], np.int64),
        "same": np.array(same),
    }


def write_counterfactual(directory: str | os.PathLike, seed: int = 0, workers: int = 2,
                         progress: bool = True) -> tuple[Path, dict]:  # fmt: skip
    """Write `directory`/counterfactual.safetensors for a complete collection; returns it and
    counts: rows, rows with another episode, and those whose chunk equals the state's own."""
    from mapdream.sim.r2r_format import read_split

    directory = Path(directory)
    manifest = read_manifest(directory)
    if not manifest.get("complete"):
        raise ValueError(f"{directory}: the collection is not complete (rerun its collect)")
    cfg = manifest["config"]
    episodes_list, _, _ = read_split(directory / "episodes", cfg["split"])
    by_scene: dict[str, list[Episode]] = {}
    for ep in episodes_list:
        by_scene.setdefault(ep.scene_id, []).append(ep)
    index = SampleShards(directory)
    paths = [str(s["path"]) for s in index.shards]
    args = (by_scene, seed, cfg["bev_size_px"], cfg["chunk_actions"])
    parts: list[dict[str, np.ndarray]] = []
    bar = tqdm(total=len(index), desc="counterfactual", unit="sample", disable=not progress,
               file=sys.stderr)  # fmt: skip
    with ProcessPoolExecutor(max_workers=max(1, workers)) as pool:
        for part in pool.map(relabel_shard, paths, *([a] * len(paths) for a in args)):
            parts.append(part)
            bar.update(len(part["episode"]))
    bar.close()
    lengths = np.concatenate([p["bev_lengths"] for p in parts])
    tensors = {
        "episode": np.concatenate([p["episode"] for p in parts]),
        "labels": np.concatenate([p["labels"] for p in parts]),
        "bev_png": np.concatenate([p["bev_png"] for p in parts]),
        "bev_offsets": np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
    }
    texts = {str(e.episode_id): e.instruction_text for e in episodes_list}
    metadata = {
        "format": FORMAT, "key": index.fingerprint(), "seed": str(seed),
        "instructions": json.dumps(texts),
    }  # fmt: skip
    out = directory / FILE
    tmp = directory / f".{FILE}.tmp"
    save_file(tensors, tmp, metadata=metadata)
    os.replace(tmp, out)
    stats = {
        "rows": len(tensors["episode"]),
        "with_other_episode": int((tensors["episode"] >= 0).sum()),
        "same_chunk": int(sum(int(p["same"]) for p in parts)),
    }
    return out, stats


class Counterfactuals:
    """One collection's counterfactual rows (`FILE`), checked against its samples."""

    def __init__(self, directory: str | os.PathLike, fingerprint: str) -> None:
        path = Path(directory) / FILE
        if not path.is_file():
            raise FileNotFoundError(
                f"{path} not found: write it with `mapdream-trainer counterfactual --data "
                f"{directory}`"
            )
        with safe_open(str(path), "numpy") as f:
            meta = f.metadata() or {}
            if meta.get("format") != FORMAT:
                raise ValueError(f"{path}: not a {FORMAT} file")
            if meta.get("key") != fingerprint:
                raise ValueError(
                    f"{path} was written for other samples than {directory}'s: write it again"
                )
            self.episode = f.get_tensor("episode")
            self.labels = f.get_tensor("labels")
            self._png = f.get_tensor("bev_png")
            self._offsets = f.get_tensor("bev_offsets")
        texts = json.loads(meta["instructions"])
        self.instructions = [texts.get(str(e), "") for e in self.episode.tolist()]

    def __len__(self) -> int:
        return len(self.episode)

    def bev(self, i: int) -> np.ndarray:
        """Row i's GT BEV map, (S, S, 3) uint8."""
        return decode_png(self._png[int(self._offsets[i]) : int(self._offsets[i + 1])])


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The `counterfactual` flags."""
    p.add_argument("--data", required=True, help="a complete collection (collect --out)")
    p.add_argument("--seed", type=int, default=0, help="seed of the other episodes' draw (0)")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                   help="processes, one shard each at a time (default min(2, CPUs))")  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run_cli(args: argparse.Namespace) -> int:
    """Entry point of `mapdream-trainer counterfactual`."""
    try:
        out, n = write_counterfactual(args.data, args.seed, args.workers, not args.no_progress)
    except (FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    other = n["with_other_episode"]
    same = n["same_chunk"] / max(other, 1)
    print(f"wrote {out}: {n['rows']} rows, {other} with another episode of the house; the"
          f" other goal's chunk is the state's own in {same:.1%}")  # fmt: skip
    return 0
