"""The map module's decode on each execution path, side by side in one run (issue 42).

Times the map module's whole decode of one step (its prefix after the cached instruction,
then its 36 tokens, with the KV cache; `MapModule.generate` as the step calls it) at batch
1, 8 and 16 on eager torch (1 and 2 threads) and on ONNX Runtime (1 and 2 intra-op threads,
its idle threads spinning or not), the paths interleaved round by round so that the load of
a shared machine falls on all of them alike; medians over the rounds, and ratios to eager
torch at 1 thread. Then whether ONNX Runtime and torch slow each other in one process: a
torch matmul loop in a thread beside the ORT decode, each against its time alone. Optional
(`--compile`): `torch.compile` of the decode step at fixed batch buckets.

    python bench/runtime_bench.py --repeats 21 [--json out.json] [--compile]
"""

from __future__ import annotations

import argparse
import json
import statistics
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from mapdream.model.decoding import GREEDY
from mapdream.model.mapdream_model import MapDreamModel
from mapdream.model.transformer import PrefixKV
from mapdream.pipeline import new_session, step, step_context
from mapdream.runtime.compiled import CompiledDecoder
from mapdream.runtime.modules import OrtRuntime, map_generate
from mapdream.runtime.ort_decoder import OrtConfig
from mapdream_bench.timing import interleaved, with_threads

CHECKPOINT = Path(__file__).resolve().parents[1] / "mapdream" / "checkpoints" / "default"
INSTRUCTIONS = [
    "Exit the bedroom and turn left. Walk down the hallway past the blue sofa and go through "
    "the second door on the right into the kitchen. Stop next to the white fridge.",
    "Go up the stairs and wait by the plant.",
    "Turn around, walk through the dining room and stop in front of the fireplace.",
    "Leave the bathroom, go left down the corridor and stop at the open door.",
]


def step_contexts(model: MapDreamModel, batch: int, steps: int = 9, seed: int = 0):
    """A step context of `batch` sessions whose histories are full (as mid-episode), and
    the instruction keys/values the step would have cached for them."""
    rng = np.random.default_rng(seed)
    sessions = [new_session(model, INSTRUCTIONS[i % len(INSTRUCTIONS)]) for i in range(batch)]
    for _ in range(steps):
        frames = [[rng.integers(0, 256, (128, 128, 3), dtype=np.uint8)] for _ in sessions]
        step(model, sessions, frames)
    ctx = step_context(model, sessions)
    mm = model.map_module
    with torch.inference_mode():
        kv = mm.instruction_kv(ctx.instr_ids, ctx.instr_mask)
    return ctx, PrefixKV(kv.k.clone(), kv.v.clone(), kv.key_mask.clone())


def decode_paths(
    model: MapDreamModel, ctx, kv: PrefixKV, runtimes: dict, two_threads: bool = True
) -> dict:
    mm = model.map_module

    def eager() -> torch.Tensor:
        with torch.inference_mode():
            return mm.generate(ctx, GREEDY, instruction_kv=kv).tokens

    paths = {"torch eager, 1 thread": with_threads(1, eager)}
    for name, rt in runtimes.items():
        paths[name] = with_threads(
            1, lambda rt=rt: map_generate(rt, mm, ctx, instruction_kv=kv).tokens
        )
    if two_threads:  # last: on an oversubscribed machine it is pathological
        paths["torch eager, 2 threads"] = with_threads(2, eager)
    return paths


class MatmulLoop:
    """A torch matmul loop in a thread (1 intra-op thread, the GIL released in each
    product): what a torch stage beside the runtime does. Counts products per second."""

    def __init__(self, rows: int = 880) -> None:
        self.a, self.b = torch.randn(rows, 192), torch.randn(192, 768)
        self.count, self._stop = 0, threading.Event()

    def _loop(self) -> None:
        torch.set_num_threads(1)
        while not self._stop.is_set():
            torch.mm(self.a, self.b)
            self.count += 1

    def rate(self, seconds: float, beside: Callable[[], None] | None = None) -> float:
        """Products per second over `seconds`, with `beside` run in a loop meanwhile."""
        self.count, self._stop = 0, threading.Event()
        worker = threading.Thread(target=self._loop)
        t0 = time.perf_counter()
        worker.start()
        while time.perf_counter() - t0 < seconds:
            if beside is None:
                time.sleep(0.01)
            else:
                beside()
        self._stop.set()
        worker.join()
        return self.count / (time.perf_counter() - t0)


def interference(
    model, ctx, kv, runtimes: dict, seconds: float, repeats: int, rounds: int = 3
) -> list[dict]:
    """Per decode path (eager torch at 1 thread first, the reference for how much any second
    busy thread costs on this machine, then each ORT config): the torch matmul loop's rate
    beside that decode against alone, and the decode's median beside the loop against alone
    (batch of ctx). Alone and beside alternate `rounds` times; medians of the ratios."""
    mm = model.map_module
    loop = MatmulLoop()

    def eager() -> None:
        with torch.inference_mode():
            mm.generate(ctx, GREEDY, instruction_kv=kv)

    decodes = {"torch eager, 1 thread (reference)": with_threads(1, eager)}
    for name, rt in runtimes.items():
        decodes[name] = with_threads(1, lambda rt=rt: map_generate(rt, mm, ctx, instruction_kv=kv))
    rows = []
    for name, decode in decodes.items():
        decode()
        loop_ratio, decode_ratio, alone_ms = [], [], []
        for _ in range(rounds):
            alone_rate = loop.rate(seconds)
            beside_rate = loop.rate(seconds, beside=decode)
            alone = interleaved({"d": decode}, max(3, repeats // 3))["d"]
            times: list[float] = []

            def timed(decode=decode, times=times) -> None:
                t0 = time.perf_counter()
                decode()
                times.append((time.perf_counter() - t0) * 1e3)

            loop.rate(seconds, beside=timed)
            loop_ratio.append(beside_rate / alone_rate)
            decode_ratio.append(statistics.median(times) / alone)
            alone_ms.append(alone)
        rows.append(
            {
                "decode": name,
                "torch_matmul_beside_vs_alone": statistics.median(loop_ratio),
                "decode_beside_torch_vs_alone": statistics.median(decode_ratio),
                "decode_alone_ms": statistics.median(alone_ms),
            }
        )
    return rows


def compiled_step_paths(model: MapDreamModel, ctxs: dict, kv_by_batch: dict) -> dict:
    """`CompiledDecoder` (torch.compile of the prefix and the decode step, one graph per
    batch size: the bucket): seconds to compile each bucket, and its decode path."""
    mm = model.map_module
    decoder = CompiledDecoder(mm.net, mm.codes)
    out = {}
    for b, ctx in ctxs.items():

        def decode(ctx=ctx, kv=kv_by_batch[b]) -> torch.Tensor:
            with torch.inference_mode():
                prefix, mask = mm.prefix(ctx, with_instruction=False)
                return decoder.generate(prefix, mask, mm.bos, mm.n_tokens, start=kv).tokens

        t0 = time.perf_counter()
        with_threads(1, decode)()
        out[b] = {"compile_s": time.perf_counter() - t0, "decode": with_threads(1, decode)}
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=CHECKPOINT)
    parser.add_argument("--batches", default="1,8,16")
    parser.add_argument("--repeats", type=int, default=21)
    parser.add_argument("--seconds", type=float, default=3.0, help="per interference run")
    parser.add_argument("--compile", action="store_true", help="also torch.compile buckets")
    parser.add_argument("--one-thread", action="store_true", help="skip the 2-thread paths")
    parser.add_argument("--settle", type=float, default=0.2, help="pause after each path, s")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    batches = [int(b) for b in args.batches.split(",")]
    if args.repeats < 1 or not batches or min(batches) < 1:
        parser.error("--repeats and every batch size must be >= 1")
    model = MapDreamModel.load(args.checkpoint).eval()
    t0 = time.perf_counter()
    runtimes = {
        "ORT, 1 thread": OrtRuntime(OrtConfig(threads=1)),
        "ORT, 1 thread, spinning": OrtRuntime(OrtConfig(threads=1, spinning=True)),
    }
    if not args.one_thread:
        runtimes["ORT, 2 threads, no spinning"] = OrtRuntime(OrtConfig(threads=2, spinning=False))
        runtimes["ORT, 2 threads, spinning"] = OrtRuntime(OrtConfig(threads=2, spinning=True))
    for rt in runtimes.values():
        rt.decoder(model.map_module.net, model.map_module.codes)
    export_s = (time.perf_counter() - t0) / len(runtimes)
    ctxs, kvs = {}, {}
    for b in batches:
        ctxs[b], kvs[b] = step_contexts(model, b)
    compiled = compiled_step_paths(model, ctxs, kvs) if args.compile else {}
    report: dict = {"export_and_session_s": export_s, "batches": {}, "repeats": args.repeats}
    for b in batches:
        paths = decode_paths(model, ctxs[b], kvs[b], runtimes, not args.one_thread)
        if b in compiled:
            paths["torch.compile (bucket), 1 thread"] = compiled[b]["decode"]
        medians = interleaved(paths, args.repeats, settle_s=args.settle)
        base = medians["torch eager, 1 thread"]
        reference = paths["torch eager, 1 thread"]()
        report["batches"][b] = {
            name: {
                "median_ms": ms,
                "vs_eager_1_thread": ms / base,
                "steps_per_s": b * 1e3 / ms,
                "same_tokens_as_eager": bool(torch.equal(paths[name](), reference)),
            }
            for name, ms in medians.items()
        }
        if b in compiled:
            report["batches"][b]["torch.compile (bucket), 1 thread"]["compile_s"] = compiled[b][
                "compile_s"
            ]
    b_int = 8 if 8 in batches else batches[0]
    report["interference_batch"] = b_int
    report["interference"] = interference(
        model, ctxs[b_int], kvs[b_int], runtimes, args.seconds, args.repeats
    )
    print_report(report, args.repeats)
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))
    return 0


def print_report(report: dict, repeats: int) -> None:
    batches = list(report["batches"])
    names = list(report["batches"][batches[0]])
    print(f"map module decode (prefix + 36 tokens), median of {repeats}; ms (x eager 1 thread);")
    print("every path's greedy tokens compared with eager torch's (a mismatch is flagged)")
    print("| path | " + " | ".join(f"batch {b}" for b in batches) + " |")
    print("|---|" + "---|" * len(batches))
    for name in names:
        cells = []
        for b in batches:
            row = report["batches"][b].get(name)
            if row is None:
                cells.append("-")
                continue
            same = "" if row["same_tokens_as_eager"] else ", TOKENS DIFFER"
            cells.append(f"{row['median_ms']:.1f} ({row['vs_eager_1_thread']:.2f}x{same})")
        print(f"| {name} | " + " | ".join(cells) + " |")
    print(f"\nexport + session build per runtime: {report['export_and_session_s']:.1f} s")
    print(f"\none process, batch {report['interference_batch']}: torch matmul loop (1 thread) "
          "beside each decode, and the converse")  # fmt: skip
    print("| decode path | torch matmul rate beside / alone | decode time beside / alone |")
    print("|---|---|---|")
    for row in report["interference"]:
        print(f"| {row['decode']} | {row['torch_matmul_beside_vs_alone']:.2f} | "
              f"{row['decode_beside_torch_vs_alone']:.2f} |")  # fmt: skip


if __name__ == "__main__":
    raise SystemExit(main())
