"""The step: the one function every caller uses (server, evaluator, RFT rollouts, benches).

(session states, newest frame(s) per session) -> per session: the BEV image, its tokens, the
next 3 actions with the validity flag, and per-stage timings. Each new frame is encoded once;
its history embedding is cached in the session, and O_t is a uniform sample of those cached
embeddings (always including the first and the latest previous frame). Each frame's pose
is kept beside it: the robot's odometry when it sends one, else dead-reckoned from the
actions the last step issued (`mapdream.model.poses`); models with `use_poses` read each
history frame's pose relative to the current frame. The instruction is
run through each module once per episode: its keys and values are cached in the session too
(valid while the module's weights are unchanged), so a step computes only what follows it.
Sessions are batched into one forward pass per stage. A session's state changes only after
its step succeeded, so a failing request never leaves it half-updated.

The step serves every backbone (`mapdream.model.interfaces.StepModel`: the compact model,
the Janus-Pro + NVILA one): the model encodes the instruction and each new frame in its own
way (the session keeps whatever a frame's entry is), builds its own context from them, and
its modules meet the map-module, BEV-codec and policy contracts; nothing here names one.

The generated tokens run where the model's runtime says (`mapdream.runtime.select_runtime`):
eager torch by default; with "ort", each map token's and action token's decode step runs on
ONNX Runtime (every variant: guidance, dreamed maps, a group of them), inside the one eager
loop, and the rest of the step (the prefix forwards, frame encoding, the stop gate, the BEV
decoder) stays eager.
"""

from __future__ import annotations

import dataclasses
import time
import weakref
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from mapdream.model.context import (  # noqa: F401  (the layout helpers: trainers import them here)
    StepContext,
    history_slots,
    pack_history,
    pack_poses,
)
from mapdream.model.decoding import GREEDY, SamplingConfig, gumbel_noise
from mapdream.model.interfaces import StepModel
from mapdream.model.poses import Pose, dead_reckon
from mapdream.model.transformer import PrefixKV
from mapdream.model.versions import weights_version
from mapdream.runtime.select import runtime_of


@dataclass
class SessionState:
    """What the server (or evaluator) keeps per robot between steps."""

    instruction: str
    instr_ids: torch.Tensor  # (L,) long, in the model's own tokenizer (`encode_instruction`)
    instr_mask: torch.Tensor  # (L,) bool
    # per previous frame, its cache entry: what the model's `encode_frames` made of it once
    # (the compact model: its (Gh^2, C) history tokens; the janus backbone: a `JanusFrame`)
    history: list = field(default_factory=list)
    current: object | None = None  # the newest frame's entry (compact: (Gc^2, C) tokens)
    frames_seen: int = 0
    steps: int = 0
    poses: list[Pose] = field(default_factory=list)  # per previous frame, like `history`
    current_pose: Pose | None = None  # the newest frame's
    issued: tuple[int, ...] = ()  # the last step's actions (dead reckoning without odometry)
    # per module name: (its weights key, the instruction's keys and values, batch 1)
    instruction_kv: dict[str, tuple[tuple, PrefixKV]] = field(default_factory=dict)
    seed: int = 0  # of the noise its dreamed maps are sampled with (config.map_samples > 1)

    def fork(self) -> SessionState:
        """An independent copy (GRPO's G rollouts from one state); embeddings are shared."""
        return dataclasses.replace(
            self,
            history=list(self.history),
            poses=list(self.poses),
            instruction_kv=dict(self.instruction_kv),
        )


@dataclass
class StepResult:
    """One session's output of a step."""

    bev: np.ndarray | None  # (S, S, 3) uint8, or None for the no-map policy / when not asked
    bev_tokens: np.ndarray | None  # (n,) int64
    actions: tuple[int, ...]  # habitat ids; at most N (fewer when the output was malformed)
    valid: bool
    action_tokens: list[int]
    map_logprobs: np.ndarray | None  # (n,) of the BEV tokens as sampled
    action_logprobs: np.ndarray  # (N + 1,)
    timings_ms: dict[str, float]
    # the stop gate's probability that the goal is within reach (None: the model has no
    # gate); STOP was forbidden this step when it is below config.stop_gate_threshold
    goal_reach: float | None = None


def new_session(model: StepModel, instruction: str, seed: int = 0) -> SessionState:
    """Start an episode: tokenize the instruction (head and tail kept if too long).

    `seed`: of the session's dreamed maps (config.map_samples > 1); a session's maps then
    depend on it and on the session's own inputs alone, not on the sessions it is batched with.
    """
    if not instruction.strip():
        raise ValueError("the instruction is empty")
    ids, mask = model.encode_instruction(instruction)
    return SessionState(instruction, ids, mask, seed=seed)


def _dream_noise(session: SessionState, shape: tuple[int, ...]) -> torch.Tensor:
    """The Gumbel noise of a session's dreamed maps at its next step (seeded by its seed and
    step count, so that a step is reproducible however sessions are batched)."""
    generator = torch.Generator().manual_seed(session.seed * 1_000_003 + session.steps)
    return gumbel_noise(shape, generator)


def _context(
    model: StepModel,
    sessions: list[SessionState],
    currents: list,
    histories: list,
    poses: tuple[list[list[Pose]], list[Pose]] | None = None,
) -> StepContext | object:
    """The model's own context of the batch (`StepContext` for the compact model)."""
    return model.build_context(sessions, currents, histories, poses)


def _frame_poses(session: SessionState, n: int, given: list | None) -> list[Pose]:
    """The poses of a session's n new frames: the robot's odometry, else dead reckoning
    from the newest pose along the actions the last step issued (the first frame of an
    episode is the origin; frames beyond the issued actions keep the last pose)."""
    if given is not None:
        poses = [tuple(float(v) for v in p) for p in given]
        if len(poses) != n or any(len(p) != 3 or not np.isfinite(p).all() for p in poses):
            raise ValueError(f"odometry: expected {n} finite (x, z, heading) poses, got {given}")
        return poses
    if session.current_pose is None:
        start, poses, actions = (0.0, 0.0, 0.0), [(0.0, 0.0, 0.0)], ()
    else:
        start, poses, actions = session.current_pose, [], session.issued
    poses += dead_reckon(start, actions[: n - len(poses)])
    return poses + [poses[-1] if poses else start] * (n - len(poses))


_MODULE_TOKENS: weakref.WeakKeyDictionary[torch.nn.Module, object] = weakref.WeakKeyDictionary()


def _weights_key(module: torch.nn.Module) -> tuple:
    """Equal only for the same module object with the same weights (`weights_version`).
    The token (not `id`, which a new module may reuse) tells module objects apart."""
    token = _MODULE_TOKENS.setdefault(module, object())
    return token, weights_version(module)


def _instruction_kv(
    module: torch.nn.Module, name: str, sessions: list[SessionState]
) -> tuple[PrefixKV | None, dict[int, tuple[tuple, PrefixKV]]]:
    """The batch's cached instruction keys/values for `module` (None if it has no such
    cache), and the entries computed now for the sessions that lacked a valid one."""
    compute = getattr(module, "instruction_kv", None)
    if compute is None:  # a backbone without a prompt cache reads the whole prefix each step
        return None, {}
    key = _weights_key(module)
    missing = [i for i, s in enumerate(sessions) if s.instruction_kv.get(name, ((),))[0] != key]
    fresh: dict[int, tuple[tuple, PrefixKV]] = {}
    if missing:
        device = next(module.parameters()).device
        ids = torch.stack([sessions[i].instr_ids for i in missing]).to(device)
        mask = torch.stack([sessions[i].instr_mask for i in missing]).to(device)
        computed = compute(ids, mask)
        fresh = {i: (key, computed.row(j)) for j, i in enumerate(missing)}
    rows = [(fresh.get(i) or s.instruction_kv[name])[1] for i, s in enumerate(sessions)]
    return PrefixKV.cat(rows), fresh


def _encode(
    model: StepModel, new_frames: list[list[np.ndarray]]
) -> tuple[list[int], Sequence, Sequence]:
    """Every new frame through the model's frame encoding once: counts, and per frame its
    entry as a current frame and as a history frame (indexable, in order)."""
    counts = [len(f) for f in new_frames]
    if min(counts) < 1:
        raise ValueError("every session needs at least one new frame per step")
    current, hist = model.encode_frames([f for frames in new_frames for f in frames])
    return counts, current, hist


@torch.inference_mode()
def observe(
    model: StepModel,
    sessions: list[SessionState],
    new_frames: list[list[np.ndarray]],
    new_poses: list[list[Pose] | None] | None = None,
    actions: list[list[int]] | None = None,
) -> None:
    """Add frames to the sessions' histories without a decision (e.g. an RFT roll-in).

    The next `step` then sees them exactly as if they had arrived with it. `actions`: what
    led to each session's frames, for dead reckoning when `new_poses` is not given.
    """
    if len(sessions) != len(new_frames):
        raise ValueError(f"{len(sessions)} sessions but {len(new_frames)} frame lists")
    if not sessions:
        return
    new_poses = new_poses or [None] * len(sessions)
    counts, current, hist = _encode(model, new_frames)
    offset = 0
    for i, (s, n) in enumerate(zip(sessions, counts, strict=True)):
        if actions is not None:
            s.issued = tuple(actions[i])
        poses = _frame_poses(s, n, new_poses[i])
        s.history = s.history + list(hist[offset : offset + n])
        s.poses = s.poses + poses
        s.current = current[offset + n - 1]
        s.current_pose = poses[-1]
        s.issued = ()
        s.frames_seen += n
        offset += n


def step_context(model: StepModel, sessions: list[SessionState]) -> StepContext:
    """The context each session's last `step` conditioned on (for RFT's teacher forcing).

    Call it right after that step: a step leaves the history ending with its newest frame,
    and `current` holding that frame's tokens; the step saw the history without it.
    """
    if any(s.steps == 0 or s.current is None for s in sessions):
        raise ValueError("step_context needs sessions that have taken a step")
    currents = [s.current for s in sessions]
    poses = ([s.poses[:-1] for s in sessions], [s.current_pose for s in sessions])
    return _context(model, sessions, currents, [s.history[:-1] for s in sessions], poses)


def _stop_gate(
    model: StepModel,
    sessions: list[SessionState],
    ctx: StepContext,
    cached: dict,
    reach: torch.Tensor | None = None,
) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """The gate's reach probabilities (B,) and the policy's logit bias (B, V) that forbids
    STOP below the threshold and all but STOP at `stop_gate_force`; (None, None) without a
    gate. `reach` given: those probabilities instead of the gate's. The gate's instruction
    cache joins `cached` under "stop_gate"; its time counts in the step's policy_ms."""
    gate = model.stop_gate
    if reach is None and gate is None:
        return None, None
    if reach is None:
        kv, cached["stop_gate"] = _instruction_kv(gate, "stop_gate", sessions)
        reach = torch.sigmoid(gate(ctx, kv))
    reach = reach.to(next(model.parameters()).device, torch.float32)
    return reach, stop_gate_bias(model, reach)


def stop_gate_bias(model: StepModel, reach: torch.Tensor) -> torch.Tensor:
    """The policy's logit bias (B, V) for reach probabilities (B,) under the model's gate
    settings: STOP forbidden below the threshold, all but STOP at `stop_gate_force`. RFT
    replays it to score gated rollouts' chunks under the distribution they were drawn from."""
    bias = torch.zeros(len(reach), model.config.text_vocab_size, device=reach.device)
    stop = model.actions.action_ids[0]  # habitat's STOP is action 0
    bias[reach < model.config.stop_gate_threshold, stop] = float("-inf")
    if model.config.stop_gate_force is not None:  # only STOP (or an empty chunk) is left
        only_stop = torch.full_like(bias[0], float("-inf"))
        only_stop[[stop, model.actions.end_id]] = 0.0
        bias[reach >= model.config.stop_gate_force] = only_stop
    return bias


def _decode_step(model: StepModel, module: torch.nn.Module) -> dict:
    """`generate`'s `decode_step` for `module`: its net's step on the model's ONNX Runtime
    when `select_runtime` gave it one (the compact model only), else nothing (eager)."""
    runtime = runtime_of(model)
    return {} if runtime is None else {"decode_step": runtime.decode_step(module.net)}


@torch.inference_mode()
def step(
    model: StepModel,
    sessions: list[SessionState],
    new_frames: list[list[np.ndarray]],
    sampling: SamplingConfig = GREEDY,
    generator: torch.Generator | None = None,
    return_bev: bool = True,
    map_tokens_override: torch.Tensor | None = None,
    map_sampling: SamplingConfig | None = None,
    new_poses: list[list[Pose] | None] | None = None,
    reach_override: torch.Tensor | None = None,
) -> list[StepResult]:
    """Advance every session by one decision step, batched.

    Args:
        new_frames: per session, its frames since the last step (oldest first, at least one);
            uint8 RGB (H, W, 3) of any size (resized to the model's frame size).
        map_tokens_override: (B, n) BEV tokens to feed the policy instead of generated ones
            (the GT-map upper bound); the map module is then skipped.
        map_sampling: how the map module chooses its tokens, when not as `sampling` (RFT
            samples maps and actions at their own temperatures).
        new_poses: per session, the odometry (x, z, heading_rad) of each new frame, or None
            for that session (or for all): the step then dead-reckons from the actions it
            issued last (mapdream.model.poses).
        reach_override: (B,) probabilities that the goal is within reach, to gate STOP with
            instead of the stop gate's (any model: the oracle gate's upper bound).
    Raises:
        ValueError: mismatched lengths, a session with no new frame, or a malformed frame;
            nothing in any session has changed then.
    """
    if len(sessions) != len(new_frames):
        raise ValueError(f"{len(sessions)} sessions but {len(new_frames)} frame lists")
    if not sessions:
        return []
    t0 = time.perf_counter()
    counts, current, hist = _encode(model, new_frames)
    new_poses = new_poses or [None] * len(sessions)
    if len(new_poses) != len(sessions):
        raise ValueError(f"{len(sessions)} sessions but {len(new_poses)} pose lists")
    if reach_override is not None and (
        reach_override.shape != (len(sessions),)
        or not bool(((reach_override >= 0) & (reach_override <= 1)).all())
    ):
        raise ValueError(
            f"reach_override: expected {len(sessions)} probabilities in [0, 1], got "
            f"{reach_override.tolist()}"
        )
    frame_poses = [
        _frame_poses(s, n, p) for s, n, p in zip(sessions, counts, new_poses, strict=True)
    ]
    device = next(model.parameters()).device
    t_enc = time.perf_counter()
    currents, histories, offset = [], [], 0
    for s, n in zip(sessions, counts, strict=True):
        # previous frames: the session's cache plus all but the newest of this step's frames
        histories.append(s.history + list(hist[offset : offset + n - 1]))
        currents.append(current[offset + n - 1])
        offset += n
    past_poses = [s.poses + p[:-1] for s, p in zip(sessions, frame_poses, strict=True)]
    poses = (past_poses, [p[-1] for p in frame_poses])
    ctx = _context(model, sessions, currents, histories, poses)
    map_lp, cached = None, {}
    dreams = model.config.map_samples if map_tokens_override is None else 1  # K maps each
    if map_tokens_override is not None:
        map_tokens = map_tokens_override.to(device)
    elif model.config.use_map or return_bev:
        kv, cached["map"] = _instruction_kv(model.map_module, "map", sessions)
        extra = {} if kv is None else {"instruction_kv": kv}
        extra.update(_decode_step(model, model.map_module))
        if dreams == 1:
            generated = model.map_module.generate(ctx, map_sampling or sampling, generator, **extra)
        else:
            shape = (dreams, model.config.bev.n_tokens, model.config.bev.codebook_size)
            noise = torch.cat([_dream_noise(s, shape) for s in sessions]).to(device)
            dream = SamplingConfig(greedy=False, temperature=model.config.map_temperature)
            generated = model.map_module.generate(ctx, dream, gumbel=noise, samples=dreams, **extra)
        map_tokens, map_lp = generated.tokens, generated.logprobs
    else:
        map_tokens = None
    t_map = time.perf_counter()
    codes = model.bev_tokenizer.embed_codes(map_tokens) if model.config.use_map else None
    reach, bias = _stop_gate(model, sessions, ctx, cached, reach_override)
    kv, cached["policy"] = _instruction_kv(model.policy, "policy", sessions)
    extra = {} if kv is None else {"instruction_kv": kv}
    if codes is not None and dreams > 1:
        extra["group"] = dreams
    extra.update(_decode_step(model, model.policy))
    out = model.policy.generate(ctx, codes, sampling, generator, logit_bias=bias, **extra)
    t_policy = time.perf_counter()
    bev = None
    if return_bev and map_tokens is not None:
        bev = model.bev_tokenizer.decode(map_tokens)
        if dreams > 1:  # the mean of a session's dreams (uncertainty shows as grey)
            bev = bev.float().view(-1, dreams, *bev.shape[1:]).mean(1).round().to(torch.uint8)
        bev = bev.cpu().numpy()
    if map_tokens is not None and dreams > 1:
        map_tokens, map_lp = map_tokens[::dreams], map_lp[::dreams]
    t_bev = time.perf_counter()
    timings = {
        "encode_ms": (t_enc - t0) * 1e3,
        "map_ms": (t_map - t_enc) * 1e3,
        "policy_ms": (t_policy - t_map) * 1e3,
        "bev_decode_ms": (t_bev - t_policy) * 1e3,
        "total_ms": (t_bev - t0) * 1e3,
    }
    # whole batches to numpy once (rows copied: a result must not pin the batch's arrays)
    action_tokens = out.tokens.tolist()
    action_lp = out.logprobs.cpu().numpy()
    bev_tokens = None if map_tokens is None else map_tokens.cpu().numpy()
    map_lp_np = None if map_lp is None else map_lp.cpu().numpy()
    reach_list = None if reach is None else reach.tolist()
    results = []
    for i, tokens in enumerate(action_tokens):
        parsed = model.actions.parse(tokens)
        results.append(
            StepResult(
                bev=None if bev is None else bev[i],
                bev_tokens=None if bev_tokens is None else bev_tokens[i].copy(),
                actions=parsed.actions,
                valid=parsed.valid,
                action_tokens=tokens,
                map_logprobs=None if map_lp_np is None else map_lp_np[i].copy(),
                action_logprobs=action_lp[i].copy(),
                timings_ms=dict(timings),
                goal_reach=None if reach_list is None else reach_list[i],
            )
        )
    # commit: only now do the sessions change; the newest frame joins the history
    offset = 0
    for i, (s, n) in enumerate(zip(sessions, counts, strict=True)):
        s.history = [*histories[i], hist[offset + n - 1]]
        s.poses = [*past_poses[i], frame_poses[i][-1]]
        s.current = currents[i]
        s.current_pose = frame_poses[i][-1]
        s.issued = results[i].actions
        s.frames_seen += n
        s.steps += 1
        offset += n
        for name, entries in cached.items():
            if i in entries:
                s.instruction_kv = {**s.instruction_kv, name: entries[i]}  # forks keep theirs
    return results
