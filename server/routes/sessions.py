"""GET and DELETE /v1/sessions/{session_id}: inspect or forget a server-side session."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Request, Response

from mapdream_server import schemas
from mapdream_server.routes.common import (
    BINARY_SCHEMA,
    PROTOBUF,
    ServiceDep,
    error_responses,
    reply,
)

router = APIRouter(prefix="/v1/sessions", tags=["sessions"])
# a malformed id can name no session: 422 invalid_request (as in a step), not 404
SessionId = Annotated[
    str, Path(pattern=schemas.SESSION_ID_PATTERN, description="1-128 letters, digits, . _ : @ -")
]


@router.get(
    "/{session_id}",
    summary="Inspect a session: instruction, step count, newest frame, model",
    response_model=schemas.SessionInfo,
    responses={
        200: {"description": "the session", "content": {PROTOBUF: BINARY_SCHEMA}},
        **error_responses(404, 422),
    },
)
def get_session(session_id: SessionId, request: Request, service: ServiceDep) -> Response:
    """The session's `SessionInfo`."""
    return reply(request, service.session_info(session_id))


@router.delete(
    "/{session_id}",
    summary="Forget a session (its next step must start a new episode)",
    status_code=204,
    responses={204: {"description": "the session is gone"}, **error_responses(404, 422)},
)
def delete_session(session_id: SessionId, service: ServiceDep) -> Response:
    """Drop the session; a step of it in flight still finishes."""
    service.delete_session(session_id)
    return Response(status_code=204)
