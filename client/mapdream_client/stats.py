"""Latency statistics of a client: the round trip it measures and the server's total.

The gap between the two is the network plus encoding on both ends; a growing `queue_ms`
on the server side (in `StepResult.server_timings_ms`) means the server is the bottleneck.
Samples are kept in a bounded window (the newest `window` steps) so a long-running robot
does not grow without bound.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LatencySummary:
    """Percentiles and mean of one latency series, milliseconds."""

    count: int
    mean_ms: float
    p50_ms: float
    p95_ms: float
    max_ms: float

    def __str__(self) -> str:
        return (
            f"n={self.count} mean={self.mean_ms:.1f} p50={self.p50_ms:.1f} "
            f"p95={self.p95_ms:.1f} max={self.max_ms:.1f} ms"
        )


def summarize(samples_ms: list[float] | deque[float]) -> LatencySummary:
    """Count, mean, p50, p95 and max of `samples_ms` (zeros when empty)."""
    if not samples_ms:
        return LatencySummary(0, 0.0, 0.0, 0.0, 0.0)
    a = np.asarray(samples_ms, dtype=np.float64)
    p50, p95 = np.percentile(a, [50, 95])
    return LatencySummary(len(a), float(a.mean()), float(p50), float(p95), float(a.max()))


class LatencyStats:
    """Round-trip and server-total latencies of the newest `window` steps."""

    def __init__(self, window: int = 10_000) -> None:
        self.round_trip_ms: deque[float] = deque(maxlen=window)
        self.server_total_ms: deque[float] = deque(maxlen=window)
        self.retries = 0  # requests sent again after a retryable failure
        self.resets = 0  # automatic episode resets (model_changed, unknown_session)

    def record(self, round_trip_ms: float, server_total_ms: float) -> None:
        """Add one answered step."""
        self.round_trip_ms.append(round_trip_ms)
        self.server_total_ms.append(server_total_ms)

    def round_trip(self) -> LatencySummary:
        """The client-measured round trip."""
        return summarize(self.round_trip_ms)

    def server_total(self) -> LatencySummary:
        """The server's `total_ms` (request received -> response ready)."""
        return summarize(self.server_total_ms)

    def as_dict(self) -> dict[str, float | int]:
        """Flat numbers for logs or JSON: `round_trip_p50_ms`, `server_total_mean_ms`, ..."""
        out: dict[str, float | int] = {"steps": len(self.round_trip_ms)}
        for name, s in (("round_trip", self.round_trip()), ("server_total", self.server_total())):
            out |= {f"{name}_mean_ms": s.mean_ms, f"{name}_p50_ms": s.p50_ms}
            out |= {f"{name}_p95_ms": s.p95_ms, f"{name}_max_ms": s.max_ms}
        return out | {"retries": self.retries, "resets": self.resets}

    def __str__(self) -> str:
        text = f"round trip {self.round_trip()}; server total {self.server_total()}"
        return text + f"; {self.retries} retries, {self.resets} automatic resets"
