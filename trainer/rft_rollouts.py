"""Stage 2's rollouts: G sampled rollouts from one start state, labelled by the expert.

Why (paper, "Reinforcement Fine-tuning"): from a start state the agent samples a group of
rollouts; at every decision the map module samples BEV tokens, the policy samples a chunk
from that map, the chunk runs in the simulator, and the shortest-path expert's chunk a* at
that state scores it. The rollouts go through `mapdream.pipeline.step` (the server's and
the evaluator's step) and execute chunks as the evaluator does (`evaluate.run_episode`).

Start states: an episode of the training split, rolled in for a random number of steps by
the noisy expert of DAgger collection (on and near the reference path, as SPT saw them);
the roll-in frames enter the history without decisions (`pipeline.observe`). The G
rollouts then run in lock-step, one batched `step` per decision, each in its own copy of
the session and of the simulator state.

Groups: the G samples of decision k of the G rollouts of one start form a group (their
advantages are normalized together). A rollout that has ended (STOP, or the step budget)
leaves a masked-out hole in its later groups.

Expert in the group (`expert_in_group`, beyond the paper; 0 by default): with that chance
per decision, the first live rollout executes the expert's chunk a* instead of its sample,
scored and updated like the others (its old log-probs are the policy's own, teacher-forced
on the same context and map, so its ratio starts at 1). Why: STOP is right at few states
and a policy that under-stops rarely samples it there, so a group at the goal seldom holds
a rewarded STOP, while wrong STOPs elsewhere are punished; the expert's chunk puts one in.

Rollouts are ungated: GRPO's teacher-forced log-probs replay no stop-gate veto, so a model
whose gate acts is refused (`rft` sets an init's gate threshold to 0 for its rollouts and
writes its checkpoints gated as the init was). The janus backbone has no gate.

Every backbone takes the same path (`mapdream.model.interfaces.RFTModel`): the expert's
next `chunk_actions` actions become the longest prefix one answer of the model's own
policy holds (`encode_actions`: 3 action tokens and the end token for the compact model;
the authors' text, at most 3 segments, for the janus one), which is what the sampled chunk
is scored against; the contexts are the model's own (`select`, `cat`); and the answers,
which differ in length for a text policy, are right-padded with a mask of the tokens that
count (`answer_length`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

from mapdream.model.decoding import SamplingConfig
from mapdream.model.interfaces import EncodedChunk, RFTModel
from mapdream.pipeline import StepResult, new_session, observe, step, step_context
from mapdream.sim.episode import Action, Episode, EpisodeGT
from mapdream.sim.expert import ExpertConfig, ShortestPathExpert
from mapdream.sim.metrics import SUCCESS_DISTANCE_M
from mapdream_trainer.collect_rollouts import ExpertLabeler, NoisyExpert
from mapdream_trainer.grpo import chunk_reward

STOP = int(Action.STOP)


@dataclass(frozen=True)
class RolloutSettings:
    """How groups are sampled (a part of `RFTConfig`)."""

    group_size: int = 8
    rollout_steps: int = 4  # K: decisions per rollout
    policy_temperature: float = 1.0
    map_temperature: float = 1.0
    roll_in_beta: float = 0.85  # noisy expert: chance of the expert's action
    roll_in_detour: float = 0.03  # noisy expert: per-step chance of a detour
    goal_start_frac: float = 0.25  # starts drawn from the last GOAL_WINDOW steps of the path
    stop_radius_m: float = 0.5  # the labelling expert says STOP within this geodesic distance
    expert_in_group: float = 0.0  # chance per decision that one rollout follows a* (see above)
    progress_coef: float = 0.0  # + coef * the chunk's geodesic progress / its most possible


@dataclass
class RolloutBatch:
    """Samples of one or more groups, `group_size` consecutive rows per group."""

    ctx: object  # the model's own context (`StepContext`, `JanusContext`): select and cat
    map_tokens: torch.Tensor | None  # (B, n) long; None for the no-map policy
    map_logp_old: torch.Tensor | None  # (B, n)
    action_tokens: torch.Tensor  # (B, T) long: N + 1 for the compact model; padded with 0
    action_logp_old: torch.Tensor  # (B, T), 0 where padded
    action_mask: torch.Tensor  # (B, T) bool: the answer's tokens (`answer_length`)
    action_reward: torch.Tensor  # (B,)
    format_reward: torch.Tensor  # (B,)
    progress_reward: torch.Tensor  # (B,) shaping: 0 unless `progress_coef`
    sample_mask: torch.Tensor  # (B,) bool: the sample exists
    group_size: int
    rollouts_ended: int = 0  # rollouts that ended (STOP or budget) within their K steps
    stops_at_goal: int = 0  # of those, STOPs within 3 m of the goal

    @property
    def rewards(self) -> torch.Tensor:
        return self.action_reward + self.format_reward + self.progress_reward

    def __len__(self) -> int:
        return self.action_reward.shape[0]

    @staticmethod
    def concat(batches: list[RolloutBatch]) -> RolloutBatch:
        """Several groups' samples as one batch."""
        if len({b.group_size for b in batches}) != 1:
            raise ValueError("batches of different group sizes")

        def cat(name: str) -> torch.Tensor | None:
            parts = [getattr(b, name) for b in batches]
            if parts[0] is None:
                return None
            return _right_pad(parts) if parts[0].ndim == 2 else torch.cat(parts)

        ctx = type(batches[0].ctx).cat([b.ctx for b in batches])  # every field
        tensors = (
            "map_tokens", "map_logp_old", "action_tokens", "action_logp_old", "action_mask",
            "action_reward", "format_reward", "progress_reward", "sample_mask",
        )  # fmt: skip
        return RolloutBatch(
            ctx,
            *(cat(n) for n in tensors),
            batches[0].group_size,
            sum(b.rollouts_ended for b in batches),
            sum(b.stops_at_goal for b in batches),
        )


def _right_pad(parts: list[torch.Tensor]) -> torch.Tensor:
    """(B_i, T_i) tensors as one (sum B_i, max T_i), zeros (False) on the right: answers of
    a text policy differ in length between decisions."""
    width = max(p.shape[1] for p in parts)
    out = parts[0].new_zeros(sum(p.shape[0] for p in parts), width)
    row = 0
    for p in parts:
        out[row : row + p.shape[0], : p.shape[1]] = p
        row += p.shape[0]
    return out


GOAL_WINDOW = 6  # steps before the path's STOP state: two chunks


def roll_in_length(n_actions: int, goal_start_frac: float, rng: np.random.Generator) -> int:
    """How many roll-in steps: uniform over the path's states, the STOP state included, or
    (with probability goal_start_frac) over its last GOAL_WINDOW states.

    Why: STOP is right at few states, and GRPO can only reinforce what the group samples;
    starts near the goal make every group there sample and score STOP (without them the
    policy learns that stopping never pays and stops stopping).
    """
    last = n_actions - 1  # the GT actions end with STOP: `last` moves reach its state
    low = max(0, last - GOAL_WINDOW) if rng.random() < goal_start_frac else 0
    return int(rng.integers(low, last + 1))


def _roll_in(sim, obs, gt: EpisodeGT, labeler: ExpertLabeler, cfg, rng) -> list:
    """The start state: the noisy expert driven from the start for a random part of the
    path; the observations it made."""
    seen = [obs]
    policy = NoisyExpert(labeler.action, rng, cfg.roll_in_beta, cfg.roll_in_detour)
    for _ in range(roll_in_length(len(gt.actions), cfg.goal_start_frac, rng)):
        action = policy(sim.pose, obs)
        if action == STOP:
            break
        obs = sim.step(action)
        seen.append(obs)
        if sim.episode_over:
            break
    return seen


def sample_group(
    model: RFTModel,
    sim,
    episode: Episode,
    gt: EpisodeGT,
    cfg: RolloutSettings,
    rng: np.random.Generator,
    generator: torch.Generator,
) -> RolloutBatch:
    """One start state of `episode`, G rollouts of K decisions from it, every chunk scored.

    Returns K' groups of G rows (K' <= K: decisions after every rollout ended are dropped).
    """
    if _gate_acts(model):
        raise ValueError("RFT rolls out ungated: set the stop gate's threshold to 0 first")
    obs = sim.reset(episode)
    gx, _, gz = episode.goal_position
    stop = ExpertConfig(stop_radius_m=cfg.stop_radius_m)
    expert = ShortestPathExpert.toward(sim.grid, gx, gz, stop, motion=sim.motion)
    labeler = ExpertLabeler(expert, sim.grid, sim.motion)
    seen = _roll_in(sim, obs, gt, labeler, cfg, rng)
    g_size, n_act = cfg.group_size, model.config.chunk_actions
    session = new_session(model, episode.instruction_text)
    if len(seen) > 1:
        observe(
            model, [session], [[o.rgb for o in seen[:-1]]], [[o.pose.odometry() for o in seen[:-1]]]
        )
    sessions = [session.fork() for _ in range(g_size)]
    snaps = [sim.snapshot()] * g_size
    pending = [[seen[-1]] for _ in range(g_size)]
    alive = [not sim.episode_over] * g_size
    policy_sampling = SamplingConfig(greedy=False, temperature=cfg.policy_temperature)
    map_sampling = SamplingConfig(greedy=False, temperature=cfg.map_temperature)
    most_progress_m = n_act * sim.motion.forward_step_m
    groups: list[dict] = []
    ended = at_goal = 0
    for _ in range(cfg.rollout_steps):
        idx = [g for g in range(g_size) if alive[g]]
        if not idx:
            break
        live = [sessions[g] for g in idx]
        results = step(
            model, live, [[o.rgb for o in pending[g]] for g in idx], policy_sampling, generator,
            return_bev=False, map_sampling=map_sampling,
            new_poses=[[o.pose.odometry() for o in pending[g]] for g in idx],
        )  # fmt: skip
        ctx = step_context(model, live)
        guided = rng.random() < cfg.expert_in_group
        rewards = []
        for j, (g, result) in enumerate(zip(idx, results, strict=True)):
            sim.restore(snaps[g])
            # a*: what one answer of this model holds of the expert's next n_act actions
            expert = model.encode_actions(labeler.chunk(sim.pose, n_act))
            if guided and j == 0:
                result = results[0] = _as_expert(model, ctx, result, expert, cfg)
            reward = chunk_reward(result.actions, expert.actions, result.valid)
            distance_before_m = sim.distance_to_goal()
            pending[g] = []
            for action in list(result.actions) or [STOP]:
                pending[g].append(sim.step(action))
                if sim.episode_over:
                    break
            progress = (distance_before_m - sim.distance_to_goal()) / most_progress_m
            shaping = cfg.progress_coef * float(np.clip(progress, -1.0, 1.0))
            stopped = sim.episode_over and action == STOP
            near = sim.distance_to_goal() <= SUCCESS_DISTANCE_M
            rewards.append((reward, shaping))
            if sim.episode_over:
                alive[g] = False
                ended += 1
                at_goal += int(stopped and near)
            snaps[g] = sim.snapshot()
        lengths = [model.answer_length(r.action_tokens) for r in results]
        groups.append(_group_rows(idx, g_size, ctx, results, rewards, lengths))
    batch = RolloutBatch.concat([_as_batch(rows, g_size) for rows in groups])
    batch.rollouts_ended, batch.stops_at_goal = ended, at_goal
    return batch


def _gate_acts(model: RFTModel) -> bool:
    """Whether the model's stop gate acts in its rollouts (a gate with a threshold or force;
    a model without a gate, such as the janus backbone, has `stop_gate` None)."""
    c = model.config
    return model.stop_gate is not None and (
        c.stop_gate_threshold > 0 or c.stop_gate_force is not None
    )


@torch.no_grad()
def _as_expert(
    model: RFTModel, ctx, result: StepResult, expert: EncodedChunk, cfg: RolloutSettings
) -> StepResult:
    """`result` (row 0 of `ctx`) with the expert's chunk as its actions and their log-probs
    under the policy on the same context and map (what the update's ratio starts from)."""
    tokens, device = list(expert.tokens), next(model.parameters()).device
    row = ctx.select(torch.tensor([0]))
    codes = None
    if model.config.use_map:
        bev_tokens = torch.as_tensor(result.bev_tokens, device=device)[None]
        codes = model.bev_tokenizer.embed_codes(bev_tokens)
    answer = torch.tensor([tokens], device=device)
    logp = model.policy.logprobs(row, codes, answer, cfg.policy_temperature)
    return dataclasses.replace(
        result,
        actions=expert.actions,
        valid=True,
        action_tokens=tokens,
        action_logprobs=logp[0].float().cpu().numpy(),
    )


def _group_rows(
    idx: list[int], g_size: int, ctx, results: list[StepResult], rewards, lengths: list[int]
) -> dict:
    """One decision's samples laid out as G rows: rollouts that ended reuse row 0, masked.
    Answers are right-padded to the longest (the expert's may differ from the sampled)."""
    rows = [idx.index(g) if g in idx else 0 for g in range(g_size)]
    pick = torch.tensor(rows)

    def stack(values) -> torch.Tensor:
        return torch.as_tensor(np.stack(values))[pick]

    width = max(len(r.action_tokens) for r in results)
    tokens = torch.zeros(len(results), width, dtype=torch.long)
    logp = torch.zeros(len(results), width)
    for i, r in enumerate(results):
        tokens[i, : len(r.action_tokens)] = torch.as_tensor(r.action_tokens)
        logp[i, : len(r.action_tokens)] = torch.as_tensor(r.action_logprobs)
    mask = torch.arange(width)[None] < torch.tensor(lengths)[:, None]

    has_map = results[0].bev_tokens is not None
    return {
        "ctx": ctx.select(pick),  # a copy of the rows (index tensor), every field
        "map_tokens": stack([r.bev_tokens for r in results]).long() if has_map else None,
        "map_logp_old": stack([r.map_logprobs for r in results]).float() if has_map else None,
        "action_tokens": tokens[pick],
        "action_logp_old": logp[pick],
        "action_mask": mask[pick],
        "action_reward": torch.tensor([r.action for r, _ in rewards])[pick],
        "format_reward": torch.tensor([r.format for r, _ in rewards])[pick],
        "progress_reward": torch.tensor([p for _, p in rewards], dtype=torch.float32)[pick],
        "sample_mask": torch.tensor([g in idx for g in range(g_size)]),
    }


def _as_batch(rows: dict, g_size: int) -> RolloutBatch:
    return RolloutBatch(**rows, group_size=g_size)
