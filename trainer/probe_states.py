"""The probe's states: where `mapdream-trainer probe` stops an episode, and what it served.

An episode runs under the evaluator's execution policy (`eval_episodes.EpisodeRun`), either
replaying its GT actions (`replay`, the oracle's states) or driven by a model (`drive`, the
agent's own states); every K-th state keeps the frames since the last kept one, the GT map
and the expert's chunk from there (`ProbeState`). `serve` then serves the kept states
through `pipeline.step`, episodes in lock-step, and keeps what each step conditioned on
(`Served`); `collect` does both for a probe run, a few episodes at a time.
"""

from __future__ import annotations

import math
import sys
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from mapdream.model.context import StepContext
from mapdream.model.mapdream_model import MapDreamModel
from mapdream.pipeline import new_session, step, step_context
from mapdream.sim.episode import Action, Episode, EpisodeGT
from mapdream.sim.expert import ShortestPathExpert
from mapdream_trainer.collect_rollouts import ExpertLabeler, RolloutConfig, make_sim
from mapdream_trainer.eval_agents import ModelAgent
from mapdream_trainer.eval_episodes import EpisodeRun
from mapdream_trainer.evaluate import load_episodes

if TYPE_CHECKING:
    from mapdream_trainer.probe import ProbeConfig


@dataclass
class ProbeState:
    """One probed state of an episode (an oracle replay, or a driven run)."""

    episode_id: int
    instruction: str
    frames: list[np.ndarray]  # RGB frames since the previous probed state, newest last
    poses: list[tuple[float, float, float]]  # their odometry, as the evaluator sends it
    gt_bev: np.ndarray  # (S, S, 3) uint8, the simulator's GT map
    view_bev: np.ndarray  # (S, S, 3) uint8, the GT map of the current pose's view alone
    expert_chunk: tuple[int, ...]  # the expert's next N actions (the training label)
    t: int = 0  # the state's step (replay) or decision (driven run)
    goal_distance_m: float = math.nan  # geodesic, from the state (what a stop gate judges)


@dataclass
class Served:
    """What the pipeline served at a probed state."""

    ctx: StepContext  # batch 1: what both modules conditioned on
    bev: np.ndarray | None  # (S, S, 3) decoded generated map (None without a map)
    tokens: np.ndarray | None  # (n,) generated map tokens
    first_action: int
    goal_reach: float | None = None  # the stop gate's probability (None: no gate)


def _probe_run(
    sim,
    run: EpisodeRun,
    chunk: int,
    act: Callable[[int], list[int]],
    probed: Callable[[int], bool],
) -> list[ProbeState]:
    """Run an episode, decision t taking `act(t)`, and keep the states where `probed(t)`;
    each state's frames are all those since the last one, its label the expert's chunk from
    there."""
    episode = run.episode
    gx, _, gz = episode.goal_position
    expert = ShortestPathExpert.toward(sim.grid, gx, gz, motion=sim.motion)
    labeler = ExpertLabeler(expert, sim.grid, sim.motion)
    states: list[ProbeState] = []
    frames, poses, t = [], [], 0
    while not run.done:
        frames += [o.rgb for o in run.pending]
        poses += [o.pose.odometry() for o in run.pending]
        if probed(t):
            label = tuple(int(a) for a in labeler.chunk(sim.pose, chunk))
            bev, view = sim.ground_truth_bev(), sim.current_view_bev()
            states.append(
                ProbeState(
                    episode.episode_id, episode.instruction_text, frames, poses, bev, view,
                    label, t, sim.distance_to_goal(),
                )
            )  # fmt: skip
            frames, poses = [], []
        run.execute(act(t))
        t += 1
    return states


def replay(sim, episode: Episode, gt: EpisodeGT, every: int, chunk: int) -> list[ProbeState]:
    """Every `every`-th state of the episode's GT actions replayed by the evaluator's run;
    each state's frames are all those since the last one."""
    run = EpisodeRun(sim, episode, gt)
    return _probe_run(
        sim, run, chunk, lambda t: list(gt.actions[t : t + 1]), lambda t: t % every == 0
    )


def drive(
    sim, model: MapDreamModel, episode: Episode, gt: EpisodeGT, every: int, chunk: int
) -> list[ProbeState]:
    """Every `every`-th decision of the model's own greedy run of the episode, driven as the
    evaluator drives it (the states it visits, not the reference's); each state's frames are
    all those since the last one, its label the expert's chunk from there."""
    run = EpisodeRun(sim, episode, gt)
    agent = ModelAgent(model, sim, gt_maps=False, seed=0)
    agent.reset(episode, run.pending[0])
    return _probe_run(sim, run, chunk, lambda t: agent.act(run.pending), lambda t: t % every == 0)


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
    """Replay (or drive) and serve the run's episodes, `batch` episodes at a time."""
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
        disable=None if progress else True,  # shown where stderr is a terminal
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
                    group += replay(sim, episode, gt, cfg.every, mc.chunk_actions)
                bar.update(1)
            served += serve(model, group)
            for s in group:
                s.frames = []  # served: the analysis needs no frames (memory)
            states += group
    finally:
        sim.close()
        bar.close()
    return states, served
