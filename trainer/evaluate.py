"""`mapdream-trainer eval`: closed-loop evaluation of an agent on a split's episodes.

Why: the paper's numbers (NE, OSR, SR, SPL, nDTW, SDTW on R2R-CE / RxR-CE val_unseen) come
from running the agent in the simulator, re-planning after every action chunk, so this is
the one place a checkpoint meets the benchmark. The model agent goes through
`mapdream.pipeline.step` (as the server does); the random and expert agents bound the
numbers from below and above, and `--gt-maps` feeds the policy the tokenized GT map (the
GT-map upper bound). Metrics come only from `mapdream.sim.metrics`; the execution policy is
documented in docs/evaluation-format.md.

This module holds the run's config, its loop over the episodes (workers, resumption, the
summary) and the command line; the agents are in `eval_agents`, the episodes' execution,
records and pictures in `eval_episodes`.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch

import mapdream
from mapdream.runtime import CHOICES, DEFAULT_RUNTIME, check_runtime, runtime_name, select_runtime
from mapdream.sim.episode import Episode, EpisodeGT
from mapdream.sim.metrics import summarize, write_records
from mapdream.sim.splits import SPLITS, get_split
from mapdream_trainer import train_utils as tu
from mapdream_trainer.eval_agents import ModelAgent  # noqa: F401 (re-exported)
from mapdream_trainer.eval_episodes import (
    EpisodeResult,
    Runner,
    run_episode,  # noqa: F401 (re-exported)
)
from mapdream_trainer.eval_progress import EvalProgress, checkpoint_digest

DEFAULT_CHECKPOINT = Path(mapdream.__file__).resolve().parent / "checkpoints" / "default"
AGENTS = ("model", "random", "expert")


@dataclass(frozen=True)
class EvalConfig:
    """One evaluation run."""

    split: str = "val_unseen"
    agent: str = "model"
    checkpoint: Path | None = None  # None: DEFAULT_CHECKPOINT (model agent only)
    episodes: int | None = None  # the first N episodes (after skip_episodes); None: all
    skip_episodes: int = 0  # leave out the split's first K episodes (a fresh held-out set)
    data_dir: Path | None = None  # read SPLIT.json.gz from here when present
    out: Path = Path("runs/eval")
    workers: int = 1
    pictures: int = 0
    gt_maps: bool = False
    oracle_gate: bool = False  # STOP is vetoed beyond the success distance (an upper bound)
    seed: int = 0
    max_steps: int = 500
    batch: int = 1  # model agent: episodes each process runs in lock-step (batched steps)
    stop_gate_threshold: float | None = None  # None: the checkpoint's (gated models only)
    fresh: bool = False  # discard a cut-off run's finished episodes in `out` (else: resume)
    rerun_save: Path | None = None  # write one rerun recording per episode here (eval_rerun)
    runtime: str = DEFAULT_RUNTIME  # model agent: where its tokens decode (auto, torch, ort)

    def __post_init__(self) -> None:
        if self.split not in SPLITS:
            raise ValueError(f"unknown split {self.split!r}; expected one of {sorted(SPLITS)}")
        if self.agent not in AGENTS:
            raise ValueError(f"unknown agent {self.agent!r}; expected one of {list(AGENTS)}")
        if self.episodes is not None and self.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {self.episodes}")
        if self.skip_episodes < 0:
            raise ValueError(f"--skip-episodes must be >= 0, got {self.skip_episodes}")
        if self.workers < 1 or self.pictures < 0 or self.max_steps < 1 or self.batch < 1:
            raise ValueError("--workers, --batch and max_steps must be >= 1, --pictures >= 0")
        if self.batch > 1 and self.agent != "model":
            raise ValueError("--batch batches the model's steps: it needs the model agent")
        if self.gt_maps and self.agent != "model":
            raise ValueError("--gt-maps needs the model agent")
        if self.oracle_gate and self.agent != "model":
            raise ValueError("--oracle-gate needs the model agent")
        if self.runtime not in CHOICES:
            raise ValueError(f"unknown runtime {self.runtime!r}; expected one of {list(CHOICES)}")
        if self.runtime != DEFAULT_RUNTIME and self.agent != "model":
            raise ValueError("--runtime decodes the model's tokens: it needs the model agent")
        gate = self.stop_gate_threshold
        if gate is not None and self.agent != "model":
            raise ValueError("--stop-gate-threshold needs the model agent")
        if gate is not None and not 0 <= gate <= 1:
            raise ValueError(f"--stop-gate-threshold must be in [0, 1], got {gate}")

    def checkpoint_path(self) -> Path:
        """The checkpoint to evaluate; raises FileNotFoundError with how to make one."""
        path = Path(self.checkpoint) if self.checkpoint is not None else DEFAULT_CHECKPOINT
        if not path.is_dir():
            what = "the default checkpoint" if self.checkpoint is None else "checkpoint"
            raise FileNotFoundError(
                f"{what} {path} is not there (yet): train one with `mapdream-trainer spt "
                f"--out DIR` and pass --checkpoint DIR/checkpoint (or copy it to "
                f"{DEFAULT_CHECKPOINT}), or use --agent expert|random"
            )
        return path


def load_model(cfg: EvalConfig):
    """The checkpoint's model, checked against the run (raises ValueError / FileNotFoundError)."""
    from mapdream.backbones.registry import load_model as load_checkpoint

    check_runtime(cfg.runtime)  # a missing `runtime` extra is said before any loading
    # whichever backbone it holds; a paper-size one with the server's raised limits
    model = load_checkpoint(cfg.checkpoint_path(), limits=tu.checkpoint_limits())
    select_runtime(model, cfg.runtime)  # every step of this process decodes there
    if cfg.gt_maps and not model.config.use_map:
        raise ValueError("--gt-maps needs a model with a map (this checkpoint is no-map)")
    if cfg.stop_gate_threshold is not None:
        model.set_stop_gate_threshold(cfg.stop_gate_threshold, model.config.stop_gate_force)
    return model


def load_episodes(cfg: EvalConfig) -> list[tuple[Episode, EpisodeGT]]:
    """The split's first `episodes` episodes after its first `skip_episodes`, with their
    ground truth (read or generated)."""
    from mapdream_trainer.data import first_episodes

    data_dir = None if cfg.data_dir is None else Path(cfg.data_dir)
    last = None if cfg.episodes is None else cfg.skip_episodes + cfg.episodes
    return first_episodes(get_split(cfg.split), data_dir, last)[cfg.skip_episodes :]


_WORKER: Runner | None = None


def _init_worker(cfg: EvalConfig) -> None:
    """A worker process: one thread, its own simulator and model."""
    global _WORKER
    torch.set_num_threads(1)
    _WORKER = Runner(cfg, load_model(cfg) if cfg.agent == "model" else None)


def _run_in_worker(jobs: list[tuple[int, Episode, EpisodeGT]]) -> list[EpisodeResult]:
    assert _WORKER is not None
    return _WORKER.run_many(jobs)


def identity(cfg: EvalConfig) -> dict:
    """What decides an evaluation's records (not where they go nor how fast they come): a
    cut-off run resumes only into the same identity."""
    fixed = asdict(cfg)
    # the runtime is left out as the batch is: the same greedy decisions (tests/runtime)
    not_deciding = ("workers", "batch", "pictures", "data_dir", "fresh", "rerun_save", "runtime")
    for key in ("out", *not_deciding):
        del fixed[key]
    checkpoint = cfg.checkpoint_path() if cfg.agent == "model" else None
    fixed["checkpoint"] = None if checkpoint is None else str(checkpoint)
    fixed["checkpoint_manifest"] = None if checkpoint is None else checkpoint_digest(checkpoint)
    return fixed


def evaluate(cfg: EvalConfig, progress: bool = True) -> dict:
    """Run the evaluation; writes OUT/episodes.jsonl and OUT/summary.json; returns the summary.

    Finished episodes go to OUT/progress.jsonl as they finish: the same evaluation rerun
    after a cut-off runs only the episodes it lacks (`cfg.fresh`: all of them again). The
    progress bar shows where stderr is a terminal (never with `progress` False)."""
    from tqdm import tqdm

    if cfg.rerun_save is not None:  # the missing extra is said here, not after the episodes
        from mapdream_client.live_view import import_rerun

        import_rerun()
    model = load_model(cfg) if cfg.agent == "model" else None  # fail here, not in workers
    pairs = load_episodes(cfg)
    if not pairs:
        after = f" after its first {cfg.skip_episodes}" if cfg.skip_episodes else ""
        raise ValueError(f"split {cfg.split!r} has no episodes{after}")
    saved = EvalProgress(cfg.out, identity(cfg), fresh=cfg.fresh)
    resumed = {i: EpisodeResult(**r) for i, r in saved.done.items() if i < len(pairs)}
    jobs = [(i, e, g) for i, (e, g) in enumerate(pairs) if i not in resumed]
    # a unit of work: one episode, or (batched) a few batches' worth so that slots refill
    size = 1 if cfg.batch == 1 else 3 * cfg.batch
    units = [jobs[i : i + size] for i in range(0, len(jobs), size)]
    desc = f"eval {cfg.agent} {cfg.split}"
    bar = tqdm(total=len(pairs), initial=len(resumed), desc=desc, unit="ep", file=sys.stderr,
               disable=None if progress else True)  # fmt: skip
    t0 = time.perf_counter()
    finished = dict(resumed)

    def keep(unit: list, results: list[EpisodeResult]) -> None:
        for (index, _, _), result in zip(unit, results, strict=True):
            saved.add(index, asdict(result))
            finished[index] = result
        bar.update(len(results))

    if len(units) == 1 or (units and cfg.workers <= 1):
        runner = Runner(cfg, model)
        try:
            for unit in units:
                keep(unit, runner.run_many(unit))
        finally:
            runner.close()
    elif units:
        ctx = mp.get_context("spawn")  # GL contexts and torch threads do not survive fork
        n = min(cfg.workers, len(units))
        with ctx.Pool(n, initializer=_init_worker, initargs=(cfg,)) as pool:
            for unit, done in zip(units, pool.imap(_run_in_worker, units), strict=True):
                keep(unit, done)  # in episode order
    bar.close()
    results = [finished[i] for i in range(len(pairs))]
    wall = time.perf_counter() - t0
    records = [r.record for r in results]
    summary = summarize(records)
    summary |= {
        "split": cfg.split,
        "agent": cfg.agent,
        "checkpoint": None if model is None else str(cfg.checkpoint_path()),
        "model_version": None if model is None else model.version,
        "gt_maps": cfg.gt_maps,
        "oracle_gate": cfg.oracle_gate,
        "map_guidance": None if model is None else model.config.map_guidance,
        "map_samples": None if model is None else model.config.map_samples,
        "map_temperature": None if model is None else model.config.map_temperature,
        "stop_gate_threshold": None
        if model is None or model.stop_gate is None
        else model.config.stop_gate_threshold,
        "stop_gate_force": None if model is None else model.config.stop_gate_force,
        "seed": cfg.seed,
        "runtime": None if model is None else runtime_name(model),  # "auto" resolved
        "skip_episodes": cfg.skip_episodes,
        "resumed_episodes": len(resumed),
        "decisions": sum(r.decisions for r in results),
        "wall_s": round(wall, 3),
        "episodes_per_s": round(len(jobs) / wall, 4) if jobs else None,  # this run's
    }
    if cfg.agent == "model":
        valid = [v for r in results for v in r.valid]
        latency = [t for r in results for t in r.latency_ms]
        summary["format_valid_rate"] = round(float(np.mean(valid)), 6) if valid else None
        summary["step_latency_ms"] = round(float(np.mean(latency)), 3) if latency else None
    cfg.out.mkdir(parents=True, exist_ok=True)
    write_records(cfg.out / "episodes.jsonl", records)
    (cfg.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    saved.finish()
    return summary


def format_table(summary: dict) -> str:
    """The means as a small table."""
    keys = ["sr", "spl", "osr", "ne", "ndtw", "sdtw", "path_length_m", "steps"]
    keys += [k for k in ("format_valid_rate", "step_latency_ms") if summary.get(k) is not None]
    head = f"{summary['agent']} on {summary['split']}: {summary['episodes']} episodes"
    return "\n".join([head, *(f"  {k:<18}{summary[k]:>10.3f}" for k in keys)])


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The `eval` flags."""
    d = EvalConfig()
    p.add_argument("--checkpoint", type=Path, help=f"checkpoint dir (default {DEFAULT_CHECKPOINT})")
    p.add_argument("--agent", choices=AGENTS, default=d.agent, help="default model")
    p.add_argument("--split", default=d.split, help=f"one of {', '.join(SPLITS)}")
    p.add_argument("--episodes", type=int, help="evaluate the first N episodes (default all)")
    p.add_argument(
        "--skip-episodes", type=int, default=d.skip_episodes, metavar="K",
        help="leave out the split's first K episodes: with --episodes N, episodes K+1..K+N "
        "(fresh episodes to confirm a comparison made on the first K) (default 0)",
    )  # fmt: skip
    p.add_argument("--data-dir", type=Path, help="read the split's json.gz from here if written")
    p.add_argument("--out", type=Path, default=d.out, help=f"output dir (default {d.out})")
    p.add_argument("--workers", type=int, default=d.workers, help="worker processes (default 1)")
    p.add_argument(
        "--batch", type=int, default=d.batch,
        help="model agent: episodes each process runs in lock-step, one batched step per "
        "decision (default 1; 8 is ~2x faster on CPU, same greedy decisions up to float "
        "rounding)",
    )  # fmt: skip
    p.add_argument("--pictures", type=int, default=0, help="PNGs for the first N episodes")
    p.add_argument(
        "--rerun-save", type=Path, metavar="DIR",
        help="write DIR/episode_<id>.rrd per episode run: a rerun recording of its frames, "
        "BEVs, map, path and actions (mapdream-client[rerun])",
    )  # fmt: skip
    p.add_argument("--gt-maps", action="store_true", help="feed the policy GT map tokens")
    p.add_argument(
        "--oracle-gate", action="store_true",
        help="veto the policy's STOP wherever the agent is farther from the goal than the "
        "success distance, as a perfect stop gate would (the gate's upper bound)",
    )  # fmt: skip
    p.add_argument(
        "--stop-gate-threshold", type=float, metavar="T",
        help="a gated checkpoint (`mapdream-trainer stop-gate`) vetoes STOP where its gate's "
        "reach probability is below T (0: never) instead of the checkpoint's threshold",
    )  # fmt: skip
    p.add_argument("--seed", type=int, default=d.seed, help="seed (random agent, sampling)")
    p.add_argument(
        "--runtime", choices=CHOICES, default=d.runtime,
        help="model agent: run each generated map and action token's decode step on eager "
        "torch or on ONNX Runtime (ort: the compact model on the CPU, pip install "
        "'mapdream[runtime]'; the same greedy decisions); auto: ort where it applies, else "
        f"torch (docs/runtime.md) (default {DEFAULT_RUNTIME})",
    )  # fmt: skip
    p.add_argument(
        "--fresh", action="store_true",
        help="run every episode again: without it, an evaluation cut off before its end "
        "(its finished episodes are in OUT/progress.jsonl) resumes where it stopped",
    )  # fmt: skip


def run_cli(args: argparse.Namespace) -> int:
    """Entry point of `mapdream-trainer eval`."""
    try:
        names = [f.name for f in fields(EvalConfig) if hasattr(args, f.name)]
        cfg = EvalConfig(**{name: getattr(args, name) for name in names})
        summary = evaluate(cfg)
    except (ValueError, FileNotFoundError, ImportError) as err:
        raise SystemExit(f"error: {err}") from None
    print(format_table(summary))
    print(f"wrote {cfg.out / 'episodes.jsonl'} and {cfg.out / 'summary.json'}")
    return 0
