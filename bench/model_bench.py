"""`mapdream-bench model`: the step's latency and throughput, where the time goes, and why.

Measures `mapdream.pipeline.step` (the path every caller uses) on this machine at the default
96 px / 36-token budget, batch 1 and batch 8, with the per-stage breakdown; counts the FLOPs
of one step (torch's FlopCounterMode) and relates them to the machine's measured fp32 matmul
throughput; times the 144- and 576-token budgets as in the paper's token-capacity table; and
times the design alternatives the default was chosen against (no KV cache, a d256 x 4 map
module) so the report can say what each choice bought.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from mapdream.backbones.registry import is_compact, load_model
from mapdream.model.config import ModelConfig, TransformerConfig, with_bev_size
from mapdream.model.mapdream_model import MapDreamModel, build_model
from mapdream.model.text_tokenizer import TextTokenizer, reference_instructions
from mapdream.pipeline import new_session, step
from mapdream.runtime import (
    DEFAULT_RUNTIME,
    RUNTIMES,
    check_runtime,
    resolve_runtime,
    runtime_name,
    runtime_of,
    select_runtime,
)
from mapdream_bench.runtime_compare import compare_runtimes

INSTRUCTION = (
    "Exit the bedroom and turn left. Walk down the hallway past the blue sofa and go through "
    "the second door on the right into the kitchen. Stop next to the white fridge."
)


@functools.lru_cache(maxsize=1)
def _bench_tokenizer() -> TextTokenizer:
    """A tokenizer for an untrained model: speed does not depend on what it learned.

    Trained on the real R2R-CE instructions when they are there, else on one built-in
    instruction (a clone without ../shared): the figures do not change, one line says so.
    Trained once: every model the bench builds shares it.
    """
    try:
        texts = reference_instructions() or [INSTRUCTION] * 50
    except FileNotFoundError as err:  # ReferenceDataNotFoundError: no R2R-CE text here
        note = f"note: the bench tokenizer is trained on a built-in instruction: {err}"
        print(note, file=sys.stderr)
        texts = [INSTRUCTION] * 50
    return TextTokenizer.train(texts, vocab_size=2048)


def load_or_build(checkpoint: Path | None, config: ModelConfig | None = None) -> MapDreamModel:
    """The given checkpoint, or an untrained model of `config` (default: ModelConfig())."""
    if checkpoint is not None:
        return load_model(checkpoint)  # whichever backbone its config.json names
    return build_model(config or ModelConfig(), _bench_tokenizer(), seed=0).eval()


def _frames(rng: np.random.Generator, n: int, size: int = 128) -> list[np.ndarray]:
    return [rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for _ in range(n)]


def time_steps(
    model: MapDreamModel,
    batch: int,
    steps: int,
    warmup: int = 9,
    frames: list[list[np.ndarray]] | None = None,
    return_bev: bool = True,
    max_seconds: float | None = None,
) -> dict:
    """Latency of `steps` steps of `batch` sessions, after `warmup` steps fill the history.

    Args:
        frames: per session, the frames it sends in turn (cycled); None: random 128 px ones.
        return_bev: decode the BEV image too (as a server does when a robot asks for it).
        max_seconds: stop the timed steps early once this much time has passed (at least one).
    """
    rng = np.random.default_rng(0)
    sessions = [new_session(model, INSTRUCTION) for _ in range(batch)]

    def next_frames(i: int) -> list[list[np.ndarray]]:
        if frames is None:
            return [_frames(rng, 1) for _ in sessions]
        return [[pool[i % len(pool)]] for pool in frames[:batch]]

    for i in range(warmup):
        step(model, sessions, next_frames(i), return_bev=return_bev)
    totals, stages = [], {}
    t_start = time.perf_counter()
    for i in range(warmup, warmup + steps):
        batch_frames = next_frames(i)
        t0 = time.perf_counter()
        result = step(model, sessions, batch_frames, return_bev=return_bev)[0]
        totals.append((time.perf_counter() - t0) * 1e3)
        for key, ms in result.timings_ms.items():
            stages.setdefault(key, []).append(ms)
        if max_seconds is not None and time.perf_counter() - t_start >= max_seconds:
            break
    return {
        "p50_ms": round(float(np.percentile(totals, 50)), 2),
        "p95_ms": round(float(np.percentile(totals, 95)), 2),
        "p99_ms": round(float(np.percentile(totals, 99)), 2),
        "steps": len(totals) * batch,
        "steps_per_s": round(batch * 1e3 / statistics.mean(totals), 2),
        "stages_p50_ms": {k: round(float(np.median(v)), 2) for k, v in stages.items()},
    }


def step_flops(model: MapDreamModel) -> int:
    """FLOPs of one batch-1 step with a full history (matmuls, convolutions, attention),
    counted on eager torch (ONNX Runtime's work is invisible to torch's counter; the
    graphs compute the same products)."""
    rng = np.random.default_rng(1)
    s = new_session(model, INSTRUCTION)
    name, before = runtime_name(model), runtime_of(model)
    select_runtime(model, "torch")
    try:
        for _ in range(model.config.history_frames):
            step(model, [s], [_frames(rng, 1)])
        counter = FlopCounterMode(display=False)
        with counter:
            step(model, [s], [_frames(rng, 1)])
    finally:
        select_runtime(model, name, before)
    return int(counter.get_total_flops())


def use_runtime(model, name: str) -> None:
    """Decode `model`'s steps on runtime `name` (auto: `resolve_runtime`), as the server and
    the evaluator do: ONNX Runtime's decode step at one thread beside torch's threads."""
    select_runtime(model, resolve_runtime(model, name))


def matmul_gflops(n: int = 512, repeats: int = 40) -> float:
    """Measured fp32 matmul throughput of this machine at the current thread count."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    for _ in range(5):
        a @ b
    t0 = time.perf_counter()
    for _ in range(repeats):
        a @ b
    return 2 * n**3 * repeats / (time.perf_counter() - t0) / 1e9


@torch.inference_mode()
def no_cache_map_ms(model: MapDreamModel, repeats: int = 3) -> float:
    """The map module decoding without its KV cache (the whole sequence rerun per token)."""
    m = model.map_module
    cfg = model.config
    d = cfg.map_module.d_model
    hs = cfg.history_frames * cfg.frame.history_grid**2
    prefix = torch.randn(1, cfg.instruction_max_tokens + hs + cfg.frame.current_grid**2, d)
    mask = torch.ones(1, prefix.shape[1], dtype=torch.bool)
    times = []
    for _ in range(repeats):
        x = torch.cat([prefix, m.bos], dim=1)
        t0 = time.perf_counter()
        for _ in range(m.n_tokens):
            full = torch.ones(1, x.shape[1], dtype=torch.bool)
            full[:, : mask.shape[1]] = mask
            logits = m.net(x, full)[:, -1] @ m.codes.weight.T
            x = torch.cat([x, m.codes(logits.argmax(-1, keepdim=True))], dim=1)
        times.append((time.perf_counter() - t0) * 1e3)
    return round(statistics.median(times), 2)


def compare_latency(
    model: MapDreamModel, baseline: MapDreamModel, steps: int, rounds: int = 3
) -> dict:
    """Batch-1 step p50 of `model` and `baseline`, measured in alternating rounds of the same
    run (a noisy machine slows both alike): the medians of the rounds' p50s, and their ratio."""
    mine, theirs = [], []
    for _ in range(rounds):
        mine.append(time_steps(model, 1, steps)["p50_ms"])
        theirs.append(time_steps(baseline, 1, steps)["p50_ms"])
    p50, base = statistics.median(mine), statistics.median(theirs)
    return {
        "baseline_version": baseline.version,
        "p50_ms_batch1": p50,
        "baseline_p50_ms_batch1": base,
        "ratio": round(p50 / base, 3),
        "rounds_p50_ms": mine,
        "baseline_rounds_p50_ms": theirs,
    }


# Seconds each phase takes at the defaults (--steps 30, --threads 2) on a 2-core x86 CPU,
# for the estimate printed at the start: the phases' shares of one run here (a busy machine,
# 12.8 min) scaled to the 4.5 min of a quiet one (issue 40). Once the first phase has timed
# this machine's batch-1 steps, the estimate is rescaled to them.
REFERENCE_PHASE_S = {
    "batch 1": 33.0,
    "batch 8": 57.0,
    "FLOPs of one step": 17.0,
    "matmul peak": 2.0,
    "144-token budget": 44.0,
    "576-token budget": 72.0,
    "map without KV cache": 21.0,
    "d256 x 4 map module": 23.0,
}
REFERENCE_STEPS = 30
BASELINE_ROUNDS = 3
# the runtimes block at the defaults (torch and ort, batch 1, 8 and 16, interleaved), here
RUNTIMES_PHASE_S = 80.0
RUNTIMES_PHASE = "runtimes side by side"


def runtime_rounds(steps: int) -> dict[int, int]:
    """Timed steps of each runtime per batch size in the runtimes block."""
    return {1: steps, 8: max(steps // 3, 5), 16: max(steps // 5, 4)}


def estimate_s(steps: int, baseline: bool, scale: float = 1.0, runtimes: bool = False) -> float:
    """The bench's expected duration: the reference phases, the step-bound ones scaled by
    `steps` (batch 1, batch 8, the baseline rounds and the runtimes block), all by `scale`
    (this machine)."""
    ref = REFERENCE_PHASE_S
    per_step = ref["batch 1"] / (REFERENCE_STEPS + 9)  # 9 warm-up steps
    total = sum(ref.values()) - ref["batch 1"] - ref["batch 8"]
    total += per_step * (steps + 9)
    total += ref["batch 8"] * (max(steps // 3, 5) + 9) / (max(REFERENCE_STEPS // 3, 5) + 9)
    if baseline:
        total += 2 * BASELINE_ROUNDS * per_step * (steps + 9)
    if runtimes:
        total += RUNTIMES_PHASE_S * (steps + 9) / (REFERENCE_STEPS + 9)
    return total * scale


def _minutes(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 90 else f"{seconds / 60:.1f} min"


class Progress:
    """One stderr line per phase: its number, name, the elapsed time and, after the first
    phase, the estimated time left (from this machine's own batch-1 steps)."""

    def __init__(
        self,
        steps: int,
        baseline: bool,
        out=None,
        clock=time.perf_counter,
        runtimes: bool = False,
    ) -> None:
        self.steps, self.baseline, self.clock = steps, baseline, clock
        self.runtimes = runtimes
        self.out = out if out is not None else sys.stderr
        self.names = [*REFERENCE_PHASE_S, *(["baseline rounds"] if baseline else [])]
        self.names += [RUNTIMES_PHASE] if runtimes else []
        self.t0 = clock()
        self.scale: float | None = None
        self.done = 0

    def say(self, text: str) -> None:
        print(text, file=self.out, flush=True)

    def start(self) -> None:
        estimate = estimate_s(self.steps, self.baseline, runtimes=self.runtimes)
        self.say(
            f"mapdream-bench model: {len(self.names)} phases, about {_minutes(estimate)} on a "
            "2-core CPU at --threads 2; one line per phase follows (stderr)"
        )

    def phase(self, name: str) -> None:
        """Call before each phase, in the order of `names`."""
        elapsed = self.clock() - self.t0
        if self.done == 1 and REFERENCE_PHASE_S["batch 1"] > 0:
            ref_b1 = REFERENCE_PHASE_S["batch 1"] * (self.steps + 9) / (REFERENCE_STEPS + 9)
            self.scale = elapsed / ref_b1
        left = ""
        if self.scale is not None:
            total = estimate_s(self.steps, self.baseline, self.scale, self.runtimes)
            left = f", about {_minutes(max(total - elapsed, 0.0))} left"
        self.done += 1
        self.say(f"[{self.done}/{len(self.names)}] {name} ({_minutes(elapsed)} elapsed{left})")


def backbone_figures(model, steps: int, threads: int, progress: Progress) -> dict:
    """A transformers backbone's figures: step latency at batch 1 and 4 (history full),
    per stage, the parameters and the process's peak resident memory."""
    import resource

    progress.phase("batch 1")
    b1 = time_steps(model, 1, steps, warmup=model.config.history_frames)
    progress.phase("batch 4")
    b4 = time_steps(model, 4, max(steps // 3, 3), warmup=2)
    progress.say(f"done in {_minutes(progress.clock() - progress.t0)}")
    return {
        "model_version": model.version,
        "backbone": json.loads(model.config.to_json()).get("backbone"),
        "threads": threads,
        "device": str(next(model.parameters()).device),
        "bev_tokens": model.config.bev.n_tokens,
        "p50_ms_batch1": b1["p50_ms"],
        "p95_ms_batch1": b1["p95_ms"],
        "steps_per_s_batch1": b1["steps_per_s"],
        "p50_ms_batch4": b4["p50_ms"],
        "steps_per_s_batch4": b4["steps_per_s"],
        "stages_p50_ms_batch1": b1["stages_p50_ms"],
        "stages_p50_ms_batch4": b4["stages_p50_ms"],
        "parameters": model.n_parameters(),
        "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }


def run_model_bench(
    checkpoint: Path | None,
    steps: int = 30,
    threads: int = 2,
    baseline: Path | None = None,
    progress: Progress | None = None,
    runtime: str = DEFAULT_RUNTIME,
    runtimes: tuple[str, ...] = RUNTIMES,
) -> dict:
    """All figures of `mapdream-bench model`, as one dict (`baseline`: also the step
    latency of that checkpoint, measured side by side). `runtime`: where the steps of the
    main figures decode; `runtimes`: those compared side by side in the `runtimes` block
    (none: no block). `progress` reports each phase (default: lines on stderr).

    Raises:
        ValueError: runtime "ort" for a model it does not cover (a Janus backbone).
        RuntimeUnavailableError: runtime "ort" without the `runtime` extra.
    """
    check_runtime(runtime)
    progress = progress or Progress(steps, baseline is not None, runtimes=bool(runtimes))
    progress.start()
    torch.set_num_threads(threads)
    model = load_or_build(checkpoint)
    if not is_compact(model):  # FLOPs, budgets and alternatives are the compact model's
        if runtime != "torch":
            select_runtime(model, runtime)  # refused with the reason: eager torch only
        return backbone_figures(model, steps, threads, progress)
    use_runtime(model, runtime)
    progress.phase("batch 1")
    b1 = time_steps(model, 1, steps)
    progress.phase("batch 8")
    b8 = time_steps(model, 8, max(steps // 3, 5))
    progress.phase("FLOPs of one step")
    flops = step_flops(model)
    progress.phase("matmul peak")
    peak = matmul_gflops()
    achieved = flops / (b1["p50_ms"] / 1e3) / 1e9
    budgets = {}
    for size in (96, 192, 384):
        if size == 96:
            budgets["36"] = {
                "bev_px": 96,
                "p50_ms_batch1": b1["p50_ms"],
                "map_ms": b1["stages_p50_ms"]["map_ms"],
            }
            continue
        bigger_config = with_bev_size(model.config, size)
        progress.phase(f"{bigger_config.bev.n_tokens}-token budget")
        bigger = load_or_build(None, bigger_config)
        use_runtime(bigger, runtime)
        t = time_steps(bigger, 1, 5 if size == 384 else 10, warmup=2)
        budgets[str(bigger.config.bev.n_tokens)] = {
            "bev_px": size,
            "p50_ms_batch1": t["p50_ms"],
            "map_ms": t["stages_p50_ms"]["map_ms"],
        }
    wide = dataclasses.replace(
        ModelConfig(), map_module=TransformerConfig(d_model=256, n_layers=4, n_heads=4, max_len=200)
    )
    progress.phase("map without KV cache")
    without_cache = no_cache_map_ms(model)
    progress.phase("d256 x 4 map module")
    wide_model = load_or_build(None, wide)
    use_runtime(wide_model, runtime)
    alternatives = {
        "map_ms_default_kv_cache": b1["stages_p50_ms"]["map_ms"],
        "map_ms_without_kv_cache": without_cache,
        "map_ms_d256_l4": time_steps(wide_model, 1, 10, warmup=2)["stages_p50_ms"]["map_ms"],
    }
    compared = {}
    if baseline is not None:
        progress.phase("baseline rounds")
        other = MapDreamModel.load(baseline)
        use_runtime(other, runtime)
        compared = {"vs_baseline": compare_latency(model, other, steps)}
    if runtimes:
        progress.phase(RUNTIMES_PHASE)
        block, setup = compare_runtimes(
            model, runtimes, threads, runtime_rounds(steps), flops, peak
        )
        compared |= {"runtimes": block, "runtimes_setup": setup}
    progress.say(f"done in {_minutes(progress.clock() - progress.t0)}")
    return {
        **compared,
        "model_version": model.version,
        "threads": threads,
        "runtime": runtime_name(model),  # "auto" resolved
        "bev_tokens": model.config.bev.n_tokens,
        "p50_ms_batch1": b1["p50_ms"],
        "p95_ms_batch1": b1["p95_ms"],
        "steps_per_s_batch1": b1["steps_per_s"],
        "p50_ms_batch8": b8["p50_ms"],
        "steps_per_s_batch8": b8["steps_per_s"],
        "batch8_speedup": round(b8["steps_per_s"] / b1["steps_per_s"], 2),
        "stages_p50_ms_batch1": b1["stages_p50_ms"],
        "stages_p50_ms_batch8": b8["stages_p50_ms"],
        "flops_per_step": flops,
        "matmul_gflops": round(peak, 1),
        "achieved_gflops_batch1": round(achieved, 2),
        "share_of_matmul_peak_batch1": round(achieved / peak, 4),
        "parameters": model.n_parameters(),
        "token_budgets": budgets,
        "alternatives": alternatives,
    }
