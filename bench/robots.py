"""Simulated robots for `mapdream-bench serve`: real simulator frames, driven through the client.

Each robot plays one val_unseen episode: its frames are the simulator's renders along the
expert's path (the reset view, then one per action), rendered once before any timing so
that the renderer never competes with the server for the CPU. A robot then runs a closed
loop with no think time through `mapdream_client.MapDreamClient` (the robot's own door:
JPEG encoding, the HTTP or Zenoh transport, the server's answer): one new frame per step,
the next request as soon as the answer is in. It does not act on the answers, so every
configuration sees the same frames. Robots wait for each other after their warm-up steps,
so the timed window starts with every robot running.
"""

from __future__ import annotations

import itertools
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from mapdream_client import ClientConfig, MapDreamClient, MapDreamClientError
from mapdream_client.transports import Transport


@dataclass(frozen=True)
class RobotEpisode:
    """The frames one simulated robot sends, in order (cycled when a run needs more)."""

    episode_id: str
    instruction: str
    frames: list[np.ndarray]  # uint8 RGB (S, S, 3), as rendered


def render_episodes(
    n_robots: int, frames_each: int, frame_px: int, split: str = "val_unseen"
) -> list[RobotEpisode]:
    """The first `n_robots` episodes of `split`, rendered along their expert paths.

    Each episode gets at most `frames_each` frames (the reset view plus one per expert
    action before STOP); a shorter path is cycled by the robot.
    """
    from mapdream.sim.env import MiniWorldSimulator
    from mapdream.sim.simulator import SimConfig
    from mapdream.sim.splits import get_split, iter_split

    if n_robots < 1 or frames_each < 1:
        raise ValueError(f"need at least one robot and one frame, got {n_robots}, {frames_each}")
    sim = MiniWorldSimulator(SimConfig(rgb_size_px=frame_px))
    out = []
    try:
        for episode, truth in itertools.islice(iter_split(get_split(split)), n_robots):
            frames = [sim.reset(episode).rgb]
            for action in truth.actions[:-1]:  # the last expert action is STOP
                if len(frames) >= frames_each:
                    break
                frames.append(sim.step(action).rgb)
            out.append(RobotEpisode(episode.episode_id, episode.instruction_text, frames))
    finally:
        sim.close()
    if len(out) < n_robots:
        raise ValueError(f"split {split} has only {len(out)} episodes, {n_robots} robots asked")
    return out


@dataclass
class RobotRecord:
    """What one robot measured in its timed window."""

    latencies_ms: list[float] = field(default_factory=list)  # client.step, frame in -> answer
    server_ms: dict[str, list[float]] = field(default_factory=dict)  # StageTimings per step
    errors: dict[str, int] = field(default_factory=dict)  # error code -> count
    warmup_errors: int = 0


@dataclass(frozen=True)
class FleetResult:
    """Every robot's record and the timed window (perf_counter seconds)."""

    records: list[RobotRecord]
    start_s: float
    end_s: float
    aborted: str = ""  # why the run stopped before its end ('' when it did not)

    @property
    def latencies_ms(self) -> list[float]:
        """All robots' timed step latencies."""
        return [ms for r in self.records for ms in r.latencies_ms]

    @property
    def errors(self) -> dict[str, int]:
        """Error counts by code, over the robots and the warm-up."""
        total: dict[str, int] = {}
        for r in self.records:
            for code, n in r.errors.items():
                total[code] = total.get(code, 0) + n
            if r.warmup_errors:
                total["warmup"] = total.get("warmup", 0) + r.warmup_errors
        return total

    def server_stage(self, name: str) -> list[float]:
        """One StageTimings field over every timed step."""
        return [ms for r in self.records for ms in r.server_ms.get(name, [])]


def robot_config(index: int, label: str, timeout_s: float, image_format: str) -> ClientConfig:
    """A robot's client settings: no retries or auto-reset (every failure is counted)."""
    return ClientConfig(
        robot_id=f"bench-{index}",
        session_id=f"bench-{index}-{label}-{time.time_ns() % 10**9:09d}",
        max_side_px=None,
        image_format=image_format,
        return_bev=False,
        timeout_s=timeout_s,
        max_retries=0,
        auto_reset=False,
    )


@dataclass
class _Window:
    """The timed window, shared by a fleet's threads (set when the last robot is ready)."""

    max_seconds: float
    fleet_wait_s: float  # how long a warmed-up robot waits for the others
    start_s: float = 0.0
    end_s: float = float("inf")

    def open(self) -> None:
        self.start_s = time.perf_counter()
        self.end_s = self.start_s + self.max_seconds


def _drive(
    client: MapDreamClient,
    episode: RobotEpisode,
    warmup: int,
    steps: int,
    barrier: threading.Barrier,
    window: _Window,
    record: RobotRecord,
) -> None:
    """One robot: warm-up steps, wait for the fleet, then timed steps until done or late."""
    client.reset(episode.instruction)
    pool = episode.frames
    for i in range(warmup):
        try:
            client.step(pool[i % len(pool)])
        except MapDreamClientError:
            record.warmup_errors += 1
            client.reset(episode.instruction)
    try:
        barrier.wait(timeout=window.fleet_wait_s)
    except threading.BrokenBarrierError:
        return
    for i in range(warmup, warmup + steps):
        if time.perf_counter() >= window.end_s:
            break
        t0 = time.perf_counter()
        try:
            result = client.step(pool[i % len(pool)])
        except MapDreamClientError as err:
            record.errors[err.code] = record.errors.get(err.code, 0) + 1
            client.reset(episode.instruction)  # start over: the server may have lost the step
            continue
        record.latencies_ms.append((time.perf_counter() - t0) * 1e3)
        for name, ms in result.server_timings_ms.items():
            record.server_ms.setdefault(name, []).append(ms)


def run_fleet(
    transports: list[Transport],
    episodes: list[RobotEpisode],
    label: str,
    warmup: int,
    steps: int,
    max_seconds: float,
    timeout_s: float = 30.0,
    image_format: str = "jpeg",
) -> FleetResult:
    """Run one robot per transport (thread each) against the server; bounded in time.

    Args:
        transports: one per robot (HTTP: one connection each; Zenoh: may share a session).
        episodes: the frames of each robot (robot i plays episode i mod len(episodes)).
        label: goes into the session ids (one fresh session per robot and run).
        warmup: untimed steps per robot first (connections, the episode's first steps).
        steps: timed steps per robot at most.
        max_seconds: the timed window ends after this (robots finish the step in flight).
        timeout_s: longest wait for one answer; also bounds the wait for the fleet.
    """
    n = len(transports)
    records = [RobotRecord() for _ in range(n)]
    clients = [
        MapDreamClient(t, robot_config(i, label, timeout_s, image_format))
        for i, t in enumerate(transports)
    ]
    window = _Window(max_seconds, fleet_wait_s=timeout_s * (warmup + 1))
    barrier = threading.Barrier(n, action=window.open)
    threads = [
        threading.Thread(
            target=_drive,
            args=(c, episodes[i % len(episodes)], warmup, steps, barrier, window, records[i]),
            name=f"bench-robot-{i}",
            daemon=True,
        )
        for i, c in enumerate(clients)
    ]
    for thread in threads:
        thread.start()
    join_by = time.monotonic() + window.fleet_wait_s + max_seconds + timeout_s + 5.0
    for thread in threads:
        thread.join(max(0.0, join_by - time.monotonic()))
    end = time.perf_counter()
    aborted = ""
    if any(t.is_alive() for t in threads):
        aborted = "robots still waiting for answers when the run's time was up"
        barrier.abort()
    elif barrier.broken or not window.start_s:
        aborted = "the robots never all finished their warm-up"
    return FleetResult(records, window.start_s or end, end, aborted)
