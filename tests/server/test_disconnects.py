"""A client that goes away is not a server error; a server error does not drop the connection."""

from __future__ import annotations

import asyncio
import logging

import httpx

from tests.server.conftest import frames, png_b64


def _asgi_post_then_disconnect(app, path: str) -> list[dict]:
    """POST half a body to `path` through the raw ASGI door, then disconnect; what was sent."""
    scope = {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": "POST",
        "scheme": "http",
        "path": path,
        "raw_path": path.encode(),
        "query_string": b"",
        "root_path": "",
        "headers": [(b"content-type", b"application/json"), (b"content-length", b"1000")],
        "client": ("127.0.0.1", 5000),
        "server": ("127.0.0.1", 8000),
    }
    messages = iter(
        [
            {"type": "http.request", "body": b'{"session_id": "s", "fra', "more_body": True},
            {"type": "http.disconnect"},
        ]
    )
    sent: list[dict] = []

    async def receive() -> dict:
        return next(messages, {"type": "http.disconnect"})

    async def send(message: dict) -> None:
        sent.append(message)

    asyncio.run(app(scope, receive, send))
    return sent


def test_a_client_gone_mid_upload_is_counted_499_without_a_traceback(serve, caplog):
    client, service = serve()
    with caplog.at_level(logging.WARNING):
        _asgi_post_then_disconnect(client.app, "/step")
    metrics = service.metrics.render().decode()
    assert 'mapdream_requests_total{route="/step",status="499"} 1.0' in metrics
    assert 'status="500"' not in metrics
    assert "unhandled error" not in caplog.text and "Traceback" not in caplog.text


def test_a_server_bug_is_a_500_on_a_connection_that_stays_open(live_http, monkeypatch, caplog):
    url, service = live_http

    def broken_info():
        raise RuntimeError("a bug")

    monkeypatch.setattr(service, "info", broken_info)
    transport = httpx.HTTPTransport()
    with httpx.Client(base_url=url, transport=transport, timeout=30) as client:
        for _ in range(3):
            r = client.get("/v1/info")
            assert r.status_code == 500 and r.json()["code"] == "internal"
        body = {
            "session_id": "after-bug",
            "instruction": "walk to the door",
            "frames": [{"image": png_b64(frames(1, 0)[0]), "sequence": 0}],
        }
        assert client.post("/step", json=body).status_code == 200
        assert len(transport._pool.connections) == 1  # no reset, no reconnect
    assert "unhandled error on GET /v1/info" in caplog.text
