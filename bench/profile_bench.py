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

`regions`: the same steps split by where they run (each transformer's prefix forward and its
per-token decode steps, the stop gate's reader, the frame encoder, the BEV decoder), timed
without the profiler, with each region's FLOPs (torch's FlopCounterMode) and the GFLOP/s it
reaches: the prefixes are matmul-bound at batch 8, the decode steps dispatch-bound at any
batch (issue 42, docs/experiments/batch8-profile.md). `rest_ms` is the step's p50 minus the
regions: Python, the heads and token choice, the context, the results.
"""

from __future__ import annotations

import contextlib
import statistics
import time
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch
from torch.profiler import ProfilerActivity, profile
from torch.utils.flop_counter import FlopCounterMode

from mapdream.model.mapdream_model import MapDreamModel
from mapdream.model.transformer import Transformer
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


# the Transformer methods a step runs: whole chunks, last-position-only chunks, cache fills
# and single decode steps (the label's part after the dot: "prefix" for chunks of T > 1)
_NET_METHODS = ("forward", "last_hidden", "write_cache", "decode_step")


def _region_modules(model: MapDreamModel) -> dict[str, torch.nn.Module]:
    """The step's regions by name: each compact transformer, the frame encoder and the BEV
    decoder (whichever this model has; a transformers backbone has none of the nets)."""
    found: dict[str, torch.nn.Module] = {}
    for name, path in (
        ("map", "map_module.net"),
        ("policy", "policy.net"),
        ("gate", "stop_gate.reader.net"),
        ("frame_encoder", "frame_encoder"),
        ("bev_decoder", "bev_tokenizer.decoder"),
    ):
        module: object = model
        for part in path.split("."):
            module = getattr(module, part, None)
        if isinstance(module, torch.nn.Module):
            found[name] = module
    return found


@contextlib.contextmanager
def timed_regions(
    model: MapDreamModel, counter: FlopCounterMode | None = None
) -> Iterator[dict[str, list[float]]]:
    """Within the block, every call of a region adds [seconds, FLOPs] to its entry (FLOPs
    read from `counter` when given, else 0); the methods are restored afterwards."""
    totals: dict[str, list[float]] = defaultdict(lambda: [0.0, 0.0])
    patched: list[tuple[torch.nn.Module, str]] = []

    def wrap(module: torch.nn.Module, method: str, name: str) -> None:
        inner = getattr(module, method)

        def timed(*args, **kwargs):
            label = name
            if isinstance(module, Transformer):
                label += ".tokens" if args[0].shape[1] == 1 else ".prefix"
            flops = counter.get_total_flops() if counter is not None else 0
            t0 = time.perf_counter()
            out = inner(*args, **kwargs)
            totals[label][0] += time.perf_counter() - t0
            if counter is not None:
                totals[label][1] += counter.get_total_flops() - flops
            return out

        setattr(module, method, timed)  # an instance attribute shadows the class's method
        patched.append((module, method))

    for name, module in _region_modules(model).items():
        methods = _NET_METHODS if isinstance(module, Transformer) else ("forward",)
        for method in methods:
            if hasattr(module, method):
                wrap(module, method, name)
    try:
        yield totals
    finally:
        for module, method in patched:
            delattr(module, method)


def region_figures(model: MapDreamModel, batch: int, steps: int, p50_ms: float) -> dict:
    """Per region: ms per step (median over `steps` steps), MFLOP per step and GFLOP/s;
    `rest_ms`: `p50_ms` minus the regions."""
    rng = np.random.default_rng(2)
    sessions = [new_session(model, INSTRUCTION) for _ in range(batch)]

    def frames() -> list[list[np.ndarray]]:
        return [[rng.integers(0, 256, (128, 128, 3), dtype=np.uint8)] for _ in sessions]

    for _ in range(model.config.history_frames + 1):  # a full history, as the timed steps
        step(model, sessions, frames())
    per_step: dict[str, list[float]] = defaultdict(list)
    for _ in range(steps):
        with timed_regions(model) as totals:
            step(model, sessions, frames())
        for label, (seconds, _) in totals.items():
            per_step[label].append(seconds * 1e3)
    counter = FlopCounterMode(display=False)
    with counter, timed_regions(model, counter) as counted:
        step(model, sessions, frames())
    regions = {}
    for label in sorted(per_step):
        ms = statistics.median(per_step[label])
        mflop = counted[label][1] / 1e6
        regions[label] = {
            "ms": round(ms, 2),
            "mflop": round(mflop, 1),
            "gflop_per_s": round(mflop / ms, 1) if ms > 0 else None,
        }
    rest = p50_ms - sum(r["ms"] for r in regions.values())
    return {"regions": regions, "rest_ms": round(rest, 1)}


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
            regions = region_figures(model, batch, max(3, steps // 2), timed["p50_ms"])
            floor = ops["ops_per_step"] * per_op / 1e3
            out["batches"][str(batch)] = {
                "p50_ms": timed["p50_ms"],
                "steps_per_s": timed["steps_per_s"],
                "stages_p50_ms": timed["stages_p50_ms"],
                "dispatch_floor_ms": round(floor, 1),
                "dispatch_share_of_p50": round(floor / timed["p50_ms"], 3),
                **ops,
                **regions,
            }
    return out
