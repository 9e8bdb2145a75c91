"""POST /step: one step of one session, as JSON or as `application/x-protobuf`."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response
from starlette.concurrency import run_in_threadpool

from mapdream_server import codec, errors, schemas
from mapdream_server.errors import StepError
from mapdream_server.routes.common import (
    BINARY_SCHEMA,
    JSON,
    PROTOBUF,
    PROTOBUF_TYPES,
    ServiceDep,
    error_responses,
    media_type,
    read_body,
    reply,
)

router = APIRouter(tags=["step"])
# Bodies up to this size are decoded on the event loop (a 96 px JPEG takes ~0.3 ms), which
# saves two thread hops per step; larger ones (big or many frames) go to the thread pool so
# that decoding them never holds up the other robots' requests.
INLINE_DECODE_BYTES = 64 * 1024

_REQUEST_BODY = {
    "required": True,
    "description": "a `mapdream.v1.StepRequest`: JSON (images base64) or serialized protobuf",
    "content": {
        JSON: {"schema": {"$ref": "#/components/schemas/StepRequest"}},
        PROTOBUF: BINARY_SCHEMA,
    },
}


@router.post(
    "/step",
    summary="Serve one step: new frame(s) in, the next action chunk out",
    description=(
        "Send the session's newest frame(s) (usually one) and, to start or reset an "
        "episode, the instruction. The answer (JSON or protobuf, as the request) carries up "
        "to 3 actions, the model version, the step index and per-stage timings, plus the BEV "
        "PNG if `options.return_bev`. A refused request leaves the session unchanged."
    ),
    response_model=schemas.StepResponse,
    responses={
        200: {"description": "the action chunk", "content": {PROTOBUF: BINARY_SCHEMA}},
        **error_responses(400, 404, 409, 413, 415, 422, 429, 503),
    },
    openapi_extra={"requestBody": _REQUEST_BODY},
)
async def step(request: Request, service: ServiceDep) -> Response:
    """Decode the body, run the transport-agnostic step (the model off the loop), encode."""
    kind = media_type(request.headers.get("content-type"))
    if kind not in (JSON, *PROTOBUF_TYPES):
        raise StepError(
            415,
            errors.UNSUPPORTED_MEDIA_TYPE,
            f"Content-Type {kind or '(none)'!r}: expected {JSON} or {PROTOBUF}",
        )
    body = await read_body(request, service.settings.max_body_bytes)
    parse = codec.parse_json_request if kind == JSON else codec.parse_protobuf_request
    message = parse(body)
    if len(body) <= INLINE_DECODE_BYTES:
        response = await service.step_async(message)
    else:
        response = await run_in_threadpool(service.step, message)
    return reply(request, response)
