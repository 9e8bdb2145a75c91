"""Rollouts for `mapdream-trainer collect`: a policy drives the simulator, the expert labels.

Why (paper, "Pre-training the VLN Policy"): the policy learns the expert's next N = 3 actions
at every state it visits, so each state is labelled by the shortest-path expert rolled N
steps forward from its pose. Oracle rollouts replay the ground-truth actions ("Dataset
Collection": the annotated trajectories as step-level samples); DAgger rollouts are driven
by any `(pose, observations) -> action` callable (a noisy expert for now, the learned
policy later) and reach off-path states the oracle never shows. Workers render shards in
spawned processes, each with its own GL context.
"""

from __future__ import annotations

import functools
import multiprocessing as mp
import queue
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from mapdream.sim.episode import Action, Episode, EpisodeGT
from mapdream.sim.expert import ShortestPathExpert
from mapdream.sim.metrics import SUCCESS_DISTANCE_M
from mapdream.sim.motion import MotionConfig, Pose, apply_action
from mapdream.sim.navgrid import NavGrid
from mapdream.sim.simulator import Observations

if TYPE_CHECKING:  # the sample format imports torch; the CLI's start-up does not need it
    from mapdream.data.samples import Rollout

STOP, FORWARD, LEFT, RIGHT = (int(a) for a in Action)
Policy = Callable[[Pose, Observations], int]  # (pose, observations) -> action id


@dataclass
class Job:
    """One rollout to run: an episode, oracle replay or DAgger, and its own seed."""

    episode: Episode
    gt: EpisodeGT
    kind: str
    seed: list[int]


class ExpertLabeler:
    """The expert's next-N-action chunk from any pose (memoized per pose within a rollout)."""

    def __init__(self, expert: ShortestPathExpert, grid: NavGrid, motion: MotionConfig) -> None:
        self.expert, self.grid, self.motion = expert, grid, motion
        self._cache: dict[Pose, int] = {}

    def action(self, pose: Pose) -> int:
        """The expert's action at `pose`."""
        if pose not in self._cache:
            self._cache[pose] = int(self.expert.action(pose))
        return self._cache[pose]

    def correction(self, success_distance_m: float) -> Callable[[Pose], int | None]:
        """What replaces a wrong STOP at a pose: the expert's action, or None where a STOP is
        right (the expert stops, or the goal is within `success_distance_m`, a success: the
        expert's own stop radius is smaller, and overriding there taught the policy never to
        stop)."""

        def instead(pose: Pose) -> int | None:
            a = self.action(pose)
            near = self.expert.field.at(pose.x, pose.z) <= success_distance_m
            return None if a == STOP or near else a

        return instead

    def chunk(self, pose: Pose, n: int) -> np.ndarray:
        """The expert's next n actions from `pose`, STOP-padded after a STOP: (n,) int8."""
        out = np.zeros(n, np.int8)
        for i in range(n):
            out[i] = a = self.action(pose)
            if a == STOP:
                break
            pose, _ = apply_action(self.grid, pose, Action(a), self.motion)
        return out


@dataclass
class ReplayPolicy:
    """The oracle: the episode's ground-truth actions in order."""

    actions: list[int]
    t: int = 0

    def __call__(self, pose: Pose, obs: Observations) -> int:
        """The next ground-truth action (STOP once they run out)."""
        a = self.actions[self.t] if self.t < len(self.actions) else STOP
        self.t += 1
        return int(a)


@dataclass
class NoisyExpert:
    """DAgger's exploring policy: the expert with probability beta, else a random move, and
    now and then a detour (a few wrong turns, then a few steps) so the agent leaves the path.
    It stops only when the expert says STOP."""

    expert_action: Callable[[Pose], int]
    rng: np.random.Generator
    beta: float
    detour_prob: float
    plan: list[int] = field(default_factory=list)  # the detour's remaining actions, last first

    def __call__(self, pose: Pose, obs: Observations) -> int:
        """The action at `pose` (the observation is unused by this policy)."""
        a = self.expert_action(pose)
        if a == STOP:
            return STOP
        if self.plan:
            return self.plan.pop()
        if self.rng.random() < self.detour_prob:
            turn = {LEFT: RIGHT, RIGHT: LEFT}.get(a, int(self.rng.choice([LEFT, RIGHT])))
            turns, steps = (int(k) for k in self.rng.integers(2, 7, size=2))
            self.plan = [FORWARD] * steps + [turn] * (turns - 1)
            return turn
        if self.rng.random() < self.beta:
            return a
        return int(self.rng.choice([FORWARD, LEFT, RIGHT]))


@dataclass
class ChunkAgentPolicy:
    """An evaluator agent (one decision -> a chunk of actions) as a per-step policy.

    The chunk runs action by action, then the agent decides again on every observation since
    its last decision: the evaluator's execution policy (`evaluate.run_episode`), so DAgger
    visits the states the evaluated policy visits.

    With `stop_overrides` K > 0, the first K wrong STOPs (where `correction` gives an action,
    not None) are replaced by that action and the agent decides again from there: a rollout
    that ends at the policy's first wrong STOP labels one state of the mistake and none of
    the states the policy would meet after it (most of the shipped model's failures are such
    STOPs).
    """

    agent: object  # evaluate.Agent: reset(episode, obs), act(observations) -> chunk
    episode: Episode
    correction: Callable[[Pose], int | None] | None = None
    stop_overrides: int = 0
    overridden: int = 0  # wrong STOPs replaced so far
    pending: list[int] = field(default_factory=list)
    seen: list[Observations] = field(default_factory=list)
    started: bool = False

    def __call__(self, pose: Pose, obs: Observations) -> int:
        """The next action of the current chunk (a new decision once it is used up)."""
        if not self.started:
            self.agent.reset(self.episode, obs)
            self.started = True
        self.seen.append(obs)
        if not self.pending:
            self.pending = list(self.agent.act(self.seen)) or [STOP]
            self.seen = []
        a = int(self.pending.pop(0))
        if a == STOP and self.overridden < self.stop_overrides and self.correction:
            instead = self.correction(pose)
            if instead is not None:
                self.overridden += 1
                self.pending = []  # the chunk's rest assumed a STOP; decide again next step
                return instead
        return a


@dataclass(frozen=True)
class RolloutConfig:
    """How a worker runs, labels and stores rollouts (a part of `CollectConfig`)."""

    chunk_actions: int = 3
    max_steps: int = 500
    dagger_policy: str = "noisy-expert"  # a key of DAGGER_POLICIES
    dagger_beta: float = 0.85  # noisy expert: chance of the expert's action
    detour_prob: float = 0.03  # noisy expert: per-step chance of a detour
    dagger_checkpoint: str | None = None  # the learned policy ("model"): a checkpoint dir
    stop_overrides: int = 0  # learned policy: wrong STOPs the expert replaces per rollout
    frame_size_px: int = 96
    bev_size_px: int = 96
    png_level: int = 1


def _noisy_expert(job: Job, labeler: ExpertLabeler, cfg: RolloutConfig) -> Policy:
    """The noisy expert, seeded by the job."""
    rng = np.random.default_rng(job.seed)
    return NoisyExpert(labeler.action, rng, cfg.dagger_beta, cfg.detour_prob)


@functools.cache
def load_policy_model(checkpoint: str):
    """A checkpoint's model, loaded once per process (collection workers reuse it)."""
    import torch

    from mapdream.model.mapdream_model import MapDreamModel

    torch.set_num_threads(1)  # one per worker process, as the evaluator's workers
    return MapDreamModel.load(checkpoint).eval()


def _learned_policy(job: Job, labeler: ExpertLabeler, cfg: RolloutConfig) -> Policy:
    """The learned policy, greedy, through `pipeline.step` (the evaluator's model agent)."""
    from mapdream_trainer.evaluate import ModelAgent

    if cfg.dagger_checkpoint is None:
        raise ValueError("the 'model' DAgger policy needs a checkpoint (--dagger-checkpoint)")
    agent = ModelAgent(load_policy_model(cfg.dagger_checkpoint), None, False, job.seed[0])
    return ChunkAgentPolicy(agent, job.episode, labeler.correction(SUCCESS_DISTANCE_M),
                            cfg.stop_overrides)  # fmt: skip


# DAgger's rollout policies by name: (job, expert labeler, config) -> a fresh policy for one
# rollout.
DAGGER_POLICIES: dict[str, Callable[[Job, ExpertLabeler, RolloutConfig], Policy]] = {
    "noisy-expert": _noisy_expert,
    "model": _learned_policy,
}


def make_sim(cfg: RolloutConfig):
    """The simulator the collection renders with (frames at the model's size, GT BEV on)."""
    from mapdream.sim.bev import BEVSpec
    from mapdream.sim.env import MiniWorldSimulator
    from mapdream.sim.simulator import SimConfig

    sim_cfg = SimConfig(rgb_size_px=cfg.frame_size_px, max_steps=cfg.max_steps)
    return MiniWorldSimulator(sim_cfg, bev_spec=BEVSpec(size_px=cfg.bev_size_px))


def run_rollout(sim, job: Job, cfg: RolloutConfig) -> Rollout:
    """Roll one job out in `sim`: every state's frame, GT BEV, view targets, pose, label chunk
    and action."""
    from mapdream.data.samples import Rollout
    from mapdream.sim.bev import ViewTargets

    obs = sim.reset(job.episode)
    views = ViewTargets(sim.scene, sim.grid, sim.bev_spec)  # the frame encoder's targets
    gx, _, gz = job.episode.goal_position
    expert = ShortestPathExpert.toward(sim.grid, gx, gz, motion=sim.motion)
    labeler = ExpertLabeler(expert, sim.grid, sim.motion)
    if job.kind == "oracle":
        policy: Policy = ReplayPolicy(list(job.gt.actions))
    else:
        policy = DAGGER_POLICIES[cfg.dagger_policy](job, labeler, cfg)
    frames, bevs, view, poses, labels, actions = [], [], [], [], [], []
    while True:
        pose = sim.pose
        frames.append(obs.rgb)
        bevs.append(sim.ground_truth_bev())
        view.append(views.render(pose))
        poses.append((pose.x, pose.z, pose.heading_rad))
        labels.append(labeler.chunk(pose, cfg.chunk_actions))
        actions.append(int(policy(pose, obs)))
        if actions[-1] == STOP or len(actions) >= cfg.max_steps:
            break
        obs = sim.step(actions[-1])
    ep = job.episode
    meta = {
        "episode_id": ep.episode_id,
        "scene_id": ep.scene_id,
        "instruction": ep.instruction_text,
        "kind": job.kind,
        "seed": job.seed,
        "ended": "stop" if actions[-1] == STOP else "max_steps",
        "final_distance_m": round(float(sim.distance_to_goal()), 4),
    }
    if isinstance(policy, ChunkAgentPolicy) and policy.stop_overrides:
        meta["overridden_stops"] = policy.overridden
    return Rollout(
        np.stack(frames),
        np.stack(bevs),
        np.stack(labels),
        np.array(actions, np.int8),
        np.array(poses, np.float32),
        meta,
        np.stack(view),
    )


def shard_name(index: int) -> str:
    """The file name of shard `index`."""
    return f"shard-{index:05d}.safetensors"


def collect_shard(
    sim, index: int, jobs: list[Job], cfg: RolloutConfig, out: Path, progress: Callable[[int], None]
) -> dict:
    """Run a shard's jobs, write the shard atomically, and return its manifest entry."""
    from mapdream.data.samples import ShardWriter

    t0 = time.perf_counter()
    writer = ShardWriter(cfg.png_level)
    entry = {"index": index, "file": shard_name(index), "rollouts": len(jobs), "samples": 0}
    entry |= {f"{k}_{u}": 0 for k in ("oracle", "dagger") for u in ("rollouts", "samples")}
    for job in jobs:
        rollout = run_rollout(sim, job, cfg)
        writer.add(rollout)
        n = len(rollout.actions)
        entry["samples"] += n
        entry[f"{job.kind}_rollouts"] += 1
        entry[f"{job.kind}_samples"] += n
        progress(n)
    entry["bytes"] = writer.write(out / entry["file"])
    entry["seconds"] = round(time.perf_counter() - t0, 2)
    return entry


def _worker(cfg: RolloutConfig, out: Path, tasks, results) -> None:
    """A collection process: its own simulator (GL context), shards from `tasks`."""
    sim = make_sim(cfg)
    while (task := tasks.get()) is not None:
        try:
            entry = collect_shard(sim, *task, cfg, out, lambda n: results.put(("rollout", n)))
        except BaseException:
            results.put(("error", traceback.format_exc()))
            return
        results.put(("done", entry))
    sim.close()


class Workers:
    """Runs shards in `n` spawned processes, or inline when n <= 1; reports come as
    ("rollout", n_states) per rollout and ("done", manifest entry) per shard."""

    def __init__(self, cfg: RolloutConfig, out: Path, n: int) -> None:
        ctx = mp.get_context("spawn")  # GL contexts do not survive fork
        self.cfg, self.out, self.pending = cfg, out, 0
        self.inline = make_sim(cfg) if n <= 1 else None
        self.results = queue.SimpleQueue() if n <= 1 else ctx.Queue()
        self.tasks = ctx.Queue()
        args = (cfg, out, self.tasks, self.results)
        self.procs = [ctx.Process(target=_worker, args=args, daemon=True) for _ in range(n)]
        self.procs = self.procs if n > 1 else []
        for p in self.procs:
            p.start()

    def submit(self, index: int, jobs: list[Job]) -> None:
        """Queue a shard (inline: run it now)."""
        self.pending += 1
        if self.inline is None:
            self.tasks.put((index, jobs))
            return
        report = lambda n: self.results.put(("rollout", n))  # noqa: E731
        entry = collect_shard(self.inline, index, jobs, self.cfg, self.out, report)
        self.results.put(("done", entry))

    def reports(self, wait: bool) -> Iterator[tuple[str, object]]:
        """The reports so far (wait: at least one, or a second's pause); raises on failure."""
        while wait or not self.results.empty():
            try:
                kind, value = self.results.get(timeout=1.0)
            except queue.Empty:
                if not all(p.is_alive() for p in self.procs):
                    raise RuntimeError("a collection worker died without a report") from None
                return
            if kind == "error":
                raise RuntimeError(f"a collection worker failed:\n{value}")
            self.pending -= kind == "done"
            yield kind, value
            wait = False

    def close(self, finished: bool) -> None:
        """Stop the processes: let idle ones exit, or kill them (a half-done shard is only a
        temp file, removed by the next run)."""
        for _ in self.procs:
            self.tasks.put(None)
        for p in self.procs:
            p.join(timeout=30 if finished else 0)
            if p.is_alive():
                p.kill()
                p.join()
        if self.inline is not None:
            self.inline.close()
