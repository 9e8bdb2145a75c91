"""`mapdream-trainer rft`: Stage 2, GRPO joint fine-tuning of map module and policy.

Paper ("Reinforcement Fine-tuning"): online in the simulator, each step samples groups of
G rollouts from start states of training episodes (`rft_rollouts.sample_group`); every
decision's chunk is scored against the expert's chunk (action reward = longest correct
prefix, format reward = well-formed), advantages are normalized within each group, and one
clipped surrogate whose ratio is the product of the policy's and the map module's ratios
trains both (`grpo.grpo_objective`). The frame encoder and the BEV tokenizer stay frozen:
the rollouts' contexts are stored and replayed with teacher forcing.

Every --checkpoint-every steps (and at the end) the model is written as a verified
checkpoint (temporary directory, hashes in the manifest, rename) and announced to the
--push targets; a validation subset is evaluated every --val-every steps through the
evaluator. The training state is saved with each checkpoint; --resume continues from it
(the rollouts of step s are seeded by (seed, rank, s), so a resumed run repeats the same
episodes). Under torchrun each rank samples its own groups; DDP averages the gradients.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from mapdream.model.config import ModelConfig
from mapdream.model.mapdream_model import MapDreamModel
from mapdream_trainer import train_utils as tu
from mapdream_trainer.evaluate import DEFAULT_CHECKPOINT
from mapdream_trainer.grpo import grpo_objective
from mapdream_trainer.push import Pusher, PushTarget, read_admin_token
from mapdream_trainer.rft_rollouts import (
    RolloutBatch,
    RolloutSettings,
    read_trajectories,
    sample_group,
)

_f = tu.flag


@dataclass(frozen=True)
class RFTConfig:
    """Settings of one RFT job (each field is a --flag; see `mapdream-trainer rft --help`)."""

    init: str = _f(
        str(DEFAULT_CHECKPOINT),
        "the checkpoint to start from: an SPT model (runs/spt/checkpoint, from "
        "scripts/spt_recipe.sh or scripts/restore_spt.sh); the default is the shipped SPT+RFT one",
    )
    out: str = _f("runs/rft", "output: state/, checkpoints/, checkpoint/, metrics.jsonl, plots/")
    seed: int = _f(0, "seed of the episodes, roll-ins and sampling")
    steps: int = _f(2000, "optimizer steps (each: new rollouts, then --updates-per-batch updates)")
    group_size: int = _f(8, "G: rollouts per start state")
    rollout_steps: int = _f(2, "K: decisions per rollout")
    groups_per_step: int = _f(2, "start states per step and rank")
    updates_per_batch: int = _f(2, "gradient updates on each step's rollouts (the clip matters >1)")
    policy_temperature: float = _f(1.0, "sampling temperature of the action tokens")
    map_temperature: float = _f(0.7, "sampling temperature of the BEV tokens")
    lr: float = _f(1e-6, "peak learning rate (the paper's; the compact model: see docs/rft.md)")
    warmup_steps: int = _f(20, "linear LR warm-up steps, then constant")
    weight_decay: float = _f(0.0, "AdamW weight decay")
    grad_clip: float = _f(1.0, "clip the global gradient norm to this")
    clip_eps: float = _f(0.28, "clip epsilon of the ratio")
    kl_coef: float = _f(0.0, "coefficient of the KL to the initial model (0: no reference model)")
    freeze_map: bool = _f(False, "train the policy only (the paper's 'RFT of the policy only')")
    freeze_policy: bool = _f(False, "train the map module only")
    roll_in_beta: float = _f(0.85, "roll-in noisy expert: chance of the expert's action")
    goal_start_frac: float = _f(0.25, "share of start states within 6 steps of the goal")
    stop_radius_m: float = _f(
        0.5, "the reward's expert says STOP within this distance of the goal (its own: 0.5)"
    )
    expert_in_group: float = _f(
        0.0,
        "chance per decision that one rollout of the group follows the expert's chunk "
        "(beyond the paper: puts a rewarded STOP into goal groups; docs/rft.md)",
    )
    accept_stop_within_m: float = _f(
        0.0,
        "score a sampled STOP as right within this distance of the goal, whatever the reward's "
        "expert says (3.0: the success rule; 0: off; beyond the paper, docs/rft.md)",
    )
    progress_coef: float = _f(
        0.0,
        "add this times the chunk's geodesic progress toward the goal (over 3 forward steps' "
        "worth, in [-1, 1]) to the reward (0: off; beyond the paper, docs/rft.md)",
    )
    wrong_stop_penalty: float = _f(
        0.0,
        "subtract this from the reward of a chunk that STOPs farther than the success distance "
        "(3 m) from the goal: else a wrong STOP scores no worse than a wrong turn and better "
        "than a step away, and RFT teaches early stops (0: off; beyond the paper, docs/rft.md)",
    )
    gated_rollouts: bool = _f(
        False,
        "an init with a stop gate: roll out with its veto of STOP, as the model is served "
        "(the update replays each chunk's veto); by default the rollouts are ungated, which "
        "measured better (docs/training.md, 'RFT of the gated model')",
    )
    start_trajectories: str = _f(
        "",
        "an `eval --out` dir of an agent on --split: start states on its own recorded "
        "trajectories instead of the noisy expert's (only its episodes; docs/rft.md)",
    )
    split: str = _f("train", "episodes to train on")
    scenes: int = _f(0, "use only the first N houses of the split (0: all)")
    data_dir: str = _f("", "read SPLIT.json.gz from here when written (else generate)")
    checkpoint_every: int = _f(250, "write, push and keep a checkpoint every N steps")
    keep_checkpoints: int = _f(3, "checkpoints kept in --out/checkpoints (the newest)")
    val_every: int = _f(500, "evaluate a validation subset every N steps (0: never)")
    val_split: str = _f("val_seen", "the validation subset's split")
    val_episodes: int = _f(20, "episodes in the validation subset")
    skip_start_val: bool = _f(False, "do not validate the initial model first")
    push: str = _f("", "comma-separated servers to announce checkpoints to: http://H:P, zenoh[:EP]")
    admin_token: str = _f("", "the servers' admin token (else --admin-token-file, else env)")
    admin_token_file: str = _f("", "a file holding the admin token")
    log_every: int = _f(1, "write a metrics record every N steps")
    device: str = _f("auto", "cpu, cuda or auto")
    threads: int = _f(0, "torch intra-op threads per rank (0: leave torch's default)")
    resume: bool = _f(False, "continue from --out/state (else --out must hold no run)")

    def rollout(self) -> RolloutSettings:
        """The rollout part."""
        return RolloutSettings(
            self.group_size, self.rollout_steps, self.policy_temperature, self.map_temperature,
            self.roll_in_beta, goal_start_frac=self.goal_start_frac,
            stop_radius_m=self.stop_radius_m, expert_in_group=self.expert_in_group,
            accept_stop_within_m=self.accept_stop_within_m, progress_coef=self.progress_coef,
            wrong_stop_penalty=self.wrong_stop_penalty,
        )  # fmt: skip

    def validate(self) -> None:
        """Raise ValueError on settings that cannot run."""
        if self.group_size < 2:
            raise ValueError("--group-size must be >= 2 (advantages are relative to the group)")
        positive = ("steps", "rollout_steps", "groups_per_step", "updates_per_batch")
        for name in (*positive, "checkpoint_every", "keep_checkpoints", "val_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1")
        if not 0 < self.stop_radius_m < 3.0:
            raise ValueError("--stop-radius-m must be in (0, 3) m (3 m: the success radius)")
        if not 0 <= self.accept_stop_within_m <= 3.0:
            raise ValueError("--accept-stop-within-m must be in [0, 3] m (3 m: the success radius)")
        if self.progress_coef < 0:
            raise ValueError("--progress-coef must be >= 0 (it rewards progress toward the goal)")
        if self.wrong_stop_penalty < 0:
            raise ValueError("--wrong-stop-penalty must be >= 0 (it is subtracted)")
        if not 0 <= self.goal_start_frac <= 1:
            raise ValueError("--goal-start-frac must be in [0, 1]")
        if not 0 <= self.expert_in_group <= 1:
            raise ValueError("--expert-in-group must be in [0, 1]")
        if self.lr <= 0 or self.clip_eps <= 0 or self.kl_coef < 0 or self.val_every < 0:
            raise ValueError("need --lr > 0, --clip-eps > 0, --kl-coef >= 0, --val-every >= 0")
        if self.freeze_map and self.freeze_policy:
            raise ValueError("--freeze-map and --freeze-policy together leave nothing to train")


SMOKE = dict(
    steps=6, group_size=4, rollout_steps=2, checkpoint_every=3, val_every=6, val_episodes=1,
    scenes=2, lr=1e-5, warmup_steps=1, threads=1,
)  # fmt: skip


class JointLogprobs(nn.Module):
    """Teacher-forced log-probs of a rollout batch under both modules (what DDP wraps)."""

    def __init__(self, model: MapDreamModel, cfg: RFTConfig) -> None:
        super().__init__()
        self.model, self.cfg = model, cfg

    def forward(self, batch: RolloutBatch) -> tuple[torch.Tensor, torch.Tensor | None]:
        m, cfg = self.model, self.cfg
        map_lp = codes = None
        if batch.map_tokens is not None:
            if not cfg.freeze_map:
                map_lp = m.map_module.logprobs(batch.ctx, batch.map_tokens, cfg.map_temperature)
            with torch.no_grad():
                codes = m.bev_tokenizer.embed_codes(batch.map_tokens)
        if cfg.freeze_policy:
            return batch.action_logp_old, map_lp  # frozen: its ratio is exactly 1
        policy_lp = m.policy.logprobs(
            batch.ctx, codes, batch.action_tokens, cfg.policy_temperature, batch.action_bias
        )
        return policy_lp, map_lp


def _to(batch: RolloutBatch, device: torch.device) -> RolloutBatch:
    if device.type == "cpu":
        return batch
    moved = {
        f.name: getattr(batch, f.name).to(device)
        if isinstance(getattr(batch, f.name), torch.Tensor)
        else getattr(batch, f.name)
        for f in dataclasses.fields(batch)
    }
    ctx = batch.ctx
    moved["ctx"] = type(ctx)(*(getattr(ctx, f.name).to(device) for f in dataclasses.fields(ctx)))
    return RolloutBatch(**moved)


def update(
    loss_fn: nn.Module,
    ref: JointLogprobs | None,
    opt: torch.optim.Optimizer,
    params: list[torch.Tensor],
    batch: RolloutBatch,
    cfg: RFTConfig,
) -> dict[str, float]:
    """--updates-per-batch clipped GRPO steps on one batch; the last update's statistics."""
    ref_lp = (None, None)
    if ref is not None:
        with torch.no_grad():
            ref_lp = ref(batch)
    stats: dict[str, float] = {}
    for _ in range(cfg.updates_per_batch):
        policy_lp, map_lp = loss_fn(batch)
        has_map = map_lp is not None
        loss, stats = grpo_objective(
            policy_lp,
            batch.action_logp_old,
            torch.ones_like(batch.action_logp_old),
            map_lp,
            batch.map_logp_old if has_map else None,
            torch.ones_like(batch.map_logp_old) if has_map else None,
            batch.rewards,
            batch.group_size,
            cfg.clip_eps,
            cfg.kl_coef,
            ref_lp[0],
            ref_lp[1] if has_map else None,
            batch.sample_mask,
        )
        opt.zero_grad(set_to_none=True)
        loss.backward()
        stats["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip))
        opt.step()
    return stats


N_BATCH_STATS = 10


def batch_stats(batch: RolloutBatch) -> torch.Tensor:
    """Sums to all-reduce (`N_BATCH_STATS`): samples, reward, its action and format parts,
    entropies, ended rollouts, STOPs at the goal, the progress part, samples drawn with STOP
    vetoed by the stop gate."""
    v = batch.sample_mask.float()
    vetoed = 0.0
    if batch.action_bias is not None:
        vetoed = float((torch.isinf(batch.action_bias).any(1).float() * v).sum())
    pol_h = -(batch.action_logp_old.mean(1) * v).sum()
    map_h = 0.0 if batch.map_logp_old is None else -(batch.map_logp_old.mean(1) * v).sum()
    return torch.tensor(
        [
            float(v.sum()),
            float((batch.rewards * v).sum()),
            float((batch.action_reward * v).sum()),
            float((batch.format_reward * v).sum()),
            float(pol_h),
            float(map_h),
            batch.rollouts_ended,
            batch.stops_at_goal,
            float((batch.progress_reward * v).sum()),
            vetoed,
        ],
        dtype=torch.float64,
    )


def load_episodes(cfg: RFTConfig) -> list:
    """The training episodes as (episode, ground truth, start trajectory or None): read from
    --data-dir or generated; only those --start-trajectories recorded, if given."""
    from mapdream.sim.splits import get_split
    from mapdream_trainer.data import load_or_generate

    if cfg.start_trajectories:  # before the split is loaded: that can take minutes
        summary = Path(cfg.start_trajectories) / "summary.json"
        recorded = json.loads(summary.read_text()).get("split") if summary.is_file() else None
        if recorded != cfg.split:
            raise ValueError(
                f"--start-trajectories {cfg.start_trajectories}: needs an eval of split "
                f"{cfg.split!r} (its summary.json says {recorded!r})"
            )
    spec = get_split(cfg.split, n_scenes=cfg.scenes or None)
    episodes, gt = load_or_generate(spec, Path(cfg.data_dir) if cfg.data_dir else None)
    if cfg.scenes:  # a written split may hold more houses than asked for
        keep = set(list(dict.fromkeys(e.scene_id for e in episodes))[: cfg.scenes])
        episodes = [e for e in episodes if e.scene_id in keep]
    if not episodes:
        raise ValueError(f"split {cfg.split!r} has no episodes")
    if not cfg.start_trajectories:
        return [(e, gt[e.episode_id], None) for e in episodes]
    trajectories = read_trajectories(cfg.start_trajectories)
    picked = [(e, gt[e.episode_id], trajectories[e.episode_id]) for e in episodes
              if e.episode_id in trajectories]  # fmt: skip
    if not picked:
        raise ValueError(
            f"--start-trajectories {cfg.start_trajectories}: no episode of split {cfg.split!r}"
        )
    return picked


def validate(model: MapDreamModel, checkpoint: Path, cfg: RFTConfig, step: int) -> dict:
    """SR / SPL of the checkpoint on the validation subset (the evaluator, greedy)."""
    from mapdream_trainer.evaluate import EvalConfig, evaluate

    out = Path(cfg.out) / "val" / f"step-{step:05d}"
    ecfg = EvalConfig(  # fresh: a resumed RFT rewrites this step's checkpoint
        split=cfg.val_split, checkpoint=checkpoint, episodes=cfg.val_episodes, out=out, fresh=True
    )
    s = evaluate(ecfg, progress=False)
    keys = ("sr", "spl", "osr", "ne", "ndtw", "steps", "format_valid_rate")
    return {"stage": "val", "step": step, **{k: s[k] for k in keys if k in s}}


@dataclass(frozen=True)
class _Init:
    """What every checkpoint keeps of the init: how it is served, and its name."""

    config: ModelConfig
    version: str


def _write_checkpoint(
    model: MapDreamModel, cfg: RFTConfig, step: int, final: bool, init: _Init
) -> Path:
    """Save the model as it is served: acting on as many dreamed maps, and gated at the same
    threshold, as the init's config says. Its version names the init's, so that an RFT
    model's eval summaries still say what it was made from (its gate, say)."""
    version = f"{init.version}+rft-seed{cfg.seed}-step{step:05d}"
    root = Path(cfg.out)
    path = root / "checkpoint" if final else root / "checkpoints" / f"step-{step:05d}"
    trained = model.config
    _serve_as(model, init.config)
    try:
        model.save(path, version, " ".join(sys.argv))
    finally:
        _serve_as(model, trained)
    MapDreamModel.load(path)  # verify what was written
    kept = sorted((root / "checkpoints").glob("step-*"))
    for old in kept[: max(0, len(kept) - cfg.keep_checkpoints)]:
        shutil.rmtree(old, ignore_errors=True)
    return path


def run_rft(cfg: RFTConfig, progress: bool = True) -> MapDreamModel:
    """The whole job; returns the fine-tuned model."""
    cfg.validate()
    d = tu.setup_distributed(cfg.device)
    try:
        return _run(cfg, d, progress)
    finally:
        tu.teardown_distributed()


def _serve_as(model: MapDreamModel, config: ModelConfig) -> None:
    """Set what RFT changes for its rollouts (the dreamed maps, the gate's threshold) to
    `config`'s."""
    model.set_map_dreams(config.map_samples, config.map_temperature)
    if model.stop_gate is not None:
        model.set_stop_gate_threshold(config.stop_gate_threshold, config.stop_gate_force)


def _run(cfg: RFTConfig, d: tu.Dist, progress: bool) -> MapDreamModel:
    from mapdream.sim.env import MiniWorldSimulator
    from mapdream.sim.simulator import SimConfig

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    state = tu.load_state(out / "state") if cfg.resume else None
    if not cfg.resume and ((out / "state").exists() or (out / "checkpoint").exists()):
        raise FileExistsError(f"{out} holds a run: pass --resume to continue it, or a new --out")
    model = MapDreamModel.load(cfg.init).to(d.device).eval()
    if cfg.freeze_policy and not model.config.use_map:
        raise ValueError("--freeze-policy: this checkpoint has no map module to train")
    if model.config.map_guidance and not cfg.freeze_map:
        # GRPO's ratio needs the sampled maps' log-probs teacher forced: guided ones are not
        raise ValueError(
            f"{cfg.init} decodes maps with guidance {model.config.map_guidance}: RFT can train "
            "its map module only unguided (pass --freeze-map)"
        )
    # GRPO's ratio needs each sampled token's log-probs teacher forced, which do not know
    # several maps: rollouts act on one map a step. A stop gate vetoes STOP in them only
    # with --gated-rollouts (the update then replays each chunk's veto). The checkpoints
    # are written to act as the init did (its gate unchanged)
    init = _Init(model.config, model.version)
    model.set_map_dreams(1)
    if model.stop_gate is not None and not cfg.gated_rollouts:
        model.set_stop_gate_threshold(0.0)
    ref = JointLogprobs(copy.deepcopy(model).requires_grad_(False), cfg) if cfg.kl_coef else None
    model.requires_grad_(False)
    if not cfg.freeze_policy:
        model.policy.requires_grad_(True)
    if not cfg.freeze_map and model.config.use_map:
        model.map_module.requires_grad_(True)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    loss_fn: nn.Module = JointLogprobs(model, cfg)
    if d.world > 1:
        loss_fn = DistributedDataParallel(loss_fn)
    metrics = tu.MetricsLog(out / "metrics.jsonl", d.is_main)
    start = 0
    if state is not None:
        files, scalars = state
        if scalars.get("init") != str(cfg.init) or scalars.get("world") != d.world:
            raise ValueError(f"{out}/state: saved from another --init or world size")
        model.load_state_dict(files["model.safetensors"])
        tu.load_optimizer_tensors(opt, files["optimizer.safetensors"], scalars["optimizer"])
        start = scalars["step"]
    elif d.is_main:
        metrics.write({"stage": "config", "rft": dataclasses.asdict(cfg), "world": d.world})
    metrics.truncate_after("rft", start)
    metrics.truncate_after("val", start)
    episodes = load_episodes(cfg)
    size = model.config.frame.frame_size_px
    sim = MiniWorldSimulator(SimConfig(rgb_size_px=size))
    token = read_admin_token(cfg.admin_token, cfg.admin_token_file or None)
    targets = [PushTarget.parse(t.strip()) for t in cfg.push.split(",") if t.strip()]
    pusher = Pusher(targets if d.is_main else [], token, report=metrics.write)
    if d.is_main and start == 0 and cfg.val_every and not cfg.skip_start_val:
        metrics.write(validate(model, Path(cfg.init), cfg, 0))
    bar = tqdm(
        total=cfg.steps, initial=start, desc="rft", disable=not (progress and d.is_main),
        file=sys.stderr,
    )  # fmt: skip
    acc, t_roll, t_upd = torch.zeros(N_BATCH_STATS, dtype=torch.float64), 0.0, 0.0
    try:
        for step in range(start, cfg.steps):
            t0 = time.perf_counter()
            rng = np.random.default_rng([cfg.seed, d.rank, step])
            gen = torch.Generator().manual_seed(int(rng.integers(1 << 62)))
            groups = []
            for _ in range(cfg.groups_per_step):
                episode, gt, start = episodes[int(rng.integers(len(episodes)))]
                groups.append(sample_group(model, sim, episode, gt, cfg.rollout(), rng, gen, start))
            batch = _to(RolloutBatch.concat(groups), d.device)
            t1 = time.perf_counter()
            lr = tu.cosine_lr(step, cfg.steps, cfg.lr, cfg.warmup_steps, min_frac=1.0)
            for g in opt.param_groups:
                g["lr"] = lr
            stats = update(loss_fn, ref, opt, params, batch, cfg)
            t2 = time.perf_counter()
            acc += batch_stats(batch)
            t_roll, t_upd = t_roll + t1 - t0, t_upd + t2 - t1
            done = step + 1
            if done % cfg.log_every == 0 or done == cfg.steps:
                s = tu.all_reduce_sum(acc.to(d.device)).cpu().tolist()
                n = max(s[0], 1.0)
                rec = {
                    "stage": "rft", "step": done, "lr": lr, "samples": int(s[0]),
                    "reward": s[1] / n, "action_reward": s[2] / n, "format_reward": s[3] / n,
                    "format_valid_rate": s[3] / n, "policy_entropy": s[4] / n,
                    "map_entropy": s[5] / n, "rollouts_ended": int(s[6]),
                    "stops_at_goal": int(s[7]), "progress_reward": s[8] / n,
                    "stop_vetoed_rate": s[9] / n,
                    "rollout_s": t_roll / cfg.log_every,
                    "update_s": t_upd / cfg.log_every, **stats,
                }  # fmt: skip
                metrics.write(rec)
                bar.set_postfix(reward=f"{rec['reward']:.3f}", kl=f"{stats['approx_kl']:.4f}")
                acc, t_roll, t_upd = torch.zeros(N_BATCH_STATS, dtype=torch.float64), 0.0, 0.0
            bar.update(1)
            if done % cfg.checkpoint_every == 0 and done < cfg.steps:
                _save(model, opt, cfg, d, done, pusher, metrics, init, final=False)
        _save(model, opt, cfg, d, cfg.steps, pusher, metrics, init, final=True)
    finally:
        bar.close()
        sim.close()
        pusher.close()
    if d.is_main:
        plot_rft(metrics.read(), out / "plots")
    tu.barrier()
    return model.eval()


def _save(model, opt, cfg: RFTConfig, d: tu.Dist, step: int, pusher, metrics, init: _Init, final):
    """Rank 0: the checkpoint (pushed), the training state, and maybe a validation."""
    if d.is_main:
        path = _write_checkpoint(model, cfg, step, final, init)
        pusher.push(path, model.version)
        opt_tensors, opt_meta = tu.optimizer_tensors(opt)
        scalars = {"step": step, "init": str(cfg.init), "world": d.world, "optimizer": opt_meta}
        files = {"model.safetensors": model.state_dict(), "optimizer.safetensors": opt_tensors}
        tu.save_state(Path(cfg.out) / "state", files, scalars)
        if cfg.val_every and (step % cfg.val_every == 0 or final):
            metrics.write(validate(model, path, cfg, step))
    tu.barrier()


PLOTS = {
    "reward": ("reward", "action_reward", "format_reward", "progress_reward"),
    "ratio": ("clip_frac", "approx_kl"),
    "entropy": ("policy_entropy", "map_entropy"),
    "val": ("sr", "spl"),
}


def plot_rft(records: list[dict], out_dir: Path) -> list[Path]:
    """PNG curves of the training metrics and the validation SR / SPL."""
    paths = []
    for name, keys in PLOTS.items():
        stage = "val" if name == "val" else "rft"
        rows = [r for r in records if r.get("stage") == stage]
        if rows:
            paths.append(tu.plot_curves(rows, keys, out_dir / f"rft_{name}.png", f"RFT {name}"))
    return paths


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The `rft` flags: one per RFTConfig field, plus --smoke."""
    tu.add_config_arguments(p, RFTConfig, skip=("push",))
    p.add_argument(
        "--push", action="append", metavar="TARGET",
        help="announce each checkpoint to this server: http://HOST:PORT, zenoh or "
        "zenoh:tcp/HOST:PORT (repeatable, or comma-separated)",
    )  # fmt: skip
    p.add_argument("--smoke", action="store_true", help=f"a few tiny steps for CI: {SMOKE}")


def config_from_args(args: argparse.Namespace) -> RFTConfig:
    """RFTConfig from parsed flags: defaults, then the smoke settings, then explicit flags."""
    values = tu.config_values(args, RFTConfig, SMOKE if args.smoke else None)
    if args.push:
        values["push"] = ",".join(args.push)
    return RFTConfig(**values)


def run_cli(args: argparse.Namespace) -> int:
    """Entry point of `mapdream-trainer rft`."""
    try:
        cfg = config_from_args(args)
        model = run_rft(cfg)
    except (ValueError, FileNotFoundError, FileExistsError) as err:
        raise SystemExit(f"error: {err}") from None
    print(f"wrote {Path(cfg.out) / 'checkpoint'} ({model.version}); metrics in {cfg.out}")
    return 0
