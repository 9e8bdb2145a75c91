"""Every refused request gets a clear 4xx (never a 500) and leaves the session unchanged."""

from __future__ import annotations

import base64
import io
import json

import cv2
import numpy as np
import pytest

from mapdream_client import mapdream_pb2 as pb
from mapdream_server import codec
from tests.server.conftest import INSTRUCTION, frames, json_step, png_b64

LIMITS = {
    "max_image_side_px": 256,
    "max_instruction_chars": 100,
    "max_frames_per_request": 2,
    "max_body_bytes": 64 * 1024,
}
PROTOBUF = {"content-type": "application/x-protobuf"}


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def _png(array: np.ndarray) -> bytes:
    return cv2.imencode(".png", array)[1].tobytes()


def _body(images: list[str], first: int = 1, **fields) -> dict:
    body = {
        "session_id": "s",
        "frames": [{"image": im, "sequence": first + i} for i, im in enumerate(images)],
    }
    body.update(fields)
    return body


def _cmyk_jpeg() -> bytes:
    from PIL import Image  # matplotlib's dependency: cv2 cannot write CMYK

    out = io.BytesIO()
    Image.new("CMYK", (32, 32), (10, 20, 30, 40)).save(out, "JPEG")
    return out.getvalue()


GOOD = png_b64(frames(1, 9)[0])
TRUNCATED = _b64(codec.encode_png(frames(1, 8)[0])[:60])
CASES = {
    "png that does not decode": (_body([TRUNCATED]), 422, "bad_image"),
    "not an image": (_body([_b64(b"GIF89a" + bytes(40))]), 422, "bad_image"),
    "empty image": (_body([""]), 422, "bad_image"),
    "bad base64": (_body(["!!not base64!!"]), 422, "invalid_request"),
    "grey image": (_body([_b64(_png(np.zeros((32, 32), np.uint8)))]), 422, "bad_channels"),
    "rgba image": (_body([_b64(_png(np.zeros((32, 32, 4), np.uint8)))]), 422, "bad_channels"),
    "16-bit image": (_body([_b64(_png(np.zeros((32, 32, 3), np.uint16)))]), 422, "bad_channels"),
    "image too large": (
        _body([_b64(_png(np.zeros((16, 300, 3), np.uint8)))]),
        422,
        "bad_image_size",
    ),
    "image too small": (_body([_b64(_png(np.zeros((4, 4, 3), np.uint8)))]), 422, "bad_image_size"),
    "instruction too long": (
        _body([GOOD], 0, reset=True, instruction="x" * 101),
        422,
        "instruction_too_long",
    ),
    "reset without instruction": (
        _body([GOOD], 0, reset=True, instruction="  "),
        422,
        "empty_instruction",
    ),
    "new instruction without reset": (
        _body([GOOD], instruction="go to the kitchen"),
        409,
        "instruction_mismatch",
    ),
    "too many frames": (_body([GOOD, GOOD, GOOD]), 422, "too_many_frames"),
    "no frames": (_body([]), 422, "no_frames"),
    "sequence gap": (_body([GOOD], 5), 409, "sequence_gap"),
    "sequence replayed": (_body([GOOD], 0), 409, "sequence_out_of_order"),
    "frames not consecutive": (
        {
            "session_id": "s",
            "frames": [{"image": GOOD, "sequence": 1}, {"image": GOOD, "sequence": 3}],
        },
        409,
        "sequence_gap",
    ),
    "bad sampling": (
        _body([GOOD], options={"sampling": {"sample": True, "temperature": -1}}),
        422,
        "bad_sampling",
    ),
    **{  # issue 39: float32 denormals overflowed the decoder (500); 3.4e38 answered nothing
        f"temperature {t:g}": (
            _body([GOOD], options={"sampling": {"sample": True, "temperature": t}}),
            422,
            "bad_sampling",
        )
        for t in (1e-45, 1e-40, 1e-38, 1e-30, 1e-7, 200.0, 3.4e38)
    },
    "temperature out of range, greedy": (
        _body([GOOD], options={"sampling": {"sample": False, "temperature": 1e-45}}),
        422,
        "bad_sampling",
    ),
    "whitespace instruction, going on": (
        _body([GOOD], instruction=" \t\n"),
        422,
        "empty_instruction",
    ),
    "unknown field": (_body([GOOD], colour="red"), 422, "invalid_request"),
    "wrong type": (_body([GOOD], frames="x"), 422, "invalid_request"),
    "reset as a string": (_body([GOOD], reset="yes"), 422, "invalid_request"),
    "return_bev as a string": (_body([GOOD], options={"return_bev": "on"}), 422, "invalid_request"),
    "sequence as a string": (
        {"session_id": "s", "frames": [{"image": GOOD, "sequence": "1"}]},
        422,
        "invalid_request",
    ),
    "sequence as a float": (
        {"session_id": "s", "frames": [{"image": GOOD, "sequence": 1.0}]},
        422,
        "invalid_request",
    ),
    "session id as a number": (_body([GOOD], session_id=5), 422, "invalid_request"),
    "robot id reserved": (_body([GOOD], robot_id="server"), 422, "invalid_request"),
    "robot id with @": (_body([GOOD], robot_id="rob@x"), 422, "invalid_request"),
    "cmyk jpeg": (_body([_b64(_cmyk_jpeg())]), 422, "bad_channels"),
    "number out of range": (
        _body([GOOD], options={"sampling": {"sample": True, "seed": 2**70}}),
        422,
        "invalid_request",
    ),
}


def _unchanged(client) -> None:
    info = client.get("/v1/sessions/s").json()
    assert (info["step_count"], info["last_sequence"], info["frames_seen"]) == (1, 0, 1)
    assert info["instruction"] == INSTRUCTION
    ok = json_step(client, "s", frames(1, 7), 1)  # the session still takes its next frame
    assert ok.status_code == 200 and ok.json()["step_index"] == 1


@pytest.fixture()
def client(serve):
    client, _ = serve(**LIMITS)
    assert json_step(client, "s", frames(1, 0), 0, INSTRUCTION).status_code == 200
    return client


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_bad_json_step_is_refused_and_changes_nothing(client, case):
    body, status, code = CASES[case]
    r = client.post("/step", json=body)
    assert r.status_code == status, r.text
    error = r.json()
    assert error["code"] == code and error["status"] == status and error["message"]
    _unchanged(client)


def test_protobuf_errors_come_back_as_protobuf(client):
    request = pb.StepRequest(session_id="s", frames=[pb.Frame(image=b"junk", sequence=1)])
    r = client.post("/step", content=request.SerializeToString(), headers=PROTOBUF)
    assert r.status_code == 422 and r.headers["content-type"] == PROTOBUF["content-type"]
    error = pb.Error.FromString(r.content)
    assert error.code == "bad_image" and error.session_id == "s" and "JPEG or PNG" in error.message
    _unchanged(client)


@pytest.mark.parametrize(
    ("content", "headers", "status", "code"),
    [
        (b"{not json", {"content-type": "application/json"}, 400, "malformed_body"),
        (b"\xff\xff\xff\xff", PROTOBUF, 400, "malformed_body"),
        (b"hello", {"content-type": "text/plain"}, 415, "unsupported_media_type"),
        (b"hello", {}, 415, "unsupported_media_type"),
    ],
)
def test_bodies_that_do_not_parse(client, content, headers, status, code):
    r = client.post("/step", content=content, headers=headers)
    assert r.status_code == status
    assert (
        pb.Error.FromString(r.content) if headers == PROTOBUF else pb.Error(**r.json())
    ).code == code
    _unchanged(client)


def test_a_body_over_the_limit_gets_413(client):
    big = frames(1, 3, size=200)[0]  # ~120 kB of PNG, over the 64 kB limit
    r = client.post("/step", json=_body([png_b64(big)]))
    assert r.status_code == 413 and r.json()["code"] == "body_too_large"
    request = pb.StepRequest(
        session_id="s", frames=[pb.Frame(image=codec.encode_png(big), sequence=1)]
    )
    r = client.post("/step", content=request.SerializeToString(), headers=PROTOBUF)
    assert r.status_code == 413 and pb.Error.FromString(r.content).code == "body_too_large"

    def chunks():  # no Content-Length: the limit applies while streaming
        yield json.dumps(_body([png_b64(big)])).encode()

    r = client.post("/step", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413
    _unchanged(client)


@pytest.mark.parametrize("temperature", [1e-6, 0.01, 1.0, 100.0])
def test_every_temperature_in_the_documented_range_answers(client, temperature):
    sampling = {"sample": True, "temperature": temperature, "seed": 3}
    r = client.post("/step", json=_body([GOOD], options={"sampling": sampling}))
    assert r.status_code == 200, r.text
    assert client.get("/v1/sessions/s").json()["step_count"] == 2


def test_a_whitespace_instruction_is_422_on_a_new_session_too(client):
    """Not 404 unknown_session: the instruction is there, it is only blank."""
    for reset in (False, True):
        r = json_step(client, f"new-{reset}", frames(1, 0), 0, " \u3000\t", reset=reset)
        assert r.status_code == 422 and r.json()["code"] == "empty_instruction", r.text
    _unchanged(client)


def test_an_unknown_session_needs_an_instruction(client):
    r = json_step(client, "never-seen", frames(1, 0), 0)
    assert r.status_code == 404 and r.json()["code"] == "unknown_session"
    assert client.get("/v1/sessions/never-seen").status_code == 404
    r = json_step(client, "never-seen", frames(1, 0), 3, INSTRUCTION)  # must start at 0
    assert r.status_code == 409 and r.json()["code"] == "sequence_gap"
    assert client.get("/v1/sessions/never-seen").status_code == 404
    bad_id = json_step(client, "a/b", frames(1, 0), 0, INSTRUCTION)
    assert bad_id.status_code == 422 and bad_id.json()["code"] == "invalid_request"
    _unchanged(client)


def test_unknown_routes_answer_json_errors(client):
    r = client.get("/nowhere")
    assert r.status_code == 404 and r.json()["code"] == "not_found"
    r = client.get("/step")
    assert r.status_code == 405 and r.headers["allow"] == "POST"  # RFC 9110 asks for Allow
    r = client.post("/v1/sessions/s")
    assert r.status_code == 405 and set(r.headers["allow"].split(", ")) == {"GET", "DELETE"}


@pytest.mark.parametrize("session_id", ["x" * 200, "a b", "semi;colon", "rob%23x"])
def test_a_session_id_no_session_can_have_is_422_on_get_and_delete(client, session_id):
    for method in ("GET", "DELETE"):
        r = client.request(method, f"/v1/sessions/{session_id}")
        assert r.status_code == 422 and r.json()["code"] == "invalid_request", r.text
    assert client.get("/v1/sessions/unknown-but-valid").status_code == 404
    _unchanged(client)


def test_the_robot_id_rule_is_zenohs_on_http_too(client):
    for robot_id in ("robot-7", "r.1:a_b", ""):
        body = {
            "session_id": f"rid-{len(robot_id)}",
            "robot_id": robot_id,
            "instruction": INSTRUCTION,
            "frames": [{"image": GOOD, "sequence": 0}],
        }
        r = client.post("/step", json=body)
        assert r.status_code == 200, (robot_id, r.text)
    request = pb.StepRequest(
        session_id="s", robot_id="admin", frames=[pb.Frame(image=b"x", sequence=1)]
    )
    r = client.post("/step", content=request.SerializeToString(), headers=PROTOBUF)
    assert r.status_code == 422 and "not server or admin" in pb.Error.FromString(r.content).message
    _unchanged(client)
