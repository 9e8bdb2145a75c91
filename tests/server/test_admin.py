"""Hot swap, refused checkpoints, rollback, admin auth and readiness."""

from __future__ import annotations

import shutil
import threading

import pytest
from fastapi.testclient import TestClient

from mapdream_server.http_app import create_app
from tests.server.conftest import INSTRUCTION, TOKEN, frames, json_step, make_settings, wait_until

AUTH = {"authorization": f"Bearer {TOKEN}"}


def _load(client, path, version=""):
    return client.post(
        "/v1/admin/checkpoint", json={"path": str(path), "version": version}, headers=AUTH
    )


def test_hot_swap_under_continuous_requests_fails_nothing(serve, checkpoints):
    client, _ = serve()
    stop, log = threading.Event(), []

    def robot() -> None:
        assert json_step(client, "long", frames(1, 0), 0, INSTRUCTION).status_code == 200
        for i in range(1, 3000):
            if stop.is_set():
                return
            r = json_step(client, "long", frames(1, i), i)
            log.append(("long", r.status_code, r.json().get("model_version")))
            r = json_step(client, f"fresh-{i}", frames(1, i), 0, INSTRUCTION)
            log.append(("fresh", r.status_code, r.json().get("model_version")))

    thread = threading.Thread(target=robot)
    thread.start()
    try:
        wait_until(lambda: len(log) >= 6, "some steps before the swap")
        swapped = _load(client, checkpoints["v2"], "v2")
        assert swapped.status_code == 200, swapped.text
        assert swapped.json()["model_version"] == "v2"
        assert swapped.json()["previous_model_version"] == "v1"
        mark = len(log)
        wait_until(lambda: len(log) >= mark + 6, "some steps after the swap")
    finally:
        stop.set()
        thread.join(60)
    assert [s for _, s, _ in log if s != 200] == []  # zero failed requests
    assert {v for kind, _, v in log if kind == "long"} == {"v1"}  # the episode stays on v1
    fresh = [v for kind, _, v in log if kind == "fresh"]
    assert fresh[0] == "v1" and fresh[-1] == "v2"  # new episodes start on the new model
    assert fresh == sorted(fresh)  # never back to v1 after the swap
    metrics = client.get("/metrics").text
    assert 'mapdream_model_info{role="live",version="v2"} 1.0' in metrics


def test_a_corrupt_checkpoint_is_refused_and_the_old_model_keeps_serving(
    serve, checkpoints, tmp_path
):
    client, _ = serve()
    bad = shutil.copytree(checkpoints["v2"], tmp_path / "corrupt")
    weights = bytearray((bad / "policy.safetensors").read_bytes())
    weights[len(weights) // 2] ^= 0xFF
    (bad / "policy.safetensors").write_bytes(bytes(weights))
    r = _load(client, bad)
    assert r.status_code == 422 and r.json()["code"] == "bad_checkpoint"
    assert "sha256" in r.json()["message"]
    wrong = _load(client, checkpoints["v2"], "v9")
    assert wrong.status_code == 422 and wrong.json()["code"] == "version_mismatch"
    missing = _load(client, tmp_path / "nowhere")
    assert missing.status_code == 422 and "not a directory" in missing.json()["message"]
    assert client.get("/v1/info").json()["model_version"] == "v1"
    step = json_step(client, "s", frames(1, 0), 0, INSTRUCTION)
    assert step.status_code == 200 and step.json()["model_version"] == "v1"
    assert 'mapdream_model_loads_total{result="refused"} 3.0' in client.get("/metrics").text


def test_rollback_goes_back_one_step_and_resets_sessions_of_the_dropped_model(serve, checkpoints):
    client, _ = serve()
    assert json_step(client, "on-v1", frames(1, 0), 0, INSTRUCTION).status_code == 200
    assert _load(client, checkpoints["v2"]).status_code == 200
    on_v2 = json_step(client, "on-v2", frames(1, 1), 0, INSTRUCTION)
    assert on_v2.json()["model_version"] == "v2"
    v1_actions = json_step(client, "on-v1", frames(1, 2), 1).json()
    assert v1_actions["model_version"] == "v1"  # still held as the previous model
    back = client.post("/v1/admin/rollback", headers=AUTH)
    assert back.status_code == 200 and back.json()["model_version"] == "v1"
    assert back.json()["previous_model_version"] == ""
    again = client.post("/v1/admin/rollback", headers=AUTH)
    assert again.status_code == 409 and again.json()["code"] == "no_previous_model"
    stale = json_step(client, "on-v2", frames(1, 3), 1)
    assert stale.status_code == 409 and stale.json()["code"] == "model_changed"
    assert client.get("/v1/sessions/on-v2").json()["step_count"] == 1  # unchanged
    reset = json_step(client, "on-v2", frames(1, 3), 0, INSTRUCTION, reset=True)
    assert reset.status_code == 200 and reset.json()["model_version"] == "v1"
    assert json_step(client, "on-v1", frames(1, 4), 2).json()["step_index"] == 2


def test_admin_needs_the_bearer_token(serve, checkpoints):
    client, _ = serve()
    none = client.post("/v1/admin/rollback")
    assert none.status_code == 401 and none.headers["www-authenticate"] == "Bearer"
    wrong = client.post("/v1/admin/rollback", headers={"authorization": "Bearer nope"})
    assert wrong.status_code == 403 and wrong.json()["code"] == "forbidden"
    r = client.post(
        "/v1/admin/checkpoint",
        json={"path": str(checkpoints["v2"])},
        headers={"authorization": "Bearer nope"},
    )
    assert r.status_code == 403
    assert client.get("/v1/info").json()["model_version"] == "v1"
    assert client.post("/v1/admin/checkpoint", json={}, headers=AUTH).status_code == 422


def test_admin_routes_are_absent_without_a_token(serve, checkpoints):
    client, _ = serve(admin_token=None)
    assert client.post("/v1/admin/rollback", headers=AUTH).status_code == 404
    assert _load(client, checkpoints["v2"]).status_code == 404
    assert not [p for p in client.get("/openapi.json").json()["paths"] if "admin" in p]


def test_ready_only_once_a_model_is_loaded(serve, checkpoints):
    client, _ = serve(load=False)
    assert client.get("/healthz").status_code == 200
    assert client.get("/readyz").status_code == 503
    r = json_step(client, "s", frames(1, 0), 0, INSTRUCTION)
    assert r.status_code == 503 and r.json()["code"] == "not_ready" and "retry-after" in r.headers
    assert client.get("/v1/info").json()["ready"] is False
    assert _load(client, checkpoints["v1"]).status_code == 200
    ready = client.get("/readyz")
    assert ready.status_code == 200 and ready.json() == {"status": "ready", "model_version": "v1"}


def test_the_app_loads_its_checkpoint_at_start(checkpoints, tmp_path):
    with TestClient(create_app(make_settings(checkpoints["v2"]))) as client:
        wait_until(lambda: client.get("/readyz").status_code == 200, "the start-up load")
        assert client.get("/v1/info").json()["model_version"] == "v2"
    app = create_app(make_settings(tmp_path / "missing"))
    with TestClient(app) as client:
        metrics = app.state.service.metrics
        wait_until(
            lambda: metrics.model_loads.labels(result="refused")._value.get() == 1, "refusal"
        )
        assert client.get("/readyz").status_code == 503
        assert client.get("/healthz").status_code == 200


ODD_BODIES = [
    (b"{bad", {"content-type": "application/json"}),
    (b"\xff\xfe\x00garbage", {"content-type": "application/json"}),
    (b"hello", {"content-type": "text/plain"}),
    (b"", {}),
    (b'{"path": 7}', {"content-type": "application/json"}),
]


@pytest.mark.parametrize(("content", "headers"), ODD_BODIES)
def test_admin_checks_the_token_before_reading_the_body(serve, content, headers):
    client, _ = serve()
    for route in ("/v1/admin/checkpoint", "/v1/admin/rollback"):
        none = client.post(route, content=content, headers=headers)
        assert none.status_code == 401 and none.json()["code"] == "unauthorized", none.text
        wrong = {**headers, "authorization": "Bearer nope"}
        r = client.post(route, content=content, headers=wrong)
        assert r.status_code == 403 and r.json()["code"] == "forbidden", r.text
        basic = {**headers, "authorization": "Basic dXNlcjpwYXNz"}
        assert client.post(route, content=content, headers=basic).status_code == 401


@pytest.mark.parametrize(
    ("content", "content_type", "status", "code"),
    [
        (b"{bad", "application/json", 400, "malformed_body"),
        (b"\xff\xfe\x00garbage", "application/json", 400, "malformed_body"),
        (b"", "application/json", 400, "malformed_body"),
        (b"hello", "text/plain", 415, "unsupported_media_type"),
        (b'{"path": 7}', "application/json", 422, "invalid_request"),
        (b'{"path": "/x", "version": 2}', "application/json", 422, "invalid_request"),
        (b'{"path": "/x", "colour": "red"}', "application/json", 422, "invalid_request"),
        (b"[]", "application/json", 422, "invalid_request"),
    ],
)
def test_admin_bodies_get_the_same_error_shapes_as_step(serve, content, content_type, status, code):
    client, _ = serve()
    headers = {**AUTH, "content-type": content_type}
    r = client.post("/v1/admin/checkpoint", content=content, headers=headers)
    assert r.status_code == status, r.text
    assert r.json()["code"] == code and r.json()["status"] == status
    assert client.get("/v1/info").json()["model_version"] == "v1"
