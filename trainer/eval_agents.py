"""The evaluator's agents: what decides each chunk of actions in `mapdream-trainer eval`.

A MapDream checkpoint through `mapdream.pipeline.step` (`ModelAgent`, one episode at a time
or several in one batched step, `act_batch`), and the two bounds: uniform random actions
(`RandomAgent`) and the shortest-path expert (`ExpertAgent`).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
import torch

from mapdream.model.decoding import GREEDY
from mapdream.sim.episode import Action, Episode
from mapdream.sim.metrics import SUCCESS_DISTANCE_M
from mapdream.sim.simulator import Observations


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
