"""A step that fails inside the model (a bug, an overflow) answers 500 `internal` once, is
counted once, and leaves its session usable on every transport (issue 39: the HTTP session
stayed checked out, every later step got 429 `session_busy` until a DELETE)."""

from __future__ import annotations

import pytest

from mapdream_client import mapdream_pb2 as pb
from tests.server.conftest import (
    INSTRUCTION,
    FailingStep,
    a_failed_step_leaves_the_session_usable,
    frames,
    proto_step,
)

PROTOBUF = {"content-type": "application/x-protobuf"}


def _http_send(client):
    def send(request: pb.StepRequest) -> tuple[int, str]:
        r = client.post("/step", content=request.SerializeToString(), headers=PROTOBUF)
        return r.status_code, "" if r.status_code == 200 else pb.Error.FromString(r.content).code

    return send


def _metric(client, line_start: str) -> float:
    lines = [x for x in client.get("/metrics").text.splitlines() if x.startswith(line_start)]
    return float(lines[0].rsplit(" ", 1)[1]) if lines else 0.0


def test_after_a_model_failure_the_http_session_takes_its_next_request(serve):
    failing = FailingStep()
    client, service = serve(step_fn=failing)
    answered = a_failed_step_leaves_the_session_usable(_http_send(client), failing)
    assert _metric(client, 'mapdream_step_errors_total{code="internal"}') == answered
    assert _metric(client, 'mapdream_requests_total{route="/step",status="500"}') == answered
    assert not service.sessions.get("wedge").busy


def test_the_json_door_releases_the_session_too(serve):
    """step_async (JSON bodies under 64 kB) raised the worker's error past finish()."""
    failing = FailingStep()
    client, _ = serve(step_fn=failing)
    image = frames(1, 0)[0]
    body = {"session_id": "j", "instruction": INSTRUCTION, "frames": []}
    from tests.server.conftest import png_b64

    body["frames"] = [{"image": png_b64(image), "sequence": 0}]
    failing.fail_next()
    assert client.post("/step", json=body).status_code == 500
    assert client.post("/step", json=body).status_code == 200
    assert client.get("/v1/sessions/j").json()["step_count"] == 1


def test_a_bug_before_the_model_is_a_counted_500_and_holds_no_session(serve, monkeypatch):
    client, service = serve()
    send = _http_send(client)

    def broken(*args, **kwargs):
        raise KeyError("injected")

    monkeypatch.setattr(service, "_plan", broken)
    assert send(proto_step("early", frames(1, 0)[0], 0, INSTRUCTION)) == (500, "internal")
    assert _metric(client, 'mapdream_step_errors_total{code="internal"}') == 1
    monkeypatch.undo()
    assert send(proto_step("early", frames(1, 0)[0], 0, INSTRUCTION)) == (200, "")


@pytest.mark.parametrize("temperature", [1e-45, 1e-38, 3.4e38, float("nan"), float("inf")])
def test_out_of_range_temperatures_never_reach_the_model(serve, temperature):
    client, service = serve()
    request = proto_step("t", frames(1, 0)[0], 0, INSTRUCTION)
    request.options.sampling.CopyFrom(pb.Sampling(sample=True, temperature=temperature))
    assert _http_send(client)(request) == (422, "bad_sampling")
    assert service.sessions.get("t") is None  # nothing started
