"""Train the BEV VQ tokenizer for a bounded time and report its reconstruction fidelity.

The paper's map module generates BEV maps as VQ tokens ("Map Supervision"; "BEV Map
Resolution and Token Budget": 96 px -> 36 tokens). This trains `BEVTokenizer` on GT maps
along expert paths of `train` episodes, then reports on `val_unseen` maps (unseen houses):
JSON, a markdown table, and a PNG of GT vs reconstructed maps. Usage:

    .venv/bin/python scripts/bev_tokenizer_report.py --minutes 8 --out /tmp/bev_tokenizer_report
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from safetensors.torch import load_file, save_file

from mapdream.model.bev_tokenizer import BEVTokenizer, codebook_usage, reconstruction_metrics
from mapdream.model.config import BEVTokenizerConfig
from mapdream.sim.bev_maps import collect_bev_maps

METRIC_KEYS = (
    "occupancy_accuracy",
    "occupancy_accuracy_observed",
    "distance_mae",
    "traversable_accuracy",
    "landmark_iou",
    "codebook_usage",
    "code_perplexity",
)


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def train(
    model: BEVTokenizer, maps: np.ndarray, minutes: float, batch: int, lr: float, seed: int
) -> dict[str, float]:
    """AdamW with warm-up and a cosine decay over the time budget; returns throughput."""
    rng = np.random.default_rng(seed)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=0.0)
    budget_s = minutes * 60
    model.train()
    start = time.time()
    step = seen = 0
    window: list[np.ndarray] = []
    while (elapsed := time.time() - start) < budget_s:
        frac = elapsed / budget_s
        # linear warm-up over 100 steps, then cosine to 5% of lr by the end of the budget
        scale = min(1.0, (step + 1) / 100) * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * frac)))
        for g in opt.param_groups:
            g["lr"] = lr * scale
        idx = rng.integers(0, len(maps), batch)
        x = maps[idx]  # (B, S, S, 3)
        flip = rng.random(batch) < 0.5  # a mirrored house is a valid house: flip left-right
        x[flip] = x[flip, :, ::-1]
        x = torch.from_numpy(np.ascontiguousarray(x))
        loss, parts = model.loss(x)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        seen += batch
        if step % 50 == 0:
            with torch.no_grad():
                window.append(model.encode(x[:16]).numpy())
            window = window[-10:]
            used = codebook_usage(
                torch.from_numpy(np.concatenate(window)), model.config.codebook_size
            )
            log(
                f"step {step:5d}  {elapsed:6.0f}s  {seen / elapsed:6.1f} maps/s  "
                f"loss {loss.item():.3f}  "
                + "  ".join(f"{k} {v:.3f}" for k, v in parts.items())
                + f"  usage(last 10 logs) {used:.2f}"
            )
    elapsed = time.time() - start
    return {
        "train_steps": step,
        "train_maps": seen,
        "train_s": elapsed,
        "train_maps_per_s": seen / elapsed,
    }


@torch.no_grad()
def evaluate(model: BEVTokenizer, maps: np.ndarray, batch: int = 128) -> tuple[dict, np.ndarray]:
    """Encode/decode every map; metrics pooled over all of them, and the reconstructions."""
    model.eval()
    recs, toks = [], []
    start = time.time()
    for i in range(0, len(maps), batch):
        t = model.encode(torch.from_numpy(maps[i : i + batch]))
        toks.append(t)
        recs.append(model.decode(t))
    elapsed = time.time() - start
    tokens = torch.cat(toks)
    rec = torch.cat(recs)
    metrics = reconstruction_metrics(rec, torch.from_numpy(maps))
    counts = torch.bincount(tokens.flatten(), minlength=model.config.codebook_size).double()
    p = counts / counts.sum()
    metrics["codebook_usage"] = codebook_usage(tokens, model.config.codebook_size)
    metrics["code_perplexity"] = float(torch.exp(-(p[p > 0] * p[p > 0].log()).sum()))
    metrics["encode_decode_maps_per_s"] = len(maps) / elapsed
    metrics["n_maps"] = len(maps)
    return metrics, rec.numpy()


def gallery(gt: np.ndarray, rec: np.ndarray, path: Path, scale: int = 2) -> None:
    """One row per map: GT occupancy / distance / landmark, then the reconstruction's."""
    s = gt.shape[1] * scale
    gap = np.full((s, 8), 64, np.uint8)
    rows = []
    for g, r in zip(gt, rec, strict=True):
        tiles = []
        for src in (g, r):
            for c in range(3):
                tiles.append(cv2.resize(src[..., c], (s, s), interpolation=cv2.INTER_NEAREST))
                tiles.append(gap[:, :2])
            tiles.append(gap)
        rows.append(np.concatenate(tiles, axis=1))
        rows.append(np.full((4, rows[-1].shape[1]), 64, np.uint8))
    body = np.concatenate(rows, axis=0)
    header = np.full((28, body.shape[1]), 0, np.uint8)
    labels = ["GT occ", "GT dist", "GT landmark", "rec occ", "rec dist", "rec landmark"]
    for i, text in enumerate(labels):
        x = (i % 3) * (s + 2) + (i // 3) * (3 * (s + 2) + 8) + 4
        cv2.putText(header, text, (x, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, 255, 1, cv2.LINE_AA)
    cv2.imwrite(str(path), np.concatenate([header, body], axis=0))


def pick_examples(maps: np.ndarray, n: int) -> np.ndarray:
    """n indices, one per equal slice of the set; every other one shows a landmark if it can."""
    has_lm = (maps[..., 2] == 255).reshape(len(maps), -1).any(axis=1)
    edges = np.linspace(0, len(maps), n + 1).astype(int)
    picks = []
    for i, (lo, hi) in enumerate(itertools.pairwise(edges)):
        lm = lo + np.flatnonzero(has_lm[lo:hi])
        picks.append(int(lm[len(lm) // 2]) if i % 2 == 0 and len(lm) else (lo + hi) // 2)
    return np.array(picks)


def time_size(size: int, steps: int, batch: int, threads: int) -> dict[str, float]:
    """Training and encode+decode throughput of the default architecture at `size` px."""
    maps = collect_bev_maps("train", 2, 2, size, every=4)
    torch.manual_seed(0)
    model = BEVTokenizer(BEVTokenizerConfig(bev_size_px=size, vq_warmup_steps=0))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    rng = np.random.default_rng(0)
    times = []
    for i in range(steps + 2):
        x = torch.from_numpy(maps[rng.integers(0, len(maps), batch)])
        t = time.time()
        loss, _ = model.loss(x)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if i >= 2:  # skip the first steps (allocator and kernel warm-up)
            times.append(time.time() - t)
    model.eval()
    x = torch.from_numpy(maps[:batch])
    t = time.time()
    with torch.no_grad():
        model.decode(model.encode(x))
    return {
        "size_px": size,
        "n_tokens": model.n_tokens,
        "threads": threads,
        "batch": batch,
        "train_maps_per_s": batch / float(np.median(times)),
        "encode_decode_maps_per_s": batch / (time.time() - t),
    }


def markdown(report: dict) -> str:
    """The report as markdown tables."""
    tr = report["train"]
    lines = [
        f"## BEV tokenizer, {report['config']['bev_size_px']} px, {report['n_tokens']} tokens, "
        f"{report['params']:,} params",
        "",
        f"Trained {tr['train_s'] / 60:.1f} min ({tr['train_steps']} steps, "
        f"{tr['train_maps']:,} maps, {tr['train_maps_per_s']:.1f} maps/s, "
        f"{report['threads']} threads) on {report['data']['train_maps']:,} train maps.",
        "",
        "| metric | " + " | ".join(report["eval"]) + " |",
        "|---|" + "---|" * len(report["eval"]),
    ]
    for k in METRIC_KEYS:
        lines.append(
            f"| {k} | " + " | ".join(f"{m[k]:.3f}" for m in report["eval"].values()) + " |"
        )
    if report.get("timing"):
        lines += [
            "",
            "| size | tokens | train maps/s | encode+decode maps/s |",
            "|---|---|---|---|",
        ]
        for t in report["timing"]:
            lines.append(
                f"| {t['size_px']} | {t['n_tokens']} | {t['train_maps_per_s']:.1f} | "
                f"{t['encode_decode_maps_per_s']:.1f} |"
            )
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=8.0, help="training time budget")
    p.add_argument("--out", type=Path, default=Path("/tmp/bev_tokenizer_report"))
    p.add_argument("--size", type=int, default=96)
    p.add_argument("--train-scenes", type=int, default=60)
    p.add_argument("--train-episodes", type=int, default=4)
    p.add_argument("--val-scenes", type=int, default=20)
    p.add_argument("--val-episodes", type=int, default=3)
    p.add_argument("--every", type=int, default=2, help="keep every n-th step of a path")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--time-sizes", default="", help="also time these sizes, e.g. 192,384")
    p.add_argument("--examples", type=int, default=6)
    p.add_argument(
        "--load", type=Path, help="start from a saved bev_tokenizer_*.safetensors (from --out)"
    )
    args = p.parse_args()

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.load is not None:  # evaluate a saved tokenizer (train further if --minutes > 0)
        meta = json.loads(args.load.with_suffix(".json").read_text())
        model = BEVTokenizer(BEVTokenizerConfig(**meta))
        model.load_state_dict(load_file(args.load))
        args.size = model.config.bev_size_px
    else:
        model = BEVTokenizer(BEVTokenizerConfig(bev_size_px=args.size))
    train_maps = collect_bev_maps(
        "train", args.train_scenes, args.train_episodes, args.size, args.every
    )
    val_maps = collect_bev_maps(
        "val_unseen", args.val_scenes, args.val_episodes, args.size, args.every
    )
    log(f"{len(train_maps)} train maps, {len(val_maps)} val_unseen maps at {args.size} px")

    n_params = sum(p.numel() for p in model.parameters())
    log(f"BEVTokenizer: {n_params:,} params, {model.n_tokens} tokens")
    stats = train(model, train_maps, args.minutes, args.batch, args.lr, args.seed)

    sub = np.random.default_rng(1).choice(
        len(train_maps), min(len(train_maps), len(val_maps)), replace=False
    )
    train_eval, _ = evaluate(model, train_maps[np.sort(sub)])
    val_eval, val_rec = evaluate(model, val_maps)
    ex = pick_examples(val_maps, args.examples)
    gallery(val_maps[ex], val_rec[ex], args.out / "reconstructions.png")
    # safetensors + JSON config: no pickle, as everywhere in MapDream
    weights = args.out / f"bev_tokenizer_{args.size}.safetensors"
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, weights)
    config = {
        k: list(v) if isinstance(v, tuple) else v
        for k, v in dataclasses.asdict(model.config).items()
    }
    weights.with_suffix(".json").write_text(json.dumps(config))

    timing = []
    for size in [int(s) for s in args.time_sizes.split(",") if s]:
        timing.append(
            time_size(size, steps=5, batch=16 if size <= 192 else 4, threads=args.threads)
        )
        log(f"timing {timing[-1]}")

    report = {
        "config": dataclasses.asdict(model.config),
        "n_tokens": model.n_tokens,
        "params": n_params,
        "threads": args.threads,
        "data": {
            "train_maps": len(train_maps),
            "val_unseen_maps": len(val_maps),
            "train": f"{args.train_scenes} scenes x {args.train_episodes} eps, every {args.every}",
            "val_unseen": f"{args.val_scenes} scenes x {args.val_episodes} eps, every {args.every}",
        },
        "train": stats,
        "eval": {"val_unseen": val_eval, "train (subset)": train_eval},
        "timing": timing,
    }
    (args.out / "report.json").write_text(json.dumps(report, indent=2))
    md = markdown(report)
    (args.out / "report.md").write_text(md)
    print(json.dumps({"train": stats, "val_unseen": val_eval}, indent=2))
    print(md)
    log(f"wrote {args.out}/report.json, report.md, reconstructions.png")


if __name__ == "__main__":
    main()
