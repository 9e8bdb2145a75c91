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
   the module's prefix knows where the goal is, whatever its map tokens draw.

7. opening turn and bends: at the first state of episodes whose instruction opens with a
   left or right turn, and at the bends of the GT route (past the start, a turn right after
   going forward: `bend_onset`), how often the policy turns that way and the generated map
   puts the goal on that side. `--bends` probes the bends alone, so that every figure
   above is the bends' own: where the way so far does not say the way on.

A no-map checkpoint (config.use_map False) skips the map figures and says so.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import torch

from mapdream.model.context import StepContext
from mapdream.model.mapdream_model import MapDreamModel
from mapdream.pipeline import new_session, step, step_context
from mapdream.sim.bev import BEVSpec
from mapdream.sim.episode import Action, Episode, EpisodeGT
from mapdream.sim.expert import ShortestPathExpert
from mapdream.sim.metrics import SUCCESS_DISTANCE_M
from mapdream.sim.splits import SPLITS
from mapdream_trainer.collect_rollouts import ExpertLabeler, RolloutConfig, make_sim
from mapdream_trainer.evaluate import (
    DEFAULT_CHECKPOINT,
    EpisodeRun,
    EvalConfig,
    ModelAgent,
    add_dream_arguments,
    add_guidance_argument,
    load_episodes,
    load_model,
)
from mapdream_trainer.goal_head import GoalHead, load_goal_head
from mapdream_trainer.probe_metrics import (
    WITHIN_DEG,
    angle_deg,
    donor_rows,
    free_everywhere,
    goal_direction_deg,
    goal_direction_hits,
    input_variants,
    median_map,
    most_frequent_codes,
    nearest_code_cosine,
    observed_patches,
    opening_side,
    pixel_metrics,
    pixel_sets,
    straight_ahead_hits,
)
from mapdream_trainer.sample_table import bend_onset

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
  bends         the same at the GT route's bends (a turn right after going forward, past
                the start), with the expert's turn; --bends probes only these states
"""


@dataclass(frozen=True)
class ProbeConfig:
    """One probe run."""

    checkpoint: Path | None = None  # None: the shipped default (DEFAULT_CHECKPOINT)
    split: str = "val_unseen"
    episodes: int = 40  # the split's first N episodes
    every: int = 4  # probe every K-th state of each oracle replay (state 0 first)
    bends: bool = False  # probe the replays' bends instead (`bend_onset`); `every` unused
    drive: bool = False  # probe every `every`-th decision of the model's own run instead
    driver: Path | None = None  # with `drive`: this checkpoint drives (None: the probed one)
    data_dir: Path | None = None  # read SPLIT.json.gz from here when present
    out: Path | None = None  # also write probe.json and probe.md here
    seed: int = 0  # the donor derangement of the input swaps
    goal_head: Path | None = None  # the map stage's goal_head.safetensors (figure 6)
    batch: int = 32  # episodes served in lock-step, and states per analysis batch
    max_steps: int = 500
    map_guidance: float | None = None  # the map's guidance weight; None: the checkpoint's
    map_samples: int | None = None  # maps dreamed per step; None: the checkpoint's
    map_temperature: float | None = None  # and their temperature; None: the checkpoint's

    def __post_init__(self) -> None:
        if self.every < 1 or self.batch < 1:
            raise ValueError(f"--every and --batch must be >= 1, got {self.every}, {self.batch}")
        if self.drive and self.bends:
            raise ValueError("--drive and --bends exclude each other (bends are the GT route's)")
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
            map_guidance=self.map_guidance,
            map_samples=self.map_samples,
            map_temperature=self.map_temperature,
        )


@dataclass
class ProbeState:
    """One probed state of an oracle replay."""

    episode_id: int
    instruction: str
    frames: list[np.ndarray]  # RGB frames since the previous probed state, newest last
    poses: list[tuple[float, float, float]]  # their odometry, as the evaluator sends it
    gt_bev: np.ndarray  # (S, S, 3) uint8, the simulator's GT map
    view_bev: np.ndarray  # (S, S, 3) uint8, the GT map of the current pose's view alone
    expert_chunk: tuple[int, ...]  # the expert's next N actions (the training label)
    t: int = 0  # the state's step in the replay
    bend: bool = False  # the GT route bends here (`bend_onset`)
    goal_distance_m: float = math.nan  # geodesic, from the state (what a stop gate judges)


@dataclass
class Served:
    """What the pipeline served at a probed state."""

    ctx: StepContext  # batch 1: what both modules conditioned on
    bev: np.ndarray | None  # (S, S, 3) decoded generated map (None without a map)
    tokens: np.ndarray | None  # (n,) generated map tokens
    first_action: int
    goal_reach: float | None = None  # the stop gate's probability (None: no gate)


def bends_of(actions: tuple[int, ...] | list[int]) -> np.ndarray:
    """Per step of a GT action sequence, whether the route bends there (`bend_onset`)."""
    now = np.asarray(actions, dtype=np.int64)
    before = np.concatenate([[int(Action.STOP)], now[:-1]]) if len(now) else now
    return bend_onset(now, before, np.arange(len(now)))


def _probe_run(
    sim,
    run: EpisodeRun,
    chunk: int,
    act: Callable[[int], list[int]],
    probed: Callable[[int], tuple[bool, bool]],
) -> list[ProbeState]:
    """Run an episode, decision t taking `act(t)`, and keep the states where `probed(t)`
    says so ((probe it, a bend)); each state's frames are all those since the last one, its
    label the expert's chunk from there."""
    episode = run.episode
    gx, _, gz = episode.goal_position
    expert = ShortestPathExpert.toward(sim.grid, gx, gz, motion=sim.motion)
    labeler = ExpertLabeler(expert, sim.grid, sim.motion)
    states: list[ProbeState] = []
    frames, poses, t = [], [], 0
    while not run.done:
        frames += [o.rgb for o in run.pending]
        poses += [o.pose.odometry() for o in run.pending]
        here, at_bend = probed(t)
        if here:
            label = tuple(int(a) for a in labeler.chunk(sim.pose, chunk))
            bev, view = sim.ground_truth_bev(), sim.current_view_bev()
            states.append(
                ProbeState(
                    episode.episode_id, episode.instruction_text, frames, poses, bev, view,
                    label, t, at_bend, sim.distance_to_goal(),
                )
            )  # fmt: skip
            frames, poses = [], []
        run.execute(act(t))
        t += 1
    return states


def replay(
    sim, episode: Episode, gt: EpisodeGT, every: int, chunk: int, bends: bool = False
) -> list[ProbeState]:
    """Every `every`-th state of the episode's GT actions replayed by the evaluator's run, or
    with `bends` its bends alone; each state's frames are all those since the last one."""
    bend = bends_of(gt.actions)

    def probed(t: int) -> tuple[bool, bool]:
        at_bend = t < len(bend) and bool(bend[t])
        return (at_bend if bends else t % every == 0), at_bend

    run = EpisodeRun(sim, episode, gt)
    return _probe_run(sim, run, chunk, lambda t: list(gt.actions[t : t + 1]), probed)


def drive(
    sim, model: MapDreamModel, episode: Episode, gt: EpisodeGT, every: int, chunk: int
) -> list[ProbeState]:
    """Every `every`-th decision of the model's own greedy run of the episode, driven as the
    evaluator drives it (the states it visits, not the reference's); each state's frames are
    all those since the last one, its label the expert's chunk from there."""
    run = EpisodeRun(sim, episode, gt)
    agent = ModelAgent(model, sim, gt_maps=False, seed=0)
    agent.reset(episode, run.pending[0])
    return _probe_run(
        sim, run, chunk, lambda t: agent.act(run.pending), lambda t: (t % every == 0, False)
    )


def first_action(actions: tuple[int, ...]) -> int:
    """The action executed first: an empty (malformed) chunk is STOP, as in the evaluator."""
    return int(actions[0]) if actions else int(Action.STOP)


def serve(model: MapDreamModel, states: list[ProbeState]) -> list[Served]:
    """Serve each episode's probed states in order, episodes in lock-step (batched steps)."""
    rows_of: dict[int, list[int]] = defaultdict(list)
    for i, s in enumerate(states):
        rows_of[s.episode_id].append(i)
    sessions = {e: new_session(model, states[rows[0]].instruction) for e, rows in rows_of.items()}
    served: list[Served | None] = [None] * len(states)
    for r in range(max(len(rows) for rows in rows_of.values())):
        rows = [v[r] for v in rows_of.values() if r < len(v)]
        batch = [sessions[states[i].episode_id] for i in rows]
        frames = [states[i].frames for i in rows]
        poses = [states[i].poses for i in rows]
        results = step(model, batch, frames, return_bev=model.config.use_map, new_poses=poses)
        ctx = step_context(model, batch)
        for j, (i, res) in enumerate(zip(rows, results, strict=True)):
            one = ctx.select(torch.tensor([j]))
            first = first_action(res.actions)
            served[i] = Served(one, res.bev, res.bev_tokens, first, res.goal_reach)
    return served  # type: ignore[return-value]


def collect(
    cfg: ProbeConfig, model: MapDreamModel, progress: bool
) -> tuple[list[ProbeState], list[Served]]:
    """Replay and serve the run's episodes, `batch` episodes at a time."""
    from tqdm import tqdm

    pairs = load_episodes(cfg.eval_config())
    if not pairs:
        raise ValueError(f"split {cfg.split!r} has no episodes")
    mc = model.config
    sim = make_sim(
        RolloutConfig(
            frame_size_px=mc.frame.frame_size_px,
            bev_size_px=mc.bev.bev_size_px,
            max_steps=cfg.max_steps,
        )
    )
    bar = tqdm(
        total=len(pairs),
        desc=f"probe {cfg.split}",
        unit="ep",
        file=sys.stderr,
        disable=not progress,
    )
    states: list[ProbeState] = []
    served: list[Served] = []
    driver = model if cfg.driver is None else MapDreamModel.load(cfg.driver).eval()
    if driver.config.frame.frame_size_px != mc.frame.frame_size_px:
        raise ValueError(f"--driver {cfg.driver} sees other frames than the probed checkpoint")
    try:
        for lo in range(0, len(pairs), cfg.batch):
            group: list[ProbeState] = []
            for episode, gt in pairs[lo : lo + cfg.batch]:
                if cfg.drive:
                    group += drive(sim, driver, episode, gt, cfg.every, mc.chunk_actions)
                else:
                    group += replay(sim, episode, gt, cfg.every, mc.chunk_actions, cfg.bends)
                bar.update(1)
            served += serve(model, group)
            for s in group:
                s.frames = []  # served: the analysis needs no frames (memory)
            states += group
    finally:
        sim.close()
        bar.close()
    return states, served


def _batches(n: int, size: int) -> list[slice]:
    return [slice(lo, min(n, lo + size)) for lo in range(0, n, size)]


@torch.inference_mode()
def model_figures(
    model: MapDreamModel,
    states: list[ProbeState],
    served: list[Served],
    gt_tokens: torch.Tensor | None,
    donors: np.ndarray,
    batch: int,
) -> dict[str, np.ndarray]:
    """Per state: the NLLs under each input variant, teacher-forced token hits, and the
    policy's first action given each kind of map (keys "policy_nll/as_served", ...)."""
    use_map = model.config.use_map
    expert = torch.tensor([model.actions.encode(s.expert_chunk) for s in states])
    per: dict[str, list[torch.Tensor]] = defaultdict(list)
    embed = model.bev_tokenizer.embed_codes
    if use_map:
        generated = torch.from_numpy(np.stack([s.tokens for s in served]))
        constant = most_frequent_codes(gt_tokens)
        grid = math.isqrt(model.config.bev.n_tokens)
    for rows in _batches(len(states), batch):
        ctx = StepContext.cat([s.ctx for s in served[rows]])
        donor_index = donors[rows]
        variants = input_variants(ctx, StepContext.cat([served[i].ctx for i in donor_index]))
        gt = gt_tokens[rows] if use_map else None
        codes = embed(gt) if use_map else None
        for name, v in variants.items():
            per[f"policy_nll/{name}"].append(-model.policy.logprobs(v, codes, expert[rows]).mean(1))
        if not use_map:
            continue
        logp = model.map_module.log_softmax(ctx, gt)  # (B, n, K), as served
        per["map_nll/as_served"].append(-logp.gather(-1, gt[..., None]).squeeze(-1).mean(1))
        per["teacher_forced_hits"].append((logp.argmax(-1) == gt).float().mean(1))
        for name, v in variants.items():
            if name != "as_served":
                per[f"map_nll/{name}"].append(-model.map_module.logprobs(v, gt).mean(1))
        # the map generated (greedy) from another episode's instruction, all else as served
        swapped = model.map_module.generate(variants["instruction"]).tokens
        per["instruction_swapped_tokens"].append(swapped)
        seen = observed_patches(np.stack([s.gt_bev for s in states[rows]]), grid)
        seen = torch.from_numpy(seen)
        maps = {
            "gt": gt,
            "shuffled": generated[donor_index],
            "constant": constant.expand_as(gt),
            "gt_observed": torch.where(seen, gt, generated[rows]),
            "gt_unobserved": torch.where(seen, generated[rows], gt),
        }
        if model.stop_gate is not None:  # the policy's own choice, before the gate's veto
            maps["ungated"] = generated[rows]
        for kind, tokens in maps.items():
            out = model.policy.generate(ctx, embed(tokens)).tokens.tolist()
            chosen = [first_action(model.actions.parse(t).actions) for t in out]
            per[f"first_action/{kind}"].append(torch.tensor(chosen))
    return {k: torch.cat(v).numpy() for k, v in per.items()}


def sensitivity(per: dict[str, np.ndarray], module: str) -> dict:
    """A module's mean NLL as served and its change under each input variant."""
    base = float(per[f"{module}_nll/as_served"].mean())
    names = [k.split("/")[1] for k in per if k.startswith(f"{module}_nll/")]
    delta = {n: float(per[f"{module}_nll/{n}"].mean()) - base for n in names if n != "as_served"}
    return {"nll": base, "delta": delta}


def map_figures(
    model: MapDreamModel,
    states: list[ProbeState],
    served: list[Served],
    gt_tokens: torch.Tensor,
    per: dict[str, np.ndarray],
    batch: int,
) -> dict:
    """Pixel-space quality, goal direction and token figures of the generated maps."""
    tok = model.bev_tokenizer
    gt = np.stack([s.gt_bev for s in states])
    sets = pixel_sets(gt, np.stack([s.view_bev for s in states]))
    generated = torch.from_numpy(np.stack([s.tokens for s in served]))
    frequent = most_frequent_codes(gt_tokens)
    preds = {
        "generated": np.stack([s.bev for s in served]),
        "instruction_swapped": np.concatenate(
            [
                tok.decode(torch.from_numpy(per["instruction_swapped_tokens"][r])).numpy()
                for r in _batches(len(gt), batch)
            ]
        ),
        "gt_tokens": np.concatenate(
            [tok.decode(gt_tokens[r]).numpy() for r in _batches(len(gt), batch)]
        ),
        "constant": median_map(gt),
        "most_frequent_code": tok.decode(frequent).numpy(),
        # observed pixels are mostly floor: "free everywhere" is the trivial map to beat there
        "free_everywhere": free_everywhere(median_map(gt)),
    }
    pixels = {k: {n: pixel_metrics(p, gt, w) for n, w in sets.items()} for k, p in preds.items()}
    m_per_px = BEVSpec(size_px=gt.shape[1]).m_per_px
    accuracy, skipped = {}, 0
    for kind, pred in preds.items():
        hits, skipped = goal_direction_hits(pred[..., 1], gt[..., 1], m_per_px)
        accuracy[kind] = float(np.mean(hits)) if hits else None
    ahead = straight_ahead_hits(gt[..., 1], m_per_px)
    accuracy["straight_ahead"] = float(np.mean(ahead)) if ahead else None
    tokens = {
        "teacher_forced_accuracy": float(per["teacher_forced_hits"].mean()),
        "free_running_accuracy": float((generated == gt_tokens).float().mean()),
        "most_frequent_code_accuracy": float((frequent == gt_tokens).float().mean()),
        "codes_in_use": int(torch.unique(gt_tokens).numel()),
        "codebook_size": tok.config.codebook_size,
        "median_nearest_code_cosine": float(nearest_code_cosine(tok.quantizer.codebook).median()),
    }
    goal = {"within_deg": 45.0, "states": len(gt) - skipped, "skipped": skipped}
    return {
        "pixels": pixels,
        "goal_direction": goal | {"accuracy": accuracy},
        "tokens": tokens,
        "instruction_effect": instruction_effect(pixels, accuracy),
    }


def instruction_effect(pixels: dict, goal_accuracy: dict) -> dict:
    """What another episode's instruction does to the generated map: the distance MAE's
    ratio (swapped / as served) on traversable observed and unobserved pixels, and the goal
    direction's accuracy change in points (swapped - as served)."""
    out: dict = {"distance_mae_ratio": {}}
    for name in ("observed", "unobserved"):
        a = pixels["generated"][name]["distance_mae"]
        b = pixels["instruction_swapped"][name]["distance_mae"]
        out["distance_mae_ratio"][name] = b / a if a and b is not None else None
    a, b = goal_accuracy["generated"], goal_accuracy["instruction_swapped"]
    out["goal_direction_points"] = 100 * (b - a) if a is not None and b is not None else None
    return out


@torch.inference_mode()
def goal_head_figures(
    model: MapDreamModel,
    head: GoalHead,
    states: list[ProbeState],
    served: list[Served],
    gt_tokens: torch.Tensor,
    donors: np.ndarray,
    batch: int,
) -> dict:
    """Figure 6: the goal head on the map module's BOS state (position 0 of `hidden`, which
    reads no map token), as served and with another episode's instruction."""
    degrees: dict[str, list[torch.Tensor]] = {"as_served": [], "instruction_swapped": []}
    for rows in _batches(len(states), batch):
        ctx = StepContext.cat([s.ctx for s in served[rows]])
        variants = input_variants(ctx, StepContext.cat([served[i].ctx for i in donors[rows]]))
        for name, v in (("as_served", ctx), ("instruction_swapped", variants["instruction"])):
            degrees[name].append(head.degrees(model.map_module.hidden(v, gt_tokens[rows])[:, 0]))
    m_per_px = BEVSpec(size_px=states[0].gt_bev.shape[0]).m_per_px
    wants = [goal_direction_deg(s.gt_bev[..., 1], m_per_px) for s in states]
    accuracy = {}
    for name, parts in degrees.items():
        got = torch.cat(parts).tolist()
        pairs = [(g, w) for g, w in zip(got, wants, strict=True) if w is not None]
        hits = [angle_deg(g, w) <= WITHIN_DEG for g, w in pairs]
        accuracy[name] = float(np.mean(hits)) if hits else None
    served_deg = torch.cat(degrees["as_served"]).tolist()
    sides = [
        (served_deg[i] < 0) == (side == "left")
        for i, s in enumerate(states)
        if s.t == 0 and (side := opening_side(s.instruction)) is not None
    ]
    a, b = accuracy["as_served"], accuracy["instruction_swapped"]
    return {
        "states": sum(w is not None for w in wants),
        "accuracy": accuracy,
        "instruction_swapped_points": 100 * (b - a) if a is not None and b is not None else None,
        "opening_turn_episodes": len(sides),
        "opening_turn_on_that_side": float(np.mean(sides)) if sides else None,
    }


def analyse(
    cfg: ProbeConfig,
    model: MapDreamModel,
    states: list[ProbeState],
    served: list[Served],
    head: GoalHead | None = None,
) -> dict:
    """The report (the JSON document) from the probed states (`head`: figure 6)."""
    use_map = model.config.use_map
    gt_tokens = None
    if use_map:
        maps = torch.from_numpy(np.stack([s.gt_bev for s in states]))
        gt_tokens = torch.cat(
            [model.bev_tokenizer.encode(maps[r]) for r in _batches(len(maps), cfg.batch)]
        )
    donors = donor_rows([s.episode_id for s in states], cfg.seed)
    per = model_figures(model, states, served, gt_tokens, donors, cfg.batch)
    expert_first = np.array([s.expert_chunk[0] for s in states])
    served_first = np.array([s.first_action for s in served])
    agree = {"generated": float(np.mean(served_first == expert_first))}
    report = {
        "split": cfg.split,
        "episodes": len({s.episode_id for s in states}),
        "every": None if cfg.bends else cfg.every,
        "bends": cfg.bends,
        "drive": cfg.drive,
        "driver": None if cfg.driver is None else str(cfg.driver),
        "states": len(states),
        "seed": cfg.seed,
        "use_map": use_map,
        "policy_map_codes": "gt" if use_map else None,
        "sensitivity": {
            "map": sensitivity(per, "map") if use_map else None,
            "policy": sensitivity(per, "policy"),
        },
        "pixels": None,
        "goal_direction": None,
        "tokens": None,
        "instruction_effect": None,
        "opening_turn": opening_turn(states, served),
        "bend_turn": bend_turn(states, served),
        "first_action_agreement": agree,
        "goal_head": None,
        "skipped": [],
    }
    if model.stop_gate is not None:
        report["stop_gate"] = stop_gate_figures(model, states, served, per)
    if not use_map:
        agree["no_map"] = agree.pop("generated")
        report["skipped"].append(
            "map figures (map sensitivity, pixels, goal direction, tokens, first action by map "
            "kind): this checkpoint's policy reads no map (config.use_map False)"
        )
        return report
    kinds = ("gt", "shuffled", "constant", "gt_observed", "gt_unobserved")
    for kind in kinds + (("ungated",) if model.stop_gate is not None else ()):
        agree[kind] = float(np.mean(per[f"first_action/{kind}"] == expert_first))
    if head is not None:
        report["goal_head"] = goal_head_figures(
            model, head, states, served, gt_tokens, donors, cfg.batch
        )
    return report | map_figures(model, states, served, gt_tokens, per, cfg.batch)


def stop_gate_figures(
    model: MapDreamModel, states: list[ProbeState], served: list[Served], per: dict
) -> dict:
    """How well the stop gate tells states within the success distance of the goal: over all
    probed states, and over those where the policy itself (its generated map, no veto)
    would STOP first, the decisions the gate is for (`stop_gate.reach_scores`; None where
    the states are all near or all far)."""
    from mapdream_trainer.stop_gate import reach_scores

    reach = torch.tensor([s.goal_reach for s in served], dtype=torch.float64)
    near = torch.tensor([st.goal_distance_m <= SUCCESS_DISTANCE_M for st in states])
    own = per.get("first_action/ungated")
    if own is None:  # a no-map policy: its served action is its own up to the veto
        wants = torch.zeros(len(states), dtype=torch.bool)
    else:
        wants = torch.from_numpy(own == int(Action.STOP))
    threshold = model.config.stop_gate_threshold

    def scores(keep: torch.Tensor) -> dict | None:
        labels = near[keep]
        if not labels.any() or labels.all():
            return None
        return reach_scores(reach[keep], labels, threshold)

    return {
        "threshold": threshold,
        "states": len(states),
        "near": int(near.sum()),
        "all": scores(torch.ones_like(near)),
        "policy_stops": int(wants.sum()),
        "policy_stops_near": int((wants & near).sum()),
        "at_policy_stops": scores(wants),
    }


def goal_on_side(sv: Served, left: bool, m_per_px: float) -> bool | None:
    """Whether the served map's goal direction lies on that side (None: no map, or no
    direction in it)."""
    deg = goal_direction_deg(sv.bev[..., 1], m_per_px) if sv.bev is not None else None
    return None if deg is None else (deg < 0) == left


def opening_turn(states: list[ProbeState], served: list[Served]) -> dict:
    """The plainest instruction following: at the first state of episodes whose instruction
    opens with a left or right turn ("Turn left, ...", "Make a right. ..."), the share where
    the policy's first action turns that way, and where the generated map's goal direction
    (the probe's definition) lies on that side; with how often the expert turns that way."""
    m_per_px = BEVSpec().m_per_px
    rows = []
    for s, sv in zip(states, served, strict=True):
        side = opening_side(s.instruction)
        if s.t != 0 or side is None:
            continue
        turn = int(Action.TURN_LEFT if side == "left" else Action.TURN_RIGHT)
        on_side = goal_on_side(sv, side == "left", m_per_px)
        rows.append((sv.first_action == turn, on_side, s.expert_chunk[0] == turn))
    maps = [r[1] for r in rows if r[1] is not None]
    return {
        "episodes": len(rows),
        "policy_turns_that_way": float(np.mean([r[0] for r in rows])) if rows else None,
        "map_goal_on_that_side": float(np.mean(maps)) if maps else None,
        "expert_turns_that_way": float(np.mean([r[2] for r in rows])) if rows else None,
    }


def bend_turn(states: list[ProbeState], served: list[Served]) -> dict:
    """At the probed bends (`ProbeState.bend`), where the way so far does not say the way
    on: the share where the policy's first action turns the expert's way, and where the
    generated map's goal direction lies on that side."""
    m_per_px = BEVSpec().m_per_px
    rows = []
    for s, sv in zip(states, served, strict=True):
        if not s.bend:
            continue
        turn = s.expert_chunk[0]
        on_side = goal_on_side(sv, turn == Action.TURN_LEFT, m_per_px)
        rows.append(
            (sv.first_action == turn, on_side, turn in (Action.TURN_LEFT, Action.TURN_RIGHT))
        )
    turning = [r for r in rows if r[2]]  # the expert's label turns (the GT route may differ)
    maps = [r[1] for r in turning if r[1] is not None]
    return {
        "states": len(rows),
        "expert_turns": len(turning),
        "policy_turns_that_way": float(np.mean([r[0] for r in turning])) if turning else None,
        "map_goal_on_that_side": float(np.mean(maps)) if maps else None,
    }


def probe(cfg: ProbeConfig, progress: bool = True) -> dict:
    """Run the probe; writes OUT/probe.json and OUT/probe.md when `out` is set."""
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


def fmt_num(x: float | None, digits: int = 3, signed: bool = False) -> str:
    """A figure for the tables: fixed digits, "-" when missing."""
    if x is None:
        return "-"
    return f"{x:+.{digits}f}" if signed else f"{x:.{digits}f}"


def fmt_pct(x: float | None) -> str:
    """A share for the tables, in percent."""
    return "-" if x is None else f"{100 * x:.1f}%"


def format_markdown(r: dict) -> str:
    """The report as markdown tables."""
    at = "their bends" if r.get("bends") else f"every {r['every']}th"
    runs = "of its own runs" if r.get("drive") else "oracle replays"
    if r.get("driver"):
        runs = f"runs of {r['driver']}"
    out = [
        f"probe of {r['model_version']} on {r['split']}: {r['states']} states of "
        f"{r['episodes']} {runs} ({at}), {r['wall_s']} s",
        "",
        "| NLL (nats) | as served | instruction swapped | current swapped | history swapped "
        "| no history |",
        "|---|---|---|---|---|---|",
    ]
    variants = ("instruction", "current", "history", "no_history")
    for module, what in (("map", "map module, GT map tokens"), ("policy", "policy, expert chunk")):
        s = r["sensitivity"][module]
        if s is not None:
            cells = [fmt_num(s["delta"][v], signed=True) for v in variants]
            out.append(f"| {what} | {fmt_num(s['nll'])} | " + " | ".join(cells) + " |")
    codes = {"gt": "given the GT map's codes", None: "no map"}[r["policy_map_codes"]]
    out += ["", f"(changes when the input is another episode's or removed; policy {codes})"]
    if r["pixels"] is not None:
        out += [
            "",
            "| map | pixels | share | occupancy acc | distance MAE | landmark IoU |",
            "|---|---|---|---|---|---|",
        ]
        for kind, sets in r["pixels"].items():
            total = sets["observed"]["pixels"] + sets["unobserved"]["pixels"]
            for name, m in sets.items():
                share = m["pixels"] / total if total else None
                out.append(
                    f"| {kind} | {name} | {fmt_pct(share)} | {fmt_pct(m['occupancy_accuracy'])} | "
                    f"{fmt_num(m['distance_mae'])} | {fmt_num(m['landmark_iou'])} |"
                )
        g = r["goal_direction"]
        kinds = list(g["accuracy"])
        out += [
            "",
            f"goal direction within {g['within_deg']:.0f} deg ({g['states']} states, "
            f"{g['skipped']} skipped: no GT direction)",
            "",
            "| " + " | ".join(kinds) + " |",
            "|" + "---|" * len(kinds),
            "| " + " | ".join(fmt_pct(g["accuracy"][k]) for k in kinds) + " |",
        ]
        e = r["instruction_effect"]
        ratio = e["distance_mae_ratio"]
        out += [
            "",
            "another episode's instruction (map generated from it, all else as served): "
            f"distance MAE x{fmt_num(ratio['observed'], 2)} on observed, "
            f"x{fmt_num(ratio['unobserved'], 2)} on unobserved pixels; goal direction "
            f"{fmt_num(e['goal_direction_points'], 1, signed=True)} points",
        ]
        t = r["tokens"]
        out += [
            "",
            "| token accuracy teacher forced | free running | most frequent code | "
            "codes in use | median cos to nearest code |",
            "|---|---|---|---|---|",
            f"| {fmt_pct(t['teacher_forced_accuracy'])} | {fmt_pct(t['free_running_accuracy'])} | "
            f"{fmt_pct(t['most_frequent_code_accuracy'])} | {t['codes_in_use']} of "
            f"{t['codebook_size']} | {fmt_num(t['median_nearest_code_cosine'])} |",
        ]
    o = r["opening_turn"]
    out += [
        "",
        f"instructions that open with a left or right turn ({o['episodes']} episodes), first "
        f"state: the policy turns that way {fmt_pct(o['policy_turns_that_way'])}, the generated "
        f"map puts the goal on that side {fmt_pct(o['map_goal_on_that_side'])} (the expert "
        f"turns that way {fmt_pct(o['expert_turns_that_way'])})",
    ]
    b = r.get("bend_turn")
    if b is not None and b["states"]:
        out += [
            "",
            f"bends of the GT route ({b['states']} probed, the expert turns at "
            f"{b['expert_turns']}): the policy turns the expert's way "
            f"{fmt_pct(b['policy_turns_that_way'])}, the generated map puts the goal on that "
            f"side {fmt_pct(b['map_goal_on_that_side'])}",
        ]
    a = r["first_action_agreement"]
    out += [
        "",
        "| first-action agreement | " + " | ".join(a) + " |",
        "|---|" + "---|" * len(a),
        "| with the expert | " + " | ".join(fmt_num(v) for v in a.values()) + " |",
    ]
    g = r.get("stop_gate")
    if g is not None:
        out += [
            "",
            f"stop gate (threshold {g['threshold']}; within reach: {g['near']} of {g['states']} "
            f"states; the policy's own STOPs: {g['policy_stops']}, {g['policy_stops_near']} of "
            "them within reach)",
            "",
            "| states | AUC | far vetoed | near let through |",
            "|---|---|---|---|",
        ]
        for name, key in (("all", "all"), ("where the policy would STOP", "at_policy_stops")):
            v = g[key] or {}
            out.append(
                f"| {name} | {fmt_num(v.get('auc'))} | {fmt_pct(v.get('far_vetoed'))} | "
                f"{fmt_pct(v.get('near_allowed'))} |"
            )
    h = r.get("goal_head")
    if h is not None:
        acc = h["accuracy"]
        out += [
            "",
            f"goal head on the map module's BOS state ({h['states']} states): goal within 45 "
            f"deg {fmt_pct(acc['as_served'])} as served, {fmt_pct(acc['instruction_swapped'])} "
            f"with another episode's instruction "
            f"({fmt_num(h['instruction_swapped_points'], 1, signed=True)} points); on an opening "
            f"turn's side {fmt_pct(h['opening_turn_on_that_side'])} of "
            f"{h['opening_turn_episodes']} episodes",
        ]
    out += [f"\nskipped: {s}" for s in r["skipped"]]
    return "\n".join(out)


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
    at = p.add_mutually_exclusive_group()
    at.add_argument(
        "--every",
        type=int,
        default=d.every,
        metavar="K",
        help=f"probe every K-th state of each oracle replay (default {d.every})",
    )
    at.add_argument(
        "--bends",
        action="store_true",
        help="probe only the bends of each oracle replay: past the start, where the GT "
        "route turns after going forward (the way so far does not say the way on)",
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
    add_guidance_argument(p)
    add_dream_arguments(p)
    p.add_argument(
        "--json", action="store_true", help="print the JSON report instead of the tables"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run_cli(args: argparse.Namespace) -> int:
    """Entry point of `mapdream-trainer probe`."""
    try:
        names = [f.name for f in fields(ProbeConfig) if hasattr(args, f.name)]
        cfg = ProbeConfig(**{name: getattr(args, name) for name in names})
        report = probe(cfg, progress=not args.no_progress)
    except (ValueError, FileNotFoundError) as err:
        raise SystemExit(f"error: {err}") from None
    print(json.dumps(report, indent=2) if args.json else format_markdown(report))
    return 0
