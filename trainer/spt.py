"""`mapdream-trainer spt`: Stage 1, supervised pre-training (paper, "Supervised Pre-training").

Four stages, each a plain loop (AdamW, warm-up + cosine LR, grad clipping), run in order:
1. tokenizer: the BEV VQ tokenizer on the samples' GT BEV maps (`BEVTokenizer.loss`);
2. frame: the frame encoder's CNN trunk on dense targets the simulator gives for free (the
   current view's local BEV, object and room classes: `mapdream.model.frame_pretrain`), the
   counterpart of the paper's pretrained vision towers; the trunk is then frozen and every
   collected frame's features are cached once (`TrunkFeatures`);
3. map: the frame encoder's token heads + map module, L_Map = cross-entropy over the frozen
   tokenizer's codes of the GT BEV map, conditioned on (I, O_t, o_t) and the history
   frames' poses laid out as the served step does (`pipeline.pack_history`, `pack_poses`);
   with scheduled sampling (some input tokens are the module's own predictions: the
   remedy for exposure bias) and a pixel-space loss through the frozen BEV decoder (the
   expected code under the predicted distribution, so near-identical codes are near-right);
   optionally an auxiliary goal-direction loss (`goal_head`, --goal-loss-weight; the head
   is written beside the run's checkpoint for `probe --goal-head`), and a loss on the goal
   direction that the decoded map itself draws (--map-goal-weight);
4. policy: the map of every sample the stage will draw is generated once (greedy) by the
   trained map module and cached; the policy learns L_Action = cross-entropy over the
   expert's 3 actions + <END> given those imperfect maps ("the generated BEV maps are then
   used to condition the VLN policy"), frame encoder and map module frozen, on oracle and
   DAgger samples as collected.
   Variants: --no-map (ModelConfig.use_map=False) and --gt-maps (GT-map tokens: upper bound).
Every batch is drawn uniformly from all samples of all houses (`SampleTable`).
Under torchrun each rank draws its own batches (DDP, gloo on CPU); rank 0 logs and saves.
Training state is saved every --checkpoint-every steps and at each stage's end; --resume
continues from it (step and RNG; batches come from per-step seeds). The result is a verified
checkpoint directory.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from mapdream.model.config import (
    BEVTokenizerConfig,
    FrameEncoderConfig,
    ModelConfig,
    TransformerConfig,
    with_history,
)
from mapdream.model.context import StepContext
from mapdream.model.frame_encoder import resize_frames
from mapdream.model.frame_pretrain import FrameTargetHeads, pretrain_loss
from mapdream.model.mapdream_model import MapDreamModel, build_model
from mapdream.model.text_tokenizer import TextTokenizer, train_default_tokenizer
from mapdream_trainer import train_utils as tu
from mapdream_trainer.goal_head import (
    GoalHead,
    goal_hits,
    goal_loss,
    goal_targets,
    soft_goal_direction,
)
from mapdream_trainer.sample_table import (
    Part,
    SampleTable,
    TrunkFeatures,
    load_or_compute_parts,
)

_f = tu.flag  # a config field with its --help text
STAGES = ("tokenizer", "frame", "map", "policy")
VARIANTS = ("map", "no-map", "gt-maps")
GT_TOKENS = "gt_tokens"  # a file per collected directory (`sample_table.Part`)
HEADS_FILE = "stage_heads.safetensors"  # a stage's training-aid heads, in the resumable state
GOAL_HEAD_FILE = "goal_head.safetensors"  # the map stage's goal head, kept for the probe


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
    frame_epochs: float = _f(1.0, "passes in the frame stage")
    map_epochs: float = _f(1.0, "passes in the map stage (the paper: one epoch)")
    policy_epochs: float = _f(2.0, "passes in the policy stage")
    tokenizer_steps: int = _f(1500, "optimizer steps of the tokenizer stage (0: from epochs)")
    frame_steps: int = _f(1500, "optimizer steps of the frame stage (0: from epochs)")
    map_steps: int = _f(2000, "optimizer steps of the map stage (0: from epochs)")
    policy_steps: int = _f(2000, "optimizer steps of the policy stage (0: from epochs)")
    tokenizer_lr: float = _f(1e-3, "peak LR of the tokenizer stage")
    frame_lr: float = _f(1e-3, "peak LR of the frame stage")
    map_lr: float = _f(3e-4, "peak LR of the map stage (paper 1e-4 for pretrained Janus-Pro)")
    policy_lr: float = _f(3e-4, "peak LR of the policy stage (paper 1e-5 for pretrained NVILA)")
    scheduled_sampling: float = _f(
        0.25, "share of the map module's input tokens replaced by its own greedy predictions"
        " (a no-grad pass first): the remedy for exposure bias; 0: plain teacher forcing",
    )  # fmt: skip
    pixel_loss_weight: float = _f(
        0.5, "weight of the map stage's pixel-space loss through the frozen BEV decoder"
    )
    map_code_temperature: float = _f(
        0.0, "soft targets for the map stage's cross-entropy: each GT code spread over the"
        " codebook by the softmax of its cosines over this temperature (0: one-hot), so that a"
        " near-identical code is not fully wrong (the codebook ablation; 0.07: about two"
        " thirds of the mass stays on the code)",
    )  # fmt: skip
    map_distance_weight: float = _f(
        5.0, "weight of the distance term in the map stage's pixel loss (the tokenizer's is"
        " 5): the channel that only the instruction can decide",
    )  # fmt: skip
    goal_loss_weight: float = _f(
        0.0, "weight of the map stage's auxiliary goal-direction loss from the map module's"
        " BOS state (trainer/goal_head.py): a gradient only the instruction can explain",
    )  # fmt: skip
    map_goal_weight: float = _f(
        0.0, "weight of a loss on the goal direction that the decoded distance channel of the"
        " module's own free-running map draws near the agent (a soft version of the probe's),"
        " against the GT map's: the goal head asks the map module's prefix where the goal is,"
        " this asks the map tokens it generates",
    )  # fmt: skip
    counterfactual: float = _f(
        0.0, "share of the map and policy stages' samples that take another episode of their"
        " house (its instruction, its expert chunk, its GT BEV map) on their own frames:"
        " only the instruction tells the two apart (`mapdream-trainer counterfactual --data"
        " DIR` writes them first)",
    )  # fmt: skip
    map_start_share: float = _f(
        0.0, "share of the map stage's samples replaced by their rollout's first state: no"
        " history yet, so only the instruction says which way the goal lies (the probe at"
        " --every 1000: the BOS state knows it there, the drawn map hardly)",
    )  # fmt: skip
    map_turn_share: float = _f(
        0.0, "share of the map stage's samples (past a rollout's start) replaced by a bend of"
        " a route, where the expert turns after it would have gone forward: there the way so"
        " far does not say the way on, and only the instruction can",
    )  # fmt: skip
    map_drop_instruction: float = _f(
        0.0, "share of the map stage's samples whose instruction is masked whole (positions"
        " kept): the unconditional map that classifier-free guidance (ModelConfig.map_guidance,"
        " `eval --map-guidance`) subtracts, so that the instruction's effect can be amplified",
    )  # fmt: skip
    map_guidance: float = _f(
        0.0, "the trained model decodes its maps with classifier-free guidance of this weight"
        " (ModelConfig.map_guidance; the policy stage's maps too): its map stage must have"
        " seen masked instructions (--map-drop-instruction)",
    )  # fmt: skip
    policy_gt_share: float = _f(
        0.0, "share of the policy stage's samples (variant map) that read the GT map's tokens"
        " instead of the generated map: a map worth reading, so that the policy learns to"
        " read its map at all (it is served generated maps only)",
    )  # fmt: skip
    policy_stop_share: float = _f(
        0.0, "share of the policy stage's samples drawn from the states where the expert"
        " STOPs (0: uniform): keeps STOP at its share when added data (a DAgger round of long"
        " gated walks) has few of them",
    )  # fmt: skip
    no_poses: bool = _f(False, "the model reads no history poses (RGB alone, as the paper)")
    codebook_size: int = _f(
        0, "BEV tokenizer codes (0: the model's default, 256; the codebook ablation's 1024)"
    )
    history_frames: int = _f(
        0, "history frames the model reads (0: the model's default, 8; the history ablation,"
        " with --init-keep tokenizer,frame: a fresh map stage on the same frame trunk)",
    )  # fmt: skip
    history_grid: int = _f(
        0, "tokens per history frame, as a grid side (0: the model's default, 3; at most the"
        " current frame's 6)",
    )  # fmt: skip
    warmup_steps: int = _f(100, "linear LR warm-up steps (at most a fifth of a stage)")
    min_lr_frac: float = _f(0.1, "the cosine decays to this fraction of the peak LR")
    weight_decay: float = _f(0.01, "AdamW weight decay")
    grad_clip: float = _f(1.0, "clip the global gradient norm to this")
    checkpoint_every: int = _f(500, "save the training state every N steps (and at stage end)")
    log_every: int = _f(10, "write a metrics record every N steps")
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
        "", "a run directory whose tokenizer, frame and map stages are done: train only the"
        " policy from its state (how the no-map and GT-map variants share one frame encoder"
        " and map module); without a state, its checkpoint/ (scripts/restore_spt.sh)",
    )  # fmt: skip
    init_keep: str = _f(
        "tokenizer,frame,map", "with --init-from: the stages taken from it (their weights, as"
        " done); the later ones train from a fresh start (tokenizer,frame: a new map stage on"
        " its frame encoder, e.g. --no-poses for the pose ablation; frame: a new tokenizer"
        " too, e.g. --codebook-size 1024 for the codebook ablation)",
    )  # fmt: skip
    init_continue: bool = _f(
        False, "with --init-keep: the later stages start from --init-from's weights instead"
        " (fine-tuning; the model config must then match)",
    )  # fmt: skip
    init_policy: bool = _f(
        False, "with --init-from: the policy stage starts from its trained policy (a longer"
        " policy stage in a second run; give another --seed so that it draws other batches)",
    )  # fmt: skip
    policy_from: str = _f(
        "", "the policy stage starts from this run's trained policy (its state or checkpoint;"
        " the same model config, but a no-map twin may start from a map policy): --init-policy"
        " for a policy trained beside another map module, e.g. the shipped policy fine-tuned on"
        " a retrained map module's maps",
    )  # fmt: skip
    until: str = _f("policy", "the last stage to train; the checkpoint is written after it")
    init_map_text: str = _f(
        "", "a fresh map stage starts its instruction embedding and transformer from this file"
        " (`probe-instruction --out`'s reader.safetensors: text-pretrained, as the paper's map"
        " module starts from an LLM)",
    )  # fmt: skip


SMOKE = dict(
    batch_size=8, tokenizer_steps=40, frame_steps=40, map_steps=40, policy_steps=40,
    warmup_steps=5, checkpoint_every=20, log_every=1, text_tokenizer="samples",
    text_vocab_size=400, tiny_model=True, tokenizer_lr=3e-3, frame_lr=3e-3, map_lr=2e-3,
    policy_lr=2e-3, threads=1,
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
        frame = FrameEncoderConfig(channels=(8, 8, 16, 16), current_grid=2, history_grid=2)
        mc = ModelConfig(frame, bev, tc, tc, history_frames=4, instruction_max_tokens=24)
    if cfg.history_frames or cfg.history_grid:
        mc = with_history(
            mc, cfg.history_frames or mc.history_frames, cfg.history_grid or mc.frame.history_grid
        )
    frame = dataclasses.replace(mc.frame, frame_size_px=frame_px)
    bev = dataclasses.replace(mc.bev, bev_size_px=bev_px)
    if cfg.codebook_size:
        bev = dataclasses.replace(bev, codebook_size=cfg.codebook_size)
    channels = tuple(c.strip() for c in cfg.map_channels.split(",") if c.strip())
    use_map = cfg.variant != "no-map"
    return dataclasses.replace(
        mc, frame=frame, bev=bev, use_map=use_map, bev_channels=channels,
        use_poses=not cfg.no_poses, map_guidance=cfg.map_guidance,
    )  # fmt: skip


def tokenizer_loss(model: MapDreamModel, bev: torch.Tensor) -> torch.Tensor:
    """BEV tokenizer loss on GT maps (left-right flipped at random: still a valid map)."""
    flip = torch.rand(bev.shape[0]) < 0.5
    bev = torch.where(flip.to(bev.device)[:, None, None, None], bev.flip(2), bev)
    return model.bev_tokenizer.loss(bev)[0]


def map_loss(
    model: MapDreamModel,
    ctx: StepContext,
    targets: torch.Tensor,
    bev: torch.Tensor,
    cfg: SPTConfig,
    generator: torch.Generator | None = None,
    goal_head: GoalHead | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """L_Map (cross-entropy over the GT codes, one-hot or spread over their neighbours:
    `map_code_temperature`) with scheduled sampling, plus the pixel loss, the auxiliary
    goal-direction loss (with `goal_head`) and the loss on the goal direction the
    free-running map draws (`map_goal_weight`)."""
    mm, tok = model.map_module, model.bev_tokenizer
    if cfg.map_drop_instruction > 0:
        drop = torch.rand(ctx.batch_size, generator=generator) < cfg.map_drop_instruction
        mask = ctx.instr_mask & ~drop.to(ctx.instr_mask.device)[:, None]
        ctx = dataclasses.replace(ctx, instr_mask=mask)
    inputs = targets
    if cfg.scheduled_sampling > 0:
        with torch.no_grad():
            own = mm.logits(ctx, targets).argmax(-1)
        swap = torch.rand(targets.shape, generator=generator) < cfg.scheduled_sampling
        inputs = torch.where(swap.to(targets.device), own, targets)
    h = mm.hidden(ctx, inputs)
    logits = mm.code_logits(h)  # (B, n, K)
    ce = F.cross_entropy(logits.flatten(0, 1), targets.flatten())
    parts = {"map_ce": ce.item()}  # one-hot in the log either way, so that runs compare
    total = ce
    if cfg.map_code_temperature > 0:
        soft = tok.neighbour_targets(targets, cfg.map_code_temperature)
        total = F.cross_entropy(logits.flatten(0, 1), soft.flatten(0, 1))
        parts["map_soft_ce"] = total.item()
    head_on = goal_head is not None and cfg.goal_loss_weight > 0
    if head_on or cfg.map_goal_weight > 0:
        want, valid = goal_targets(bev)
    if head_on:
        pred = goal_head(h[:, 0])
        goal = goal_loss(pred, want, valid)
        total = total + cfg.goal_loss_weight * goal
        parts |= {"map_goal": goal.item(), "map_goal_hits": goal_hits(pred, want, valid)}
    if cfg.pixel_loss_weight > 0:
        pixel, _ = tok.planes_loss(tok.decode_expected(logits), bev, cfg.map_distance_weight)
        total = total + cfg.pixel_loss_weight * pixel
        parts["map_pixel"] = pixel.item()
    if cfg.map_goal_weight > 0:
        # on the module's own free-running map: teacher forced, the GT tokens above the
        # agent already give the distance gradient near it (95% of the drawn directions were
        # right on training batches, 75% of the generated ones on val_unseen)
        with torch.no_grad():
            free = mm.generate(ctx).tokens
        drawn_planes = tok.decode_expected(mm.logits(ctx, free))
        drawn = soft_goal_direction(torch.sigmoid(drawn_planes[:, 3]), bev[..., 1] > 0)
        goal = goal_loss(drawn, want, valid)
        total = total + cfg.map_goal_weight * goal
        parts |= {
            "map_drawn_goal": goal.item(),
            "map_drawn_goal_hits": goal_hits(drawn, want, valid),
        }
    return total, parts


def policy_loss(
    model: MapDreamModel, ctx: StepContext, labels: torch.Tensor, map_tokens: torch.Tensor | None
) -> torch.Tensor:
    """L_Action: cross-entropy over the expert's N actions + <END>; frame encoder frozen."""
    codes = None if map_tokens is None else model.bev_tokenizer.embed_codes(map_tokens)
    chunk = torch.tensor([model.actions.encode(a) for a in labels.tolist()])
    return model.policy.loss(ctx, codes, chunk.to(ctx.current.device))


class StageLoss(nn.Module):
    """The loss of one stage as a module, so DDP can wrap it (frozen parts need no grad)."""

    def __init__(
        self,
        model: MapDreamModel,
        stage: str,
        cfg: SPTConfig,
        table: SampleTable,
        features: TrunkFeatures | None = None,
        maps: torch.Tensor | None = None,
        gt_tokens: torch.Tensor | None = None,
        heads: nn.Module | None = None,
    ) -> None:
        super().__init__()
        self.model, self.stage, self.cfg, self.table = model, stage, cfg, table
        self.features, self.maps, self.gt_tokens, self.heads = features, maps, gt_tokens, heads
        self.parts: dict[str, float] = {}

    def forward(self, idx: torch.Tensor) -> torch.Tensor:
        """The stage's loss on the samples `idx`."""
        model, table = self.model, self.table
        device = next(model.parameters()).device
        if self.stage == "tokenizer":
            return tokenizer_loss(model, table.bev()[idx].to(device))
        if self.stage == "frame":
            size = model.config.frame.frame_size_px
            frames = torch.from_numpy(resize_frames(table.frames(idx), size)).to(device)
            views = torch.from_numpy(table.views(idx)).to(device)
            loss, parts = pretrain_loss(model.frame_encoder, self.heads, frames, views)
            self.parts = {f"frame_{k}": v.item() for k, v in parts.items() if k != "total"}
            return loss
        if self.stage == "map":
            ctx = self.features.context(model, table, idx, device)
            targets = self.gt_tokens[idx].to(device)
            g = torch.Generator().manual_seed(int(idx.sum()))
            loss, self.parts = map_loss(
                model, ctx, targets, table.bev()[idx].to(device), self.cfg, g, self.heads
            )
            return loss
        tokens = None
        with torch.no_grad():
            ctx = self.features.context(model, table, idx, device)
            all_gt = self.cfg.variant == "map" and self.cfg.policy_gt_share >= 1  # no map cache
            if self.cfg.variant == "gt-maps" or all_gt:
                tokens = self.gt_tokens[idx].to(device)
            elif self.cfg.variant == "map":
                tokens = self.maps[idx].to(device)
                if (tokens < 0).any():  # generated_maps caches only the rows drawn
                    raise RuntimeError("a policy batch drew a sample whose map is not cached")
                if self.cfg.policy_gt_share > 0:
                    g = torch.Generator().manual_seed(int(idx.sum()))
                    gt = torch.rand(len(idx), generator=g) < self.cfg.policy_gt_share
                    tokens = torch.where(
                        gt.to(device)[:, None], self.gt_tokens[idx].to(device), tokens
                    )
        return policy_loss(model, ctx, table.labels[idx], tokens)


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

    parts = table.parts(counterfactual=True)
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
        draws = [
            table.draw(cfg.batch_size, cfg.seed, stage, s, d.rank, cfg.counterfactual)
            for s in range(steps)
        ]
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
    n = data.table.n_real
    total = getattr(cfg, f"{stage}_steps") or math.ceil(
        getattr(cfg, f"{stage}_epochs") * n / (cfg.batch_size * d.world)
    )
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
        share = cfg.counterfactual if stage in ("map", "policy") else 0.0
        start, turn = (cfg.map_start_share, cfg.map_turn_share) if stage == "map" else (0, 0)
        stop = cfg.policy_stop_share if stage == "policy" else 0.0
        idx = data.table.draw(cfg.batch_size, cfg.seed, i, step, d.rank, share, start, turn, stop)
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


def text_tokenizer(cfg: SPTConfig, d: tu.Dist, table: SampleTable) -> TextTokenizer:
    """The instruction tokenizer: loaded from --out (resume) or a directory, or trained once."""
    where = Path(cfg.out) / "text_tokenizer"
    if cfg.init_from:  # the source run's tokenizer, copied so that this run stands alone
        if d.is_main and not (where / "tokenizer.json").is_file():
            TextTokenizer.load(_source_tokenizer_dir(cfg.init_from)).save(where)
        tu.barrier()
        return TextTokenizer.load(where)
    if cfg.text_tokenizer not in ("default", "samples"):
        return TextTokenizer.load(cfg.text_tokenizer)
    if d.is_main and not (where / "tokenizer.json").is_file():
        if cfg.text_tokenizer == "default":
            tok = train_default_tokenizer(cfg.text_vocab_size)
        else:
            texts = table.instructions
            tok = TextTokenizer.train(texts, cfg.text_vocab_size)
        where.mkdir(parents=True, exist_ok=True)
        tok.save(where)
    tu.barrier()
    return TextTokenizer.load(where)


def _stage_prefixes(stages: list[str]) -> tuple[str, ...]:
    """The state-dict prefixes of the weights that `stages` train."""
    return tuple(f"{name}." for stage in stages for name in TRAINABLE[stage])


def same_weights(saved: dict, config: ModelConfig) -> bool:
    """Whether a run's saved model config (a dict, maybe from before a field existed) is
    `config` but for how maps are decoded (map_guidance) and its stop gate (a component SPT
    neither trains nor carries over: `stop-gate --gate-from` puts it back): the same weights
    fit both."""
    ours = {name: getattr(config, name) for name in ("map_guidance", *ModelConfig.GATE_FIELDS)}
    return dataclasses.replace(ModelConfig.from_dict(saved), **ours) == config


def _init_weights(
    run: str,
    config: ModelConfig,
    keep: list[str],
    everything: bool = False,
    policy: bool = False,
) -> dict[str, torch.Tensor]:
    """The weights of the `keep` stages of a run whose map stage is done (`everything`: all
    but the policy's; `policy`: its trained policy's too).

    The policy is left as `build_model` made it unless `policy`, so a variant's policy
    trains from the same start as the source run's did; so are the later stages' modules
    unless `everything`.
    """
    weights, their_config, their_done = _source_weights(run)
    if policy and "policy" not in their_done:
        raise ValueError(f"--init-from {run}: its policy stage is not done (--init-policy)")
    theirs = {**their_config, "use_map": their_config["use_map"] if policy else config.use_map}
    ours = json.loads(config.to_json())
    if "map" not in keep and not everything:  # a fresh map stage may read poses or not,
        theirs["use_poses"] = config.use_poses  # and another number or grid of history frames
        theirs["history_frames"] = config.history_frames
        theirs["frame"] = {**theirs["frame"], "history_grid": config.frame.history_grid}
        for name in ("map_module",) + (() if policy else ("policy",)):
            theirs[name] = {**theirs[name], "max_len": ours[name]["max_len"]}
    if "tokenizer" not in keep and not everything:  # a fresh tokenizer: another codebook
        theirs["bev"] = ours["bev"]
    if not same_weights(theirs, config):
        raise ValueError(f"--init-from {run}: saved with another model config")
    shared = ("bev_tokenizer.", "frame_encoder.", "map_module.")
    if not everything:
        shared = _stage_prefixes(keep)
    if policy:
        shared += _stage_prefixes(["policy"])
    return {k: v for k, v in weights.items() if k.startswith(shared)}


def _policy_weights(run: str, config: ModelConfig) -> dict[str, torch.Tensor]:
    """The trained policy of a run (--policy-from), checked against `config`. Whether it
    read a map does not matter: its weights are the same either way, so a no-map twin can
    start where a map policy did."""
    weights, their_config, their_done = _source_weights(run, "--policy-from")
    if "policy" not in their_done:
        raise ValueError(f"--policy-from {run}: its policy stage is not done")
    if not same_weights({**their_config, "use_map": config.use_map}, config):
        raise ValueError(f"--policy-from {run}: saved with another model config")
    return {k: v for k, v in weights.items() if k.startswith(_stage_prefixes(["policy"]))}


def _source_weights(
    run: str, flag: str = "--init-from"
) -> tuple[dict[str, torch.Tensor], dict, list[str]]:
    """(state dict, model config, stages done) of a run (`flag`): its training state,
    or, where the state is gone (a model restored from git by scripts/restore_spt.sh), its
    checkpoint, taken as fully trained."""
    state = tu.load_state(Path(run) / "state")
    if state is not None:
        files, scalars = state
        if not {"tokenizer", "frame", "map"} <= set(scalars["done"]):
            done = scalars["done"]
            raise ValueError(f"{flag} {run}: its map stage is not done (done: {done})")
        return files["model.safetensors"], scalars["model_config"], list(scalars["done"])
    checkpoint = Path(run) / "checkpoint"
    if not (checkpoint / "manifest.json").is_file():
        raise FileNotFoundError(f"{flag} {run}: neither {run}/state nor {checkpoint}")
    model = MapDreamModel.load(checkpoint)
    return model.state_dict(), json.loads(model.config.to_json()), list(STAGES)


def _source_tokenizer_dir(run: str) -> Path:
    """Where an --init-from run keeps its instruction tokenizer (see _source_weights)."""
    for where in (Path(run) / "text_tokenizer", Path(run) / "checkpoint"):
        if (where / "tokenizer.json").is_file():
            return where
    raise FileNotFoundError(f"--init-from {run}: neither {run}/state nor {run}/checkpoint")


def load_map_text(model: MapDreamModel, path: Path) -> None:
    """The map module's instruction embedding and transformer from a text-pretrained reader
    (`text.*`, `net.*`; trainer/instruction_probe.py), which must have their shapes."""
    if not path.is_file():
        raise FileNotFoundError(f"--init-map-text: no file {path} (`probe-instruction --out`)")
    weights = load_file(path)
    mm = model.map_module
    for name, module in (("text", mm.text), ("net", mm.net)):
        part = {k[len(name) + 1 :]: v for k, v in weights.items() if k.startswith(f"{name}.")}
        try:
            module.load_state_dict(part)
        except RuntimeError as err:
            first = str(err).splitlines()[0]
            raise ValueError(
                f"--init-map-text {path}: not this map module's {name}: {first}"
            ) from None


def run_spt(cfg: SPTConfig) -> MapDreamModel | None:
    """The whole job; returns the trained model (None when stopped early by stop_after_steps)."""
    d = tu.setup_distributed(cfg.device)
    try:
        return _run(cfg, d)
    finally:
        tu.teardown_distributed()


def init_stages(cfg: SPTConfig) -> list[str]:
    """The stages --init-from supplies (--init-keep), checked: a prefix of STAGES, or the
    frame stage alone (its trunk reads frames only: a fresh tokenizer, e.g. another
    --codebook-size, and a fresh map stage on it)."""
    keep = [s.strip() for s in cfg.init_keep.split(",") if s.strip()]
    prefix = keep == list(STAGES[: len(keep)]) and bool(keep) and "policy" not in keep
    if not prefix and keep != ["frame"]:
        raise ValueError(
            f"--init-keep must be tokenizer, tokenizer,frame, tokenizer,frame,map or frame; "
            f"got {cfg.init_keep!r}"
        )
    return keep


def _run(cfg: SPTConfig, d: tu.Dist) -> MapDreamModel | None:
    if cfg.variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {cfg.variant!r}")
    if cfg.until not in STAGES:
        raise ValueError(f"--until must be one of {STAGES}, got {cfg.until!r}")
    if cfg.init_from:
        init_stages(cfg)
    elif cfg.init_policy:
        raise ValueError("--init-policy starts the policy from --init-from's: give --init-from")
    if cfg.init_policy and cfg.policy_from:
        raise ValueError("--init-policy and --policy-from both say where the policy starts")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    state = tu.load_state(out / "state") if cfg.resume else None
    if not cfg.resume and ((out / "state").exists() or (out / "checkpoint").exists()):
        raise FileExistsError(f"{out} holds a run: pass --resume to continue it, or a new --out")
    if not 0.0 <= cfg.counterfactual < 1.0:
        raise ValueError(f"--counterfactual must be in [0, 1), got {cfg.counterfactual}")
    if not 0.0 <= cfg.policy_gt_share <= 1.0:
        raise ValueError(f"--policy-gt-share must be in [0, 1], got {cfg.policy_gt_share}")
    if cfg.policy_gt_share and cfg.variant != "map":
        raise ValueError("--policy-gt-share mixes GT maps into generated ones: variant map only")
    if cfg.map_guidance < 0:
        raise ValueError(f"--map-guidance must be >= 0, got {cfg.map_guidance}")
    if cfg.map_code_temperature < 0:
        raise ValueError(f"--map-code-temperature must be >= 0, got {cfg.map_code_temperature}")
    if not 0.0 <= cfg.map_drop_instruction < 1.0:
        raise ValueError(
            f"--map-drop-instruction must be in [0, 1), got {cfg.map_drop_instruction}"
        )
    for name in ("map_start_share", "map_turn_share", "policy_stop_share"):
        if not 0.0 <= getattr(cfg, name) <= 1.0:
            flag = "--" + name.replace("_", "-")
            raise ValueError(f"{flag} must be in [0, 1], got {getattr(cfg, name)}")
    table = SampleTable(cfg.data, 1, d.is_main, counterfactual=cfg.counterfactual > 0)
    mc = model_config(cfg, table.index.frame(0, 0).shape[0], table.index.bev(0, 0).shape[0])
    table.history_frames = mc.history_frames
    model = build_model(mc, text_tokenizer(cfg, d, table), cfg.seed).to(d.device)
    metrics = tu.MetricsLog(out / "metrics.jsonl", d.is_main)
    done: list[str] = []
    if state is not None:
        files, scalars = state
        if (
            ModelConfig.from_dict(scalars["model_config"]) != model.config
            or scalars["world"] != d.world
        ):
            raise ValueError(f"{out}/state: saved with another model config or world size")
        model.load_state_dict(files["model.safetensors"])
        done = list(scalars["done"])
    else:
        if cfg.init_from:
            done = init_stages(cfg)
            weights = _init_weights(
                cfg.init_from, model.config, done, cfg.init_continue, cfg.init_policy
            )
            missing, _ = model.load_state_dict(weights, strict=False)
            wanted = [k for k in model.state_dict() if k.startswith(_stage_prefixes(done))]
            if any(k in missing for k in wanted):
                raise ValueError(f"--init-from {cfg.init_from}: weights missing: {missing}")
        if cfg.policy_from:
            model.load_state_dict(_policy_weights(cfg.policy_from, model.config), strict=False)
        if cfg.init_map_text:
            if "map" in done:
                raise ValueError("--init-map-text starts a fresh map stage: not with map kept")
            load_map_text(model, Path(cfg.init_map_text))
        if d.is_main:
            metrics.write({"stage": "config", "spt": dataclasses.asdict(cfg), "world": d.world})
    budget = cfg.stop_after_steps or 1 << 62
    data = Data(table)
    for stage in STAGES:
        if stage in done:
            continue
        if stage == "frame" and not table.has_views:
            # samples collected before view targets existed: the trunk keeps its init
            print(f"warning: {cfg.data} has no view targets (collect again): no frame stage",
                  file=sys.stderr)  # fmt: skip
            done.append(stage)
            continue
        if budget <= 0:  # --stop-after-steps ran out at a stage's end
            return None
        ended, used = run_stage(stage, model, cfg, d, metrics, state, done, budget, data)
        budget -= used
        if not ended:  # stopped inside the stage: the state is saved, --resume continues
            return None
        done.append(stage)
        if stage == cfg.until:
            break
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
