"""What the HTTP routes share: the service dependency, body reading, formats, error replies.

A request is answered in its own format: a protobuf body (or an `Accept` asking for
protobuf) gets protobuf, anything else JSON. Errors use the same rule, as `mapdream.v1.Error`
or its JSON model, with `Retry-After` on 429 and 503 and `WWW-Authenticate` on 401.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Annotated

from fastapi import Depends, Request, Response
from fastapi.responses import JSONResponse
from google.protobuf.message import Message

from mapdream_server import codec, errors, schemas
from mapdream_server.errors import StepError
from mapdream_server.service import StepService

PROTOBUF = "application/x-protobuf"
PROTOBUF_TYPES = ("application/x-protobuf", "application/protobuf")
JSON = "application/json"
BINARY_SCHEMA = {"schema": {"type": "string", "format": "binary"}}


async def get_service(request: Request) -> StepService:
    """The app's step service (tests may override this dependency).

    A coroutine so that FastAPI calls it on the event loop: a plain function dependency is
    run in the thread pool, one thread hop more on every request.
    """
    return request.app.state.service


ServiceDep = Annotated[StepService, Depends(get_service)]


def media_type(header: str | None) -> str:
    """The bare media type of a Content-Type header value, lower case."""
    return (header or "").split(";", 1)[0].strip().lower()


def wants_protobuf(request: Request) -> bool:
    """Whether to answer in protobuf: the body is protobuf, or Accept asks for it."""
    if media_type(request.headers.get("content-type")) in PROTOBUF_TYPES:
        return True
    accept = request.headers.get("accept", "")
    return any(t in accept for t in PROTOBUF_TYPES)


async def read_body(request: Request, limit_bytes: int) -> bytes:
    """The request body, refused with 413 as soon as it passes `limit_bytes`."""
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit_bytes:
        raise StepError(
            413, errors.BODY_TOO_LARGE, f"the body is {declared} bytes; at most {limit_bytes}"
        )
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit_bytes:
            raise StepError(413, errors.BODY_TOO_LARGE, f"the body is over {limit_bytes} bytes")
        chunks.append(chunk)
    return b"".join(chunks)


def reply(request: Request, message: Message, status_code: int = 200) -> Response:
    """A proto message in the request's format."""
    if wants_protobuf(request):
        return Response(message.SerializeToString(), status_code, media_type=PROTOBUF)
    return JSONResponse(codec.to_schema(message).model_dump(mode="json"), status_code)


def error_reply(
    request: Request, err: StepError, headers: Mapping[str, str] | None = None
) -> Response:
    """A `StepError` in the request's format, with its retry and auth headers (and `headers`:
    a 405's `Allow`)."""
    response = reply(request, err.to_proto(), err.status)
    response.headers.update(headers or {})
    if err.status in (429, 503) and err.retry_after_s > 0:
        response.headers["Retry-After"] = str(max(1, math.ceil(err.retry_after_s)))
    if err.status == 401:
        response.headers["WWW-Authenticate"] = "Bearer"
    return response


def error_responses(*statuses: int) -> dict[int | str, dict]:
    """OpenAPI entries for error statuses: the `Error` model as JSON or protobuf."""
    described = {
        400: "the body does not parse (malformed_body)",
        401: "no admin bearer token (unauthorized)",
        403: "wrong admin bearer token (forbidden)",
        404: "unknown session (unknown_session)",
        409: "sequence_gap, sequence_out_of_order, instruction_mismatch, model_changed, "
        "no_previous_model or load_in_progress",
        413: "the body is over max_body_bytes (body_too_large)",
        415: "neither JSON nor protobuf (unsupported_media_type)",
        422: "a field is invalid: invalid_request, bad_image, bad_channels, bad_image_size, "
        "empty_instruction, instruction_too_long, no_frames, too_many_frames, bad_sampling, "
        "bad_checkpoint, version_mismatch",
        429: "this session's previous step is still running (session_busy); see Retry-After",
        503: "not_ready, overloaded, too_many_sessions or timeout; see Retry-After",
    }
    return {
        s: {
            "model": schemas.Error,
            "description": described[s],
            "content": {PROTOBUF: BINARY_SCHEMA},
        }
        for s in statuses
    }
