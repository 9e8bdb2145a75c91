"""`mapdream-trainer probe`: measure why the agent does not navigate (issue 17, part 1).

Why: the shipped model fed GT maps succeeds far more often than with its own maps, so the
probe asks, on the states of oracle rollouts, what each module reads and how good the
generated map is. Each episode's GT actions are replayed in the simulator; at every K-th
state (state 0 first) the model is served through `pipeline.step` with the frames since the
last probed state, exactly as the evaluator serves it (every frame joins the history), and
`pipeline.step_context` gives back the StepContext it conditioned on. The GT BEV is the
simulator's `ground_truth_bev()`; the expert's chunk is the collection's label
(`ExpertLabeler.chunk`). The figures (definitions in `probe_metrics`):

1. sensitivity: mean NLL of the GT map's tokens under the map module (L_Map, teacher
   forced) and of the expert's chunk under the policy (L_Action, given the GT map's codes),
   and its change when the instruction, the current frame or the history comes from another
   episode's state (a seeded derangement never pairing two states of one episode; fields
   swap by name prefix) or the history is removed (all masked);
2. pixels: the greedily generated map as decoded by the BEV tokenizer, per pixel set
   (in the current view, seen only in history, observed = both, unobserved): occupancy
   accuracy (blocked <= 64, unobserved 65..191, free >= 192), distance-channel MAE in [0, 1]
   where GT is traversable, landmark IoU (>= 128); beside the GT map's own tokens decoded
   (the tokenizer's ceiling), a constant map (the per-pixel median of the probe's GT maps)
   and the per-position most frequent GT code, decoded; and the map generated from another
   episode's instruction, all else as served (`instruction_effect`: its distance MAE over
   the served map's, and its goal-direction accuracy minus the served map's);
3. goal direction: the share of states whose map puts the goal within 45 deg of where the
   GT map puts it, the direction being from the agent (image centre, facing up) to the
   centroid of the traversable pixels within 2.5 m whose distance value is in the top 5%;
   states where the GT map has no such pixel are skipped (and counted); "straight ahead"
   is a baseline too;
4. tokens: greedy token accuracy against the GT map's codes, teacher forced (argmax of the
   teacher-forced distribution) and free running (the generated tokens: exposure bias),
   the most-frequent-code baseline, codes in use among the GT maps and the median cosine
   of each codebook entry to its nearest other entry;
5. first-action agreement of the policy with the expert's first action given the generated
   map (as served), the GT map's tokens, another state's generated map (shuffled), the
   most-frequent-code map (constant), and two hybrids: the GT map's tokens on the patches
   mostly observed and the generated ones elsewhere (gt_observed), and the reverse
   (gt_unobserved). They say which part of the map the policy would gain most from: what
   the frames saw, or what the map must dream;
6. with --goal-head (the map stage's goal head, `spt --goal-loss-weight`): the head on the
   map module's BOS state, which has read the instruction, history and current frame and no
   map token, as served and with another episode's instruction: how often it puts the goal
   within 45 deg of the GT map's direction, and on an opening turn's side. It tells whether
   the module's prefix knows where the goal is, whatever its map tokens draw;
7. opening turn: at the first state of episodes whose instruction opens with a left or
   right turn, how often the policy turns that way and the generated map puts the goal on
   that side.

With --drive the states are the model's own run's instead of the oracle's. A no-map
checkpoint (config.use_map False) skips the map figures and says so.

This module holds the run's config, its driver (`probe`) and the command line; the states
are gathered and served in `probe_states`, the figures computed in `probe_figures` (on
`probe_metrics`'s definitions) and printed in `probe_report`.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass, fields
from pathlib import Path

import torch

from mapdream.sim.splits import SPLITS
from mapdream_trainer.evaluate import DEFAULT_CHECKPOINT, EvalConfig, load_model
from mapdream_trainer.goal_head import load_goal_head
from mapdream_trainer.probe_figures import analyse
from mapdream_trainer.probe_report import (  # noqa: F401 (fmt_*: re-exported)
    fmt_num,
    fmt_pct,
    format_markdown,
)
from mapdream_trainer.probe_states import (  # noqa: F401 (re-exported)
    collect,
    drive,
    replay,
    serve,
)

FIGURES_HELP = """figures (see docs/training.md, "The probe"):
  sensitivity   mean NLL of the GT map's tokens (map module, teacher forced) and of the
                expert's chunk (policy, given the GT map's codes), and its change when the
                instruction, current frame or history is another episode's, or no history
  pixels        the generated map decoded, per pixel set (current view, seen only in
                history, observed, unobserved): occupancy accuracy, distance MAE in [0, 1]
                where GT is traversable, landmark IoU; also for the map generated from
                another episode's instruction (all else as served: how much the map
                follows the instruction), the GT tokens decoded, a constant map
                (per-pixel median of the GT maps) and the most frequent code
  goal          share of states whose map puts the goal within 45 deg of the GT map's
                direction (centroid of the top 5% distance values within 2.5 m); also for
                "straight ahead"
  tokens        token accuracy vs the GT codes, teacher forced and free running; the most
                frequent code's; codes in use and median cosine to the nearest other code
  first action  the policy's agreement with the expert's first action given generated,
                GT, shuffled (another state's generated) and constant maps
  goal head     (--goal-head) the map stage's goal head on the map module's BOS state:
                goal within 45 deg as served and with another episode's instruction
  opening turn  at the first state of episodes whose instruction opens with a left or
                right turn: how often the policy's first action turns that way, and how
                often the generated map puts the goal on that side
"""


@dataclass(frozen=True)
class ProbeConfig:
    """One probe run."""

    checkpoint: Path | None = None  # None: the shipped default (DEFAULT_CHECKPOINT)
    split: str = "val_unseen"
    episodes: int = 40  # the split's first N episodes
    every: int = 4  # probe every K-th state of each oracle replay (state 0 first)
    drive: bool = False  # probe every `every`-th decision of the model's own run instead
    driver: Path | None = None  # with `drive`: this checkpoint drives (None: the probed one)
    data_dir: Path | None = None  # read SPLIT.json.gz from here when present
    out: Path | None = None  # also write probe.json and probe.md here
    seed: int = 0  # the donor derangement of the input swaps
    goal_head: Path | None = None  # the map stage's goal_head.safetensors (figure 6)
    batch: int = 32  # episodes served in lock-step, and states per analysis batch
    max_steps: int = 500

    def __post_init__(self) -> None:
        if self.every < 1 or self.batch < 1:
            raise ValueError(f"--every and --batch must be >= 1, got {self.every}, {self.batch}")
        if self.driver is not None and not self.drive:
            raise ValueError("--driver needs --drive")
        self.eval_config()  # validates the split, episodes and max_steps

    def eval_config(self) -> EvalConfig:
        """The evaluator's view of the run (its episodes, checkpoint and checks)."""
        return EvalConfig(
            split=self.split,
            checkpoint=self.checkpoint,
            episodes=self.episodes,
            data_dir=self.data_dir,
            max_steps=self.max_steps,
        )


def probe(cfg: ProbeConfig, progress: bool = True) -> dict:
    """Run the probe; writes OUT/probe.json and OUT/probe.md when `out` is set. The progress
    bar shows where stderr is a terminal (never with `progress` False)."""
    ecfg = cfg.eval_config()
    model = load_model(ecfg)  # fails before any rendering, as does a bad --goal-head
    goal_head = None
    if cfg.goal_head is not None:
        if not model.config.use_map:
            raise ValueError("--goal-head: this checkpoint has no map module (use_map False)")
        goal_head = load_goal_head(cfg.goal_head, model.config.map_module.d_model)
    torch.manual_seed(cfg.seed)
    t0 = time.perf_counter()
    states, served = collect(cfg, model, progress)
    head = {
        "checkpoint": str(ecfg.checkpoint_path()),
        "model_version": model.version,
        "map_samples": model.config.map_samples,
    }
    report = head | analyse(cfg, model, states, served, goal_head)
    report["wall_s"] = round(time.perf_counter() - t0, 1)
    if cfg.out is not None:
        cfg.out.mkdir(parents=True, exist_ok=True)
        (cfg.out / "probe.json").write_text(json.dumps(report, indent=2) + "\n")
        (cfg.out / "probe.md").write_text(format_markdown(report) + "\n")
    return report


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The `probe` flags."""
    d = ProbeConfig()
    p.add_argument("--checkpoint", type=Path, help=f"checkpoint dir (default {DEFAULT_CHECKPOINT})")
    p.add_argument(
        "--split", default=d.split, help=f"one of {', '.join(SPLITS)} (default {d.split})"
    )
    p.add_argument(
        "--episodes",
        type=int,
        default=d.episodes,
        help=f"the split's first N episodes (default {d.episodes})",
    )
    p.add_argument(
        "--every",
        type=int,
        default=d.every,
        metavar="K",
        help=f"probe every K-th state of each oracle replay (default {d.every})",
    )
    p.add_argument(
        "--drive",
        action="store_true",
        help="probe the model's own greedy runs instead of the oracle replays: every K-th "
        "decision (--every) of each episode as the evaluator drives it, labelled by the expert "
        "from where the agent is (the states it serves, off the reference path too)",
    )
    p.add_argument(
        "--driver",
        type=Path,
        metavar="CHECKPOINT",
        help="with --drive: this checkpoint drives, and the probed one is served its states "
        "(two map modules compared on the same visited states; default: the probed one)",
    )
    p.add_argument("--data-dir", type=Path, help="read the split's json.gz from here if written")
    p.add_argument("--out", type=Path, help="also write probe.json and probe.md here")
    p.add_argument(
        "--seed", type=int, default=d.seed, help="seed of the input swaps' donors (default 0)"
    )
    p.add_argument(
        "--goal-head",
        type=Path,
        metavar="FILE",
        help="also probe the map stage's goal head (a run's goal_head.safetensors, written "
        "by `spt --goal-loss-weight`) on the map module's BOS state",
    )
    p.add_argument(
        "--batch",
        type=int,
        default=d.batch,
        help=f"episodes served in lock-step (default {d.batch})",
    )
    p.add_argument(
        "--json", action="store_true", help="print the JSON report instead of the tables"
    )


def run_cli(args: argparse.Namespace) -> int:
    """Entry point of `mapdream-trainer probe`."""
    try:
        names = [f.name for f in fields(ProbeConfig) if hasattr(args, f.name)]
        cfg = ProbeConfig(**{name: getattr(args, name) for name in names})
        report = probe(cfg)
    except (ValueError, FileNotFoundError) as err:
        raise SystemExit(f"error: {err}") from None
    print(json.dumps(report, indent=2) if args.json else format_markdown(report))
    return 0
