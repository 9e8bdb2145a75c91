"""Timing helpers the benches share: paths run in turn, and a torch thread count per call.

On a shared machine the load changes from second to second, so paths that are compared are
timed round by round, each once per round (`interleaved`): the load falls on all of them
alike, and their medians are comparable where one run after the other would not be.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import torch


def interleaved(
    paths: dict[str, Callable[[], object]],
    repeats: int,
    budget_s: float = 20.0,
    settle_s: float = 0.0,
) -> dict[str, float]:
    """Median ms of each path, the paths run in turn each round (after one warm-up); a path
    that has taken `budget_s` stops after 3 samples (a pathological one must not take the
    whole run). `settle_s`: a pause after each path, so that thread pools still spinning
    after a multi-threaded path do not slow the next one."""
    times: dict[str, list[float]] = {name: [] for name in paths}
    for fn in paths.values():
        fn()
    for _ in range(repeats):
        for name, fn in paths.items():
            if len(times[name]) >= 3 and sum(times[name]) > budget_s * 1e3:
                continue
            t0 = time.perf_counter()
            fn()
            times[name].append((time.perf_counter() - t0) * 1e3)
            time.sleep(settle_s)
    return {name: statistics.median(ts) for name, ts in times.items()}


def with_threads(n: int, fn: Callable[[], object]) -> Callable[[], object]:
    """`fn` run with `n` torch intra-op threads (the count before is restored after)."""

    def run() -> object:
        before = torch.get_num_threads()
        torch.set_num_threads(n)
        try:
            return fn()
        finally:
            torch.set_num_threads(before)

    return run
