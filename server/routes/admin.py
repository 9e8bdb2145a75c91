"""Admin: hot-swap a checkpoint, or roll back one step. Bearer token; absent without one.

`create_app` includes this router only when `admin_token` is set, so without a token the
routes do not exist (404). Both routes are the HTTP form of `CheckpointAnnouncement` and end
in `StepService.announce`, like the Zenoh announcement.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Request, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.concurrency import run_in_threadpool

from mapdream_client import mapdream_pb2 as pb
from mapdream_server import schemas
from mapdream_server.routes.common import ServiceDep, error_responses, reply

router = APIRouter(prefix="/v1/admin", tags=["admin"])
_bearer = HTTPBearer(auto_error=False, description="the server's admin_token")
Bearer = Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]


def _token(credentials: HTTPAuthorizationCredentials | None) -> str:
    return credentials.credentials if credentials is not None else ""


@router.post(
    "/checkpoint",
    summary="Load a checkpoint: verify hashes and config, warm up, swap atomically",
    description=(
        "Steps in flight finish on the old model; episodes started before the swap stay on "
        "their model while it is held (live or previous). A refused checkpoint changes "
        "nothing. Answers the new ServerInfo."
    ),
    response_model=schemas.ServerInfo,
    responses=error_responses(401, 403, 409, 422),
)
async def load_checkpoint(
    body: schemas.CheckpointLoad, request: Request, credentials: Bearer, service: ServiceDep
) -> Response:
    """Verify and swap in the checkpoint at `body.path`."""
    announcement = pb.CheckpointAnnouncement(
        path=body.path, version=body.version, token=_token(credentials)
    )
    return reply(request, await run_in_threadpool(service.announce, announcement))


@router.post(
    "/rollback",
    summary="Go back to the previous model (one step)",
    response_model=schemas.ServerInfo,
    responses=error_responses(401, 403, 409),
)
async def rollback(request: Request, credentials: Bearer, service: ServiceDep) -> Response:
    """Make the previous model live again."""
    announcement = pb.CheckpointAnnouncement(rollback=True, token=_token(credentials))
    return reply(request, await run_in_threadpool(service.announce, announcement))
