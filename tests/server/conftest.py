"""Server test fixtures: tiny checkpoints on disk, and apps over them through TestClient."""

from __future__ import annotations

import base64
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
import uvicorn
from fastapi.testclient import TestClient

from mapdream import pipeline
from mapdream.model.mapdream_model import MapDreamModel, build_model
from mapdream_client import mapdream_pb2 as pb
from mapdream_server import codec
from mapdream_server.http_app import create_app
from mapdream_server.registry import ModelRegistry
from mapdream_server.service import StepService
from mapdream_server.settings import ServerSettings
from tests.tiny_models import tiny_config

INSTRUCTION = "walk past the blue sofa and stop next to the fridge"
TOKEN = "s3cret-token"


def frames(n: int, seed: int, size: int = 48) -> list[np.ndarray]:
    """n random uint8 RGB frames (seeded)."""
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for _ in range(n)]


def png_b64(frame: np.ndarray) -> str:
    """A frame as a base64 PNG (lossless, so the server sees exactly `frame`)."""
    return base64.b64encode(codec.encode_png(frame)).decode()


def json_step(
    client: TestClient,
    session_id: str,
    images: list[np.ndarray],
    first_sequence: int,
    instruction: str = "",
    reset: bool = False,
    return_bev: bool = False,
):
    """POST a JSON step with PNG frames numbered from `first_sequence`."""
    body = {
        "session_id": session_id,
        "robot_id": "robot-1",
        "instruction": instruction,
        "reset": reset,
        "frames": [
            {"image": png_b64(f), "sequence": first_sequence + i} for i, f in enumerate(images)
        ],
        "options": {"return_bev": return_bev},
    }
    return client.post("/step", json=body)


class CountingStep:
    """Wraps `pipeline.step`: counts calls and batch sizes; can hold the first call."""

    def __init__(self) -> None:
        self.batch_sizes: list[int] = []
        self.hold = None  # a threading.Event the next call waits on, if set

    def __call__(self, model, sessions, new_frames, **options):
        if self.hold is not None:
            event, self.hold = self.hold, None
            assert event.wait(30), "the test never released the held step"
        self.batch_sizes.append(len(sessions))
        return pipeline.step(model, sessions, new_frames, **options)


def decisive(model: MapDreamModel) -> MapDreamModel:
    """Make an untrained model emit actions: grow the action tokens' rows of the tied head.

    An untrained tiny policy ends its chunk at once (no actions); with the four action rows
    scaled up and the rest scaled down it answers three actions, so tests compare real names.
    """
    ids = list(model.tokenizer.action_token_ids)
    with torch.no_grad():
        weight = model.policy.text.weight  # (V, C), also the output head
        scale = torch.full((weight.shape[0], 1), 0.05)
        scale[ids] = 10.0
        weight.mul_(scale)
    return model


@pytest.fixture()
def checkpoints(tmp_path: Path, tokenizer) -> dict[str, Path]:
    """Two tiny checkpoints with different weights (and actions): v1 and v2."""
    out = {}
    for seed, version in enumerate(("v1", "v2")):
        model = build_model(tiny_config(tokenizer.vocab_size), tokenizer, seed=seed).eval()
        out[version] = decisive(model).save(tmp_path / version, version, "test")
    return out


def make_settings(checkpoint_dir: Path, **overrides) -> ServerSettings:
    """Test settings: admin on, no batching window, Zenoh off unless asked."""
    values = {
        "zenoh_enabled": False,
        "checkpoint_dir": checkpoint_dir,
        "admin_token": TOKEN,
        "batch_window_ms": 0.0,
        "request_timeout_s": 30.0,
    }
    values.update(overrides)
    return ServerSettings(**values)


@pytest.fixture()
def serve(checkpoints) -> Iterator[Callable[..., tuple[TestClient, StepService]]]:
    """A factory: (client, service) over a registry with v1 live; closed after the test."""
    opened: list[TestClient] = []

    def start(load: bool = True, step_fn=pipeline.step, clock=None, **overrides):
        settings = make_settings(checkpoints["v1"], **overrides)
        registry = ModelRegistry(settings.device)
        if load:
            registry.load(checkpoints["v1"])
        extra = {"clock": clock} if clock is not None else {}
        service = StepService(settings, registry, step_fn=step_fn, **extra)
        client = TestClient(create_app(service=service))
        client.__enter__()
        opened.append(client)
        return client, service

    yield start
    for client in opened:
        client.__exit__(None, None, None)


def wait_until(condition: Callable[[], bool], what: str, polls: int = 3000) -> None:
    """Poll `condition` (bounded: `polls` x 10 ms); fail naming `what` if it never holds."""
    for _ in range(polls):
        if condition():
            return
        time.sleep(0.01)
    raise AssertionError(f"never happened: {what}")


def session_idle(service, session_id: str) -> bool:
    """The session's step committed and released: the next step will not get 429."""
    s = service.sessions.get(session_id)
    return s is not None and not s.busy


def free_port() -> int:
    """A TCP port free on loopback right now."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture()
def live_http(checkpoints) -> Iterator[tuple[str, StepService]]:
    """A real uvicorn server (v1 live, admin on) on a free loopback port: (base URL, service)."""
    settings = make_settings(checkpoints["v1"])
    registry = ModelRegistry()
    registry.load(checkpoints["v1"])
    service = StepService(settings, registry)
    app = create_app(service=service)
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    wait_until(lambda: server.started, "uvicorn starts")
    try:
        yield f"http://127.0.0.1:{port}", service
    finally:
        server.should_exit = True
        thread.join(30)


class FailingStep:
    """Wraps `pipeline.step`; `fail_next()` makes its next call raise (a model bug)."""

    def __init__(self) -> None:
        self.armed = False
        self.failures = 0

    def fail_next(self) -> None:
        self.armed = True

    def __call__(self, model, sessions, new_frames, **options):
        if self.armed:
            self.armed = False
            self.failures += 1
            raise RuntimeError("injected: probability tensor contains inf or nan")
        return pipeline.step(model, sessions, new_frames, **options)


Send = Callable[[pb.StepRequest], tuple[int, str]]  # a step over a transport: (status, code)


def proto_step(session_id: str, image: np.ndarray, sequence: int, instruction: str = "",
               reset: bool = False) -> pb.StepRequest:  # fmt: skip
    """A one-frame StepRequest (PNG)."""
    frame = pb.Frame(image=codec.encode_png(image), sequence=sequence)
    return pb.StepRequest(
        session_id=session_id, instruction=instruction, frames=[frame], reset=reset
    )


def a_failed_step_leaves_the_session_usable(send: Send, failing: FailingStep) -> int:
    """Issue 39's scenario on one transport: after each injected failure (500 internal) the
    session answers its next request: a retry of the same frame, a reset, another frame.
    Returns how many 500s were answered."""
    sid, images = "wedge", frames(3, 11)
    assert send(proto_step(sid, images[0], 0, INSTRUCTION)) == (200, "")
    nxt, answered_500 = 1, 0
    for then in ("retry", "retry", "reset", "another image"):
        failing.fail_next()
        assert send(proto_step(sid, images[1], nxt)) == (500, "internal"), then
        answered_500 += 1
        if then == "retry":  # the same frame again: not 429 session_busy, not the 500 again
            assert send(proto_step(sid, images[1], nxt)) == (200, ""), then
            nxt += 1
        elif then == "reset":
            assert send(proto_step(sid, images[2], 0, INSTRUCTION, reset=True)) == (200, "")
            nxt = 1
        else:
            assert send(proto_step(sid, images[2], nxt)) == (200, ""), then
    assert failing.failures == answered_500
    return answered_500


def fuzz_settings(examples: int):
    """Hypothesis settings of the fuzz tests: `examples` cases, derandomized (the same cases
    each run, so a CI failure reproduces), no deadline, no health checks, no database."""
    from hypothesis import HealthCheck, settings

    return settings(
        max_examples=examples,
        deadline=None,
        derandomize=True,
        suppress_health_check=list(HealthCheck),
        database=None,
    )
