"""`mapdream-bench serve`: step latency and throughput of the server, per transport and fleet.

The paper reports 1.3 s per decision step at 36 BEV tokens (4.5 s at 144, 12.7 s at 576);
this measures what our server gives robots. For each token budget and robot count:

- **in-process** (the floor): `mapdream.pipeline.step` in this process on the robots' frames,
  the robots' sessions batched in lockstep (`model_bench.time_steps`), no transport at all;
- **http** and **zenoh**: N simulated robots (robots.py) stream real simulator frames to a
  `mapdream-server` child process on loopback (server_proc.py), each robot in its own
  thread through `mapdream_client` (HTTP: one connection each; Zenoh: one shared session).

Each configuration is bounded by `steps` timed steps per robot and `max_seconds`. The 36-
token budget is the shipped default checkpoint; there is no trained model at 144 or 576
tokens, so those run untrained models of the same architecture with a 192 / 384 px BEV,
written to a temporary checkpoint (latency does not depend on the weights: the map module
always generates every BEV token). CPU and peak RSS come from /proc (proc_stats.py).
"""

from __future__ import annotations

import dataclasses
import gc
import math
import os
import sys
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
import torch

from mapdream.model.config import BEV_STRIDE, with_bev_size
from mapdream.model.mapdream_model import MapDreamModel, build_model
from mapdream.runtime import DEFAULT_RUNTIME, check_runtime, select_runtime
from mapdream_bench.model_bench import time_steps
from mapdream_bench.proc_stats import Usage, UsageMeter
from mapdream_bench.robots import FleetResult, RobotEpisode, render_episodes, run_fleet
from mapdream_bench.server_proc import ServerProcess

TRANSPORTS = ("in-process", "http", "zenoh")
TOKEN_BUDGETS = (36, 144, 576)  # 96, 192 and 384 px BEV, the paper's three budgets
STAGES = ("decode_ms", "queue_ms", "encode_ms", "map_ms", "policy_ms", "bev_decode_ms", "total_ms")
Progress = Callable[[str], None]


def _stderr(message: str) -> None:
    print(f"[mapdream-bench serve] {message}", file=sys.stderr, flush=True)


@dataclass(frozen=True)
class ServeBenchConfig:
    """What `mapdream-bench serve` runs (each field is a command-line option).

    Attributes:
        tokens: BEV token budgets (36, 144, 576).
        robots: robot counts (concurrent closed-loop robots).
        transports: `in-process`, `http`, `zenoh`.
        steps: timed steps per robot at most, per configuration.
        warmup: untimed steps per robot first.
        max_seconds: the timed window of one configuration at most.
        threads: torch intra-op threads, in-process and in the server.
        frame_px: rendered frame side; None: the model's frame size.
        image_format: how robots encode frames (`jpeg` or `png`).
        return_bev: robots ask for the BEV map (the server then decodes and sends it).
        checkpoint: the 36-token model; None: the shipped default.
        server_url: drive this running HTTP server instead of starting one.
        zenoh_endpoints: drive a running server over Zenoh at these endpoints.
        server_pid: the running server's process id (for its CPU and peak RSS).
        server_args: extra `mapdream-server` options for the servers the bench starts.
        timeout_s: longest wait for one answer.
        start_timeout_s: longest wait for a started server to be ready.
        floor_rounds: bare-transport round trips per figure (transport_floor.py); 0: none.
        runtime: where the model decodes its tokens, in-process and in the started servers
            (`auto`, `torch` or `ort`: mapdream.runtime, the server's `--runtime`).
    """

    tokens: tuple[int, ...] = TOKEN_BUDGETS
    robots: tuple[int, ...] = (1, 4, 16)
    transports: tuple[str, ...] = TRANSPORTS
    steps: int = 40
    warmup: int = 3
    max_seconds: float = 20.0
    threads: int = 2
    frame_px: int | None = None
    image_format: str = "jpeg"
    return_bev: bool = False
    checkpoint: Path | None = None
    server_url: str | None = None
    zenoh_endpoints: tuple[str, ...] = ()
    server_pid: int | None = None
    server_args: tuple[str, ...] = ()
    timeout_s: float = 30.0
    start_timeout_s: float = 180.0
    floor_rounds: int = 40
    runtime: str = DEFAULT_RUNTIME

    def __post_init__(self) -> None:
        check_runtime(self.runtime)  # unknown: ValueError; ort without its extra: ImportError
        bad = [t for t in self.transports if t not in TRANSPORTS]
        if bad or not self.transports:
            raise ValueError(f"transports {bad or '(none)'}: expected some of {TRANSPORTS}")
        bad_tokens = [t for t in self.tokens if t not in TOKEN_BUDGETS]
        if bad_tokens or not self.tokens:
            raise ValueError(f"tokens {bad_tokens or '(none)'}: expected some of {TOKEN_BUDGETS}")
        if not self.robots or min(self.robots) < 1 or max(self.robots) > 256:
            raise ValueError(f"robots {self.robots}: expected counts from 1 to 256")
        if self.steps < 1 or self.warmup < 1 or self.max_seconds <= 0 or self.threads < 1:
            raise ValueError("steps, warmup and threads must be >= 1 and max_seconds > 0")
        if not 0 <= self.floor_rounds <= 1000:
            raise ValueError(f"floor_rounds {self.floor_rounds}: expected 0..1000")
        if self.image_format not in ("jpeg", "png"):
            raise ValueError(f"image_format {self.image_format!r}: expected jpeg or png")
        if self.frame_px is not None and not 16 <= self.frame_px <= 1024:
            raise ValueError(f"frame_px {self.frame_px}: expected 16..1024")
        running = self.server_url is not None or bool(self.zenoh_endpoints)
        if running and "zenoh" in self.transports and not self.zenoh_endpoints:
            raise ValueError("the zenoh transport of a running server needs --zenoh ENDPOINT")
        if running and "http" in self.transports and self.server_url is None:
            raise ValueError("the http transport of a running server needs --server URL")
        if self.server_url is not None and not self.server_url.startswith("http://"):
            raise ValueError(f"server URL {self.server_url!r}: expected http://HOST:PORT")

    @property
    def drives_running_server(self) -> bool:
        """True: measure a server someone else started (one token budget: its model's)."""
        return self.server_url is not None or bool(self.zenoh_endpoints)


@dataclass(frozen=True)
class _Budget:
    """One token budget's model: where it is on disk and what it is."""

    tokens: int
    checkpoint: Path
    trained: bool | None  # None: a running server's model, not known here
    version: str
    frame_px: int  # the model's frame size (what the robots render)


@dataclass
class BenchRun:
    """Everything measured: the records, and what they were measured on."""

    records: list[dict] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    settings: dict = field(default_factory=dict)
    floors: list[dict] = field(default_factory=list)  # bare transports (transport_floor.py)


def default_checkpoint() -> Path:
    """The shipped 36-token model (the server's default)."""
    from mapdream_server.settings import default_checkpoint_dir

    return default_checkpoint_dir()


def untrained_checkpoint(base: MapDreamModel, tokens: int, out_dir: Path) -> Path:
    """An untrained model of `base`'s architecture at `tokens` BEV tokens, saved to disk."""
    bev_px = int(math.isqrt(tokens)) * BEV_STRIDE
    config = with_bev_size(base.config, bev_px)
    model = build_model(config, base.tokenizer, seed=0).eval()
    path = out_dir / f"untrained-{tokens}"
    return model.save(path, f"untrained-bev{bev_px}", "mapdream-bench serve (latency only)")


def _percentiles(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50_ms": None, "p95_ms": None, "p99_ms": None, "mean_ms": None, "max_ms": None}
    a = np.asarray(values, dtype=np.float64)
    p50, p95, p99 = np.percentile(a, [50, 95, 99])
    return {
        "p50_ms": round(float(p50), 2),
        "p95_ms": round(float(p95), 2),
        "p99_ms": round(float(p99), 2),
        "mean_ms": round(float(a.mean()), 2),
        "max_ms": round(float(a.max()), 2),
    }


def _usage_fields(prefix: str, usage: Usage | None) -> dict:
    if usage is None:
        return {f"{prefix}_cpu_cores": None, f"{prefix}_peak_rss_mb": None}
    return {
        f"{prefix}_cpu_cores": round(usage.cpu_cores, 2),
        f"{prefix}_peak_rss_mb": round(usage.peak_rss_mb, 1),
        f"{prefix}_peak_rss_since_start": usage.peak_since_start,
    }


def in_process_record(
    model: MapDreamModel, budget: _Budget, robots: int, episodes: list[RobotEpisode], cfg
) -> dict:
    """The floor: the robots' sessions stepped in lockstep by `pipeline.step`, no transport."""
    meter = UsageMeter()
    meter.start()
    timed = time_steps(
        model,
        robots,
        cfg.steps,
        warmup=cfg.warmup,
        frames=[episodes[i % len(episodes)].frames for i in range(robots)],
        return_bev=cfg.return_bev,
        max_seconds=cfg.max_seconds,
    )
    usage = meter.stop()
    return {
        "transport": "in-process",
        "robots": robots,
        "tokens": budget.tokens,
        "model_version": budget.version,
        "trained": budget.trained,
        "steps": timed["steps"],
        "p50_ms": timed["p50_ms"],
        "p95_ms": timed["p95_ms"],
        "p99_ms": timed["p99_ms"],
        "steps_per_s": timed["steps_per_s"],
        "errors": 0,
        "error_codes": {},
        "stages_p50_ms": timed["stages_p50_ms"],
        "wire_p50_ms": None,
        "outside_model_p50_ms": None,
        "mean_batch": float(robots),
        **_usage_fields("server", usage),  # the model runs in this process
        "client_cpu_cores": None,
    }


def _batch_counters(url: str | None) -> tuple[float, float] | None:
    """(sum, count) of the server's `mapdream_batch_size` histogram, or None."""
    if url is None:
        return None
    from prometheus_client.parser import text_string_to_metric_families

    try:
        text = httpx.get(f"{url}/metrics", timeout=5.0).text
    except httpx.HTTPError:
        return None
    values = {}
    for family in text_string_to_metric_families(text):
        if family.name == "mapdream_batch_size":
            for sample in family.samples:
                values[sample.name] = sample.value
    if "mapdream_batch_size_sum" not in values:
        return None
    return values["mapdream_batch_size_sum"], values["mapdream_batch_size_count"]


def _transports(kind: str, robots: int, url: str | None, endpoints: list[str], timeout_s: float):
    """One client transport per robot, and a closer for them all."""
    if kind == "http":
        from mapdream_client.transports.http import HttpTransport

        made = [HttpTransport(url, timeout_s) for _ in range(robots)]
        return made, lambda: [t.close() for t in made]
    import zenoh

    from mapdream_client.transports.zenoh import ZenohTransport, peer_config

    session = zenoh.open(peer_config(endpoints))  # the fleet's one session (see robots.py)
    try:
        made = [
            ZenohTransport(endpoints, f"bench-{i}", timeout_s, session=session)
            for i in range(robots)
        ]
    except BaseException:
        session.close()
        raise
    return made, session.close


def transport_record(
    kind: str,
    budget: _Budget,
    robots: int,
    episodes: list[RobotEpisode],
    cfg: ServeBenchConfig,
    url: str | None,
    endpoints: list[str],
    server_pid: int | None,
) -> dict:
    """N robots over one transport against the server; the record of their timed window."""
    transports, close = _transports(kind, robots, url, endpoints, cfg.timeout_s)
    server_meter = UsageMeter(server_pid) if server_pid else None
    client_meter = UsageMeter()
    before = _batch_counters(url)
    try:
        if server_meter:
            server_meter.start()
        client_meter.start()
        fleet: FleetResult = run_fleet(
            transports,
            episodes,
            f"{kind}-{budget.tokens}",
            cfg.warmup,
            cfg.steps,
            cfg.max_seconds,
            cfg.timeout_s,
            cfg.image_format,
        )
        client_usage = client_meter.stop()
        server_usage = server_meter.stop() if server_meter else None
    finally:
        close()
    after = _batch_counters(url)
    mean_batch = None
    if before and after and after[1] > before[1]:
        mean_batch = round((after[0] - before[0]) / (after[1] - before[1]), 2)
    latencies = fleet.latencies_ms
    wall = fleet.end_s - fleet.start_s
    errors = fleet.errors
    stats = _percentiles(latencies)
    return {
        "transport": kind,
        "robots": robots,
        "tokens": budget.tokens,
        "model_version": budget.version,
        "trained": budget.trained,
        "steps": len(latencies),
        "p50_ms": stats["p50_ms"],
        "p95_ms": stats["p95_ms"],
        "p99_ms": stats["p99_ms"],
        "steps_per_s": round(len(latencies) / wall, 2) if wall > 0 else 0.0,
        "errors": sum(errors.values()),
        "error_codes": errors,
        "stages_p50_ms": {
            s: round(float(np.median(v)), 2) for s in STAGES if (v := fleet.server_stage(s))
        },
        "wire_p50_ms": _gap_p50(fleet, ("total_ms",)),
        "outside_model_p50_ms": _gap_p50(fleet, MODEL_STAGES),
        "mean_batch": mean_batch,
        **_usage_fields("server", server_usage),
        "client_cpu_cores": round(client_usage.cpu_cores, 2),
        **({"aborted": fleet.aborted} if fleet.aborted else {}),
    }


MODEL_STAGES = ("encode_ms", "map_ms", "policy_ms", "bev_decode_ms")  # pipeline.step's own


def _gap_p50(fleet: FleetResult, stages: tuple[str, ...]) -> float | None:
    """p50 over steps of (robot latency - the sum of these server stages of the same step)."""
    gaps = []
    for r in fleet.records:
        columns = [r.server_ms.get(s, []) for s in stages]
        for i, ms in enumerate(r.latencies_ms):
            if all(i < len(c) for c in columns):
                gaps.append(ms - sum(c[i] for c in columns))
    return round(float(np.median(gaps)), 2) if gaps else None


def add_overheads(records: list[dict]) -> None:
    """`overhead_p50_ms`: a transport's p50 minus the in-process p50 at the same load."""
    floor = {
        (r["tokens"], r["robots"]): r["p50_ms"] for r in records if r["transport"] == "in-process"
    }
    for r in records:
        base = floor.get((r["tokens"], r["robots"]))
        ok = base is not None and r["p50_ms"] is not None and r["transport"] != "in-process"
        r["overhead_p50_ms"] = round(r["p50_ms"] - base, 2) if ok else None


def _log_record(progress: Progress, r: dict, index: int, total: int) -> None:
    if r["p50_ms"] is None:
        progress(f"[{index}/{total}] {r['transport']} x{r['robots']}: no step answered")
        return
    progress(
        f"[{index}/{total}] {r['tokens']} tokens, {r['transport']}, {r['robots']} robot(s): "
        f"{r['steps']} steps, p50 {r['p50_ms']:.1f} / p95 {r['p95_ms']:.1f} / p99 "
        f"{r['p99_ms']:.1f} ms, {r['steps_per_s']:.1f} steps/s, batch {r['mean_batch']}, "
        f"errors {r['errors']}"
    )


def _budgets(cfg: ServeBenchConfig, tmp: Path, progress: Progress) -> list[_Budget]:
    base_path = cfg.checkpoint or default_checkpoint()
    base = MapDreamModel.load(base_path)
    frame_px = base.config.frame.frame_size_px  # the same at every token budget
    budgets = []
    for tokens in cfg.tokens:
        if tokens == base.config.bev.n_tokens:
            budgets.append(_Budget(tokens, base_path, True, base.version, frame_px))
            continue
        progress(f"building an untrained {tokens}-token model (no trained one exists)")
        path = untrained_checkpoint(base, tokens, tmp)
        version = MapDreamModel.load(path).version
        budgets.append(_Budget(tokens, path, False, version, frame_px))
    return budgets


def run_serve_bench(cfg: ServeBenchConfig, progress: Progress = _stderr) -> BenchRun:
    """Run every configuration of `cfg`; the records (see docs/bench.md for the schema)."""
    torch.set_num_threads(cfg.threads)
    run = BenchRun(settings=_settings(cfg))
    with tempfile.TemporaryDirectory(prefix="mapdream-bench-") as tmp_dir:
        tmp = Path(tmp_dir)
        if cfg.drives_running_server:
            budgets = [_running_budget(cfg, run)]
            run.notes.append(
                f"a running server: only its model's budget ({budgets[0].tokens} tokens, "
                f"{budgets[0].version}) was measured"
            )
        else:
            budgets = _budgets(cfg, tmp, progress)
        frame_px = cfg.frame_px or budgets[0].frame_px
        n = max(cfg.robots)
        progress(f"rendering {n} val_unseen episode(s) at {frame_px} px (expert paths)")
        episodes = render_episodes(n, cfg.warmup + cfg.steps, frame_px)
        run.settings["frame_px"] = frame_px
        # the robots' process holds torch and the renderer: keep its full garbage
        # collections (tens of ms) out of the robots' latencies, as a thin client has none
        gc.collect()
        gc.freeze()
        try:
            _run_budgets(cfg, run, budgets, episodes, tmp, progress)
        finally:
            gc.unfreeze()
    add_overheads(run.records)
    return run


def _run_budgets(
    cfg: ServeBenchConfig,
    run: BenchRun,
    budgets: list[_Budget],
    episodes: list[RobotEpisode],
    tmp: Path,
    progress: Progress,
) -> None:
    served = [t for t in cfg.transports if t != "in-process"]
    total = len(budgets) * len(cfg.robots) * len(cfg.transports)
    done = 0
    for budget in budgets:
        if budget.trained is False:
            run.notes.append(
                f"{budget.tokens} tokens: an untrained model of the default architecture "
                f"({budget.version}); latency does not depend on the weights"
            )
        if "in-process" in cfg.transports:
            model = MapDreamModel.load(budget.checkpoint)
            select_runtime(model, cfg.runtime)  # as the server does (its default OrtConfig)
            for robots in cfg.robots:
                done += 1
                run.records.append(in_process_record(model, budget, robots, episodes, cfg))
                _log_record(progress, run.records[-1], done, total)
            del model
            gc.collect()
        if not served:
            continue
        if cfg.drives_running_server:
            done = _serve_all(cfg, budget, episodes, run, served, None, done, total, progress)
            continue
        progress(f"starting mapdream-server for {budget.tokens} tokens ({budget.version})")
        with ServerProcess(
            budget.checkpoint,
            tmp / f"server-{budget.tokens}.log",
            cfg.threads,
            ["--runtime", cfg.runtime, *cfg.server_args],
            cfg.start_timeout_s,
        ) as server:
            done = _serve_all(cfg, budget, episodes, run, served, server, done, total, progress)
    if served and cfg.floor_rounds:
        run.floors = _floors(cfg, run.records, episodes, progress)


def _floors(
    cfg: ServeBenchConfig, records: list[dict], episodes: list[RobotEpisode], progress: Progress
) -> list[dict]:
    """The bare transports, paused like one robot: as long as its step (the model's stages)."""
    from mapdream_bench.transport_floor import measure_floors
    from mapdream_client.encoding import build_frames
    from mapdream_client.mapdream_pb2 import StepRequest

    one = [r for r in records if r["robots"] == 1 and r.get("stages_p50_ms")]
    stages = one[0]["stages_p50_ms"] if one else {}
    pause_ms = sum(stages.get(s, 0.0) for s in MODEL_STAGES) or 30.0
    frames = build_frames([episodes[0].frames[-1]], 1, 0, None, cfg.image_format, 90)
    payload = len(
        StepRequest(session_id="bench-0", robot_id="bench-0", frames=frames).SerializeToString()
    )
    progress(
        f"bare transports: {cfg.floor_rounds} round trips of {payload} B, {pause_ms:.0f} ms apart"
    )
    return measure_floors(pause_ms, payload, cfg.floor_rounds)


def _serve_all(
    cfg: ServeBenchConfig,
    budget: _Budget,
    episodes: list[RobotEpisode],
    run: BenchRun,
    served: list[str],
    server: ServerProcess | None,
    done: int,
    total: int,
    progress: Progress,
) -> int:
    url = server.url if server else cfg.server_url
    endpoints = [server.zenoh_endpoint] if server else list(cfg.zenoh_endpoints)
    pid = server.pid if server else cfg.server_pid
    for kind in served:
        for robots in cfg.robots:
            done += 1
            record = transport_record(kind, budget, robots, episodes, cfg, url, endpoints, pid)
            run.records.append(record)
            _log_record(progress, record, done, total)
            if server is not None and server.process.poll() is not None:
                raise RuntimeError(f"the server died during the run:\n{server.log_tail()}")
    return done


def _running_budget(cfg: ServeBenchConfig, run: BenchRun) -> _Budget:
    """The token budget of a running server's model; the in-process floor loads `checkpoint`."""
    from mapdream_client import MapDreamClient
    from mapdream_client.client import ClientConfig

    config = ClientConfig(timeout_s=cfg.timeout_s, max_retries=0)
    if cfg.server_url is not None:
        client = MapDreamClient.over_http(cfg.server_url, config)
    else:
        client = MapDreamClient.over_zenoh(list(cfg.zenoh_endpoints), config)
    with client:
        info = client.info()  # raises MapDreamClientError when nothing answers
    if not info.ready:
        raise RuntimeError("the server answers but has no model loaded yet (not ready)")
    path = cfg.checkpoint or default_checkpoint()
    if "in-process" in cfg.transports:
        local = MapDreamModel.load(path)
        if local.config.to_json() != info.model_config_json:
            run.notes.append(
                f"the server's model ({info.model_version}) differs from the in-process "
                f"floor's ({path}); pass --checkpoint with the server's checkpoint"
            )
    return _Budget(info.bev_tokens, path, None, info.model_version, info.frame_size_px)


def _settings(cfg: ServeBenchConfig) -> dict:
    values = dataclasses.asdict(cfg)
    values["checkpoint"] = str(cfg.checkpoint or default_checkpoint())
    values["cpu_count"] = os.cpu_count()
    values["torch_version"] = torch.__version__
    return values
