"""Can the instruction alone say which way the path goes? A probe of the text pathway.

The map probe found the generated map's goal direction deaf to the instruction (swapping it
moves the goal direction by under a point), while the policy follows an opening "turn
left". Two questions choose the next lever, and neither needs a frame:

- does the trained map module's instruction prefix encode the way at all? A small head on
  its frozen hidden state at the instruction's last token (the map module is causal and
  reads the instruction first, so that state is exactly what it computes when serving);
- how much does the same transformer, trained from scratch on this task alone, learn from
  more instructions (1,200 is what `collect` renders; `data episodes` writes any number
  without rendering)?

Targets, in the start pose's frame (right, ahead), from the episode file alone: the first
leg (the reference path's point `FIRST_LEG_M` along it, where the opening turn points) and
the goal (straight line). A prediction counts within 45 deg, as in the map probe.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import time
from collections import defaultdict
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file
from torch import nn
from tqdm import tqdm

from mapdream.model.mapdream_model import MapDreamModel
from mapdream.model.poses import egocentric_offset
from mapdream.model.text_tokenizer import TextTokenizer
from mapdream.model.transformer import Transformer, init_weights
from mapdream.sim.episode import Episode
from mapdream.sim.r2r_format import read_episodes
from mapdream.sim.scene import quaternion_to_heading
from mapdream_trainer.goal_head import goal_hits, goal_loss

FIRST_LEG_M = 2.0
READER_FILE = "reader.safetensors"  # the from-scratch reader's text embedding and transformer
TARGETS = ("first_leg", "goal")
COS_45 = math.cos(math.radians(45))


def in_start_frame(episode: Episode, x: float, z: float) -> tuple[float, float]:
    """(right, ahead) of the floor point (x, z) seen from the episode's start pose."""
    theta = quaternion_to_heading(episode.start_rotation)
    dx, dz = x - episode.start_position[0], z - episode.start_position[2]
    ahead, right = egocentric_offset(dx, dz, theta)
    return right, ahead


def point_along(path: list[list[float]], distance_m: float) -> tuple[float, float]:
    """The floor point `distance_m` along a polyline of [x, y, z] points (its end if shorter)."""
    for a, b in itertools.pairwise(path):
        seg = math.hypot(b[0] - a[0], b[2] - a[2])
        if seg >= distance_m and seg > 0:
            f = distance_m / seg
            return a[0] + f * (b[0] - a[0]), a[2] + f * (b[2] - a[2])
        distance_m -= seg
    return path[-1][0], path[-1][2]


def targets(episode: Episode) -> np.ndarray:
    """Unit (right, ahead) vectors (2, 2): the first leg's direction, then the goal's."""
    points = (
        point_along(episode.reference_path, FIRST_LEG_M),
        tuple(episode.goal_position[::2]),
    )
    out = np.zeros((2, 2), np.float32)
    for i, (x, z) in enumerate(points):
        v = np.array(in_start_frame(episode, x, z), np.float32)
        n = float(np.linalg.norm(v))
        out[i] = v / n if n > 1e-6 else (0.0, 1.0)
    return out


def first_per_scene(episodes: list[Episode], k: int | None) -> list[Episode]:
    """The first k episodes of each house, in file order (all with k None)."""
    seen: dict[str, int] = defaultdict(int)
    kept = []
    for ep in episodes:
        if k is None or seen[ep.scene_id] < k:
            kept.append(ep)
        seen[ep.scene_id] += 1
    return kept


class InstructionReader(nn.Module):
    """Instruction ids -> one (right, ahead) 2-vector per target, read at the last token.

    `text`/`net`: an embedding and a causal `Transformer` (a trained map module's, for the
    frozen probe, else fresh ones of its shape).
    """

    def __init__(self, text: nn.Embedding, net: Transformer, frozen: bool) -> None:
        super().__init__()
        self.text, self.net, self.frozen = text, net, frozen
        d = net.cfg.d_model
        self.head = nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, 2 * len(TARGETS)))
        if frozen:
            for p in [*text.parameters(), *net.parameters()]:
                p.requires_grad_(False)

    def features(self, ids: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """(B, L) ids and mask -> the hidden state at each instruction's last token (B, d)."""
        n = mask.long().sum(1).clamp(min=1)
        width = int(n.max())  # causal: the padding after the longest one changes nothing
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.frozen):
            h = self.net(self.text(ids[:, :width]), mask[:, :width])  # (B, width, d)
        return h[torch.arange(len(h)), n - 1]

    def forward(self, ids: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """(B, L) ids and mask -> (B, len(TARGETS), 2)."""
        return self.predict(self.features(ids, mask))

    def predict(self, features: torch.Tensor) -> torch.Tensor:
        """Features (B, d) -> (B, len(TARGETS), 2)."""
        return self.head(features).view(len(features), len(TARGETS), 2)


@dataclass(frozen=True)
class InstructionProbeConfig:
    """One run of the instruction probe."""

    train: Path  # a train split's json.gz (`data episodes --split train`)
    val: Path  # the held-out split's json.gz (val_unseen)
    checkpoint: Path  # the model whose tokenizer (and, with --frozen, map module) is used
    per_scene: int | None = None  # the first N training episodes of each house (all: None)
    frozen: bool = False  # a head on the checkpoint's frozen map module, else from scratch
    steps: int = 1500
    batch: int = 64
    lr: float = 1e-3
    seed: int = 0
    out: Path | None = None  # also write instruction_probe.json here

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch < 1:
            raise ValueError(f"--steps and --batch must be >= 1, got {self.steps}, {self.batch}")
        if self.per_scene is not None and self.per_scene < 1:
            raise ValueError(f"--per-scene must be >= 1, got {self.per_scene}")
        for path in (self.train, self.val):
            if not path.is_file():
                raise FileNotFoundError(
                    f"no episode file {path} (write one: `mapdream-trainer data episodes`)"
                )


def encode(
    tokenizer: TextTokenizer, episodes: list[Episode], max_tokens: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """ids (N, L), mask (N, L) and targets (N, 2, 2) of the episodes."""
    ids, mask = tokenizer.encode_batch([e.instruction_text for e in episodes], max_tokens)
    return ids, mask, torch.from_numpy(np.stack([targets(e) for e in episodes]))


def hits(pred: torch.Tensor, target: torch.Tensor) -> dict[str, float]:
    """Share within 45 deg, per target, of predictions (N, T, 2) against targets (N, T, 2)."""
    valid = torch.ones(len(pred), dtype=torch.bool)
    return {k: goal_hits(pred[:, i], target[:, i], valid) for i, k in enumerate(TARGETS)}


def baselines(train_t: torch.Tensor, val_t: torch.Tensor) -> dict[str, dict[str, float]]:
    """Instruction-blind predictions: always straight ahead, and the training set's mean
    direction of each target (the best constant under the cosine loss)."""
    ahead = torch.tensor([0.0, 1.0]).expand_as(val_t)
    mean = train_t.mean(0, keepdim=True).expand_as(val_t)
    return {"straight_ahead": hits(ahead, val_t), "mean_direction": hits(mean, val_t)}


def build_reader(cfg: InstructionProbeConfig) -> tuple[InstructionReader, TextTokenizer, int]:
    """The reader, the checkpoint's tokenizer and its instruction length."""
    model = MapDreamModel.load(cfg.checkpoint)
    mm = model.map_module
    max_tokens = model.config.instruction_max_tokens
    if cfg.frozen:
        return InstructionReader(mm.text, mm.net, frozen=True), model.tokenizer, max_tokens
    torch.manual_seed(cfg.seed)
    text = nn.Embedding(mm.text.num_embeddings, mm.text.embedding_dim)
    net = Transformer(mm.net.cfg)
    init_weights(text)
    init_weights(net)
    return InstructionReader(text, net, frozen=False), model.tokenizer, max_tokens


def run(cfg: InstructionProbeConfig, progress: bool = True) -> dict:
    """Train the reader on the train file's instructions; its hits on the val file's."""
    t0 = time.perf_counter()
    reader, tokenizer, max_tokens = build_reader(cfg)
    train_eps = first_per_scene(read_episodes(cfg.train)[0], cfg.per_scene)
    val_eps = read_episodes(cfg.val)[0]
    tr_ids, tr_mask, tr_t = encode(tokenizer, train_eps, max_tokens)
    va_ids, va_mask, va_t = encode(tokenizer, val_eps, max_tokens)
    params = [p for p in reader.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=0.01)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, cfg.lr, total_steps=cfg.steps)
    gen = torch.Generator().manual_seed(cfg.seed)
    valid = torch.ones(cfg.batch, dtype=torch.bool)
    reader.train()
    frozen_features = None
    if cfg.frozen:  # the trunk never changes: read every instruction once
        with torch.no_grad():
            frozen_features = _features(reader, tr_ids, tr_mask)
    bar = tqdm(range(cfg.steps), desc="instruction probe", disable=not progress)
    for _ in bar:
        idx = torch.randint(len(train_eps), (cfg.batch,), generator=gen)
        if frozen_features is not None:
            pred = reader.predict(frozen_features[idx])
        else:
            pred = reader(tr_ids[idx], tr_mask[idx])
        loss = sum(goal_loss(pred[:, i], tr_t[idx, i], valid) for i in range(len(TARGETS)))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        bar.set_postfix(loss=f"{loss.item():.3f}", refresh=False)
    reader.eval()
    with torch.no_grad():
        train_hits = hits(reader.predict(_features(reader, tr_ids, tr_mask)), tr_t)
        val_hits = hits(reader.predict(_features(reader, va_ids, va_mask)), va_t)
    report = {
        "config": {k: str(v) if isinstance(v, Path) else v for k, v in asdict(cfg).items()},
        "train_instructions": len(train_eps),
        "val_instructions": len(val_eps),
        "train_hits": train_hits,
        "val_hits": val_hits,
        "val_baselines": baselines(tr_t, va_t),
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    if cfg.out is not None:
        cfg.out.mkdir(parents=True, exist_ok=True)
        (cfg.out / "instruction_probe.json").write_text(json.dumps(report, indent=2) + "\n")
        if not cfg.frozen:  # a text-pretrained start for a map stage (`spt --init-map-text`)
            trunk = {k: v for k, v in reader.state_dict().items() if not k.startswith("head.")}
            save_file(trunk, cfg.out / READER_FILE)
    return report


def _features(reader: InstructionReader, ids: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    parts = [reader.features(ids[s : s + 256], mask[s : s + 256]) for s in range(0, len(ids), 256)]
    return torch.cat(parts)


def format_markdown(r: dict) -> str:
    """The report as a small table: val hits of the reader against the blind baselines."""
    rows = [
        ("reader", r["val_hits"]),
        ("reader, on its training instructions", r["train_hits"]),
        ("always straight ahead", r["val_baselines"]["straight_ahead"]),
        ("the training set's mean direction", r["val_baselines"]["mean_direction"]),
    ]
    kind = "frozen map module + head" if r["config"]["frozen"] else "from scratch"
    out = [
        f"instruction probe ({kind}, {r['train_instructions']} training instructions, "
        f"{r['val_instructions']} held out): within 45 deg",
        "",
        "| prediction | first leg | goal |",
        "|---|---|---|",
    ]
    out += [f"| {name} | {h['first_leg']:.1%} | {h['goal']:.1%} |" for name, h in rows]
    return "\n".join(out)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The `probe-instruction` flags."""
    d = InstructionProbeConfig.__dataclass_fields__
    p.add_argument("--train", type=Path, required=True, help="train episodes (json.gz)")
    p.add_argument("--val", type=Path, required=True, help="held-out episodes (json.gz)")
    p.add_argument(
        "--checkpoint", type=Path, required=True, help="its tokenizer (and --frozen map module)"
    )
    p.add_argument("--per-scene", type=int, help="use the first N train episodes of each house")
    p.add_argument(
        "--frozen", action="store_true", help="train a head on the checkpoint's frozen map module"
    )
    for name in ("steps", "batch", "seed"):
        default = d[name].default
        p.add_argument(f"--{name}", type=int, default=default, help=f"(default {default})")
    p.add_argument("--lr", type=float, default=d["lr"].default, help="(default 1e-3)")
    p.add_argument(
        "--out",
        type=Path,
        help="also write instruction_probe.json here (and, from scratch, the reader's trunk: "
        f"{READER_FILE}, for `spt --init-map-text`)",
    )
    p.add_argument("--json", action="store_true", help="print the JSON report")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run_cli(args: argparse.Namespace) -> int:
    """Entry point of `mapdream-trainer probe-instruction`."""
    try:
        names = [f.name for f in fields(InstructionProbeConfig) if hasattr(args, f.name)]
        cfg = InstructionProbeConfig(**{n: getattr(args, n) for n in names})
        report = run(cfg, progress=not args.no_progress)
    except (ValueError, FileNotFoundError) as err:
        raise SystemExit(f"error: {err}") from None
    print(json.dumps(report, indent=2) if args.json else format_markdown(report))
    return 0
