"""`mapdream-trainer rft`: Stage 2, GRPO joint fine-tuning of map module and policy.

Paper ("Reinforcement Fine-tuning"): online in the simulator, each step samples groups of
G rollouts from start states of training episodes (`rft_rollouts.sample_group`); every
decision's chunk is scored against the expert's chunk (action reward = longest correct
prefix, format reward = well-formed), advantages are normalized within each group, and one
clipped surrogate whose ratio is the product of the policy's and the map module's ratios
trains both (`rft_update.update`, `grpo.grpo_objective`). The frame encoder and the BEV
tokenizer stay frozen: the rollouts' contexts are stored and replayed with teacher forcing.

This module holds the job's settings, its CLI and the loop. Every --checkpoint-every steps
(and at the end) the model is written as a verified checkpoint, announced to the --push
targets and saved with the training state; a validation subset is evaluated every
--val-every steps (`rft_checkpoints`). --resume continues from the state (the rollouts of
step s are seeded by (seed, rank, s), so a resumed run repeats the same episodes). Under
torchrun each rank samples its own groups; DDP averages the gradients.

Either backbone trains (the checkpoint's config.json says which; `registry.load_model`):
the compact model, or the janus one (a Janus-Pro map module and an NVILA-style policy
answering in text; docs/backbones.md, "RFT on the janus backbone"), through the same
rollouts, update and checkpoints (`mapdream.model.interfaces.RFTModel`). --precision bf16
(the janus backbone's only) runs the rollouts' steps and the update's forward passes under
bf16 autocast on float32 weights and optimizer state.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from mapdream.backbones.registry import JANUS, backbone_of, load_model
from mapdream.model.interfaces import RFTModel
from mapdream.runtime import RFT_DEFAULT_RUNTIME, check_runtime, select_runtime
from mapdream_trainer import train_utils as tu
from mapdream_trainer.evaluate import DEFAULT_CHECKPOINT
from mapdream_trainer.push import Pusher, PushTarget, read_admin_token
from mapdream_trainer.rft_checkpoints import InitServing, save_checkpoint, validate
from mapdream_trainer.rft_rollouts import RolloutBatch, RolloutSettings, sample_group
from mapdream_trainer.rft_update import (
    BATCH_STATS,
    JointLogprobs,
    batch_stats,
    step_record,
    to_device,
    update,
)

_f = tu.flag


@dataclass(frozen=True)
class RFTConfig:
    """Settings of one RFT job (see `mapdream-trainer rft --help`). Every field is a --flag
    but those of `NOT_FLAGS`: the paper's optimizer and batch settings, kept at their
    defaults by the recipe, which a Python caller may still set."""

    init: str = _f(
        str(DEFAULT_CHECKPOINT),
        "the checkpoint to start from: an SPT model (runs/spt/checkpoint, from "
        "scripts/spt_recipe.sh or scripts/restore_spt.sh), compact or janus (init-backbone, "
        "convert-official); the default is the shipped SPT+RFT one",
    )
    out: str = _f("runs/rft", "output: state/, checkpoints/, checkpoint/, metrics.jsonl, plots/")
    seed: int = _f(0, "seed of the episodes, roll-ins and sampling")
    steps: int = _f(2000, "optimizer steps (each: new rollouts, then 2 clipped updates)")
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
    progress_coef: float = _f(
        0.0,
        "add this times the chunk's geodesic progress toward the goal (over 3 forward steps' "
        "worth, in [-1, 1]) to the reward (0: off; beyond the paper, docs/rft.md)",
    )
    split: str = _f("train", "episodes to train on")
    scenes: int = _f(0, "use only the first N houses of the split (0: all)")
    data_dir: str = _f("", "read SPLIT.json.gz from here when written (else generate)")
    checkpoint_every: int = _f(250, "write, push and keep a checkpoint every N steps")
    keep_checkpoints: int = _f(3, "checkpoints kept in --out/checkpoints (the newest)")
    val_every: int = _f(500, "evaluate a validation subset every N steps, and the init (0: never)")
    val_split: str = _f("val_seen", "the validation subset's split")
    val_episodes: int = _f(20, "episodes in the validation subset")
    push: str = _f("", "comma-separated servers to announce checkpoints to: http://H:P, zenoh[:EP]")
    admin_token_file: str = _f(
        "", "a file holding the servers' admin token (else $MAPDREAM_ADMIN_TOKEN)"
    )
    log_every: int = _f(1, "write a metrics record every N steps")
    device: str = _f("auto", "cpu, cuda or auto")
    precision: str = _f(
        "fp32", "fp32, or bf16: the rollouts' steps and the update's teacher-forced log-probs"
        " under torch.autocast(--device's type, bfloat16); the weights, gradients and AdamW"
        " state float32, GRPO's log-probs float32 (of the autocast logits), the checkpoints"
        " float32; a janus --init only (docs/backbones.md, GPU recipe)",
    )  # fmt: skip
    runtime: str = _f(
        RFT_DEFAULT_RUNTIME, "where the rollouts decode their tokens: torch, ort (ONNX Runtime: the"
        " compact model on the CPU, its decode-step graphs built again after every update) or"
        " auto (docs/runtime.md); the update's teacher-forced log-probs are eager torch's",
    )  # fmt: skip
    threads: int = _f(0, "torch intra-op threads per rank (0: torch's default, $OMP_NUM_THREADS)")
    resume: bool = _f(False, "continue from --out/state (else --out must hold no run)")

    def rollout(self) -> RolloutSettings:
        """The rollout part."""
        return RolloutSettings(
            self.group_size, self.rollout_steps, self.policy_temperature, self.map_temperature,
            self.roll_in_beta, goal_start_frac=self.goal_start_frac,
            stop_radius_m=self.stop_radius_m, expert_in_group=self.expert_in_group,
            progress_coef=self.progress_coef,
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
        if self.progress_coef < 0:
            raise ValueError("--progress-coef must be >= 0 (it rewards progress toward the goal)")
        if not 0 <= self.goal_start_frac <= 1:
            raise ValueError("--goal-start-frac must be in [0, 1]")
        if not 0 <= self.expert_in_group <= 1:
            raise ValueError("--expert-in-group must be in [0, 1]")
        if self.lr <= 0 or self.clip_eps <= 0 or self.kl_coef < 0 or self.val_every < 0:
            raise ValueError("need --lr > 0, --clip-eps > 0, --kl-coef >= 0, --val-every >= 0")
        tu.check_precision(self.precision)
        check_runtime(self.runtime)  # an unknown name, or ort without its extra
        if self.freeze_map and self.freeze_policy:
            raise ValueError("--freeze-map and --freeze-policy together leave nothing to train")


# the paper's settings the recipe keeps, and run details: fields without a --flag
NOT_FLAGS = (
    "groups_per_step", "updates_per_batch", "warmup_steps", "weight_decay", "grad_clip",
    "roll_in_beta", "keep_checkpoints", "log_every", "threads",
)  # fmt: skip

SMOKE = dict(
    steps=6, group_size=4, rollout_steps=2, checkpoint_every=3, val_every=6, val_episodes=1,
    scenes=2, lr=1e-5, warmup_steps=1, threads=1,
)  # fmt: skip


def load_episodes(cfg: RFTConfig) -> list:
    """The training episodes as (episode, ground truth): read from --data-dir or generated."""
    from mapdream.sim.splits import get_split
    from mapdream_trainer.data import load_or_generate

    spec = get_split(cfg.split, n_scenes=cfg.scenes or None)
    episodes, gt = load_or_generate(spec, Path(cfg.data_dir) if cfg.data_dir else None)
    if cfg.scenes:  # a written split may hold more houses than asked for
        keep = set(list(dict.fromkeys(e.scene_id for e in episodes))[: cfg.scenes])
        episodes = [e for e in episodes if e.scene_id in keep]
    if not episodes:
        raise ValueError(f"split {cfg.split!r} has no episodes")
    return [(e, gt[e.episode_id]) for e in episodes]


def run_rft(cfg: RFTConfig, progress: bool = True) -> RFTModel:
    """The whole job; returns the fine-tuned model."""
    cfg.validate()
    d = tu.setup_distributed(cfg.device)
    try:
        return _run(cfg, d, progress)
    finally:
        tu.teardown_distributed()


def _trainable(model: RFTModel, cfg: RFTConfig) -> InitServing:
    """Check that RFT can train `model`, set it up for the rollouts and mark what trains;
    what the checkpoints keep of the init."""
    if cfg.freeze_policy and not model.config.use_map:
        raise ValueError("--freeze-policy: this checkpoint has no map module to train")
    if model.config.map_guidance and not cfg.freeze_map:
        # GRPO's ratio needs the sampled maps' log-probs teacher forced: guided ones are not
        raise ValueError(
            f"{cfg.init} decodes maps with guidance {model.config.map_guidance}: RFT can train "
            "its map module only unguided (pass --freeze-map)"
        )
    # GRPO's ratio needs each sampled token's log-probs teacher forced, which do not know
    # several maps or a stop gate's veto: rollouts act on one map a step, ungated. The
    # checkpoints are written to act as the init did (its gate unchanged)
    init = InitServing(model.config, model.version)
    if model.config.map_samples != 1:  # (a janus model always acts on one map)
        model.set_map_dreams(1)
    if model.stop_gate is not None:
        model.set_stop_gate_threshold(0.0)
    return init


def _run(cfg: RFTConfig, d: tu.Dist, progress: bool) -> RFTModel:
    from mapdream.sim.env import MiniWorldSimulator
    from mapdream.sim.simulator import SimConfig

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    state = tu.load_state(out / "state") if cfg.resume else None
    if not cfg.resume and ((out / "state").exists() or (out / "checkpoint").exists()):
        raise FileExistsError(f"{out} holds a run: pass --resume to continue it, or a new --out")
    if cfg.precision != "fp32" and backbone_of(cfg.init) != JANUS:
        # the compact modules' sampled log-probs come out bfloat16 under autocast
        raise ValueError(
            f"--precision {cfg.precision} runs the janus backbone only: {cfg.init} is a compact "
            "checkpoint, whose RFT runs in fp32"
        )
    model = load_model(cfg.init, limits=tu.checkpoint_limits()).to(d.device).eval()
    init = _trainable(model, cfg)
    select_runtime(model, cfg.runtime)  # the rollouts' steps decode there (a copy: its own)
    ref = JointLogprobs(copy.deepcopy(model).requires_grad_(False), cfg) if cfg.kl_coef else None
    model.requires_grad_(False)
    trained = model.rft_modules()  # what encodes frames and the BEV codec stay frozen
    if not cfg.freeze_policy:
        for module in trained["policy"]:
            module.requires_grad_(True)
    if not cfg.freeze_map and model.config.use_map:
        for module in trained["map_module"]:
            module.requires_grad_(True)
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
    token = read_admin_token(None, cfg.admin_token_file or None)
    targets = [PushTarget.parse(t.strip()) for t in cfg.push.split(",") if t.strip()]
    pusher = Pusher(targets if d.is_main else [], token, report=metrics.write)
    if d.is_main and start == 0 and cfg.val_every:
        metrics.write(validate(model, Path(cfg.init), cfg, 0))
    bar = tqdm(
        total=cfg.steps, initial=start, desc="rft", disable=not (progress and d.is_main),
        file=sys.stderr,
    )  # fmt: skip
    acc, t_roll, t_upd = torch.zeros(len(BATCH_STATS), dtype=torch.float64), 0.0, 0.0
    try:
        for step in range(start, cfg.steps):
            t0 = time.perf_counter()
            rng = np.random.default_rng([cfg.seed, d.rank, step])
            # on the model's device: sampling draws where the logits are (CUDA needs its own)
            gen = torch.Generator(d.device).manual_seed(int(rng.integers(1 << 62)))
            groups = []
            for _ in range(cfg.groups_per_step):
                episode, gt = episodes[int(rng.integers(len(episodes)))]
                with tu.autocast(cfg.precision, d.device):
                    group = sample_group(model, sim, episode, gt, cfg.rollout(), rng, gen)
                groups.append(group)
            batch = to_device(RolloutBatch.concat(groups), d.device)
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
                sums = tu.all_reduce_sum(acc.to(d.device)).cpu().tolist()
                rec = {
                    "stage": "rft", "step": done, "lr": lr, **step_record(sums),
                    "rollout_s": t_roll / cfg.log_every, "update_s": t_upd / cfg.log_every,
                    **stats, **tu.peak_memory(d.device),
                }  # fmt: skip
                metrics.write(rec)
                bar.set_postfix(reward=f"{rec['reward']:.3f}", kl=f"{stats['approx_kl']:.4f}")
                acc, t_roll, t_upd = torch.zeros(len(BATCH_STATS), dtype=torch.float64), 0.0, 0.0
            bar.update(1)
            if done % cfg.checkpoint_every == 0 and done < cfg.steps:
                save_checkpoint(model, opt, cfg, d, done, pusher, metrics, init, final=False)
        save_checkpoint(model, opt, cfg, d, cfg.steps, pusher, metrics, init, final=True)
    finally:
        bar.close()
        sim.close()
        pusher.close()
    if d.is_main:
        plot_rft(metrics.read(), out / "plots")
    tu.barrier()
    return model.eval()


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
    """The `rft` flags: one per RFTConfig field but `NOT_FLAGS`, plus --smoke."""
    tu.add_config_arguments(p, RFTConfig, skip=("push", *NOT_FLAGS))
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
