"""Admin: hot-swap a checkpoint, or roll back one step. Bearer token; absent without one.

`create_app` includes this router only when `admin_token` is set, so without a token the
routes do not exist (404). Authentication comes before anything else: the body is read and
parsed only once the bearer token is right. Both routes are the HTTP form of
`CheckpointAnnouncement` and end in `StepService.announce`, like the Zenoh announcement.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Request, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.concurrency import run_in_threadpool

from mapdream_client import mapdream_pb2 as pb
from mapdream_server import codec, errors, schemas
from mapdream_server.errors import StepError
from mapdream_server.routes.common import (
    JSON,
    ServiceDep,
    error_responses,
    media_type,
    read_body,
    reply,
)

ADMIN_BODY_BYTES = 64 * 1024  # a path and a version: anything larger is not a CheckpointLoad

router = APIRouter(prefix="/v1/admin", tags=["admin"])
_bearer = HTTPBearer(auto_error=False, description="the server's admin_token")
Bearer = Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]
_REQUEST_BODY = {
    "required": True,
    "description": "the checkpoint to load, as JSON",
    "content": {JSON: {"schema": {"$ref": "#/components/schemas/CheckpointLoad"}}},
}


async def require_admin(credentials: Bearer, service: ServiceDep) -> str:
    """The request's admin token, checked before anything else (the body is not read yet).

    The routes read their bodies by hand, after this dependency: a body FastAPI parsed
    itself would be refused (422, 400) before the token was looked at.
    """
    token = credentials.credentials if credentials is not None else ""
    service.authorize(token)
    return token


AdminToken = Annotated[str, Depends(require_admin)]


@router.post(
    "/checkpoint",
    summary="Load a checkpoint: verify hashes and config, warm up, swap atomically",
    description=(
        "Steps in flight finish on the old model; episodes started before the swap stay on "
        "their model while it is held (live or previous). A refused checkpoint changes "
        "nothing. Answers the new ServerInfo. The token is checked first: without one 401, "
        "with a wrong one 403, whatever the body."
    ),
    response_model=schemas.ServerInfo,
    responses=error_responses(400, 401, 403, 409, 413, 415, 422),
    openapi_extra={"requestBody": _REQUEST_BODY},
)
async def load_checkpoint(request: Request, token: AdminToken, service: ServiceDep) -> Response:
    """Verify and swap in the checkpoint at the body's `path`."""
    kind = media_type(request.headers.get("content-type"))
    if kind not in (JSON, ""):
        raise StepError(
            415, errors.UNSUPPORTED_MEDIA_TYPE, f"Content-Type {kind!r}: expected {JSON}"
        )
    body = codec.parse_json(schemas.CheckpointLoad, await read_body(request, ADMIN_BODY_BYTES))
    announcement = pb.CheckpointAnnouncement(path=body.path, version=body.version, token=token)
    return reply(request, await run_in_threadpool(service.announce, announcement))


@router.post(
    "/rollback",
    summary="Go back to the previous model (one step)",
    description="The token is checked first (401 without, 403 wrong); a body is ignored.",
    response_model=schemas.ServerInfo,
    responses=error_responses(401, 403, 409),
)
async def rollback(request: Request, token: AdminToken, service: ServiceDep) -> Response:
    """Make the previous model live again."""
    announcement = pb.CheckpointAnnouncement(rollback=True, token=token)
    return reply(request, await run_in_threadpool(service.announce, announcement))
