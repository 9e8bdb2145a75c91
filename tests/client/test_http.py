"""The HTTP transport: status codes and bodies (mocked), then the real server on loopback."""

from __future__ import annotations

import httpx
import numpy as np
import pytest

from mapdream import pipeline
from mapdream.model.mapdream_model import MapDreamModel
from mapdream_client import ClientConfig, MapDreamClient, MapDreamClientError
from mapdream_client import mapdream_pb2 as pb
from mapdream_client.transports.http import PROTOBUF, HttpTransport
from tests.client.conftest import INSTRUCTION, frames, free_port, response


def _mocked(handler) -> HttpTransport:
    return HttpTransport("http://mapdream.test", transport=httpx.MockTransport(handler))


def test_protobuf_bodies_headers_and_error_mapping():
    seen: list[httpx.Request] = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        step = pb.StepRequest.FromString(request.content)
        if step.session_id == "ok":
            return httpx.Response(200, content=response(1, 2).SerializeToString())
        if step.session_id == "busy":
            error = pb.Error(status=503, code="overloaded", message="queue full")
            headers = {"content-type": PROTOBUF, "retry-after": "3"}
            return httpx.Response(503, content=error.SerializeToString(), headers=headers)
        if step.session_id == "proxy":
            return httpx.Response(502, text="<html>bad gateway</html>")
        return httpx.Response(200, content=b"\xff\xfe not a protobuf")

    transport = _mocked(handler)
    assert list(transport.step(pb.StepRequest(session_id="ok")).actions) == [1, 2]
    assert seen[0].url.path == "/step" and seen[0].method == "POST"
    assert seen[0].headers["content-type"] == PROTOBUF and seen[0].headers["accept"] == PROTOBUF
    with pytest.raises(MapDreamClientError) as err:
        transport.step(pb.StepRequest(session_id="busy"))
    assert (err.value.status, err.value.code, err.value.retry_after_s) == (503, "overloaded", 3.0)
    assert err.value.retryable and err.value.message == "queue full"
    with pytest.raises(MapDreamClientError) as err:
        transport.step(pb.StepRequest(session_id="proxy"))
    assert (err.value.status, err.value.code) == (502, "http_error") and not err.value.retryable
    with pytest.raises(MapDreamClientError) as err:
        transport.step(pb.StepRequest(session_id="garbage"))
    assert err.value.code == "bad_reply"


def test_an_unreachable_server_is_one_retryable_error(sleeps):
    waited, sleep = sleeps
    transport = HttpTransport(f"http://127.0.0.1:{free_port()}", connect_timeout_s=1.0)
    config = ClientConfig(max_retries=2, backoff_initial_s=0.1)
    client = MapDreamClient(transport, config, sleep=sleep)
    with client, pytest.raises(MapDreamClientError) as err:
        client.step(frames(1, 0)[0], INSTRUCTION)
    assert err.value.code == "unreachable" and err.value.status == 0
    assert "cannot reach http://127.0.0.1" in err.value.message and waited == [0.1, 0.2]
    with pytest.raises(ValueError, match="http://"):
        HttpTransport("127.0.0.1:8000")


def test_steps_over_http_equal_the_in_process_pipeline(live_server, checkpoint):
    config = ClientConfig(robot_id="r-http", image_format="png", return_bev=True)
    model = MapDreamModel.load(checkpoint)
    state = pipeline.new_session(model, INSTRUCTION)
    chunks = [frames(1, 10), frames(1, 11), frames(3, 12), frames(1, 13)]
    with MapDreamClient.over_http(live_server.url, config) as client:
        info = client.info()
        assert info.model_version == "v1" and info.ready and info.frame_size_px == 32
        for i, chunk in enumerate(chunks):
            result = client.step(chunk, INSTRUCTION)
            expected = pipeline.step(model, [state], [chunk])[0]
            assert result.action_ids == tuple(expected.actions) and len(result.actions) == 3
            assert result.valid == expected.valid and result.step_index == i
            assert np.array_equal(result.bev, expected.bev)
            assert result.reset == (i == 0) and result.model_version == "v1"
        assert result.last_sequence == 5 and client.next_sequence == 6
        with httpx.Client(base_url=live_server.url) as http:
            session = http.get(f"/v1/sessions/{client.session_id}").json()
        assert session["frames_seen"] == 6 and session["step_count"] == 4
        assert session["robot_id"] == "r-http"
        stats = client.stats.round_trip()
        assert stats.count == 4 and stats.p95_ms >= stats.p50_ms > 0
        assert client.stats.server_total().mean_ms > 0
        client.reset(INSTRUCTION)  # a new episode under the same session id
        assert client.step(frames(1, 20)[0]).step_index == 0


def test_jpeg_frames_and_server_refusals(live_server):
    with MapDreamClient.over_http(live_server.url, ClientConfig(return_bev=False)) as client:
        big = frames(1, 30, size=900)[0]  # shrunk to 640 px before sending
        result = client.step(big, INSTRUCTION)
        assert len(result.actions) == 3 and result.bev is None
        with pytest.raises(MapDreamClientError) as err:
            client.step(np.zeros((4, 4, 3), np.uint8))  # under the server's 8 px
        assert (err.value.status, err.value.code) == (422, "bad_image_size")
        assert client.next_sequence == 1  # the refused frame's number is used again
        assert client.step(frames(1, 31)[0]).step_index == 1
    long_text = "go " * 1000
    with (
        MapDreamClient.over_http(live_server.url) as client,
        pytest.raises(MapDreamClientError) as err,
    ):
        client.step(frames(1, 32)[0], long_text)
    assert (err.value.status, err.value.code) == (422, "instruction_too_long")
