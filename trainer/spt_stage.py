"""One SPT stage's training loop (`run_stage`), the caches it reads (every sample's GT
codes, the policy stage's generated maps) and the resumable training state it writes."""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from mapdream.model.frame_pretrain import FrameTargetHeads
from mapdream.model.mapdream_model import MapDreamModel
from mapdream_trainer import train_utils as tu
from mapdream_trainer.goal_head import GoalHead
from mapdream_trainer.sample_table import (
    Part,
    SampleTable,
    TrunkFeatures,
    load_or_compute_parts,
)
from mapdream_trainer.spt_config import STAGES, SPTConfig
from mapdream_trainer.spt_losses import StageLoss

GT_TOKENS = "gt_tokens"  # a file per collected directory (`sample_table.Part`)
HEADS_FILE = "stage_heads.safetensors"  # a stage's training-aid heads, in the resumable state
GOAL_HEAD_FILE = "goal_head.safetensors"  # the map stage's goal head, kept for the probe


@torch.no_grad()
def gt_tokens(model: MapDreamModel, table: SampleTable, cfg: SPTConfig, d: tu.Dist) -> torch.Tensor:
    """Every sample's GT-map codes under the frozen tokenizer, (N, n): each collected
    directory's cached in --out (or read from --init-from) under a digest of the tokenizer
    and its samples, so a run that adds samples or changes the tokenizer computes only
    what is new."""

    def encode(part: Part) -> torch.Tensor:
        bev, codes = table.bev_rows(part.rows), []
        bar = tqdm(total=len(bev), desc="GT tokens", disable=not d.is_main, file=sys.stderr)
        for start in range(0, len(bev), 512):
            codes.append(model.bev_tokenizer.encode(bev[start : start + 512].to(d.device)).cpu())
            bar.update(len(codes[-1]))
        bar.close()
        return torch.cat(codes)

    parts = table.parts()
    dirs = [cfg.out, cfg.init_from]
    tokens = load_or_compute_parts(GT_TOKENS, model.bev_tokenizer, parts, dirs, encode, d.is_main)
    tu.barrier()
    return tokens


@torch.no_grad()
def generated_maps(
    model: MapDreamModel,
    cfg: SPTConfig,
    d: tu.Dist,
    metrics,
    table: SampleTable,
    features: TrunkFeatures,
    targets: torch.Tensor,
    steps: int,
) -> torch.Tensor:
    """The map of every sample the policy stage's `steps` will draw on this rank, generated
    once (greedy) and cached on disk: (samples, n) codes, -1 where never drawn. Drawing is
    seeded per step, so the rows are known in advance (about a third of 100K samples for
    2000 steps of 32), and a resumed run finds them all cached."""
    cache = Path(cfg.out) / "map_cache"
    mine = cache / f"rank{d.rank}of{d.world}.safetensors"
    counts, t0 = torch.zeros(3, dtype=torch.float64), time.perf_counter()
    if not mine.is_file():
        model.eval()
        stage = STAGES.index("policy")
        draws = [table.draw(cfg.batch_size, cfg.seed, stage, s, d.rank) for s in range(steps)]
        rows = torch.unique(torch.cat(draws)) if draws else torch.zeros(0, dtype=torch.long)
        tokens = []
        bar = tqdm(total=len(rows), desc="map cache", disable=not d.is_main, file=sys.stderr)
        for idx in rows.split(cfg.map_cache_batch_size):
            out = model.map_module.generate(features.context(model, table, idx, d.device)).tokens
            counts[0] += (out.cpu() == targets[idx]).sum().item()
            counts[1:] += torch.tensor([out.numel(), out.shape[0]])
            tokens.append(out.cpu())
            bar.update(len(idx))
        bar.close()
        cache.mkdir(parents=True, exist_ok=True)
        tmp = cache / f".{mine.name}.tmp"
        save_file({"rows": rows, "tokens": torch.cat(tokens)}, tmp)
        os.replace(tmp, mine)
    stats = tu.all_reduce_sum(counts.to(d.device)).cpu()
    if stats[2]:
        metrics.write({
            "stage": "map_cache", "samples": int(stats[2]), "seconds": time.perf_counter() - t0,
            "token_accuracy_vs_gt": float(stats[0] / stats[1]),
        })  # fmt: skip
    tu.barrier()
    maps = torch.full((len(table), model.config.bev.n_tokens), -1, dtype=torch.long)
    for path in sorted(cache.glob(f"rank*of{d.world}.safetensors")):
        t = load_file(path)
        maps[t["rows"]] = t["tokens"]
    return maps


TRAINABLE = {
    "tokenizer": ["bev_tokenizer"],
    "frame": ["frame_encoder.stages"],  # the trunk (and the target heads)
    "map": ["frame_encoder.current", "frame_encoder.history", "map_module"],
    "policy": ["policy"],
}


@dataclass
class Data:
    """What the stages read: the sample table, then what frozen parts make of it."""

    table: SampleTable
    features: TrunkFeatures | None = None
    gt_tokens: torch.Tensor | None = None


def run_stage(
    stage: str,
    model: MapDreamModel,
    cfg: SPTConfig,
    d: tu.Dist,
    metrics: tu.MetricsLog,
    state: tuple[dict, dict] | None,
    done: list[str],
    budget: int,
    data: Data,
) -> tuple[bool, int]:
    """Train one stage to its end or for `budget` steps: (stage ended, steps done)."""
    i = STAGES.index(stage)
    model.requires_grad_(False).eval()
    modules = [model.get_submodule(name) for name in TRAINABLE[stage]]
    heads = None
    if stage == "frame":
        heads = FrameTargetHeads.for_encoder(model.frame_encoder).to(d.device)
    if stage == "map" and cfg.goal_loss_weight > 0:
        heads = GoalHead(model.config.map_module.d_model).to(d.device)
    if heads is not None:
        if state is not None and state[1]["stage"] == stage and HEADS_FILE in state[0]:
            heads.load_state_dict(state[0][HEADS_FILE])
        modules.append(heads)
    for m in modules:
        m.requires_grad_(True).train()
    params = [p for m in modules for p in m.parameters()]
    maps = None
    if stage in ("map", "policy"):
        if data.features is None:
            dirs = [cfg.out, cfg.init_from]
            data.features = TrunkFeatures.load_or_compute(
                model.frame_encoder, data.table, dirs, d.device
            )
        if data.gt_tokens is None and (stage == "map" or cfg.variant != "no-map"):
            data.gt_tokens = gt_tokens(model, data.table, cfg, d)
    total = getattr(cfg, f"{stage}_steps")
    if stage == "policy" and cfg.variant == "map" and cfg.policy_gt_share < 1:
        maps = generated_maps(
            model, cfg, d, metrics, data.table, data.features, data.gt_tokens, total
        )
        for m in modules:
            m.train()
    base_lr, warmup = getattr(cfg, f"{stage}_lr"), min(cfg.warmup_steps, max(1, total // 5))
    opt = torch.optim.AdamW(params, lr=base_lr, weight_decay=cfg.weight_decay)
    stage_loss = StageLoss(
        model, stage, cfg, data.table, data.features, maps, data.gt_tokens, heads
    )
    loss_fn: nn.Module = stage_loss
    if d.world > 1:
        # unused: the history-token head when a batch has no O_t; map inputs of no-map
        unused = stage == "map" or cfg.variant == "no-map"
        loss_fn = DistributedDataParallel(
            loss_fn, find_unused_parameters=unused, forward_sync_buffers=stage == "tokenizer"
        )
    step = 0
    torch.manual_seed(cfg.seed * 1000 + i * 100 + d.rank)
    if state is not None and state[1]["stage"] == stage:
        files, scalars = state
        tu.load_optimizer_tensors(opt, files["optimizer.safetensors"], scalars["optimizer"])
        step = scalars["step"]
        torch.set_rng_state(files["rng.safetensors"]["torch"][d.rank])
    metrics.truncate_after(stage, step)
    bar = tqdm(total=total, initial=step, desc=stage, disable=not d.is_main, file=sys.stderr)
    done_here, acc, t0 = 0, torch.zeros(3, dtype=torch.float64), time.perf_counter()
    parts: dict[str, float] = {}
    while step < total and done_here < budget:
        start = cfg.map_start_share if stage == "map" else 0.0
        idx = data.table.draw(cfg.batch_size, cfg.seed, i, step, d.rank, start)
        lr = tu.cosine_lr(step, total, base_lr, warmup, cfg.min_lr_frac)
        for g in opt.param_groups:
            g["lr"] = lr
        loss = loss_fn(idx)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()
        step, done_here = step + 1, done_here + 1
        dagger = sum(data.table.kinds[int(data.table.rollout[j])] == "dagger" for j in idx)
        acc += torch.tensor([loss.item() * len(idx), len(idx), dagger], dtype=torch.float64)
        for k, v in stage_loss.parts.items():
            parts[k] = parts.get(k, 0.0) + v
        if step % cfg.log_every == 0 or step == total:
            s = tu.all_reduce_sum(acc.to(d.device)).cpu()
            sps = float(s[1]) / (time.perf_counter() - t0)
            rec = {"stage": stage, "step": step, "loss": float(s[0] / s[1]), "lr": lr}
            rec |= {"samples_per_s": sps, "dagger_frac": float(s[2] / s[1])}
            batches = float(s[1]) / (cfg.batch_size * d.world)
            rec |= {k: v / batches for k, v in parts.items()}
            metrics.write(rec)
            bar.set_postfix(loss=f"{rec['loss']:.4f}", samples_s=f"{sps:.1f}")
            acc, t0, parts = torch.zeros(3, dtype=torch.float64), time.perf_counter(), {}
        bar.update(1)
        if step % cfg.checkpoint_every == 0 or step == total or done_here == budget:
            if step == total:
                for m in modules:
                    tu.broadcast_module(m)  # VQ buffers follow rank 0
            finished = [*done, stage] if step == total else done
            extra = {HEADS_FILE: heads.state_dict()} if heads is not None else {}
            save_training(model, cfg, d, opt, finished, (stage, step), extra)
            if step == total and stage == "map" and heads is not None and d.is_main:
                save_file(heads.state_dict(), Path(cfg.out) / GOAL_HEAD_FILE)  # for the probe
    bar.close()
    return step >= total, done_here


def save_training(
    model: MapDreamModel,
    cfg: SPTConfig,
    d: tu.Dist,
    opt: torch.optim.Optimizer,
    done: list[str],
    where: tuple[str, int],
    extra: dict[str, dict[str, torch.Tensor]] | None = None,
) -> None:
    """Rank 0 writes the resumable state (step, RNG states of every rank)."""
    stage, step = where
    rng = tu.all_gather_tensor(torch.get_rng_state().to(d.device)).cpu()
    if d.is_main:
        opt_tensors, opt_meta = tu.optimizer_tensors(opt)
        scalars = {
            "stage": stage, "step": step, "done": done, "world": d.world,
            "optimizer": opt_meta, "model_config": model.config.to_dict(),
        }  # fmt: skip
        files = {
            "model.safetensors": model.state_dict(),
            "optimizer.safetensors": opt_tensors,
            "rng.safetensors": {"torch": rng},
            **(extra or {}),
        }
        tu.save_state(Path(cfg.out) / "state", files, scalars)
    tu.barrier()
