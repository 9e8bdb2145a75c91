"""Prometheus metrics of one server (GET /metrics): requests, stage latencies, sessions, model.

Each server owns its own `CollectorRegistry` (no process-wide globals), so several apps in
one process (tests) never clash. Names follow Prometheus conventions: `_total` counters,
`_seconds` histograms.
"""

from __future__ import annotations

from collections.abc import Callable

from prometheus_client import CONTENT_TYPE_LATEST as _CONTENT_TYPE
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

CONTENT_TYPE = _CONTENT_TYPE
LATENCY_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128)
STAGES = ("decode", "queue", "encode", "map", "policy", "bev_decode", "total")


class ServerMetrics:
    """The server's collectors, registered in a private registry."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter(
            "mapdream_requests", "HTTP requests by route and status", ["route", "status"],
            registry=r,
        )  # fmt: skip
        self.request_latency = Histogram(
            "mapdream_request_latency_seconds", "HTTP request latency by route", ["route"],
            buckets=LATENCY_BUCKETS_S, registry=r,
        )  # fmt: skip
        self.stage_latency = Histogram(
            "mapdream_stage_latency_seconds", "server time per step stage", ["stage"],
            buckets=LATENCY_BUCKETS_S, registry=r,
        )  # fmt: skip
        self.steps = Counter(
            "mapdream_steps", "steps served by model version", ["model_version"], registry=r
        )
        self.replays = Counter(
            "mapdream_step_replays", "resent steps answered with their committed answer",
            registry=r,
        )  # fmt: skip
        self.step_errors = Counter(
            "mapdream_step_errors", "refused steps by error code", ["code"], registry=r
        )
        self.batch_size = Histogram(
            "mapdream_batch_size", "sessions per pipeline call", buckets=BATCH_BUCKETS,
            registry=r,
        )  # fmt: skip
        self.sessions = Gauge("mapdream_sessions", "live sessions", registry=r)
        self.evictions = Counter(
            "mapdream_session_evictions", "sessions dropped by reason (ttl, lru)", ["reason"],
            registry=r,
        )  # fmt: skip
        self.queue_depth = Gauge("mapdream_queue_depth", "steps waiting for the model", registry=r)
        self.model_info = Gauge(
            "mapdream_model_info", "held models (value 1) by role", ["role", "version"],
            registry=r,
        )  # fmt: skip
        self.model_loads = Counter(
            "mapdream_model_loads", "checkpoint loads by result (ok, refused, rollback)",
            ["result"], registry=r,
        )  # fmt: skip

    def bind_gauges(self, sessions: Callable[[], int], queue_depth: Callable[[], int]) -> None:
        """Read the live-session count and queue depth at scrape time."""
        self.sessions.set_function(sessions)
        self.queue_depth.set_function(queue_depth)

    def set_models(self, live: str | None, previous: str | None) -> None:
        """Show which model versions are held."""
        self.model_info.clear()
        if live is not None:
            self.model_info.labels(role="live", version=live).set(1)
        if previous is not None:
            self.model_info.labels(role="previous", version=previous).set(1)

    def observe_stages(self, timings_ms: dict[str, float]) -> None:
        """Record one step's per-stage timings (keys `<stage>_ms`)."""
        for stage in STAGES:
            value = timings_ms.get(f"{stage}_ms")
            if value is not None:
                self.stage_latency.labels(stage=stage).observe(value / 1e3)

    def render(self) -> bytes:
        """The text exposition format."""
        return generate_latest(self.registry)
