"""`MapDreamClient`: one `step(frame, instruction)` door to a MapDream server.

The client owns the episode's bookkeeping so that a robot only hands it camera frames:
the session id, the next frame `sequence` (0, 1, 2, ... per episode, never repeated),
capture timestamps, whether the next step starts an episode (`reset`), client-side resize
and encoding, retries and latency statistics. Only the newest frame(s) are sent each step;
the server keeps the history (docs/server.md, "Sessions").

Retries: a request that reached no server (`unreachable`), got no answer in time or lost
its connection (`timeout`), or was turned away for load (429 `session_busy`, 503
`overloaded` / `not_ready` / `too_many_sessions` / `timeout`) is sent again, unchanged,
after an exponential backoff (`backoff_initial_s` doubling up to `backoff_max_s`, at least
the server's Retry-After), until `retry_deadline_s` after its first failure (and at most
`max_retries` times, if set). Resending a step that may have run is safe: the server
answers a resend of a session's latest step with that step's answer (docs/server.md,
"Sessions"). The default deadline outlasts a server restart of a minute.

Automatic reset (`auto_reset`, on by default): when the server no longer holds the episode
(409 `model_changed` after a checkpoint swap, or 404 `unknown_session` after expiry or
eviction) the client starts the episode again under the same session id, with the same
instruction and the current frames, and retries once; the history before that step is lost
and `StepResult.reset` is True.
"""

from __future__ import annotations

import itertools
import math
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TypeVar

import numpy as np

from mapdream_client import mapdream_pb2 as pb
from mapdream_client.encoding import IMAGE_FORMATS, as_frame_list, build_frames, to_result
from mapdream_client.results import NO_INSTRUCTION, MapDreamClientError, StepResult
from mapdream_client.stats import LatencyStats
from mapdream_client.transports import Transport

RESET_CODES = ("model_changed", "unknown_session")
M = TypeVar("M")


@dataclass(frozen=True)
class ClientConfig:
    """How a client talks to a server.

    Attributes:
        robot_id: who is asking (server metrics; the Zenoh key `mapdream/<robot_id>/step`).
        session_id: the episode's id on the server; None: `<robot_id>-<random hex>`.
        max_side_px: frames are shrunk so their longest side is at most this; None: as is.
        image_format: `jpeg` (small, lossy) or `png` (lossless: exact simulator pixels).
        jpeg_quality: JPEG quality 1..100.
        return_bev: ask for the generated BEV map (decoded into `StepResult.bev`).
        timeout_s: longest wait for one answer, seconds.
        connect_timeout_s: longest wait to open an HTTP connection, seconds.
        max_retries: times a retryable failure is sent again at most; None: no count, the
            deadline alone decides.
        retry_deadline_s: how long one request keeps being retried after its first
            failure, seconds; None: no deadline (then `max_retries` decides).
        backoff_initial_s: first wait before a retry, seconds (doubles each retry).
        backoff_max_s: longest wait between retries, seconds.
        auto_reset: restart the episode once when the server lost it (see the module doc).
    """

    robot_id: str = "robot"
    session_id: str | None = None
    max_side_px: int | None = 640
    image_format: str = "jpeg"
    jpeg_quality: int = 90
    return_bev: bool = True
    timeout_s: float = 10.0
    connect_timeout_s: float = 3.0
    max_retries: int | None = None
    retry_deadline_s: float | None = 90.0  # a restart (kill to ready) of 60 s, with margin
    backoff_initial_s: float = 0.25
    backoff_max_s: float = 4.0
    auto_reset: bool = True

    def __post_init__(self) -> None:
        if self.image_format not in IMAGE_FORMATS:
            raise ValueError(f"image_format {self.image_format!r}; expected one of {IMAGE_FORMATS}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be 1..100, got {self.jpeg_quality}")
        if self.max_side_px is not None and self.max_side_px < 8:
            raise ValueError(f"max_side_px must be >= 8 (or None), got {self.max_side_px}")
        if (self.max_retries or 0) < 0 or (self.retry_deadline_s or 0) < 0:
            raise ValueError("max_retries and retry_deadline_s must be >= 0 (or None)")
        if self.timeout_s <= 0 or self.backoff_initial_s < 0:
            raise ValueError("backoff_initial_s must be >= 0, timeout_s > 0")


class MapDreamClient:
    """Frames in, action chunks out, over any `Transport`.

    Args:
        transport: HTTP or Zenoh (or a fake in tests); closed by `close()`.
        config: robot and session ids, encoding, timeouts, retries.
        sleep: how to wait between retries (tests pass a recorder).
        clock_us: capture timestamps, microseconds since the Unix epoch.
        clock_s: monotonic seconds for the retry deadline (tests pass a fake one).
    """

    def __init__(
        self,
        transport: Transport,
        config: ClientConfig = ClientConfig(),
        sleep: Callable[[float], None] = time.sleep,
        clock_us: Callable[[], int] = lambda: time.time_ns() // 1000,
        clock_s: Callable[[], float] = time.monotonic,
    ) -> None:
        self.transport, self.config = transport, config
        self.sleep, self.clock_us, self.clock_s = sleep, clock_us, clock_s
        self.session_id = config.session_id or f"{config.robot_id}-{uuid.uuid4().hex[:12]}"
        self.stats = LatencyStats()
        self.instruction: str | None = None
        self.next_sequence = 0
        self._new_episode = True

    @classmethod
    def over_http(cls, url: str, config: ClientConfig = ClientConfig()) -> MapDreamClient:
        """A client of the HTTP server at `url` (e.g. `http://127.0.0.1:8000`)."""
        from mapdream_client.transports.http import HttpTransport

        transport = HttpTransport(url, config.timeout_s, config.connect_timeout_s)
        return cls(transport, config)

    @classmethod
    def over_zenoh(
        cls, endpoints: list[str], config: ClientConfig = ClientConfig()
    ) -> MapDreamClient:
        """A client through Zenoh endpoints (e.g. `["tcp/127.0.0.1:7447"]`)."""
        from mapdream_client.transports.zenoh import ZenohTransport

        transport = ZenohTransport(
            endpoints, config.robot_id, config.timeout_s, config.connect_timeout_s
        )
        return cls(transport, config)

    def reset(self, instruction: str) -> None:
        """Start a new episode with `instruction`; the next `step` sends it with `reset`."""
        if not instruction.strip():
            raise MapDreamClientError(0, NO_INSTRUCTION, "the instruction is empty")
        self.instruction, self.next_sequence, self._new_episode = instruction, 0, True

    def step(
        self,
        frame: np.ndarray | Sequence[np.ndarray],
        instruction: str | None = None,
        odometry: Sequence[tuple[float, float, float]] | None = None,
    ) -> StepResult:
        """Send the newest frame (or the frames since the last step, oldest first).

        Args:
            frame: uint8 RGB (H, W, 3), or several of them (a list or an (N, H, W, 3) stack).
            instruction: a new instruction starts a new episode (as `reset`); the current
                one, or None, continues the episode.
            odometry: per frame, where the camera stood (x m, z m, heading rad, in any fixed
                frame of the robot's; `Odometry` in protos/). None: the server dead-reckons.

        Raises:
            MapDreamClientError: refused by the server, or failed after the retries.
        """
        if instruction is not None and instruction != self.instruction:
            self.reset(instruction)
        if self.instruction is None:
            raise MapDreamClientError(
                0, NO_INSTRUCTION, "the first step needs an instruction (step(frame, text))"
            )
        frames = as_frame_list(frame)
        if odometry is not None and len(odometry) != len(frames):
            raise ValueError(f"{len(odometry)} odometry poses for {len(frames)} frames")
        try:
            return self._send(frames, odometry)
        except MapDreamClientError as err:
            if not (self.config.auto_reset and err.code in RESET_CODES and not self._new_episode):
                raise
            self.stats.resets += 1
            self.reset(self.instruction)
            return self._send(frames, odometry)

    def _send(
        self, frames: list[np.ndarray], odometry: Sequence[tuple] | None = None
    ) -> StepResult:
        cfg = self.config
        reset = self._new_episode
        request = pb.StepRequest(
            session_id=self.session_id,
            robot_id=cfg.robot_id,
            instruction=self.instruction if reset else "",
            reset=reset,
            frames=build_frames(
                frames,
                self.next_sequence,
                self.clock_us(),
                cfg.max_side_px,
                cfg.image_format,
                cfg.jpeg_quality,
                odometry,
            ),
            options=pb.StepOptions(return_bev=cfg.return_bev),
        )
        t0 = time.perf_counter()
        response = self._with_retries(lambda: self.transport.step(request))
        round_trip_ms = (time.perf_counter() - t0) * 1000.0
        self.next_sequence += len(frames)
        self._new_episode = False
        result = to_result(response, round_trip_ms, reset)
        self.stats.record(round_trip_ms, result.server_timings_ms.get("total_ms", 0.0))
        return result

    def _with_retries(self, call: Callable[[], M]) -> M:
        """`call()`, sent again after a backoff while it fails in a retryable way."""
        cfg = self.config
        delay_s, first_failure_s = cfg.backoff_initial_s, None
        for attempt in itertools.count():
            try:
                return call()
            except MapDreamClientError as err:
                if not err.retryable:
                    raise
                now_s = self.clock_s()
                first_failure_s = now_s if first_failure_s is None else first_failure_s
                left_s = math.inf
                if cfg.retry_deadline_s is not None:
                    left_s = first_failure_s + cfg.retry_deadline_s - now_s
                if left_s <= 0 or (cfg.max_retries is not None and attempt >= cfg.max_retries):
                    if attempt:
                        waited = f"{attempt + 1} tries in {now_s - first_failure_s:.1f} s"
                        err.message += f" (gave up after {waited})"
                        err.args = (f"{err.args[0]} (gave up after {waited})",)
                    raise
                self.stats.retries += 1
                self.sleep(min(cfg.backoff_max_s, max(delay_s, err.retry_after_s), left_s))
                delay_s = min(cfg.backoff_max_s, delay_s * 2)
        raise AssertionError("unreachable: the loop returns or raises")

    def info(self) -> pb.ServerInfo:
        """The server's `ServerInfo` (model version, action space, limits), with retries."""
        return self._with_retries(self.transport.info)

    def close(self) -> None:
        """Close the transport."""
        self.transport.close()

    def __enter__(self) -> MapDreamClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
