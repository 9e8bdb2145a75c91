"""Stage 2's checkpoints: writing, keeping, pushing and validating them, with the run's state.

Every `checkpoint_every` steps and at the end, rank 0 writes the model as a verified
checkpoint (the backbone's own `save`: a temporary directory, hashes in the manifest, a
rename; then loaded back by `registry.load_model`, which reads either backbone) under
OUT/checkpoints/step-NNNNN (the newest `keep_checkpoints` kept) or, the last one,
OUT/checkpoint. Each is saved as the init is served (its dreamed maps, its stop gate's
threshold), which RFT's rollouts change, and named after the init's version. It is
announced to the --push servers, the training state (model and optimizer) is saved beside
it for --resume, and every `val_every` steps the evaluator scores it on the validation
subset.
"""

from __future__ import annotations

import shutil
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from mapdream.backbones.registry import load_model
from mapdream.model.interfaces import RFTModel
from mapdream_trainer import train_utils as tu
from mapdream_trainer.push import Pusher

if TYPE_CHECKING:
    from mapdream_trainer.rft import RFTConfig


@dataclass(frozen=True)
class InitServing:
    """What every checkpoint keeps of the init: how it is served, and its name."""

    config: object  # the model's config (`ModelConfig`, `JanusBackboneConfig`)
    version: str


def serve_as(model: RFTModel, config) -> None:
    """Set what RFT changes for its rollouts (the dreamed maps, the gate's threshold) to
    `config`'s (nothing, for a model that acts on one map and has no gate: the janus one)."""
    c = model.config
    if (c.map_samples, c.map_temperature) != (config.map_samples, config.map_temperature):
        model.set_map_dreams(config.map_samples, config.map_temperature)
    if model.stop_gate is not None:
        model.set_stop_gate_threshold(config.stop_gate_threshold, config.stop_gate_force)


def write_checkpoint(
    model: RFTModel, cfg: RFTConfig, step: int, final: bool, init: InitServing
) -> Path:
    """Save the model as it is served: acting on as many dreamed maps, and gated at the same
    threshold, as the init's config says. Its version names the init's, so that an RFT
    model's eval summaries still say what it was made from (its gate, say)."""
    version = f"{init.version}+rft-seed{cfg.seed}-step{step:05d}"
    root = Path(cfg.out)
    path = root / "checkpoint" if final else root / "checkpoints" / f"step-{step:05d}"
    trained = model.config
    serve_as(model, init.config)
    try:
        model.save(path, version, " ".join(sys.argv))
    finally:
        serve_as(model, trained)
    load_model(path, limits=tu.checkpoint_limits())  # verify what was written (either one)
    kept = sorted((root / "checkpoints").glob("step-*"))
    for old in kept[: max(0, len(kept) - cfg.keep_checkpoints)]:
        shutil.rmtree(old, ignore_errors=True)
    return path


def validate(model: RFTModel, checkpoint: Path, cfg: RFTConfig, step: int) -> dict:
    """SR / SPL of the checkpoint on the validation subset (the evaluator, greedy)."""
    from mapdream_trainer.evaluate import EvalConfig, evaluate

    out = Path(cfg.out) / "val" / f"step-{step:05d}"
    ecfg = EvalConfig(  # fresh: a resumed RFT rewrites this step's checkpoint
        split=cfg.val_split, checkpoint=checkpoint, episodes=cfg.val_episodes, out=out, fresh=True
    )
    s = evaluate(ecfg, progress=False)
    keys = ("sr", "spl", "osr", "ne", "ndtw", "steps", "format_valid_rate")
    return {"stage": "val", "step": step, **{k: s[k] for k in keys if k in s}}


def _unshared(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The state dict with a copy of each tensor whose storage an earlier one holds (a tied
    LM head and embedding, as the janus policy's): safetensors refuses shared storage, and
    `load_state_dict` writes the same values into both keys again."""
    seen: set[int] = set()
    out = {}
    for key, t in tensors.items():
        ptr = t.untyped_storage().data_ptr()
        out[key] = t.clone() if ptr in seen else t
        seen.add(ptr)
    return out


def save_checkpoint(
    model: RFTModel,
    opt: torch.optim.Optimizer,
    cfg: RFTConfig,
    d: tu.Dist,
    step: int,
    pusher: Pusher,
    metrics: tu.MetricsLog,
    init: InitServing,
    final: bool,
) -> None:
    """Rank 0: the checkpoint (pushed), the training state, and maybe a validation."""
    if d.is_main:
        path = write_checkpoint(model, cfg, step, final, init)
        pusher.push(path, model.version)
        opt_tensors, opt_meta = tu.optimizer_tensors(opt)
        scalars = {"step": step, "init": str(cfg.init), "world": d.world, "optimizer": opt_meta}
        files = {
            "model.safetensors": _unshared(model.state_dict()),
            "optimizer.safetensors": opt_tensors,
        }
        tu.save_state(Path(cfg.out) / "state", files, scalars)
        if cfg.val_every and (step % cfg.val_every == 0 or final):
            metrics.write(validate(model, path, cfg, step))
    tu.barrier()
