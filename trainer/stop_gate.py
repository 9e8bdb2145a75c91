"""`mapdream-trainer stop-gate`: train a room gate for a checkpoint and write the gated model.

Why (docs/training.md, "A room gate"): most failed episodes of the policy end in a STOP far
from the goal, nearly all of them in a room of another type than the goal's. The gate
(`mapdream.model.stop_gate`) reads no map: the instruction, the history with its poses and
the current frame, through a reader that starts from a no-map policy (`--reader`), which
already reads those inputs to act. Its two heads at BOS learn, by cross-entropy at every
collected state, the room type the agent stands in and the room type of the goal (the
simulator's, `stop_gate_data.room_labels`); its reach is the chance that they match, and
the gated model vetoes STOP below --threshold. Those states include the learned agents'
own DAgger rounds, so it sees the places where they stopped wrongly. The frame encoder is
the checkpoint's, frozen (its trunk features are cached as in `spt`).

Validation (`stop_gate_scores`): the states of held-out houses (`val_houses` of 10), the
gate judged as a reach gate against "the goal within --radius-m" (AUC, far states vetoed
and near states let through at the threshold) and by both room types' accuracy.

`--gate-from C` gives --checkpoint C's gate as it is, without training (SPT neither trains
nor carries over a gate): e.g. the shipped gate for a newly trained policy. A transplant
takes any gate that loads (the one-logit reach gate and the room-near gate of the
negative results included); training makes room gates only.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from mapdream.model.mapdream_model import MapDreamModel
from mapdream.model.stop_gate import StopGate
from mapdream.sim.scene import ROOM_TYPES
from mapdream_trainer import train_utils as tu
from mapdream_trainer.sample_table import SampleTable, TrunkFeatures, hash_seed
from mapdream_trainer.stop_gate_data import goal_distances, held_out, room_labels
from mapdream_trainer.stop_gate_scores import reach_scores as reach_scores  # probe's import
from mapdream_trainer.stop_gate_scores import validate

_f = tu.flag
TARGETS = ("room",)  # the one-logit reach gate and the room-near gate: negative results
STATE = "state"
_RUN_CONTROL = ("resume", "threads", "log_every", "checkpoint_every")  # a resume may change them


@dataclass(frozen=True)
class StopGateConfig:
    """Settings of one stop-gate job (each field is a --flag)."""

    checkpoint: str = _f(
        "mapdream/checkpoints/default", "the model to gate (its frame encoder reads)"
    )
    reader: str = _f(
        "", "checkpoint whose policy starts the gate's reader, best a no-map one (default: "
        "--checkpoint's own policy, read without its map)",
    )  # fmt: skip
    gate_from: str = _f(
        "", "a gated checkpoint whose gate to give --checkpoint as it is, without training"
        " (the two must share their frame encoder, which the gate reads): e.g. to gate a"
        " newly trained policy with the shipped model's gate",
    )  # fmt: skip
    data: str = _f("data/samples", "collected samples; several: a,b (DAgger rounds help most)")
    features_from: str = _f("", "a run directory to read cached trunk features from (an spt --out)")
    out: str = _f("runs/stop-gate", "output: state/, metrics.jsonl, summary.json, checkpoint/")
    steps: int = _f(1500, "optimizer steps")
    batch_size: int = _f(32, "states per step")
    lr: float = _f(1e-4, "peak LR (cosine decay after a linear warm-up)")
    warmup_steps: int = _f(50, "linear LR warm-up steps")
    weight_decay: float = _f(0.01, "AdamW weight decay")
    target: str = _f(
        "room", "room: the room type here and the goal's, the reach their chance to match"
        " (the only gate trained now: docs/training.md, 'A room gate')",
    )  # fmt: skip
    radius_m: float = _f(3.0, "the validation's near states: the goal within this (R2R-CE's 3 m)")
    threshold: float = _f(0.5, "the gated model vetoes STOP below this reach probability")
    val_houses: int = _f(1, "houses in 10 held out for validation (by a hash of the house id)")
    val_states: int = _f(3000, "held-out states the validation scores")
    seed: int = _f(0, "seed of the head, the batches and the held-out draw")
    checkpoint_every: int = _f(250, "save the training state every N steps")
    log_every: int = _f(25, "write a metrics record every N steps")
    resume: bool = _f(False, "continue from --out/state (else --out must hold no state)")
    threads: int = _f(0, "torch intra-op threads (0: leave torch's default)")

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1 or self.lr <= 0 or self.radius_m <= 0:
            raise ValueError("--steps, --batch-size must be >= 1, --lr and --radius-m > 0")
        if not 0 <= self.threshold <= 1:
            raise ValueError(f"--threshold must be in [0, 1], got {self.threshold}")
        if not 0 <= self.val_houses < 10:
            raise ValueError(f"--val-houses must be in 0..9, got {self.val_houses}")
        if self.target not in TARGETS:
            raise ValueError(f"--target must be one of {', '.join(TARGETS)}, got {self.target!r}")


def build_gate(
    model: MapDreamModel,
    reader: MapDreamModel,
    seed: int,
    room_types: int = 0,
    near: bool = False,
) -> StopGate:
    """A gate for `model` whose reader starts as `reader`'s policy, a room gate of
    `room_types` types if > 0, with a near head if `near` (raises ValueError if the two
    policies differ in shape)."""
    torch.manual_seed(seed)
    cfg = dataclasses.replace(model.config, stop_gate_room_types=room_types, stop_gate_near=near)
    gate = StopGate(cfg, model.config.map_module.d_model)
    try:
        gate.reader.load_state_dict(reader.policy.state_dict())
    except RuntimeError as err:
        first = str(err).splitlines()[0]
        raise ValueError(f"--reader: its policy is not shaped like the model's: {first}") from None
    return gate


def _gate_donor(model: MapDreamModel, checkpoint: str) -> MapDreamModel:
    """The gated model at `checkpoint`, checked to read `model`'s frame encoder."""
    donor = MapDreamModel.load(checkpoint)
    if donor.stop_gate is None:
        raise ValueError(f"--gate-from: {checkpoint} has no stop gate")
    mine, theirs = model.frame_encoder.state_dict(), donor.frame_encoder.state_dict()
    if mine.keys() != theirs.keys() or not all(torch.equal(mine[k], theirs[k]) for k in mine):
        raise ValueError(
            f"--gate-from: {checkpoint}'s frame encoder is not --checkpoint's, and its gate"
            " reads that encoder's features"
        )
    return donor


def run(cfg: StopGateConfig, progress: bool = True) -> dict:
    """Train the gate, score it on held-out houses, write OUT/checkpoint; the summary."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    state = tu.load_state(out / STATE)
    if state is not None and not cfg.resume:
        raise ValueError(f"{out / STATE} holds a run: pass --resume, or choose another --out")
    settings = {k: v for k, v in asdict(cfg).items() if k not in _RUN_CONTROL}
    # a field added since the run was saved reads as its default
    saved = asdict(StopGateConfig()) | (state[1]["config"] if state is not None else {})
    if state is not None and {k: saved.get(k) for k in settings} != settings:
        differ = sorted(k for k, v in settings.items() if saved.get(k) != v)
        raise ValueError(f"--resume with other settings than the saved run's: {differ}")
    model = MapDreamModel.load(cfg.checkpoint)
    replaced = model.stop_gate is not None
    model.remove_stop_gate()  # a gated checkpoint gets the new gate instead of its own
    if cfg.gate_from:
        return _transplant(model, replaced, cfg)
    model.requires_grad_(False)
    reader = MapDreamModel.load(cfg.reader) if cfg.reader else model
    gate = build_gate(model, reader, cfg.seed, len(ROOM_TYPES))
    table = SampleTable(cfg.data, model.config.history_frames, progress=progress)
    dirs = [str(out), cfg.features_from or None]
    features = TrunkFeatures.load_or_compute(model.frame_encoder, table, dirs, "cpu")
    near = goal_distances(table, [str(out)], progress) <= cfg.radius_m
    rooms = room_labels(table, [str(out)], progress)
    held = held_out(table, cfg.val_houses)
    train_rows = torch.nonzero(~held).squeeze(1)
    if len(train_rows) == 0:
        raise ValueError("no training states: every house is held out")
    opt = torch.optim.AdamW(gate.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    step = 0
    if state is not None:
        files, scalars = state
        gate.load_state_dict(files["gate.safetensors"])
        tu.load_optimizer_tensors(opt, files["optimizer.safetensors"], scalars["optimizer"])
        step = scalars["step"]
    metrics = tu.MetricsLog(out / "metrics.jsonl")
    metrics.truncate_after("stop_gate", step)
    gate.train()
    bar = tqdm(total=cfg.steps, initial=step, desc="stop gate", disable=not progress)
    losses = []
    while step < cfg.steps:
        g = torch.Generator().manual_seed(hash_seed(cfg.seed, step))
        idx = train_rows[torch.randint(len(train_rows), (cfg.batch_size,), generator=g)]
        lr = tu.cosine_lr(step, cfg.steps, cfg.lr, min(cfg.warmup_steps, max(1, cfg.steps // 5)))
        for group in opt.param_groups:
            group["lr"] = lr
        here, goal = gate.room_logits(features.context(model, table, idx, "cpu"))
        loss = F.cross_entropy(here, rooms[idx, 0]) + F.cross_entropy(goal, rooms[idx, 1])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(gate.parameters(), 1.0)
        opt.step()
        step += 1
        losses.append(loss.item())
        bar.update(1)
        if step % cfg.log_every == 0 or step == cfg.steps:
            metrics.write(
                {"stage": "stop_gate", "step": step, "loss": float(np.mean(losses)), "lr": lr}
            )
            bar.set_postfix(loss=f"{np.mean(losses):.4f}")
            losses = []
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            opt_tensors, opt_meta = tu.optimizer_tensors(opt)
            files = {"gate.safetensors": gate.state_dict(), "optimizer.safetensors": opt_tensors}
            tu.save_state(
                out / STATE, files, {"step": step, "config": asdict(cfg), "optimizer": opt_meta}
            )
    bar.close()
    summary: dict = {"config": asdict(cfg), "train_states": len(train_rows)}
    summary["replaced_gate"] = replaced
    held_rows = torch.nonzero(held).squeeze(1)
    summary |= validate(gate, model, table, features, near, rooms, held_rows, cfg)
    tu.plot_losses(metrics.read(), out / "plots")
    model.add_stop_gate(gate.eval(), cfg.threshold)
    model.save(out / "checkpoint", _gated_version(model, replaced, "room-gate"), " ".join(sys.argv))
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _gated_version(model: MapDreamModel, replaced: bool, suffix: str) -> str:
    """The gated checkpoint's version: the model's, its old gate's suffix dropped, + suffix."""
    base = model.version.rsplit("+", 1)[0] if replaced else model.version
    return f"{base}+{suffix}"


def _transplant(model: MapDreamModel, replaced: bool, cfg: StopGateConfig) -> dict:
    """Give `model` the gate of `cfg.gate_from` (its threshold unless --threshold says
    otherwise), write OUT/checkpoint; the summary."""
    donor = _gate_donor(model, cfg.gate_from)
    near = donor.stop_gate.near_head is not None
    gate = build_gate(model, model, cfg.seed, donor.stop_gate.room_types, near)
    gate.load_state_dict(donor.stop_gate.state_dict())
    model.add_stop_gate(gate.eval(), cfg.threshold)
    suffix = donor.version.rsplit("+", 1)[-1] if "+" in donor.version else "stop-gate"
    version = _gated_version(model, replaced, suffix)
    model.save(Path(cfg.out) / "checkpoint", version, " ".join(sys.argv))
    # nothing trains here: the summary names only what a transplant reads
    used = {k: getattr(cfg, k) for k in ("checkpoint", "gate_from", "out", "threshold")}
    summary = {"config": used, "gate_from": cfg.gate_from, "replaced_gate": replaced,
               "model_version": version}  # fmt: skip
    (Path(cfg.out) / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The `stop-gate` flags (one per StopGateConfig field)."""
    tu.add_config_arguments(p, StopGateConfig)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run_cli(args: argparse.Namespace) -> int:
    """Entry point of `mapdream-trainer stop-gate`."""
    try:
        cfg = StopGateConfig(**tu.config_values(args, StopGateConfig))
        summary = run(cfg, progress=not args.no_progress)
    except (ValueError, FileNotFoundError) as err:
        raise SystemExit(f"error: {err}") from None
    for name in ("val", "val_dagger", "room_accuracy"):
        if name in summary:
            print(
                name,
                " ".join(
                    f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}"
                    for k, v in summary[name].items()
                ),
            )
    print(f"wrote {Path(cfg.out) / 'checkpoint'} and {Path(cfg.out) / 'summary.json'}")
    return 0
