"""`mapdream-trainer eval`: closed-loop evaluation of an agent on a split's episodes.

Why: the paper's numbers (NE, OSR, SR, SPL, nDTW, SDTW on R2R-CE / RxR-CE val_unseen) come
from running the agent in the simulator, re-planning after every action chunk, so this is
the one place a checkpoint meets the benchmark. The model agent goes through
`mapdream.pipeline.step` (as the server does); the random and expert agents bound the
numbers from below and above, and `--gt-maps` feeds the policy the tokenized GT map (the
GT-map upper bound). Metrics come only from `mapdream.sim.metrics`; the execution policy is
documented in docs/evaluation-format.md.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

import mapdream
from mapdream.model.decoding import GREEDY
from mapdream.sim.episode import Action, Episode, EpisodeGT
from mapdream.sim.metrics import SUCCESS_DISTANCE_M, build_record, summarize, write_records
from mapdream.sim.simulator import Observations
from mapdream.sim.splits import SPLITS, get_split
from mapdream_trainer.eval_progress import EvalProgress, checkpoint_digest

DEFAULT_CHECKPOINT = Path(mapdream.__file__).resolve().parent / "checkpoints" / "default"
AGENTS = ("model", "random", "expert")
PICTURE_MAPS = 4  # decision steps shown in a BEV picture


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
    map_guidance: float | None = None  # the map's guidance weight; None: the checkpoint's
    map_samples: int | None = None  # maps dreamed per step; None: the checkpoint's
    map_temperature: float | None = None  # and their temperature; None: the checkpoint's
    stop_gate_threshold: float | None = None  # None: the checkpoint's (gated models only)
    stop_gate_force: float | None = None  # None: the checkpoint's
    fresh: bool = False  # discard a cut-off run's finished episodes in `out` (else: resume)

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
        if self.map_guidance is not None and (self.agent != "model" or self.map_guidance < 0):
            raise ValueError(
                f"--map-guidance needs the model agent and W >= 0, got {self.map_guidance}"
            )
        dreams = (self.map_samples, self.map_temperature)
        if dreams != (None, None) and (self.agent != "model" or self.gt_maps):
            raise ValueError("--map-samples/--map-temperature need the model agent's own maps")
        gate, force = self.stop_gate_threshold, self.stop_gate_force
        if (gate, force) != (None, None) and self.agent != "model":
            raise ValueError("--stop-gate-threshold/--stop-gate-force need the model agent")
        if (gate is not None and not 0 <= gate <= 1) or (force is not None and not 0 < force <= 1):
            raise ValueError(
                f"--stop-gate-threshold must be in [0, 1] and --stop-gate-force in (0, 1], "
                f"got {gate}, {force}"
            )
        samples, temperature = (1 if v is None else v for v in dreams)
        if samples < 1 or temperature <= 0:
            raise ValueError(f"--map-samples must be >= 1 and --map-temperature > 0, got {dreams}")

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


class Agent(Protocol):
    """What the evaluator drives: a fresh episode, then action chunks until it ends."""

    def reset(self, episode: Episode, obs: Observations) -> None:
        """Start an episode at the observation `obs`."""
        ...

    def act(self, observations: list[Observations]) -> list[int]:
        """The next chunk (habitat ids) given every observation since the last call."""
        ...


class RandomAgent:
    """Uniform over all 4 actions (STOP included), seeded by (seed, episode_id)."""

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self.rng = np.random.default_rng(seed)

    def reset(self, episode: Episode, obs: Observations) -> None:
        """Reseed for this episode (so results do not depend on episode order or workers)."""
        self.rng = np.random.default_rng([self.seed, int(episode.episode_id)])

    def act(self, observations: list[Observations]) -> list[int]:
        """One uniform action."""
        return [int(self.rng.integers(len(Action)))]


class ExpertAgent:
    """The shortest-path expert, one action per decision (a sanity bound, not a baseline)."""

    def __init__(self, sim) -> None:
        self.sim = sim

    def reset(self, episode: Episode, obs: Observations) -> None:
        """Plan toward this episode's goal."""
        from mapdream.sim.expert import ShortestPathExpert

        gx, _, gz = episode.goal_position
        self.expert = ShortestPathExpert.toward(self.sim.grid, gx, gz, motion=self.sim.motion)

    def act(self, observations: list[Observations]) -> list[int]:
        """The oracle action at the newest pose."""
        return [int(self.expert.action(observations[-1].pose))]


class ModelAgent:
    """A MapDream checkpoint through `pipeline.step`: every new frame joins the history."""

    def __init__(self, model, sim, gt_maps: bool, seed: int, oracle_gate: bool = False) -> None:
        self.model, self.sim, self.gt_maps, self.seed = model, sim, gt_maps, seed
        self.oracle_gate = oracle_gate
        self.keep_maps = False  # set per episode: keep (step, generated, GT) BEVs for pictures
        self.valid, self.latency_ms, self.maps = [], [], []

    def reset(self, episode: Episode, obs: Observations) -> None:
        """New session for the episode's instruction."""
        from mapdream.pipeline import new_session

        self.session = new_session(self.model, episode.instruction_text, episode.episode_id)
        self.generator = torch.Generator().manual_seed(self.seed * 1_000_003 + episode.episode_id)
        self.valid, self.latency_ms, self.maps = [], [], []

    def inputs(
        self, observations: list[Observations]
    ) -> tuple[list, torch.Tensor | None, object, list]:
        """The step's inputs for this episode: frames, GT-map tokens (or None), the GT BEV,
        and the frames' poses (the simulator's odometry, as a robot sends its own)."""
        override, gt = None, None
        if self.gt_maps or self.keep_maps:
            gt = self.sim.ground_truth_bev()
        if self.gt_maps:
            override = self.model.bev_tokenizer.encode(torch.from_numpy(gt)[None])
        poses = [o.pose.odometry() for o in observations]
        return [o.rgb for o in observations], override, gt, poses

    def take(self, result, observations: list[Observations], gt) -> list[int]:
        """Record a step's result for this episode; its parsed actions."""
        self.valid.append(result.valid)
        self.latency_ms.append(result.timings_ms["total_ms"])
        if self.keep_maps and result.bev is not None:
            self.maps.append((observations[-1].step_index, result.bev, gt))
        return list(result.actions)

    def reach(self) -> torch.Tensor | None:
        """The oracle gate's verdict (1: the goal is within the success distance), (1,)."""
        if not self.oracle_gate:
            return None
        return torch.tensor([float(self.sim.distance_to_goal() <= SUCCESS_DISTANCE_M)])

    def act(self, observations: list[Observations]) -> list[int]:
        """One step of the model on the frames since the last step; its parsed actions."""
        from mapdream.pipeline import step

        frames, override, gt, poses = self.inputs(observations)
        (result,) = step(  # sampling, generator, return_bev, map_tokens_override
            self.model, [self.session], [frames], GREEDY, self.generator, self.keep_maps, override,
            new_poses=[poses], reach_override=self.reach(),
        )  # fmt: skip
        return self.take(result, observations, gt)


def act_batch(agents: list[ModelAgent], observations: list[list[Observations]]) -> list[list[int]]:
    """Several episodes' decisions in one batched `pipeline.step` (agents share one model).

    Greedy decoding, so each episode's chunk is the one `ModelAgent.act` would choose, up to
    float rounding in batched matrix products.
    """
    from mapdream.pipeline import step

    inputs = [a.inputs(o) for a, o in zip(agents, observations, strict=True)]
    override = torch.cat([i[1] for i in inputs]) if agents[0].gt_maps else None
    keep = any(a.keep_maps for a in agents)
    sessions = [a.session for a in agents]
    frames, poses = [i[0] for i in inputs], [i[3] for i in inputs]
    reach = torch.cat([a.reach() for a in agents]) if agents[0].oracle_gate else None
    results = step(
        agents[0].model, sessions, frames, GREEDY, None, keep, override, new_poses=poses,
        reach_override=reach,
    )  # fmt: skip
    return [
        a.take(r, o, i[2]) for a, r, o, i in zip(agents, results, observations, inputs, strict=True)
    ]


@dataclass
class EpisodeResult:
    """One episode's record plus the model agent's per-decision stats (not in the record)."""

    record: dict
    decisions: int
    valid: list[bool] = field(default_factory=list)
    latency_ms: list[float] = field(default_factory=list)


class EpisodeRun:
    """One episode under the execution policy, one decision at a time.

    Each chunk's actions run in order until the episode ends (STOP or the step budget); an
    empty chunk is STOP. The agent then gets every observation since its last decision
    (`pending`).
    """

    def __init__(self, sim, episode: Episode, gt: EpisodeGT) -> None:
        self.sim, self.episode, self.gt = sim, episode, gt
        obs = sim.reset(episode)
        self.positions, self.distances = [sim.pose.position3()], [sim.distance_to_goal()]
        self.actions: list[int] = []
        self.pending, self.decisions = [obs], 0

    @property
    def done(self) -> bool:
        return self.sim.episode_over

    def execute(self, chunk: list[int]) -> None:
        """Run one decision's chunk in the simulator."""
        sim = self.sim
        self.decisions += 1
        self.pending = []
        for action in list(chunk) or [int(Action.STOP)]:
            self.pending.append(sim.step(action))
            self.actions.append(int(action))
            self.positions.append(sim.pose.position3())
            self.distances.append(sim.distance_to_goal())
            if sim.episode_over:
                break

    def record(self) -> dict:
        """The episode's record (docs/evaluation-format.md)."""
        ep = self.episode
        record = build_record(
            ep.episode_id, self.positions, self.distances, self.actions, self.gt.locations,
            ep.geodesic_distance_m,
        )  # fmt: skip
        record["scene_id"] = ep.scene_id
        return record


def run_episode(sim, agent: Agent, episode: Episode, gt: EpisodeGT) -> tuple[dict, int]:
    """Roll one episode out under the execution policy; its record and number of decisions."""
    run = EpisodeRun(sim, episode, gt)
    agent.reset(episode, run.pending[0])
    while not run.done:
        run.execute(agent.act(run.pending))
    return run.record(), run.decisions


class Runner:
    """Simulators and agents (in the main process or in one worker) that run episodes.

    The model agent runs `batch` episodes in lock-step, one batched step per decision, each
    in its own simulator; a finished episode's slot takes the next one.
    """

    def __init__(self, cfg: EvalConfig, model=None) -> None:
        from mapdream.sim.bev import BEVSpec
        from mapdream.sim.env import MiniWorldSimulator
        from mapdream.sim.simulator import SimConfig

        self.cfg, self.model = cfg, model
        if cfg.agent == "model":
            self.model = model if model is not None else load_model(cfg)
            size, bev = self.model.config.frame.frame_size_px, self.model.config.bev.bev_size_px
            sim_cfg = SimConfig(rgb_size_px=size, max_steps=cfg.max_steps)
            self.sims = [
                MiniWorldSimulator(sim_cfg, bev_spec=BEVSpec(size_px=bev)) for _ in range(cfg.batch)
            ]
            self.agents: list[Agent] = [
                ModelAgent(self.model, sim, cfg.gt_maps, cfg.seed, cfg.oracle_gate)
                for sim in self.sims
            ]
        else:
            sim = MiniWorldSimulator(SimConfig(rgb=False, max_steps=cfg.max_steps))
            agent = ExpertAgent(sim) if cfg.agent == "expert" else RandomAgent(cfg.seed)
            self.sims, self.agents = [sim], [agent]

    def run(self, index: int, episode: Episode, gt: EpisodeGT) -> EpisodeResult:
        """Run one episode; the first `pictures` episodes also write their PNGs."""
        return self.run_many([(index, episode, gt)])[0]

    def run_many(self, jobs: list[tuple[int, Episode, EpisodeGT]]) -> list[EpisodeResult]:
        """Run episodes, up to one per simulator at a time; results in the order of `jobs`."""
        queue, active, done = list(jobs), {}, {}
        while queue or active:
            for slot, (sim, agent) in enumerate(zip(self.sims, self.agents, strict=True)):
                if slot not in active and queue:
                    index, episode, gt = queue.pop(0)
                    picture = index < self.cfg.pictures
                    if isinstance(agent, ModelAgent):
                        agent.keep_maps = picture
                    run = EpisodeRun(sim, episode, gt)
                    agent.reset(episode, run.pending[0])
                    active[slot] = (index, run, picture)
            slots = sorted(active)
            runs = [active[k][1] for k in slots]
            agents = [self.agents[k] for k in slots]
            if len(slots) > 1:
                chunks = act_batch(agents, [r.pending for r in runs])
            else:
                chunks = [agents[0].act(runs[0].pending)]
            for slot, run, agent, chunk in zip(slots, runs, agents, chunks, strict=True):
                run.execute(chunk)
                if run.done:
                    index, _, picture = active.pop(slot)
                    done[index] = self._result(run, agent, self.sims[slot], picture)
        return [done[index] for index, _, _ in jobs]

    def _result(self, run: EpisodeRun, agent: Agent, sim, picture: bool) -> EpisodeResult:
        record = run.record()
        result = EpisodeResult(record, run.decisions)
        if isinstance(agent, ModelAgent):
            result.valid, result.latency_ms = agent.valid, agent.latency_ms
        if picture:
            self._pictures(sim, agent, run.episode, run.gt, record)
        return result

    def _pictures(self, sim, agent: Agent, episode: Episode, gt: EpisodeGT, record: dict) -> None:
        from mapdream.sim.visualize import save_rgb, top_down_map

        out = self.cfg.out / "pictures"
        out.mkdir(parents=True, exist_ok=True)
        stem = f"episode_{episode.episode_id}"
        top_down_map(out / f"{stem}_topdown.png", sim.scene, episode, gt, record["positions"])
        if isinstance(agent, ModelAgent) and agent.maps:
            save_rgb(out / f"{stem}_bev.png", bev_comparison(agent.maps))

    def close(self) -> None:
        """Release the simulators' GL contexts."""
        for sim in self.sims:
            sim.close()


def bev_comparison(maps: list[tuple[int, np.ndarray, np.ndarray]]) -> np.ndarray:
    """Generated BEVs (left) beside the GT BEVs (right) at up to PICTURE_MAPS decisions."""
    from mapdream.sim.visualize import bev_panel

    picks = sorted({round(i * (len(maps) - 1) / (PICTURE_MAPS - 1)) for i in range(PICTURE_MAPS)})
    steps = [maps[i][0] for i in picks]
    generated = bev_panel([maps[i][1] for i in picks], [f"t={s} gen" for s in steps])
    truth = bev_panel([maps[i][2] for i in picks], [f"t={s} GT" for s in steps])
    gap = np.full((generated.shape[0], 12, 3), 255, np.uint8)
    return np.concatenate([generated, gap, truth], axis=1)


def load_model(cfg: EvalConfig):
    """The checkpoint's model, checked against the run (raises ValueError / FileNotFoundError)."""
    from mapdream.model.mapdream_model import MapDreamModel

    model = MapDreamModel.load(cfg.checkpoint_path())
    if cfg.gt_maps and not model.config.use_map:
        raise ValueError("--gt-maps needs a model with a map (this checkpoint is no-map)")
    if cfg.map_guidance is not None:
        model.set_map_guidance(cfg.map_guidance)
    if cfg.map_samples is not None or cfg.map_temperature is not None:
        model.set_map_dreams(cfg.map_samples or model.config.map_samples, cfg.map_temperature)
    if cfg.stop_gate_threshold is not None or cfg.stop_gate_force is not None:
        threshold, force = cfg.stop_gate_threshold, cfg.stop_gate_force
        model.set_stop_gate_threshold(
            model.config.stop_gate_threshold if threshold is None else threshold,
            model.config.stop_gate_force if force is None else force,
        )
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
    _WORKER = Runner(cfg)


def _run_in_worker(jobs: list[tuple[int, Episode, EpisodeGT]]) -> list[EpisodeResult]:
    assert _WORKER is not None
    return _WORKER.run_many(jobs)


def identity(cfg: EvalConfig) -> dict:
    """What decides an evaluation's records (not where they go nor how fast they come): a
    cut-off run resumes only into the same identity."""
    fixed = asdict(cfg)
    for key in ("out", "workers", "batch", "pictures", "data_dir", "fresh"):
        del fixed[key]
    checkpoint = cfg.checkpoint_path() if cfg.agent == "model" else None
    fixed["checkpoint"] = None if checkpoint is None else str(checkpoint)
    fixed["checkpoint_manifest"] = None if checkpoint is None else checkpoint_digest(checkpoint)
    return fixed


def evaluate(cfg: EvalConfig, progress: bool = True) -> dict:
    """Run the evaluation; writes OUT/episodes.jsonl and OUT/summary.json; returns the summary.

    Finished episodes go to OUT/progress.jsonl as they finish: the same evaluation rerun
    after a cut-off runs only the episodes it lacks (`cfg.fresh`: all of them again)."""
    from tqdm import tqdm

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
               disable=not progress)  # fmt: skip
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


def add_guidance_argument(p: argparse.ArgumentParser) -> None:
    """--map-guidance, shared by `eval` and `probe`."""
    p.add_argument(
        "--map-guidance",
        type=float,
        metavar="W",
        help="decode the map with classifier-free guidance of weight W (each token from "
        "l + W (l - l without the instruction); 0: plain) instead of the checkpoint's "
        "config.map_guidance; its map stage must have seen masked instructions "
        "(spt --map-drop-instruction)",
    )


def add_dream_arguments(p: argparse.ArgumentParser) -> None:
    """--map-samples and --map-temperature, shared by `eval` and `probe`."""
    p.add_argument(
        "--map-samples", type=int, metavar="K",
        help="dream K maps a step, each sampled at --map-temperature, and choose every action "
        "token from the mean of the policy's K distributions (1: one greedy map) instead of "
        "the checkpoint's config.map_samples",
    )  # fmt: skip
    p.add_argument(
        "--map-temperature", type=float, metavar="T",
        help="the dreamed maps' sampling temperature (default: the checkpoint's "
        "config.map_temperature)",
    )  # fmt: skip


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
    p.add_argument("--gt-maps", action="store_true", help="feed the policy GT map tokens")
    p.add_argument(
        "--oracle-gate", action="store_true",
        help="veto the policy's STOP wherever the agent is farther from the goal than the "
        "success distance, as a perfect stop gate would (the gate's upper bound)",
    )  # fmt: skip
    add_guidance_argument(p)
    add_dream_arguments(p)
    p.add_argument(
        "--stop-gate-threshold", type=float, metavar="T",
        help="a gated checkpoint (`mapdream-trainer stop-gate`) vetoes STOP where its gate's "
        "reach probability is below T (0: never) instead of the checkpoint's threshold",
    )  # fmt: skip
    p.add_argument(
        "--stop-gate-force", type=float, metavar="F",
        help="a gated checkpoint stops the episode wherever its gate's reach probability is "
        "at least F (default: the checkpoint's; none unless set)",
    )  # fmt: skip
    p.add_argument("--seed", type=int, default=d.seed, help="seed (random agent, sampling)")
    p.add_argument(
        "--fresh", action="store_true",
        help="run every episode again: without it, an evaluation cut off before its end "
        "(its finished episodes are in OUT/progress.jsonl) resumes where it stopped",
    )  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run_cli(args: argparse.Namespace) -> int:
    """Entry point of `mapdream-trainer eval`."""
    try:
        names = [f.name for f in fields(EvalConfig) if hasattr(args, f.name)]
        cfg = EvalConfig(**{name: getattr(args, name) for name in names})
        summary = evaluate(cfg, progress=not args.no_progress)
    except (ValueError, FileNotFoundError) as err:
        raise SystemExit(f"error: {err}") from None
    print(format_table(summary))
    print(f"wrote {cfg.out / 'episodes.jsonl'} and {cfg.out / 'summary.json'}")
    return 0
