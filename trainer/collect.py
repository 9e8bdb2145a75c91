"""`mapdream-trainer collect`: step-level oracle and DAgger samples from a split's episodes.

Why (paper, "Dataset Collection"): the annotated trajectories are converted into step-level
state-action pairs (1.2M in the paper) and exploratory non-oracle rollouts add DAgger
samples (500K) for robustness to off-path states; "Pre-training the VLN Policy" trains on
the expert's next N = 3 actions at each step, so every visited state is labelled by the
shortest-path expert rolled forward N steps from its pose. Oracle rollouts replay the
ground-truth actions; DAgger rollouts run a policy (a noisy expert for now, any
`(pose, obs) -> action` callable later). Shards are written atomically and listed in a
manifest, so a rerun resumes. Each state also stores the current view's dense targets
(`sim.bev.ViewTargets`), on which the frame encoder is pretrained (issue 17). See
docs/samples-format.md.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, fields
from fractions import Fraction
from pathlib import Path

from mapdream.sim.episode import Episode, EpisodeGT
from mapdream.sim.r2r_format import InstructionVocab, read_split, split_paths, write_split
from mapdream.sim.splits import SPLITS, get_split, iter_split
from mapdream_trainer.collect_rollouts import DAGGER_POLICIES, Job, RolloutConfig, Workers

SMOKE = {"n_scenes": 2, "episodes_per_scene": 6, "shard_size": 4}


@dataclass(frozen=True)
class CollectConfig:
    """Everything that decides the collected samples (stored in the manifest)."""

    split: str = "train"
    n_scenes: int | None = None  # None: the whole split
    episodes_per_scene: int | None = None
    skip_per_scene: int = 0  # leave out each house's first K episodes (a second collection)
    dagger_fraction: float = 0.15  # of rollouts (25% of samples: DAgger runs ~1.9x longer)
    dagger_policy: str = RolloutConfig.dagger_policy
    dagger_checkpoint: str | None = None  # the "model" policy's checkpoint directory
    stop_overrides: int = RolloutConfig.stop_overrides  # "model": wrong STOPs replaced
    oracle: bool = True  # False: only DAgger rollouts (a round beside an earlier collection)
    dagger_beta: float = RolloutConfig.dagger_beta  # the expert's action, else a random move
    detour_prob: float = RolloutConfig.detour_prob  # per step: 2-6 wrong turns, 2-6 steps
    seed: int = 0
    shard_size: int = 64  # rollouts per shard
    frame_size_px: int = RolloutConfig.frame_size_px  # ModelConfig().frame.frame_size_px
    bev_size_px: int = RolloutConfig.bev_size_px  # ModelConfig().bev.bev_size_px
    chunk_actions: int = RolloutConfig.chunk_actions  # ModelConfig().chunk_actions
    max_steps: int = RolloutConfig.max_steps
    png_level: int = RolloutConfig.png_level

    def __post_init__(self) -> None:
        if not 0.0 <= self.dagger_fraction < 1.0:
            raise ValueError(f"--dagger-fraction must be in [0, 1), got {self.dagger_fraction}")
        if not 0.0 <= self.dagger_beta <= 1.0:
            raise ValueError(f"--dagger-beta must be in [0, 1], got {self.dagger_beta}")
        if self.dagger_policy not in DAGGER_POLICIES:
            raise ValueError(f"--dagger-policy must be one of {list(DAGGER_POLICIES)}")
        if (self.dagger_policy == "model") != (self.dagger_checkpoint is not None):
            raise ValueError("--dagger-checkpoint goes with --dagger-policy model, and only there")
        if self.stop_overrides < 0:
            raise ValueError(f"--stop-overrides must be >= 0, got {self.stop_overrides}")
        if self.stop_overrides and self.dagger_policy != "model":
            raise ValueError("--stop-overrides goes with --dagger-policy model, and only there")
        if not self.oracle and self.dagger_fraction == 0:
            raise ValueError("--no-oracle needs --dagger-fraction > 0 (nothing to collect)")
        sizes = (self.n_scenes or 1, self.episodes_per_scene or 1, self.shard_size, self.max_steps)
        if self.skip_per_scene < 0:
            raise ValueError(f"--skip-per-scene must be >= 0, got {self.skip_per_scene}")
        if min(sizes) < 1 or self.chunk_actions < 1:
            raise ValueError("--scenes, --episodes-per-scene, --shard-size, --max-steps: >= 1")

    def resolved(self) -> dict:
        """The config as JSON, split sizes filled in (so `None` and the default compare equal)."""
        spec = get_split(self.split, self.n_scenes, self.episodes_per_scene)
        sizes = {"n_scenes": spec.n_scenes, "episodes_per_scene": spec.episodes_per_scene}
        return asdict(self) | sizes

    def rollout(self) -> RolloutConfig:
        """The workers' part of the config."""
        names = [f.name for f in fields(RolloutConfig)]
        return RolloutConfig(**{k: getattr(self, k) for k in names})


def plan_shards(
    pairs: Iterator[tuple[Episode, EpisodeGT]], cfg: CollectConfig
) -> Iterator[tuple[int, list[Job]]]:
    """Jobs in split order (each episode's oracle replay, then its DAgger rollouts, spread
    evenly so DAgger makes `dagger_fraction` of all rollouts), cut into shards."""
    f = Fraction(cfg.dagger_fraction).limit_denominator(10**6)
    ratio = f / (1 - f)
    jobs: list[Job] = []
    index = 0
    for i, (episode, gt) in enumerate(pairs):
        if cfg.oracle:
            jobs.append(Job(episode, gt, "oracle", [cfg.seed, episode.episode_id, 0]))
        n_dagger = int((i + 1) * ratio) - int(i * ratio)
        jobs += [
            Job(episode, gt, "dagger", [cfg.seed, episode.episode_id, k + 1])
            for k in range(n_dagger)
        ]
        while len(jobs) >= cfg.shard_size:
            yield index, jobs[: cfg.shard_size]
            jobs, index = jobs[cfg.shard_size :], index + 1
    if jobs:
        yield index, jobs


def _write_json(path: Path, data: dict) -> None:
    """Write JSON atomically (temp file + rename)."""
    tmp = path.with_name(f".{path.name}.tmp.{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    os.replace(tmp, path)


def open_manifest(out: Path, config: dict) -> dict:
    """The manifest to continue (same settings) or a new one; refuse a conflicting folder."""
    from mapdream.data.samples import FORMAT, MANIFEST

    path = out / MANIFEST
    if path.is_file():
        manifest = json.loads(path.read_text())
        # a setting newer than the folder's manifest had its default when it was collected
        old = asdict(CollectConfig()) | manifest.get("config", {})
        diff = [f"{k} {old.get(k)!r} -> {v!r}" for k, v in config.items() if old.get(k) != v]
        if manifest.get("format") != FORMAT or diff:
            raise SystemExit(
                f"error: {out} holds samples collected with other settings "
                f"({'; '.join(diff) or 'format ' + repr(manifest.get('format'))}). To resume it, "
                f"rerun with the settings in {path}; to start over, delete {out}; "
                "or pass another --out."
            )
        return manifest
    if out.exists() and any(out.iterdir()):
        raise SystemExit(f"error: {out} is not empty and has no {MANIFEST}; pass an empty --out")
    out.mkdir(parents=True, exist_ok=True)
    manifest = {"format": FORMAT, "config": config, "complete": False, "shards": [], "counts": {}}
    _write_json(path, manifest)
    return manifest


def _add_shard(manifest: dict, entry: dict) -> None:
    """Record a finished shard and refresh the totals."""
    manifest["shards"] = sorted([*manifest["shards"], entry], key=lambda s: s["index"])
    keys = [k for k in entry if k not in ("index", "file")]
    manifest["counts"] = {k: round(sum(s[k] for s in manifest["shards"]), 2) for k in keys}


def _episodes(out: Path, cfg: CollectConfig) -> Iterator[tuple[Episode, EpisodeGT]]:
    """The split's episodes: read from out/episodes (written by the first run), else drawn."""
    cache = out / "episodes"
    if split_paths(cache, cfg.split)[1].is_file():
        episodes, gt, _ = read_split(cache, cfg.split)
        yield from ((e, gt[e.episode_id]) for e in episodes)
        return
    pairs = []
    spec = get_split(cfg.split, cfg.n_scenes, cfg.episodes_per_scene)
    for pair in iter_split(spec, cfg.skip_per_scene):
        pairs.append(pair)
        yield pair
    tmp = out / f".episodes.tmp.{os.getpid()}"
    vocab = InstructionVocab.from_texts(e.instruction_text for e, _ in pairs)
    write_split(tmp, cfg.split, [e for e, _ in pairs], {e.episode_id: g for e, g in pairs}, vocab)
    os.replace(tmp, cache)


def check_policy_checkpoint(cfg: CollectConfig) -> None:
    """Load the DAgger policy here (a bad checkpoint fails now, not in a worker)."""
    from mapdream_trainer.collect_rollouts import load_policy_model

    try:
        model = load_policy_model(cfg.dagger_checkpoint)
    except (FileNotFoundError, ValueError) as err:
        raise SystemExit(f"error: --dagger-checkpoint: {err}") from None
    size = model.config.frame.frame_size_px
    if size != cfg.frame_size_px:
        raise SystemExit(
            f"error: the checkpoint's frames are {size} px; collect with --frame-size {size}"
        )


def collect(cfg: CollectConfig, out: Path, workers: int = 2, progress: bool = True) -> dict:
    """Collect (or resume) the samples of `cfg` into `out`; returns the manifest."""
    from tqdm import tqdm

    from mapdream.data.samples import MANIFEST

    out, config = Path(out), cfg.resolved()
    if cfg.dagger_policy == "model":
        check_policy_checkpoint(cfg)
    manifest = open_manifest(out, config)
    done = {s["index"] for s in manifest["shards"] if (out / s["file"]).is_file()}
    if manifest["complete"] and len(done) == len(manifest["shards"]):
        print(f"{out}: complete already, nothing to do", file=sys.stderr)
        return manifest
    for stale in out.glob(".*.tmp.*"):  # left by a crash; never visible as shards
        shutil.rmtree(stale) if stale.is_dir() else stale.unlink()
    manifest["shards"] = [s for s in manifest["shards"] if s["index"] in done]
    f = Fraction(cfg.dagger_fraction).limit_denominator(10**6)
    total = int(config["n_scenes"] * config["episodes_per_scene"] * (cfg.oracle or f) / (1 - f))
    bar = tqdm(total=total, unit="rollout", desc="collect", file=sys.stderr, disable=not progress)
    finished = False
    pool, t0, samples, n_shards = Workers(cfg.rollout(), out, workers), time.perf_counter(), 0, 0

    def handle(wait: bool) -> None:
        nonlocal samples
        for kind, value in pool.reports(wait):
            if kind == "rollout":
                samples += value
                rate = f"{samples / (time.perf_counter() - t0):.0f}/s"
                bar.set_postfix(samples=samples, rate=rate, refresh=False)
                bar.update(1)
            else:
                _add_shard(manifest, value)
                _write_json(out / MANIFEST, manifest)

    try:
        for index, jobs in plan_shards(_episodes(out, cfg), cfg):
            n_shards = index + 1
            if index in done:
                bar.update(len(jobs))
            else:
                pool.submit(index, jobs)
            handle(wait=False)
        while pool.pending:
            handle(wait=True)
        finished = True
    finally:
        pool.close(finished)
        bar.close()
    manifest["complete"] = len(manifest["shards"]) == n_shards
    _write_json(out / MANIFEST, manifest)
    return manifest


# flag, CollectConfig field (None: not one), type, help
_FLAGS = (
    ("--scenes", "n_scenes", int, "only the first N houses (default: all the split's)"),
    (
        "--episodes-per-scene",
        "episodes_per_scene",
        int,
        "episodes per house (default: the split's)",
    ),
    (
        "--skip-per-scene",
        "skip_per_scene",
        int,
        "leave out each house's first K episodes (default %(default)s): new paths beside a "
        "collection of K per house (train on both with `spt --data A,B`)",
    ),
    (
        "--dagger-fraction",
        "dagger_fraction",
        float,
        "fraction of rollouts that are DAgger (default %(default)s); they run ~2x longer, "
        "so 0.15 gives ~25%% of the samples (the paper: 500K DAgger to 1.2M oracle)",
    ),
    (
        "--dagger-policy",
        "dagger_policy",
        str,
        "DAgger's rollout policy (default %(default)s): 'noisy-expert' (the expert, random "
        "moves and detours) or 'model' (a trained checkpoint, greedy, executing its action "
        "chunks as the evaluator does; needs --dagger-checkpoint)",
    ),
    (
        "--dagger-checkpoint",
        "dagger_checkpoint",
        str,
        "checkpoint directory of the 'model' DAgger policy",
    ),
    (
        "--stop-overrides",
        "stop_overrides",
        int,
        "'model' DAgger: in each rollout, the expert replaces the policy's first K wrong "
        "STOPs (where it would move on) with its own action, and the policy drives on, so "
        "the states after a mistaken stop are labelled too (default %(default)s: a STOP "
        "ends the rollout)",
    ),
    (
        "--frame-size",
        "frame_size_px",
        int,
        "RGB frame size in pixels, the model's (default %(default)s)",
    ),
    (
        "--bev-size",
        "bev_size_px",
        int,
        "GT BEV size in pixels: 96 / 192 / 384 give 36 / 144 / 576 map tokens "
        "(default %(default)s)",
    ),
    (
        "--dagger-beta",
        "dagger_beta",
        float,
        "noisy expert: chance of the expert's action (default %(default)s)",
    ),
    (
        "--seed",
        "seed",
        int,
        "seed of the DAgger noise; same seed, same samples (default %(default)s)",
    ),
    ("--shard-size", "shard_size", int, "rollouts per shard file (default %(default)s)"),
    ("--max-steps", "max_steps", int, "cap on a rollout's steps (default %(default)s)"),
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The `collect` subcommand's options."""
    d = CollectConfig()
    p.add_argument("--split", default=d.split, help=f"one of {', '.join(SPLITS)} (default train)")
    p.add_argument("--out", type=Path, required=True, help="output folder (rerun to resume)")
    for flag, name, kind, text in _FLAGS:
        choices = list(DAGGER_POLICIES) if name == "dagger_policy" else None
        p.add_argument(
            flag, dest=name, type=kind, default=getattr(d, name), choices=choices, help=text
        )
    p.add_argument(
        "--no-oracle",
        dest="oracle",
        action="store_false",
        help="only DAgger rollouts: a round of the learned policy beside an earlier "
        "collection (train on both with `spt --data A,B`)",
    )
    workers = min(2, os.cpu_count() or 1)
    p.add_argument(
        "--workers",
        type=int,
        default=workers,
        help=f"rendering processes (default {workers}); the samples do not depend on it",
    )
    p.add_argument(
        "--smoke",
        action="store_true",
        help="a tiny run: "
        + ", ".join(f"{k}={v}" for k, v in SMOKE.items())
        + " (where not given)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run_cli(args: argparse.Namespace) -> int:
    """`mapdream-trainer collect` from parsed arguments."""
    values = {name: getattr(args, name) for _, name, _, _ in _FLAGS}
    if args.smoke:  # the smoke sizes, unless a flag was given explicitly
        d = asdict(CollectConfig())
        values |= {k: v for k, v in SMOKE.items() if values[k] == d[k]}
    try:
        cfg = CollectConfig(split=args.split, oracle=args.oracle, **values)
        cfg.resolved()
    except ValueError as err:
        raise SystemExit(f"error: {err}") from None
    t0 = time.perf_counter()
    c = collect(cfg, args.out, args.workers, progress=not args.no_progress)["counts"]
    print(
        f"{args.out}: {c['rollouts']} rollouts ({c['dagger_rollouts']} DAgger), "
        f"{c['samples']} samples ({c['dagger_samples']} DAgger), {c['bytes'] / 1e9:.2f} GB "
        f"({c['bytes'] / c['samples'] / 1e3:.1f} kB/sample); "
        f"this run {time.perf_counter() - t0:.0f} s"
    )
    return 0
