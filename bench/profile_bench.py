"""`mapdream-bench profile`: where a step's time goes, per batch size and kind of operator.

For each batch size: the step's p50 and its stages (as `mapdream-bench model` times them),
then a few steps under torch.profiler, their ATen operators grouped by kind (matmul,
attention, norms, activations, memory moves, softmax and choice, convolutions, the rest):
calls per step (nested ones included) and each kind's share of the operators' own time. The
profiler adds a fixed cost to every operator, so the shares are what to read, not the
profiled milliseconds. `ops_per_step` counts the operators Python called (no nested ones);
`dispatch_floor_ms` is that count times what one trivial operator costs from Python here:
the part of the step no faster kernel can remove while the step is this many operators
(issue 42).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
from torch.profiler import ProfilerActivity, profile

from mapdream.model.mapdream_model import MapDreamModel
from mapdream.pipeline import new_session, step
from mapdream_bench.model_bench import INSTRUCTION, load_or_build, time_steps

# kinds of ATen operator, by a substring of their name (the first that matches)
KINDS = {
    "matmul": ("addmm", "aten::mm", "bmm", "matmul", "linear", "baddbmm"),
    "attention": ("scaled_dot_product", "flash_attention"),
    "norm": ("layer_norm", "group_norm", "batch_norm"),
    "activation": ("gelu", "silu", "relu", "sigmoid", "tanh"),
    "softmax_choice": ("softmax", "argmax", "topk", "multinomial", "nan_to_num", "gather"),
    "convolution": ("conv", "pool", "upsample"),
    "memory": (
        "copy", "cat", "index", "empty", "as_strided", "slice", "select", "view", "reshape",
        "permute", "transpose", "expand", "contiguous", "clone", "stack", "repeat", "unsqueeze",
        "squeeze", "split", "chunk", "fill", "zeros", "ones", "to", "_to_copy", "t",
    ),
}  # fmt: skip


def kind_of(op: str) -> str:
    """The kind of an ATen operator's name (`aten::addmm` -> matmul); "other" if none."""
    name = op.removeprefix("aten::")
    for kind, parts in KINDS.items():
        if any(p.removeprefix("aten::") in name for p in parts if len(p) > 2):
            return kind
        if name in parts:  # short names ("t", "to") only as a whole
            return kind
    return "other"


def dispatch_us(repeats: int = 20000) -> float:
    """What one trivial ATen operator costs here, microseconds (a 1-element add)."""
    x = torch.zeros(1)
    for _ in range(1000):
        x.add(1.0)
    t0 = time.perf_counter()
    for _ in range(repeats):
        x.add(1.0)
    return (time.perf_counter() - t0) / repeats * 1e6


def profile_batch(model: MapDreamModel, batch: int, steps: int) -> dict:
    """Operators per step of `batch` sessions, by kind: calls and share of their own time."""
    rng = np.random.default_rng(1)
    sessions = [new_session(model, INSTRUCTION) for _ in range(batch)]

    def frames() -> list[list[np.ndarray]]:
        return [[rng.integers(0, 256, (128, 128, 3), dtype=np.uint8)] for _ in sessions]

    for _ in range(3):
        step(model, sessions, frames())
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(steps):
            step(model, sessions, frames())
    calls: dict[str, float] = {}
    own_us: dict[str, float] = {}
    for event in prof.key_averages():
        kind = kind_of(event.key)
        calls[kind] = calls.get(kind, 0.0) + event.count / steps
        own_us[kind] = own_us.get(kind, 0.0) + event.self_cpu_time_total / steps
    total = sum(own_us.values()) or 1.0
    order = sorted(own_us, key=own_us.get, reverse=True)
    top = sum(1 for e in prof.events() if e.cpu_parent is None)  # what Python dispatched
    return {
        "ops_per_step": round(top / steps),
        "ops_per_step_nested": round(sum(calls.values())),
        "kinds": {
            k: {"calls_per_step": round(calls[k]), "share": round(own_us[k] / total, 3)}
            for k in order
        },
    }


def run_profile_bench(
    checkpoint: Path | None, batches: list[int], steps: int, threads: int
) -> dict:
    """The figures of `mapdream-bench profile` (one JSON object)."""
    torch.set_num_threads(threads)
    model = load_or_build(checkpoint)
    per_op = dispatch_us()
    out: dict = {
        "model_version": model.version,
        "threads": threads,
        "dispatch_us_per_op": round(per_op, 2),
        "batches": {},
    }
    with torch.inference_mode():
        for batch in batches:
            timed = time_steps(model, batch, steps)
            ops = profile_batch(model, batch, max(2, steps // 3))
            floor = ops["ops_per_step"] * per_op / 1e3
            out["batches"][str(batch)] = {
                "p50_ms": timed["p50_ms"],
                "steps_per_s": timed["steps_per_s"],
                "stages_p50_ms": timed["stages_p50_ms"],
                "dispatch_floor_ms": round(floor, 1),
                "dispatch_share_of_p50": round(floor / timed["p50_ms"], 3),
                **ops,
            }
    return out
