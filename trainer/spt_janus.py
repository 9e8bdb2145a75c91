"""`mapdream-trainer spt --init-from DIR` where DIR is a janus checkpoint: Stage 1 for the
Janus-Pro map module and the NVILA-style policy (docs/backbones.md, "Training the janus
backbone").

`spt.run_cli` routes here when `--init-from` names a janus checkpoint (or a run directory
whose checkpoint/ is one), read from its own config.json (`registry.backbone_of`): no flag
picks the backbone. The two losses are `spt_backbone.spt_losses` (L_Map teacher-forced on
Janus's VQ ids of the GT BEV, L_Action on the expert's chunk in the authors' text format,
the policy reading the GT map), trained in one loop over the same collected samples as the
compact SPT (`SampleTable`, batches uniform over every sample, one seed per step):
- a sample is the frames the served step would show at its state (up to `max_frames`
  uniform over its rollout so far, first and current kept: `history_slots(t + 1, 9)`, which
  is what `JanusBackboneModel.build_context` picks from a session's frames), its
  instruction, its GT BEV resized to the map module's size, and the expert's next actions
  (the sample's labels up to the first STOP);
- AdamW with one parameter group per module: the map module at --map-lr for --map-steps
  steps, the policy at --policy-lr for --policy-steps steps, each with its own warm-up and
  cosine decay (`train_utils.cosine_lr`); the loop runs the longer of the two, and a
  module's loss leaves the sum once its steps are done. Janus's VQ model is frozen (its ids
  are the labels); the global gradient norm is clipped.
- --precision bf16: the losses' forward passes under `torch.autocast(bfloat16)` on
  --device's type (the backward pass follows the forward's casts); the weights, their
  gradients and AdamW's state stay float32, and so does the checkpoint. The VQ ids are
  computed outside it (and the VQ codec turns autocast off anyway), the answer check runs
  in float32, as the step is served.
Written to --out: metrics.jsonl, plots/, and checkpoint/ (`JanusBackboneModel.save`,
loaded back to verify). The compact stages' options are refused by name; so are --resume,
--stop-after-steps and --checkpoint-every (no resumable state is written) and torchrun.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from mapdream.backbones.janus.modeling import centre_crops
from mapdream.backbones.registry import JANUS, backbone_of
from mapdream.model.checkpoint import CheckpointError
from mapdream.model.context import history_slots
from mapdream.model.decoding import GREEDY
from mapdream_trainer import train_utils as tu
from mapdream_trainer.sample_table import SampleTable
from mapdream_trainer.spt_backbone import BackboneSample, context, spt_losses
from mapdream_trainer.spt_config import STAGES, SPTConfig

# the SPTConfig fields this loop reads; every other spt flag is the compact stages' own
READS = (
    "data", "out", "seed", "batch_size", "map_steps", "policy_steps", "map_lr", "policy_lr",
    "log_every", "device", "threads", "init_from", "precision",
)  # fmt: skip
COMPACT_ONLY = ("no_map", "gt_maps")  # spt's own flags beside the config's
SMOKE = dict(
    batch_size=4, map_steps=8, policy_steps=8, warmup_steps=2, log_every=1, map_lr=2e-3,
    policy_lr=2e-3, threads=1,
)  # fmt: skip
STAGE = len(STAGES)  # the draw's stage index: batches unlike any compact stage's
ANSWER_SAMPLES = 32  # at most this many samples' served answers are checked at the end


def janus_checkpoint(init_from: str) -> Path | None:
    """The janus checkpoint `--init-from` names: the directory itself or its checkpoint/
    (a janus SPT run's output); None when it is no janus checkpoint (the compact SPT's).

    Raises:
        CheckpointError: its config.json names an unknown backbone.
    """
    for where in (Path(init_from), Path(init_from) / "checkpoint"):
        if (where / "manifest.json").is_file() and backbone_of(where) == JANUS:
            return where
    return None


def check_args(args: argparse.Namespace) -> None:
    """Refuse every spt flag this loop would ignore (ValueError naming the first)."""
    flags = [f.name for f in dataclasses.fields(SPTConfig) if hasattr(args, f.name)]
    given = [n for n in flags if n not in READS and getattr(args, n) is not None]
    given += [n for n in COMPACT_ONLY if getattr(args, n, False)]
    if given:
        takes = ", ".join("--" + n.replace("_", "-") for n in READS if n != "init_from")
        raise ValueError(
            f"--{given[0].replace('_', '-')} is a compact SPT option, not one of the janus "
            f"backbone's SPT (--init-from is a janus checkpoint), which takes {takes}, --smoke"
        )


class JanusSamples:
    """`BackboneSample`s of collected samples, laid out as the served step sees them, with
    the frozen VQ model's ids of every frame and GT map computed once, when first drawn."""

    def __init__(self, table: SampleTable, model) -> None:
        mc = model.config.map_module
        self.table, self.model = table, model
        self.max_frames, self.bev_px = mc.max_frames, mc.frame_px
        # -1: not yet computed; a row is a sample's current frame, or its GT map
        self._frame_ids = torch.full((len(table), mc.n_tokens), -1, dtype=torch.int32)
        self._map_ids = torch.full((len(table), mc.n_tokens), -1, dtype=torch.int32)

    def frame_rows(self, i: int) -> list[int]:
        """Rows of the frames the step shows at sample i (its current frame last)."""
        first, t = int(self.table.rollout_first[self.table.rollout[i]]), int(self.table.t[i])
        return [first + j for j in history_slots(t + 1, self.max_frames)]

    def gt_bev(self, i: int) -> np.ndarray:
        """Sample i's GT BEV at the map module's size (area filter down, nearest up)."""
        bev = self.table.index.bev(int(self.table.rollout[i]), int(self.table.t[i]))
        if bev.shape[0] == self.bev_px:
            return bev
        smaller = bev.shape[0] > self.bev_px
        how = cv2.INTER_AREA if smaller else cv2.INTER_NEAREST
        return cv2.resize(bev, (self.bev_px, self.bev_px), interpolation=how)

    def expert(self, i: int) -> list[int]:
        """The expert's next actions from sample i: its labels up to the first STOP."""
        labels = [int(a) for a in self.table.labels[i]]
        return labels[: labels.index(0) + 1] if 0 in labels else labels

    def _ids(self, cache: torch.Tensor, images: dict[int, np.ndarray]) -> None:
        """Fill `cache` rows of `images` not yet computed, in one pass of the VQ encoder."""
        todo = [r for r in images if cache[r, 0] < 0]
        if todo:
            crops = centre_crops([images[r] for r in todo], self.bev_px)
            ids = self.model.map_module.tokenize(torch.from_numpy(crops))
            cache[todo] = ids.cpu().to(torch.int32)

    def batch(self, idx: torch.Tensor) -> list[BackboneSample]:
        """The samples `idx`, each frame decoded once per batch."""
        idx = [int(i) for i in idx]
        rows = [self.frame_rows(i) for i in idx]
        unique = sorted({r for rs in rows for r in rs})
        frames = dict(zip(unique, self.table.frames(torch.tensor(unique)), strict=True))
        bevs = {i: self.gt_bev(i) for i in idx}
        self._ids(self._frame_ids, frames)
        self._ids(self._map_ids, bevs)
        out = []
        for i, rs in zip(idx, rows, strict=True):
            images = [frames[r] for r in rs]
            ids, gt = self._frame_ids[rs].long(), self._map_ids[i].long()
            instruction, expert = self.table.instruction(i), self.expert(i)
            out.append(BackboneSample(images, instruction, bevs[i], expert, ids, gt))
        return out


def _groups(model, cfg: SPTConfig) -> list[dict]:
    """AdamW's parameter groups: the map module's (its VQ model frozen) and the policy's."""
    model.map_module.janus.model.vqmodel.requires_grad_(False)
    out = []
    for name, module, steps, lr in (
        ("map", model.map_module, cfg.map_steps, cfg.map_lr),
        ("action", model.policy, cfg.policy_steps, cfg.policy_lr),
    ):
        params = [p for p in module.parameters() if p.requires_grad]
        warmup = min(cfg.warmup_steps, max(1, steps // 5))
        out.append({"params": params, "lr": lr, "name": name, "steps": steps, "base": lr,
                    "warmup": warmup})  # fmt: skip
    return out


@torch.no_grad()
def answer_check(model, samples: list[BackboneSample], batch: int) -> dict:
    """The policy's greedy answers as served (on the map module's greedy, decoded map):
    the share that parse, and that agree with the expert on the first action and on the
    whole chunk."""
    model.eval()
    valid = first = whole = 0
    for k in range(0, len(samples), batch):
        part = samples[k : k + batch]
        ctx = context(model, part)
        maps = model.bev_tokenizer.embed_codes(model.map_module.generate(ctx).tokens)
        answers = model.policy.generate(ctx, maps, GREEDY, None).tokens
        for (actions, ok), s in zip(model.policy.net.actions(answers), part, strict=True):
            valid += ok
            first += bool(actions) and actions[0] == s.expert[0]
            whole += tuple(actions[: len(s.expert)]) == tuple(s.expert)
    n = max(1, len(samples))
    return {"samples": len(samples), "valid_frac": valid / n, "first_action_agreement":
            first / n, "chunk_agreement": whole / n}  # fmt: skip


def run_janus_spt(cfg: SPTConfig, init: Path):
    """The whole job on one process; returns the trained `JanusBackboneModel`."""
    from mapdream.backbones.janus.model import JanusBackboneModel

    d = tu.setup_distributed(cfg.device)
    if d.world > 1:
        raise ValueError("the janus backbone's SPT runs in one process (no torchrun yet)")
    for name in ("map_steps", "policy_steps", "batch_size", "log_every"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1")
    tu.check_precision(cfg.precision)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    for held in ("checkpoint", "metrics.jsonl"):
        if (out / held).exists():
            raise FileExistsError(f"{out} holds a run ({held}): pass a new --out")
    model = JanusBackboneModel.load(init, limits=tu.checkpoint_limits()).to(d.device)
    table = SampleTable(cfg.data, 1, d.is_main)
    data = JanusSamples(table, model)
    metrics = tu.MetricsLog(out / "metrics.jsonl")
    metrics.write({"stage": "config", "spt": dataclasses.asdict(cfg), "backbone": JANUS,
                   "init": str(init), "init_version": model.version, "samples": len(table),
                   "parameters": model.n_parameters()})  # fmt: skip
    groups = _groups(model, cfg)
    opt = torch.optim.AdamW(groups, weight_decay=cfg.weight_decay)
    params = [p for g in groups for p in g["params"]]
    total = max(cfg.map_steps, cfg.policy_steps)
    torch.manual_seed(cfg.seed)
    model.train()
    model.map_module.janus.model.vqmodel.eval()  # frozen, as it tokenizes when served
    bar = tqdm(total=total, desc="janus spt", file=sys.stderr)
    acc: dict[str, float] = {}
    n_acc, t0 = 0, time.perf_counter()
    for step in range(total):
        for g in opt.param_groups:
            live = step < g["steps"]
            g["lr"] = tu.cosine_lr(step, g["steps"], g["base"], g["warmup"], cfg.min_lr_frac)
            g["lr"] *= live
        parts = tuple(g["name"] for g in opt.param_groups if step < g["steps"])
        batch = data.batch(table.draw(cfg.batch_size, cfg.seed, STAGE, step, d.rank))
        with tu.autocast(cfg.precision, d.device):  # the losses come out float32
            losses = spt_losses(model, batch, parts)
        opt.zero_grad(set_to_none=True)
        losses["total"].backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()
        for k, v in losses.items():
            acc[k] = acc.get(k, 0.0) + v.item()
        acc["grad_norm"] = acc.get("grad_norm", 0.0) + float(grad_norm)
        n_acc += 1
        if (step + 1) % cfg.log_every == 0 or step + 1 == total:
            rec = {"stage": "janus", "step": step + 1, "loss": acc["total"] / n_acc}
            rec |= {f"{k}_loss": acc[k] / n_acc for k in ("map", "action") if k in acc}
            rec |= {"grad_norm": acc["grad_norm"] / n_acc}
            rec |= {f"lr_{g['name']}": g["lr"] for g in opt.param_groups}
            rec["samples_per_s"] = n_acc * cfg.batch_size / (time.perf_counter() - t0)
            rec |= tu.peak_memory(d.device)
            metrics.write(rec)
            bar.set_postfix(loss=f"{rec['loss']:.3f}", samples_s=f"{rec['samples_per_s']:.1f}")
            acc, n_acc, t0 = {}, 0, time.perf_counter()
        bar.update(1)
    bar.close()
    n_check = min(ANSWER_SAMPLES, 4 * cfg.batch_size, len(table))  # a cost like 4 steps
    check_idx = table.draw(n_check, cfg.seed, STAGE + 1, 0, d.rank)
    answers = answer_check(model, data.batch(check_idx), n_check)
    metrics.write({"stage": "answers", "on": "training samples", **answers})
    model = model.cpu()
    version = f"spt-janus-{model.config.size}-seed{cfg.seed}"
    model.save(out / "checkpoint", version, " ".join(sys.argv))
    # verify what was written
    JanusBackboneModel.load(out / "checkpoint", limits=tu.checkpoint_limits())
    rows = [r for r in metrics.read() if r.get("stage") == "janus"]
    tu.plot_curves(rows, ("map_loss", "action_loss"), out / "plots" / "janus_loss.png",
                   "janus SPT losses")  # fmt: skip
    print(f"spt: greedy answers on {answers['samples']} training samples: "
          f"{answers['valid_frac']:.0%} parse, {answers['first_action_agreement']:.0%} first "
          f"actions and {answers['chunk_agreement']:.0%} chunks as the expert's")  # fmt: skip
    print(f"spt: checkpoint {version} (janus, {total} steps) written to {out / 'checkpoint'}; "
          f"losses plotted in {out / 'plots'}")  # fmt: skip
    return model.eval()


def run_cli(args: argparse.Namespace, init: Path) -> int:
    """`mapdream-trainer spt --init-from <janus checkpoint>`: flags checked, then the run;
    a user's mistake is one `error:` line."""
    try:
        check_args(args)
        values = tu.config_values(args, SPTConfig, SMOKE if args.smoke else None)
        run_janus_spt(SPTConfig(**values), init)
    except (ValueError, FileNotFoundError, FileExistsError, CheckpointError) as err:
        raise SystemExit(f"error: {err}") from None
    finally:
        tu.teardown_distributed()
    return 0
