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
Modules: spt_config (settings, the model), spt_losses (each stage's loss), spt_stage (the
loop of one stage, its caches and state), spt_init (--init-from / --policy-from).
Under torchrun each rank draws its own batches (DDP, gloo on CPU); rank 0 logs and saves.
Training state is saved every --checkpoint-every steps and at each stage's end; --resume
continues from it (step and RNG; batches come from per-step seeds). The result is a verified
checkpoint directory.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import torch

from mapdream.model.config import ModelConfig
from mapdream.model.mapdream_model import MapDreamModel, build_model
from mapdream_trainer import train_utils as tu
from mapdream_trainer.sample_table import SampleTable
from mapdream_trainer.spt_config import (
    NOT_FLAGS,
    SMOKE,
    STAGES,
    SPTConfig,
    check_config,
    init_stages,
    model_config,
)
from mapdream_trainer.spt_init import (
    init_weights,
    policy_weights,
    same_weights,
    stage_prefixes,
    text_tokenizer,
)
from mapdream_trainer.spt_losses import StageLoss, map_loss
from mapdream_trainer.spt_stage import GOAL_HEAD_FILE, GT_TOKENS, Data, run_stage

__all__ = [  # what other modules and the tests import from here
    "GOAL_HEAD_FILE", "GT_TOKENS", "SMOKE", "STAGES", "SPTConfig", "StageLoss", "map_loss",
    "model_config", "run_spt", "same_weights",
]  # fmt: skip


def run_spt(cfg: SPTConfig) -> MapDreamModel | None:
    """The whole job; returns the trained model (None when stopped early by stop_after_steps)."""
    d = tu.setup_distributed(cfg.device)
    try:
        return _run(cfg, d)
    finally:
        tu.teardown_distributed()


def _start(cfg: SPTConfig, model: MapDreamModel, state, metrics, d: tu.Dist) -> list[str]:
    """Load the resumed state or the weights --init-from / --policy-from give; the stages
    already done."""
    out = Path(cfg.out)
    if state is not None:
        files, scalars = state
        if (
            ModelConfig.from_dict(scalars["model_config"]) != model.config
            or scalars["world"] != d.world
        ):
            raise ValueError(f"{out}/state: saved with another model config or world size")
        model.load_state_dict(files["model.safetensors"])
        return list(scalars["done"])
    done: list[str] = []
    if cfg.init_from:
        done = init_stages(cfg)
        weights = init_weights(cfg.init_from, model.config, done, cfg.init_continue)
        missing, _ = model.load_state_dict(weights, strict=False)
        wanted = [k for k in model.state_dict() if k.startswith(stage_prefixes(done))]
        if any(k in missing for k in wanted):
            raise ValueError(f"--init-from {cfg.init_from}: weights missing: {missing}")
    if cfg.policy_from:
        model.load_state_dict(policy_weights(cfg.policy_from, model.config), strict=False)
    if d.is_main:
        metrics.write({"stage": "config", "spt": dataclasses.asdict(cfg), "world": d.world})
    return done


def _run(cfg: SPTConfig, d: tu.Dist) -> MapDreamModel | None:
    check_config(cfg)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    state = tu.load_state(out / "state") if cfg.resume else None
    if not cfg.resume and ((out / "state").exists() or (out / "checkpoint").exists()):
        raise FileExistsError(f"{out} holds a run: pass --resume to continue it, or a new --out")
    table = SampleTable(cfg.data, 1, d.is_main)
    mc = model_config(cfg, table.index.frame(0, 0).shape[0], table.index.bev(0, 0).shape[0])
    table.history_frames = mc.history_frames
    model = build_model(mc, text_tokenizer(cfg, d, table), cfg.seed).to(d.device)
    metrics = tu.MetricsLog(out / "metrics.jsonl", d.is_main)
    done = _start(cfg, model, state, metrics, d)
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
            print(f"spt: stopped in the {stage} stage; --resume continues from {out}/state",
                  file=sys.stderr)  # fmt: skip
            return None
        done.append(stage)
        if stage == cfg.until:
            break
    if d.is_main:
        version = f"spt-{cfg.variant}-seed{cfg.seed}"
        model.save(out / "checkpoint", version, " ".join(sys.argv))
        MapDreamModel.load(out / "checkpoint")  # verify what was written
        tu.plot_losses(metrics.read(), out / "plots")
        print(f"spt: checkpoint {version} (through the {stage} stage) written to "
              f"{out / 'checkpoint'}; losses plotted in {out / 'plots'}")  # fmt: skip
    tu.barrier()
    return model.eval()


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The `spt` flags: one per SPTConfig field but the NOT_FLAGS ones, plus --smoke, --no-map
    and --gt-maps."""
    tu.add_config_arguments(p, SPTConfig, skip=NOT_FLAGS)
    p.add_argument("--smoke", action="store_true", help=f"tiny model and steps: {SMOKE}")
    p.add_argument("--no-map", action="store_true", help="train a policy without the map "
                   "(the staged table's no-map twin)")  # fmt: skip
    p.add_argument("--gt-maps", action="store_true", help="train a policy on GT maps (the "
                   "staged table's upper bound)")  # fmt: skip


def config_from_args(args: argparse.Namespace) -> SPTConfig:
    """SPTConfig from parsed flags: defaults, then the smoke settings, then explicit flags."""
    values = tu.config_values(args, SPTConfig, SMOKE if args.smoke else None)
    if args.no_map or args.gt_maps:
        values["variant"] = "no-map" if args.no_map else "gt-maps"
    return SPTConfig(**values)


def run_cli(args: argparse.Namespace) -> int:
    """Entry point of `mapdream-trainer spt`; a janus checkpoint as --init-from trains the
    janus backbone (`spt_janus`), read from its config.json, not from a flag."""
    from mapdream_trainer import spt_janus

    try:
        janus = spt_janus.janus_checkpoint(args.init_from) if args.init_from else None
    except ValueError as err:  # an unknown backbone (CheckpointError)
        raise SystemExit(f"error: {err}") from None
    if janus is not None:
        return spt_janus.run_cli(args, janus)
    try:
        cfg = config_from_args(args)
        check_config(cfg)  # a user's mistake is one `error:` line, before anything is read
    except ValueError as err:
        raise SystemExit(f"error: {err}") from None
    run_spt(cfg)
    return 0
