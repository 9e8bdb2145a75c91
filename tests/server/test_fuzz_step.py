"""Property-based fuzzing that reaches the model: decodable frames with generated options.

The schema fuzzer (test_fuzz.py) sends bodies that are mostly refused before the model. Here
every case is a short episode of well-formed frames (PNG or JPEG, any size the server takes,
odometry or not) with generated options (sampling on or off, any float32 temperature, any
top-k and seed, BEV or not) and generated session moves (the next frame, a resend, a reset,
a gap, a stale frame, another instruction, a blank one). Over HTTP (JSON and protobuf) and
Zenoh, no answer may be a 5xx, and afterwards the session must take a well-formed next
step. Bounded for CI; issue 39's run: `FUZZ_STEP_EXAMPLES=5000 .venv/bin/python -m pytest
-q -s tests/server/test_fuzz_step.py`.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Callable

import cv2
import numpy as np
import pytest
import zenoh
from fastapi.testclient import TestClient
from hypothesis import given
from hypothesis import strategies as st

from mapdream_client import mapdream_pb2 as pb
from mapdream_server import codec
from mapdream_server.http_app import create_app
from mapdream_server.registry import ModelRegistry
from mapdream_server.service import StepService
from mapdream_server.zenoh_bridge import ZenohBridge
from tests.server.conftest import (
    INSTRUCTION,
    frames,
    free_port,
    fuzz_settings,
    make_settings,
    proto_step,
)
from tests.server.test_zenoh import peer_config, query_step, wait_until

EXAMPLES = int(os.environ.get("FUZZ_STEP_EXAMPLES", "25"))  # per transport
PROTOBUF = {"content-type": "application/x-protobuf"}
Send = Callable[[pb.StepRequest], tuple[int, str]]

# float32 temperatures around every edge: denormals, the decoder's bounds, huge, non-finite
TEMPERATURES = st.one_of(
    st.floats(width=32, allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, 1e-45, 1e-38, 9e-7, 1e-6, 0.01, 0.5, 1.0, 100.0, 100.1, 3.4e38]),
    st.floats(1e-6, 100.0).map(lambda t: float(np.float32(t))),
)
SAMPLING = st.builds(
    pb.Sampling,
    sample=st.booleans(),
    temperature=TEMPERATURES,
    top_k=st.one_of(st.integers(0, 8), st.integers(0, 2**32 - 1)),
    seed=st.one_of(st.just(0), st.integers(0, 2**64 - 1)),
)
OPTIONS = st.builds(
    pb.StepOptions, return_bev=st.booleans(), sampling=st.one_of(st.none(), SAMPLING)
)
MOVES = ("next", "next", "next", "resend", "reset", "gap", "stale", "other", "blank")
ODOMETRY = st.one_of(
    st.none(),
    st.tuples(
        st.floats(-50, 50), st.floats(-50, 50), st.floats(-7, 7)
    ),  # finite: non-finite ones are refused before the model (test_odometry.py)
)


@st.composite
def image(draw) -> bytes:
    """A decodable RGB frame of a size the server takes, as PNG or JPEG."""
    h, w = draw(st.integers(8, 160)), draw(st.integers(8, 160))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    pixels = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    if draw(st.booleans()):
        return codec.encode_png(pixels)
    quality = draw(st.integers(5, 100))
    return cv2.imencode(".jpg", pixels, [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes()


@st.composite
def episode(draw) -> list[tuple[str, list[bytes], tuple | None, pb.StepOptions]]:
    """A session's moves: (move, its frames' images, odometry or None, options)."""
    moves = [draw(st.sampled_from(MOVES)) for _ in range(draw(st.integers(1, 4)))]
    out = []
    for move in moves:
        images = draw(st.lists(image(), min_size=1, max_size=3))
        out.append((move, images, draw(ODOMETRY), draw(OPTIONS)))
    return out


def _request(sid: str, move: str, images, odometry, options, last: int) -> pb.StepRequest:
    """The request a move makes, given the session's newest frame number (-1: none yet)."""
    first = {"next": last + 1, "resend": max(last, 0), "gap": last + 3, "stale": max(last - 1, 0)}
    start = move == "reset" or last < 0
    instruction = {"other": "turn around and go to the bed", "blank": " \t"}.get(
        move, INSTRUCTION if start else ""
    )
    request = pb.StepRequest(
        session_id=sid,
        instruction=instruction,
        reset=move == "reset",
        options=options,
        frames=[
            pb.Frame(image=data, sequence=(0 if start else first.get(move, last + 1)) + i)
            for i, data in enumerate(images)
        ],
    )
    if odometry is not None:
        for i, frame in enumerate(request.frames):
            frame.odometry.CopyFrom(pb.Odometry(x_m=odometry[0] + 0.25 * i, z_m=odometry[1],
                                                heading_rad=odometry[2]))  # fmt: skip
    return request


def _fuzz(send: Send, service: StepService, label: str) -> dict[int, int]:
    """Run EXAMPLES generated episodes through `send`; the statuses seen, by count."""
    ids = itertools.count()
    statuses: dict[int, int] = {}

    @fuzz_settings(EXAMPLES)
    @given(moves=episode())
    def run(moves) -> None:
        sid = f"{label}-{next(ids)}"
        last = -1
        for move, images, odometry, options in moves:
            status, code = send(_request(sid, move, images, odometry, options, last))
            statuses[status] = statuses.get(status, 0) + 1
            assert status < 500, (move, options, status, code)
            info = service.sessions.info(sid)
            last = -1 if info is None else info.last_sequence
        # whatever happened, the session takes a well-formed next step
        image_ = frames(1, 5)[0]
        after = (
            proto_step(sid, image_, 0, INSTRUCTION)
            if last < 0
            else proto_step(sid, image_, last + 1)
        )
        assert send(after) == (200, ""), (sid, moves)

    run()
    print(f"fuzz {label}: {sum(statuses.values())} steps after {EXAMPLES} cases: {statuses}")
    return statuses


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, tokenizer):
    from mapdream.model.mapdream_model import build_model
    from tests.server.conftest import decisive
    from tests.tiny_models import tiny_config

    model = build_model(tiny_config(tokenizer.vocab_size), tokenizer, seed=0).eval()
    return decisive(model).save(tmp_path_factory.mktemp("fuzz-step") / "v1", "v1", "fuzz")


def _service(checkpoint, **overrides) -> StepService:
    registry = ModelRegistry()
    registry.load(checkpoint)
    return StepService(make_settings(checkpoint, **overrides), registry)


def _finite_json(request: pb.StepRequest) -> bool:
    """JSON has no NaN or infinity: such a temperature only travels as protobuf."""
    return np.isfinite(request.options.sampling.temperature)


def test_http_steps_with_generated_options_never_5xx(checkpoint):
    service = _service(checkpoint)
    with TestClient(create_app(service=service)) as client:
        as_json = itertools.cycle((True, False))

        def send(request: pb.StepRequest) -> tuple[int, str]:
            if next(as_json) and _finite_json(request):
                body = codec.to_schema(request).model_dump(mode="json")
                r = client.post("/step", json=body)
                return r.status_code, "" if r.status_code == 200 else r.json()["code"]
            r = client.post("/step", content=request.SerializeToString(), headers=PROTOBUF)
            error = "" if r.status_code == 200 else pb.Error.FromString(r.content).code
            return r.status_code, error

        statuses = _fuzz(send, service, "http")
    assert statuses.get(200, 0) > 0 and any(400 <= s < 500 for s in statuses)


def test_zenoh_steps_with_the_same_options_never_5xx(checkpoint):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    service = _service(checkpoint, zenoh_enabled=True, zenoh_listen=[endpoint])
    service.start()
    bridge = ZenohBridge(service)
    bridge.start()
    robot = zenoh.open(peer_config([endpoint]))
    try:
        wait_until(lambda: bool(robot.info.peers_zid()), "the robot connects")

        def send(request: pb.StepRequest) -> tuple[int, str]:
            reply = query_step(robot, request)
            if reply.WhichOneof("result") == "response":
                return 200, ""
            return reply.error.status, reply.error.code

        statuses = _fuzz(send, service, "zenoh")
    finally:
        robot.close()
        bridge.close()
        service.close()
    assert statuses.get(200, 0) > 0 and any(400 <= s < 500 for s in statuses)
