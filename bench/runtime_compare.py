"""The `runtimes` block of `mapdream-bench model --json`: the whole step on each runtime.

Each runtime (`mapdream.runtime.select_runtime`: eager torch, ONNX Runtime) steps its own
batch of sessions through `mapdream.pipeline.step`, one step per call, from the same frames;
the runtimes take turns step by step (`timing.interleaved`), so a shared machine's load
falls on both alike. Per batch size:
the median step, steps/s from it, the stages' medians and the share of the matmul peak the
step reaches; and whether every step's BEV tokens and action tokens equal torch's.
"""

from __future__ import annotations

import statistics

import numpy as np

from mapdream.pipeline import new_session, step
from mapdream.runtime import RuntimeUnavailableError, check_runtime, select_runtime
from mapdream_bench.timing import interleaved

INSTRUCTION = (
    "Exit the bedroom and turn left. Walk down the hallway past the blue sofa and go through "
    "the second door on the right into the kitchen. Stop next to the white fridge."
)
POOL = 16  # random frames each loop cycles through (made once: never inside a timed step)


class StepLoop:
    """A batch of sessions stepped on one runtime, one `pipeline.step` per call, after
    `warmup` steps fill their history; keeps each call's outputs and stage timings."""

    def __init__(self, model, batch: int, runtime, warmup: int = 9, seed: int = 0) -> None:
        self.model, self.runtime = model, runtime  # runtime: an OrtRuntime, or None (torch)
        rng = np.random.default_rng(seed)
        self.pool = [rng.integers(0, 256, (128, 128, 3), dtype=np.uint8) for _ in range(POOL)]
        self.sessions = [new_session(model, INSTRUCTION) for _ in range(batch)]
        self.calls = 0
        self.outputs: list[list[tuple]] = []  # per call: (bev tokens, action tokens) per row
        self.stages: list[dict[str, float]] = []
        for _ in range(warmup):
            self()
        self.outputs.clear()
        self.stages.clear()

    def __call__(self) -> None:
        frames = [[self.pool[(i + self.calls) % POOL]] for i in range(len(self.sessions))]
        select_runtime(self.model, "torch" if self.runtime is None else "ort", self.runtime)
        results = step(self.model, self.sessions, frames)
        self.calls += 1
        bevs = [None if r.bev_tokens is None else r.bev_tokens.tolist() for r in results]
        self.outputs.append([(b, r.action_tokens) for b, r in zip(bevs, results, strict=True)])
        self.stages.append(results[0].timings_ms)


def available(names: tuple[str, ...]) -> tuple[list[str], dict[str, str]]:
    """The runtimes of `names` that can run here, and why each other one cannot."""
    ok, skipped = [], {}
    for name in names:
        try:
            check_runtime(name)
        except RuntimeUnavailableError as err:
            skipped[name] = str(err)
            continue
        ok.append(name)
    return ok, skipped


def compare_runtimes(
    model,
    names: tuple[str, ...],
    threads: int,
    rounds: dict[int, int],
    flops_per_step: int,
    matmul_gflops: float,
) -> tuple[dict, dict]:
    """Every runtime of `names` side by side, per batch size of `rounds` (batch -> timed
    steps of each runtime); torch at the current thread count, ONNX Runtime's decode step at
    one thread (`OrtConfig()`, as the server and the evaluator run it). `threads`: torch's,
    for the record. Returns (`runtimes`: name -> figures, `runtimes_setup`: how they were
    measured). `flops_per_step`: a batch-1 step's FLOPs (a batch of B does B times as many)."""
    from mapdream.runtime.modules import OrtRuntime

    ok, skipped = available(names)
    before = getattr(model, "runtime", None)
    report: dict[str, dict] = {name: {} for name in ok}
    same: dict[str, bool] = {name: True for name in ok}
    try:
        for batch, n in rounds.items():
            loops = {
                name: StepLoop(model, batch, OrtRuntime() if name == "ort" else None) for name in ok
            }
            medians = interleaved(dict(loops), n, budget_s=120.0)
            for name, loop in loops.items():
                ms = medians[name]
                stages = loop.stages[1:]  # the first call was interleaved's warm-up
                achieved = flops_per_step * batch / (ms / 1e3) / 1e9
                report[name] |= {
                    f"p50_ms_batch{batch}": round(ms, 2),
                    f"steps_per_s_batch{batch}": round(batch * 1e3 / ms, 2),
                    f"stages_p50_ms_batch{batch}": {
                        k: round(statistics.median(s[k] for s in stages), 2) for k in stages[0]
                    },
                    f"share_of_matmul_peak_batch{batch}": round(achieved / matmul_gflops, 4),
                }
                if "torch" in loops and name != "torch":
                    same[name] &= loop.outputs == loops["torch"].outputs
    finally:
        select_runtime(model, "torch" if before is None else "ort", before)
    for name, figures in report.items():
        figures["same_outputs_as_torch"] = same[name]
        if name != "torch" and "torch" in report:
            torch_figures = report["torch"]
            figures["vs_torch"] = {
                key: round(figures[key] / torch_figures[key], 3)
                for key in figures
                if key.startswith(("p50_ms_batch", "steps_per_s_batch"))
            }
    setup = {
        "threads": threads,
        "ort_threads": 1,
        "timed_steps": {str(b): n for b, n in rounds.items()},
        "interleaved": "the runtimes take turns step by step; medians of each one's steps",
        "steps_per_s": "batch x 1000 / the median step (ms)",
        "share_of_matmul_peak": "flops_per_step x batch / median step / matmul_gflops",
        "skipped": skipped,
    }
    return report, setup
