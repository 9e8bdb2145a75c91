"""`mapdream-trainer spt`: Stage 1, supervised pre-training (paper, "Supervised Pre-training").

Three stages, each a plain loop (AdamW, warm-up + cosine LR, grad clipping), run in order:
1. tokenizer: the BEV VQ tokenizer on the samples' GT BEV maps (`BEVTokenizer.loss`);
2. map: frame encoder + map module, L_Map = cross-entropy over the frozen tokenizer's codes of
   the GT BEV map, conditioned on (I, O_t, o_t) laid out as the served step does
   (`pipeline.pack_history`);
3. policy: the map of every training sample is generated once (greedy) by the trained map
   module and cached; the policy learns L_Action = cross-entropy over the expert's 3 actions +
   <END> given those imperfect maps ("the generated BEV maps are then used to condition the VLN
   policy"), frame encoder and map module frozen, on oracle and DAgger samples as collected.
   Variants: --no-map (ModelConfig.use_map=False) and --gt-maps (GT-map tokens: upper bound).
Under torchrun each rank streams its share of shards (DDP, gloo on CPU); rank 0 logs and saves.
Training state is saved every --checkpoint-every steps and at each stage's end; --resume
continues from it (step, data position, RNG). The result is a verified checkpoint directory.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader
from tqdm import tqdm

from mapdream.data.samples import SampleShards, StepSampleDataset
from mapdream.model.config import (
    BEVTokenizerConfig,
    FrameEncoderConfig,
    ModelConfig,
    TransformerConfig,
)
from mapdream.model.context import StepContext
from mapdream.model.frame_encoder import resize_frames
from mapdream.model.mapdream_model import MapDreamModel, build_model
from mapdream.model.text_tokenizer import TextTokenizer, train_default_tokenizer
from mapdream.pipeline import pack_history
from mapdream_trainer import train_utils as tu

_f = tu.flag  # a config field with its --help text
STAGES = ("tokenizer", "map", "policy")
VARIANTS = ("map", "no-map", "gt-maps")


@dataclass(frozen=True)
class SPTConfig:
    """Settings of one SPT job (each field is a --flag; see `mapdream-trainer spt --help`)."""

    data: str = _f(
        "data/samples", "directory of collected samples (manifest.json + shards); several: a,b"
    )
    out: str = _f("runs/spt", "output: state/, metrics.jsonl, plots/, checkpoint/")
    seed: int = _f(0, "seed of initialization, data order and every RNG")
    variant: str = _f("map", "policy input: map (generated maps), no-map, gt-maps")
    batch_size: int = _f(32, "samples per optimizer step per rank")
    map_cache_batch_size: int = _f(256, "samples per forward pass when caching generated maps")
    tokenizer_epochs: float = _f(1.0, "passes over the samples in the tokenizer stage")
    map_epochs: float = _f(1.0, "passes in the map stage (the paper: one epoch)")
    policy_epochs: float = _f(2.0, "passes in the policy stage")
    tokenizer_steps: int = _f(1500, "optimizer steps of the tokenizer stage (0: from epochs)")
    map_steps: int = _f(2000, "optimizer steps of the map stage (0: from epochs)")
    policy_steps: int = _f(3000, "optimizer steps of the policy stage (0: from epochs)")
    tokenizer_lr: float = _f(1e-3, "peak LR of the tokenizer stage")
    map_lr: float = _f(3e-4, "peak LR of the map stage (paper 1e-4 for pretrained Janus-Pro)")
    policy_lr: float = _f(3e-4, "peak LR of the policy stage (paper 1e-5 for pretrained NVILA)")
    warmup_steps: int = _f(100, "linear LR warm-up steps (at most a fifth of a stage)")
    min_lr_frac: float = _f(0.1, "the cosine decays to this fraction of the peak LR")
    weight_decay: float = _f(0.01, "AdamW weight decay")
    grad_clip: float = _f(1.0, "clip the global gradient norm to this")
    checkpoint_every: int = _f(500, "save the training state every N steps (and at stage end)")
    log_every: int = _f(10, "write a metrics record every N steps")
    num_workers: int = _f(1, "DataLoader workers per rank (PNG decoding)")
    shuffle_buffer: int = _f(2048, "samples in the streaming shuffle buffer")
    text_tokenizer: str = _f("default", "default (train split text), samples, or a directory")
    text_vocab_size: int = _f(2048, "BPE vocabulary size when the tokenizer is trained here")
    map_channels: str = _f(
        "occupancy,distance,landmark", "BEV channels the map carries (the channel ablation)"
    )
    tiny_model: bool = _f(False, "a tiny model (d32 x 2 layers, 4 history frames, 64 codes)")
    device: str = _f("auto", "cpu, cuda or auto")
    threads: int = _f(0, "torch intra-op threads per rank (0: leave torch's default)")
    stop_after_steps: int = _f(0, "save and stop after N steps in this run (0: run to the end)")
    resume: bool = _f(False, "continue from --out/state (else --out must hold no state)")
    init_from: str = _f(
        "", "a run directory whose tokenizer and map stages are done: train only the policy"
        " from its state (how the no-map and GT-map variants share one frame encoder and map"
        " module)",
    )  # fmt: skip


SMOKE = dict(
    batch_size=8, tokenizer_steps=40, map_steps=40, policy_steps=40, warmup_steps=5,
    checkpoint_every=20, log_every=1, num_workers=0, shuffle_buffer=256, text_tokenizer="samples",
    text_vocab_size=400, tiny_model=True, tokenizer_lr=3e-3, map_lr=2e-3, policy_lr=2e-3, threads=1,
)  # fmt: skip


def model_config(cfg: SPTConfig, frame_px: int, bev_px: int) -> ModelConfig:
    """The model to train: the compact default (or tiny), at the samples' frame and BEV size."""
    mc = ModelConfig()
    if cfg.tiny_model:
        tc = TransformerConfig(d_model=32, n_layers=2, n_heads=2, max_len=160)
        bev = BEVTokenizerConfig(
            codebook_size=64, code_dim=8, channels=(8, 8, 16, 16), vq_warmup_steps=4,
            restart_after=20,
        )  # fmt: skip
        frame = FrameEncoderConfig(channels=(8, 8, 16, 16), current_grid=2)
        mc = ModelConfig(frame, bev, tc, tc, history_frames=4, instruction_max_tokens=24)
    frame = dataclasses.replace(mc.frame, frame_size_px=frame_px)
    bev = dataclasses.replace(mc.bev, bev_size_px=bev_px)
    channels = tuple(c.strip() for c in cfg.map_channels.split(",") if c.strip())
    use_map = cfg.variant != "no-map"
    return dataclasses.replace(mc, frame=frame, bev=bev, use_map=use_map, bev_channels=channels)


def _context(
    model: MapDreamModel, batch: dict, current: torch.Tensor, past: list, device: torch.device
) -> StepContext:
    """StepContext from current-frame tokens (B, Gc^2, C) and each sample's history tokens."""
    cfg = model.config
    history, history_mask = pack_history(
        past, cfg.history_frames, cfg.frame.history_grid**2, current.shape[-1], device
    )
    ids, mask = model.tokenizer.encode_batch(batch["instruction"], cfg.instruction_max_tokens)
    return StepContext(ids.to(device), mask.to(device), history, history_mask, current)


def step_context(
    model: MapDreamModel, batch: dict, device: torch.device, history_grad: bool = True
) -> StepContext:
    """The StepContext of a batch of samples, laid out exactly as `pipeline.step` builds it.

    history_grad=False runs the CNN trunk of the history frames without autograd (their
    token head still learns): 8 of a sample's 9 frames are history, so this cuts the map
    stage's time 1.6x, and the trunk still learns through the current frame.
    """
    cfg, enc = model.config, model.frame_encoder
    frames, hist, hmask = batch["frame"], batch["history"], batch["history_mask"]
    b = frames.shape[0]
    flat = torch.cat([frames, hist[hmask]])  # current frames, then every valid history frame
    if flat.shape[1] != cfg.frame.frame_size_px:
        flat = torch.from_numpy(resize_frames(flat.numpy(), cfg.frame.frame_size_px))
    flat = flat.to(device)
    if history_grad or flat.shape[0] == b:
        current, past = enc(flat)  # (F, Gc^2, C), (F, Gh^2, C)
        current, past = current[:b], past[b:]
    else:
        current = enc(flat[:b])[0]
        with torch.no_grad():
            feat = enc.trunk(flat[b:])
        past = enc.history(feat)
    rows = past.split(hmask.sum(1).tolist())  # per sample: its previous frames, in order
    return _context(model, batch, current, [list(r) for r in rows], device)


class FrameFeatures:
    """Tokens of every collected frame under the frozen frame encoder, looked up by sample.

    Why: after the map stage the frame encoder no longer changes, and a frame appears in up
    to 9 samples (as o_t and in O_t of later steps); encoding each once makes the map cache
    and the policy stage run at the transformers' speed.
    """

    FILE = "frame_features.safetensors"

    def __init__(self, rows: torch.Tensor, current: torch.Tensor, history: torch.Tensor) -> None:
        self.rows, self.current, self.history = rows, current, history

    @classmethod
    def load_or_compute(cls, model: MapDreamModel, cfg: SPTConfig, d: tu.Dist) -> FrameFeatures:
        """From --out (or --init-from) when made by this frame encoder on these samples."""
        key = _features_key(model, cfg)
        for where in filter(None, (cfg.out, cfg.init_from)):
            path = Path(where) / cls.FILE
            if path.is_file():
                with safe_open(str(path), "pt") as f:
                    if (f.metadata() or {}).get("key") == key:
                        return cls(*(f.get_tensor(k) for k in ("rows", "current", "history")))
        features = cls.compute(model, cfg, d)
        if d.is_main:
            tmp = Path(cfg.out) / f".{cls.FILE}.tmp"
            tensors = {"rows": features.rows, "current": features.current}
            save_file({**tensors, "history": features.history}, tmp, metadata={"key": key})
            os.replace(tmp, Path(cfg.out) / cls.FILE)
        return features

    @classmethod
    def compute(cls, model: MapDreamModel, cfg: SPTConfig, d: tu.Dist) -> FrameFeatures:
        """Encode every frame of --data once (inference mode, batches of 256)."""
        index = SampleShards(cfg.data, model.config.history_frames)
        size, enc = model.config.frame.frame_size_px, model.frame_encoder.eval()
        current, history = [], []
        bar = tqdm(total=len(index), desc="frame features", disable=not d.is_main, file=sys.stderr)
        with torch.inference_mode():
            for k in range(len(index.shards)):
                shard = index.shard(k)
                frames = np.concatenate([shard.frames(r) for r in range(len(shard.rollouts))])
                for chunk in np.array_split(frames, max(1, len(frames) // 256)):
                    c, h = enc(torch.from_numpy(resize_frames(chunk, size)).to(d.device))
                    current.append(c.cpu())
                    history.append(h.cpu())
                bar.update(len(frames))
        bar.close()
        rows = torch.from_numpy(index.rollout_rows())
        return cls(rows, torch.cat(current), torch.cat(history))

    def sample_rows(self, batch: dict) -> torch.Tensor:
        """Feature row of each sample's current frame."""
        return self.rows[batch["rollout"]] + batch["t"]

    def context(self, model: MapDreamModel, batch: dict, device: torch.device) -> StepContext:
        """The same StepContext as `step_context`, from cached tokens (no frames needed)."""
        first = self.rows[batch["rollout"]]
        index, mask = batch["history_index"], batch["history_mask"]
        past = [
            list(self.history[first[i] + index[i][mask[i]]].to(device)) for i in range(len(first))
        ]
        current = self.current[first + batch["t"]].to(device)
        return _context(model, batch, current, past, device)


def _features_key(model: MapDreamModel, cfg: SPTConfig) -> str:
    """Digest of the frame encoder's weights and the samples' manifest."""
    h = hashlib.sha256(SampleShards(cfg.data, 1).fingerprint().encode())
    for name, t in sorted(model.frame_encoder.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def tokenizer_loss(model: MapDreamModel, batch: dict, device: torch.device) -> torch.Tensor:
    """BEV tokenizer loss on the GT maps (left-right flipped at random: still a valid map)."""
    bev = batch["bev"].to(device)
    flip = torch.rand(bev.shape[0]) < 0.5
    bev = torch.where(flip.to(device)[:, None, None, None], bev.flip(2), bev)
    return model.bev_tokenizer.loss(bev)[0]


def map_loss(model: MapDreamModel, batch: dict, device: torch.device) -> torch.Tensor:
    """L_Map: cross-entropy over the (frozen) tokenizer's codes of the GT BEV map."""
    targets = model.bev_tokenizer.encode(batch["bev"].to(device))  # (B, n)
    ctx = step_context(model, batch, device, history_grad=False)
    return model.map_module.loss(ctx, targets)


def policy_loss(
    model: MapDreamModel, ctx: StepContext, batch: dict, map_tokens: torch.Tensor | None
) -> torch.Tensor:
    """L_Action: cross-entropy over the expert's N actions + <END>; frame encoder frozen."""
    codes = None if map_tokens is None else model.bev_tokenizer.embed_codes(map_tokens)
    chunk = torch.tensor([model.actions.encode(a) for a in batch["labels"].tolist()])
    return model.policy.loss(ctx, codes, chunk.to(ctx.current.device))


class StageLoss(nn.Module):
    """The loss of one stage as a module, so DDP can wrap it (frozen parts need no grad)."""

    def __init__(
        self,
        model: MapDreamModel,
        stage: str,
        variant: str,
        features: FrameFeatures | None = None,
        maps: torch.Tensor | None = None,
    ) -> None:
        super().__init__()
        self.model, self.stage, self.variant = model, stage, variant
        self.features, self.maps = features, maps

    def forward(self, batch: dict) -> torch.Tensor:
        """The stage's loss on one batch."""
        device = next(self.model.parameters()).device
        if self.stage == "tokenizer":
            return tokenizer_loss(self.model, batch, device)
        if self.stage == "map":
            return map_loss(self.model, batch, device)
        tokens = None
        with torch.no_grad():
            ctx = self.features.context(self.model, batch, device)
            if self.variant == "gt-maps":
                tokens = self.model.bev_tokenizer.encode(batch["bev"].to(device))
            elif self.variant == "map":
                tokens = self.maps[self.features.sample_rows(batch)].to(device)
        return policy_loss(self.model, ctx, batch, tokens)


def batches(dataset: StepSampleDataset, cfg: SPTConfig, epoch: int, skip: int):
    """Endless (epoch, batches done in it, batch), from a position (skipping done batches)."""
    while True:
        dataset.set_epoch(epoch)
        loader = DataLoader(
            dataset, cfg.batch_size, num_workers=cfg.num_workers, generator=torch.Generator()
        )
        n = 0
        for n, batch in enumerate(loader, start=1):
            if n > skip:
                yield epoch, n, batch
        if n == 0:
            raise RuntimeError(f"rank {dataset.rank}: no samples in epoch {epoch}")
        epoch, skip = epoch + 1, 0


@torch.no_grad()
def generated_maps(
    model: MapDreamModel, cfg: SPTConfig, d: tu.Dist, metrics, features: FrameFeatures
) -> torch.Tensor:
    """Every sample's map, generated once (greedy) and cached on disk: (samples, n) codes."""
    cache = Path(cfg.out) / "map_cache"
    mine = cache / f"rank{d.rank}of{d.world}.safetensors"
    counts, t0 = torch.zeros(3, dtype=torch.float64), time.perf_counter()
    if not mine.is_file():
        model.eval()
        ds = StepSampleDataset(
            cfg.data, model.config.history_frames, shuffle=False, rank=d.rank,
            world_size=d.world, frames=False,
        )  # fmt: skip
        rows, tokens = [], []
        loader = DataLoader(ds, cfg.map_cache_batch_size, num_workers=cfg.num_workers)
        bar = tqdm(total=len(ds), desc="map cache", disable=not d.is_main, file=sys.stderr)
        for batch in loader:
            out = model.map_module.generate(features.context(model, batch, d.device)).tokens
            counts[0] += (out == model.bev_tokenizer.encode(batch["bev"].to(d.device))).sum().item()
            counts[1:] += torch.tensor([out.numel(), out.shape[0]])
            rows.append(features.sample_rows(batch))
            tokens.append(out.cpu())
            bar.update(out.shape[0])
        bar.close()
        cache.mkdir(parents=True, exist_ok=True)
        tmp = cache / f".{mine.name}.tmp"
        save_file({"rows": torch.cat(rows), "tokens": torch.cat(tokens)}, tmp)
        os.replace(tmp, mine)
    stats = tu.all_reduce_sum(counts.to(d.device)).cpu()
    if stats[2]:
        metrics.write({
            "stage": "map_cache", "samples": int(stats[2]), "seconds": time.perf_counter() - t0,
            "token_accuracy_vs_gt": float(stats[0] / stats[1]),
        })  # fmt: skip
    tu.barrier()
    maps = torch.full((len(features.current), model.config.bev.n_tokens), -1, dtype=torch.long)
    for path in sorted(cache.glob(f"rank*of{d.world}.safetensors")):
        t = load_file(path)
        maps[t["rows"]] = t["tokens"]
    return maps


def run_stage(
    stage: str,
    model: MapDreamModel,
    cfg: SPTConfig,
    d: tu.Dist,
    metrics: tu.MetricsLog,
    state: tuple[dict, dict] | None,
    done: list[str],
    budget: int,
) -> tuple[bool, int]:
    """Train one stage to its end or for `budget` steps: (stage ended, steps done)."""
    i = STAGES.index(stage)
    trainable = {"tokenizer": ["bev_tokenizer"], "map": ["frame_encoder", "map_module"]}
    names = trainable.get(stage, ["policy"])
    model.requires_grad_(False).eval()
    for name in names:
        getattr(model, name).requires_grad_(True).train()
    params = [p for p in model.parameters() if p.requires_grad]
    features = maps = None
    if stage == "policy":
        features = FrameFeatures.load_or_compute(model, cfg, d)
        if cfg.variant == "map":
            maps = generated_maps(model, cfg, d, metrics, features)
    for name in names:
        getattr(model, name).train()
    ds = StepSampleDataset(
        cfg.data, model.config.history_frames, True, cfg.shuffle_buffer, cfg.seed, d.rank,
        d.world, frames=stage == "map",
    )  # fmt: skip
    if not len(ds):
        raise ValueError(f"{cfg.data}: rank {d.rank} of {d.world} gets no shard; use fewer ranks")
    total = getattr(cfg, f"{stage}_steps") or math.ceil(
        getattr(cfg, f"{stage}_epochs") * len(ds.index) / (cfg.batch_size * d.world)
    )
    base_lr, warmup = getattr(cfg, f"{stage}_lr"), min(cfg.warmup_steps, max(1, total // 5))
    opt = torch.optim.AdamW(params, lr=base_lr, weight_decay=cfg.weight_decay)
    loss_fn: nn.Module = StageLoss(model, stage, cfg.variant, features, maps)
    if d.world > 1:
        # unused: history-token head when a batch has no O_t; map inputs of the no-map policy
        unused = stage == "map" or cfg.variant == "no-map"
        loss_fn = DistributedDataParallel(
            loss_fn, find_unused_parameters=unused, forward_sync_buffers=stage == "tokenizer"
        )
    step, epoch, pos = 0, 0, 0
    torch.manual_seed(cfg.seed * 1000 + i * 100 + d.rank)
    if state is not None and state[1]["stage"] == stage:
        files, scalars = state
        tu.load_optimizer_tensors(opt, files["optimizer.safetensors"], scalars["optimizer"])
        step = scalars["step"]
        epoch, pos = scalars["positions"][d.rank]
        torch.set_rng_state(files["rng.safetensors"]["torch"][d.rank])
    metrics.truncate_after(stage, step)
    data = batches(ds, cfg, epoch, pos)
    bar = tqdm(total=total, initial=step, desc=stage, disable=not d.is_main, file=sys.stderr)
    done_here, acc, t0 = 0, torch.zeros(3, dtype=torch.float64), time.perf_counter()
    while step < total and done_here < budget:
        epoch, pos, batch = next(data)
        lr = tu.cosine_lr(step, total, base_lr, warmup, cfg.min_lr_frac)
        for g in opt.param_groups:
            g["lr"] = lr
        loss = loss_fn(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()
        step, done_here = step + 1, done_here + 1
        n = len(batch["instruction"])
        dagger = sum(k == "dagger" for k in batch["kind"])
        acc += torch.tensor([loss.item() * n, n, dagger], dtype=torch.float64)
        if step % cfg.log_every == 0 or step == total:
            s = tu.all_reduce_sum(acc.to(d.device)).cpu()
            sps = float(s[1]) / (time.perf_counter() - t0)
            rec = {"stage": stage, "step": step, "loss": float(s[0] / s[1]), "lr": lr}
            rec |= {"samples_per_s": sps, "epoch": epoch, "dagger_frac": float(s[2] / s[1])}
            metrics.write(rec)
            bar.set_postfix(loss=f"{rec['loss']:.4f}", samples_s=f"{sps:.1f}")
            acc, t0 = torch.zeros(3, dtype=torch.float64), time.perf_counter()
        bar.update(1)
        if step % cfg.checkpoint_every == 0 or step == total or done_here == budget:
            if step == total:
                for name in names:
                    tu.broadcast_module(getattr(model, name))  # VQ buffers follow rank 0
            finished = [*done, stage] if step == total else done
            save_training(model, cfg, d, opt, finished, (stage, step, epoch, pos))
    bar.close()
    return step >= total, done_here


def save_training(
    model: MapDreamModel,
    cfg: SPTConfig,
    d: tu.Dist,
    opt: torch.optim.Optimizer,
    done: list[str],
    where: tuple[str, int, int, int],
) -> None:
    """Rank 0 writes the resumable state (data positions and RNG states of every rank)."""
    stage, step, epoch, pos = where
    positions = tu.all_gather_tensor(torch.tensor([epoch, pos]).to(d.device)).cpu().tolist()
    rng = tu.all_gather_tensor(torch.get_rng_state().to(d.device)).cpu()
    if d.is_main:
        opt_tensors, opt_meta = tu.optimizer_tensors(opt)
        scalars = {
            "stage": stage, "step": step, "positions": positions, "done": done, "world": d.world,
            "optimizer": opt_meta, "model_config": model.config.to_dict(),
        }  # fmt: skip
        files = {
            "model.safetensors": model.state_dict(),
            "optimizer.safetensors": opt_tensors,
            "rng.safetensors": {"torch": rng},
        }
        tu.save_state(Path(cfg.out) / "state", files, scalars)
    tu.barrier()


def text_tokenizer(cfg: SPTConfig, d: tu.Dist) -> TextTokenizer:
    """The instruction tokenizer: loaded from --out (resume) or a directory, or trained once."""
    where = Path(cfg.out) / "text_tokenizer"
    if cfg.init_from:  # the source run's tokenizer, copied so that this run stands alone
        if d.is_main and not (where / "tokenizer.json").is_file():
            TextTokenizer.load(Path(cfg.init_from) / "text_tokenizer").save(where)
        tu.barrier()
        return TextTokenizer.load(where)
    if cfg.text_tokenizer not in ("default", "samples"):
        return TextTokenizer.load(cfg.text_tokenizer)
    if d.is_main and not (where / "tokenizer.json").is_file():
        if cfg.text_tokenizer == "default":
            tok = train_default_tokenizer(cfg.text_vocab_size)
        else:
            index = SampleShards(cfg.data, 1)
            texts = []
            for shard in index.shards:  # the rollouts' JSON is in each shard's header
                with safe_open(str(shard["path"]), "numpy") as f:
                    texts += [r["instruction"] for r in json.loads(f.metadata()["rollouts"])]
            tok = TextTokenizer.train(texts, cfg.text_vocab_size)
        where.mkdir(parents=True, exist_ok=True)
        tok.save(where)
    tu.barrier()
    return TextTokenizer.load(where)


def _init_weights(run: str, config: ModelConfig) -> dict[str, torch.Tensor]:
    """BEV tokenizer, frame encoder and map module of a run whose map stage is done.

    The policy is left as `build_model` made it, so a variant's policy trains from the same
    start as the source run's did.
    """
    state = tu.load_state(Path(run) / "state")
    if state is None:
        raise FileNotFoundError(f"--init-from {run}: no training state in {run}/state")
    files, scalars = state
    if not {"tokenizer", "map"} <= set(scalars["done"]):
        raise ValueError(f"--init-from {run}: its map stage is not done (done: {scalars['done']})")
    theirs = {**scalars["model_config"], "use_map": config.use_map}
    if theirs != json.loads(config.to_json()):
        raise ValueError(f"--init-from {run}: saved with another model config")
    shared = ("bev_tokenizer.", "frame_encoder.", "map_module.")
    return {k: v for k, v in files["model.safetensors"].items() if k.startswith(shared)}


def run_spt(cfg: SPTConfig) -> MapDreamModel | None:
    """The whole job; returns the trained model (None when stopped early by stop_after_steps)."""
    d = tu.setup_distributed(cfg.device)
    try:
        return _run(cfg, d)
    finally:
        tu.teardown_distributed()


def _run(cfg: SPTConfig, d: tu.Dist) -> MapDreamModel | None:
    if cfg.variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {cfg.variant!r}")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    state = tu.load_state(out / "state") if cfg.resume else None
    if not cfg.resume and ((out / "state").exists() or (out / "checkpoint").exists()):
        raise FileExistsError(f"{out} holds a run: pass --resume to continue it, or a new --out")
    first = SampleShards(cfg.data, 1)[0]
    mc = model_config(cfg, first["frame"].shape[0], first["bev"].shape[0])
    model = build_model(mc, text_tokenizer(cfg, d), cfg.seed).to(d.device)
    metrics = tu.MetricsLog(out / "metrics.jsonl", d.is_main)
    done: list[str] = []
    if state is not None:
        files, scalars = state
        if (
            scalars["model_config"] != json.loads(model.config.to_json())
            or scalars["world"] != d.world
        ):
            raise ValueError(f"{out}/state: saved with another model config or world size")
        model.load_state_dict(files["model.safetensors"])
        done = list(scalars["done"])
    else:
        if cfg.init_from:
            missing, _ = model.load_state_dict(
                _init_weights(cfg.init_from, model.config), strict=False
            )
            if any(not k.startswith("policy.") for k in missing):
                raise ValueError(f"--init-from {cfg.init_from}: weights missing: {missing}")
            done = ["tokenizer", "map"]
        if d.is_main:
            metrics.write({"stage": "config", "spt": dataclasses.asdict(cfg), "world": d.world})
    budget = cfg.stop_after_steps or 1 << 62
    for stage in STAGES:
        if stage in done:
            continue
        if budget <= 0:  # --stop-after-steps ran out at a stage's end
            return None
        ended, used = run_stage(stage, model, cfg, d, metrics, state, done, budget)
        budget -= used
        if not ended:  # stopped inside the stage: the state is saved, --resume continues
            return None
        done.append(stage)
    if d.is_main:
        version = f"spt-{cfg.variant}-seed{cfg.seed}"
        model.save(out / "checkpoint", version, " ".join(sys.argv))
        MapDreamModel.load(out / "checkpoint")  # verify what was written
        tu.plot_losses(metrics.read(), out / "plots")
    tu.barrier()
    return model.eval()


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The `spt` flags: one per SPTConfig field, plus --smoke, --no-map and --gt-maps."""
    tu.add_config_arguments(p, SPTConfig)
    p.add_argument("--smoke", action="store_true", help=f"tiny model and steps: {SMOKE}")
    p.add_argument("--no-map", action="store_true", help="= --variant no-map (ablation)")
    p.add_argument("--gt-maps", action="store_true", help="= --variant gt-maps (upper bound)")


def config_from_args(args: argparse.Namespace) -> SPTConfig:
    """SPTConfig from parsed flags: defaults, then the smoke settings, then explicit flags."""
    values = tu.config_values(args, SPTConfig, SMOKE if args.smoke else None)
    if args.no_map or args.gt_maps:
        values["variant"] = "no-map" if args.no_map else "gt-maps"
    return SPTConfig(**values)


def run_cli(args: argparse.Namespace) -> int:
    """Entry point of `mapdream-trainer spt`."""
    run_spt(config_from_args(args))
    return 0
