"""Operations: liveness, readiness, server info and Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field

from mapdream_server import metrics, schemas
from mapdream_server.routes.common import BINARY_SCHEMA, PROTOBUF, ServiceDep, reply

router = APIRouter(tags=["operations"])


class Health(BaseModel):
    """Liveness or readiness."""

    status: str = Field(description="'ok' (alive), 'ready' or 'not_ready'")
    model_version: str = Field("", description="the live model, if any")


@router.get("/healthz", summary="Liveness: the process answers", response_model=Health)
def healthz(service: ServiceDep) -> Health:
    """Always ok while the process serves HTTP."""
    live = service.registry.live
    return Health(status="ok", model_version=live.version if live else "")


@router.get(
    "/readyz",
    summary="Readiness: a model is loaded and warmed up",
    response_model=Health,
    responses={503: {"model": Health, "description": "no model loaded yet"}},
)
def readyz(service: ServiceDep) -> Response:
    """200 once a model is live and the worker runs, 503 before."""
    live = service.registry.live
    if service.ready():
        return JSONResponse(Health(status="ready", model_version=live.version).model_dump())
    return JSONResponse(Health(status="not_ready").model_dump(), status_code=503)


@router.get(
    "/v1/info",
    summary="What the server runs: model version and config, action space, BEV, limits",
    response_model=schemas.ServerInfo,
    responses={200: {"description": "server info", "content": {PROTOBUF: BINARY_SCHEMA}}},
)
def info(request: Request, service: ServiceDep) -> Response:
    """The `mapdream.v1.ServerInfo` (protobuf when Accept asks for it)."""
    return reply(request, service.info())


@router.get(
    "/metrics",
    summary="Prometheus metrics: requests, stage latencies, sessions, batches, model",
    response_class=Response,
    responses={200: {"description": "text exposition format", "content": {"text/plain": {}}}},
)
def prometheus(service: ServiceDep) -> Response:
    """The server's metrics in the Prometheus text format."""
    return Response(service.metrics.render(), media_type=metrics.CONTENT_TYPE)
