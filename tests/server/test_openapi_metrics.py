"""The OpenAPI document lists every route with summaries and errors; /metrics has content."""

from __future__ import annotations

import re

from fastapi.routing import APIRoute

from mapdream_server.routes import admin, ops, sessions, step
from tests.server.conftest import INSTRUCTION, frames, json_step

ROUTES = {
    ("POST", "/step"),
    ("GET", "/healthz"),
    ("GET", "/readyz"),
    ("GET", "/v1/info"),
    ("GET", "/metrics"),
    ("GET", "/v1/sessions/{session_id}"),
    ("DELETE", "/v1/sessions/{session_id}"),
    ("POST", "/v1/admin/checkpoint"),
    ("POST", "/v1/admin/rollback"),
}


def test_openapi_lists_every_route_with_a_summary(serve):
    client, _ = serve()
    spec = client.get("/openapi.json").json()
    documented = {(m.upper(), p) for p, item in spec["paths"].items() for m in item}
    routers = (step.router, sessions.router, ops.router, admin.router)
    served = {
        (method, r.path)
        for router in routers
        for r in router.routes
        if isinstance(r, APIRoute)
        for method in r.methods
    }
    assert documented == served == ROUTES
    for path, item in spec["paths"].items():
        for method, op in item.items():
            assert op.get("summary"), f"{method} {path} has no summary"


def test_the_step_route_documents_both_formats_and_its_errors(serve):
    client, _ = serve()
    spec = client.get("/openapi.json").json()
    op = spec["paths"]["/step"]["post"]
    body = op["requestBody"]["content"]
    assert set(body) == {"application/json", "application/x-protobuf"}
    assert body["application/json"]["schema"]["$ref"] == "#/components/schemas/StepRequest"
    for name in ("StepRequest", "Frame", "StepOptions", "Sampling", "StepResponse", "Error"):
        assert name in spec["components"]["schemas"], name
    assert set(op["responses"]) == {"200", "400", "404", "409", "413", "415", "422", "429", "503"}
    ok = op["responses"]["200"]["content"]
    assert ok["application/json"]["schema"]["$ref"] == "#/components/schemas/StepResponse"
    assert "application/x-protobuf" in ok
    error = op["responses"]["422"]["content"]["application/json"]["schema"]["$ref"]
    assert error == "#/components/schemas/Error"
    frame = spec["components"]["schemas"]["Frame"]["properties"]["image"]
    assert frame["contentEncoding"] == "base64"
    admin = spec["paths"]["/v1/admin/rollback"]["post"]
    assert admin["security"] and {"401", "403", "409"} <= set(admin["responses"])


def test_metrics_count_requests_stages_sessions_and_the_model(serve):
    client, _ = serve()
    assert json_step(client, "s", frames(1, 0), 0, INSTRUCTION).status_code == 200
    assert json_step(client, "s", frames(1, 1), 5).status_code == 409
    text = client.get("/metrics").text
    assert 'mapdream_requests_total{route="/step",status="200"} 1.0' in text
    assert 'mapdream_requests_total{route="/step",status="409"} 1.0' in text
    assert 'mapdream_request_latency_seconds_count{route="/step"} 2.0' in text
    for stage in ("decode", "queue", "encode", "map", "policy", "bev_decode", "total"):
        assert f'mapdream_stage_latency_seconds_count{{stage="{stage}"}} 1.0' in text
    assert 'mapdream_step_errors_total{code="sequence_gap"} 1.0' in text
    assert 'mapdream_steps_total{model_version="v1"} 1.0' in text
    assert "mapdream_sessions 1.0" in text and "mapdream_queue_depth 0.0" in text
    assert 'mapdream_model_info{role="live",version="v1"} 1.0' in text


def test_the_document_is_as_strict_as_the_server(serve):
    """Issue 39: bodies the schema admitted got 422 (no frames, an empty admin path)."""
    client, _ = serve(max_frames_per_request=3, max_instruction_chars=50)
    spec = client.get("/openapi.json").json()["components"]["schemas"]
    step = spec["StepRequest"]
    assert "frames" in step["required"] and "session_id" in step["required"]
    frames = step["properties"]["frames"]
    assert (frames["minItems"], frames["maxItems"]) == (1, 3)
    instruction = step["properties"]["instruction"]
    assert instruction["maxLength"] == 50
    pattern = re.compile(instruction["pattern"])
    assert pattern.search("go") and pattern.search("") and not pattern.search(" \t")
    temperature = spec["Sampling"]["properties"]["temperature"]
    assert {"type": "number", "enum": [0]} in temperature["anyOf"]
    assert spec["CheckpointLoad"]["properties"]["path"]["minLength"] == 1
    # what the document refuses, the server refuses
    assert client.post("/step", json={"session_id": "0"}).json()["code"] == "no_frames"
    assert (
        client.post("/step", json={"session_id": "0", "frames": [], "instruction": " "}).status_code
        == 422
    )
