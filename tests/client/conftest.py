"""Client test fixtures: a tiny decisive checkpoint served by the real HTTP app on loopback.

The server is `mapdream_server.http_app.create_app` under uvicorn in a thread, on a socket
bound to 127.0.0.1 with a free port, so the client talks real HTTP. Fakes for unit tests
(a scripted transport, a recording sleep) live here too.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import uvicorn

from mapdream import pipeline
from mapdream.model.mapdream_model import build_model
from mapdream_client import mapdream_pb2 as pb
from mapdream_client.results import MapDreamClientError
from mapdream_server.http_app import create_app
from mapdream_server.registry import ModelRegistry, StepFn
from mapdream_server.service import StepService
from mapdream_server.settings import ServerSettings
from tests.server.conftest import decisive
from tests.tiny_models import tiny_config

INSTRUCTION = "walk past the blue sofa and stop next to the fridge"


def frames(n: int, seed: int, size: int = 48) -> list[np.ndarray]:
    """n random uint8 RGB frames (seeded)."""
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for _ in range(n)]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, tokenizer) -> Path:
    """A tiny checkpoint (frames 32 px) whose policy answers full 3-action chunks."""
    model = build_model(tiny_config(tokenizer.vocab_size), tokenizer, seed=0).eval()
    return decisive(model).save(tmp_path_factory.mktemp("ckpt") / "v1", "v1", "client-test")


@dataclass
class LiveServer:
    """A running server: its HTTP URL, its Zenoh endpoint and the service behind both."""

    url: str
    zenoh_endpoint: str
    service: StepService


def _free_socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    return sock


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with _free_socket() as sock:
        return sock.getsockname()[1]


@contextmanager
def serving(checkpoint: Path, step_fn: StepFn = pipeline.step, **overrides) -> Iterator[LiveServer]:
    """The real app over `checkpoint`, under uvicorn on 127.0.0.1:<free port>.

    Its lifespan also starts the server's Zenoh bridge, listening on another free loopback
    port (peer mode, no multicast scouting): one server for both transports. `overrides`
    are more `ServerSettings` (e.g. an admin token).
    """
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = ServerSettings(
        checkpoint_dir=checkpoint,
        batch_window_ms=0.0,
        zenoh_enabled=True,
        zenoh_listen=[endpoint],
        server_id="client-test",
        **overrides,
    )
    registry = ModelRegistry(settings.device)
    registry.load(checkpoint)
    service = StepService(settings, registry, step_fn=step_fn)
    sock = _free_socket()
    config = uvicorn.Config(create_app(service=service), log_level="warning", lifespan="on")
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    try:
        for _ in range(1000):  # bounded: 10 s
            if server.started or not thread.is_alive():
                break
            time.sleep(0.01)
        assert server.started, "uvicorn did not start"
        yield LiveServer(f"http://127.0.0.1:{sock.getsockname()[1]}", endpoint, service)
    finally:
        server.should_exit = True
        thread.join(10)
        sock.close()


@pytest.fixture(scope="module")
def live_server(checkpoint) -> Iterator[LiveServer]:
    """The tiny checkpoint served over HTTP and Zenoh on loopback (one per test module)."""
    with serving(checkpoint) as served:
        yield served


@dataclass
class FakeTransport:
    """A scripted `Transport`: each step pops the next answer (a response or an error)."""

    answers: list[pb.StepResponse | MapDreamClientError]
    requests: list[pb.StepRequest] = field(default_factory=list)
    closed: bool = False

    def step(self, request: pb.StepRequest) -> pb.StepResponse:
        copy = pb.StepRequest()
        copy.CopyFrom(request)
        self.requests.append(copy)
        answer = self.answers.pop(0)
        if isinstance(answer, MapDreamClientError):
            raise answer
        return answer

    def info(self) -> pb.ServerInfo:
        return pb.ServerInfo(model_version="fake", frame_size_px=32)

    def close(self) -> None:
        self.closed = True


def response(*actions: int, total_ms: float = 5.0, step_index: int = 0) -> pb.StepResponse:
    """A canned StepResponse."""
    return pb.StepResponse(
        session_id="s",
        actions=list(actions),
        valid=True,
        model_version="v1",
        step_index=step_index,
        timings=pb.StageTimings(total_ms=total_ms),
    )


@pytest.fixture()
def sleeps() -> tuple[list[float], Callable[[float], None]]:
    """A recording sleep: (the waits asked for, the function)."""
    waited: list[float] = []
    return waited, waited.append
