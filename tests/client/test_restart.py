"""Fault test: the server is killed (SIGKILL) and restarted under a running robot.

`mapdream-server` runs as a subprocess on fixed loopback ports; the client drives simulator
episodes with its default retry settings (a deadline, not a count). Mid-episode the server
is killed and started again on the same ports: the client must ride out the restart
(unreachable, then 503 not_ready while the new server loads), start the episode again on
the new server (404 unknown_session -> automatic reset) and finish every episode.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from mapdream_client import ClientConfig, MapDreamClient
from mapdream_client.loop import run_loop
from mapdream_client.sim import SimulatorSource
from tests.client.conftest import free_port
from tests.client.test_sim_e2e import data_dir  # noqa: F401 (a fixture this module uses)
from tests.server.conftest import wait_until

EPISODES, EPISODE_STEPS, KILL_AT_STEP = 2, 30, 3
START_POLLS = 6000  # x 10 ms: a loaded 2-core machine takes seconds to import torch


class ServerProcess:
    """`mapdream-server` on fixed ports, which can be killed and started again."""

    def __init__(self, checkpoint: Path, port: int, zenoh_endpoint: str) -> None:
        self.argv = [
            sys.executable,
            "-m",
            "mapdream_server.cli",
            "--checkpoint-dir", str(checkpoint),
            "--port", str(port),
            "--zenoh-listen", zenoh_endpoint,
            "--batch-window-ms", "0",
            "--torch-threads", "1",
            "--log-level", "warning",
            "--server-id", "restart-test",
        ]  # fmt: skip
        self.url = f"http://127.0.0.1:{port}"
        self.process: subprocess.Popen | None = None

    def start(self) -> None:
        """Start it and wait (bounded) until it is ready."""
        env = os.environ | {"OMP_NUM_THREADS": "1"}
        self.process = subprocess.Popen(self.argv, env=env)
        wait_until(self._ready, "the server is ready", polls=START_POLLS)

    def _ready(self) -> bool:
        assert self.process is not None and self.process.poll() is None, "the server exited"
        try:
            return httpx.get(f"{self.url}/readyz", timeout=1.0).status_code == 200
        except httpx.HTTPError:
            return False

    def kill(self) -> None:
        """SIGKILL: no shutdown, no goodbye to the clients."""
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGKILL)
            self.process.wait(30)


@pytest.fixture()
def server(checkpoint) -> Iterator[ServerProcess]:
    """The server subprocess, started; killed at the end whatever happened."""
    served = ServerProcess(checkpoint, free_port(), f"tcp/127.0.0.1:{free_port()}")
    served.start()
    try:
        yield served
    finally:
        served.kill()


@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_a_robot_finishes_its_episodes_across_a_server_restart(
    server,
    data_dir,  # noqa: F811 (the imported fixture)
    transport,
):
    config = ClientConfig(robot_id=f"restart-{transport}", image_format="png", return_bev=False)
    if transport == "http":
        client = MapDreamClient.over_http(server.url, config)
    else:
        client = MapDreamClient.over_zenoh(
            [server.argv[server.argv.index("--zenoh-listen") + 1]], config
        )
    steps: list[int] = []
    restarted: list[BaseException | None] = []

    def restart() -> None:  # the simulator's GL context stays on the main thread
        try:
            wait_until(lambda: len(steps) >= KILL_AT_STEP, "the first steps")
            server.kill()  # mid-episode: the episode has more steps to go
            server.start()
            restarted.append(None)
        except BaseException as err:  # reported by the test thread
            restarted.append(err)

    chaos = threading.Thread(target=restart, daemon=True)
    chaos.start()
    source = SimulatorSource("val_unseen", EPISODES, 32, EPISODE_STEPS, data_dir)
    with client:
        try:
            summary = run_loop(
                client, source, source.actuator(), on_step=lambda r: steps.append(r.step_index)
            )
        finally:
            source.close()
            chaos.join(120)
    assert restarted == [None], restarted
    assert summary.episodes == EPISODES and len(source.records) == EPISODES
    assert client.stats.retries >= 1  # it waited for the new server
    assert client.stats.resets == 1  # and started the episode again there, once
    assert all(r["steps"] > 0 for r in source.records)
