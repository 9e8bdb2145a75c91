"""The one converter between wire messages, their JSON models and arrays.

- proto <-> pydantic (`to_schema`, `from_schema`): the JSON and protobuf bodies of a route
  are the same message; bytes are base64 in JSON, enums their names.
- request bodies -> `pb.StepRequest` (`parse_json_request`, `parse_protobuf_request`), with
  400 for bodies that do not parse and 422 for fields of the wrong type.
- image bytes <-> arrays (`decode_frame`, `encode_png`): only JPEG and PNG are accepted; the
  width and height are read from the header first, so an image too large is refused before
  it is decompressed (a small PNG can hold gigabytes of pixels). Nothing is ever unpickled.
"""

from __future__ import annotations

import struct
from typing import TypeVar

import cv2
import numpy as np
from google.protobuf import json_format
from google.protobuf.message import DecodeError, Message
from pydantic import BaseModel, ValidationError

from mapdream_client import mapdream_pb2 as pb
from mapdream_server import errors, schemas
from mapdream_server.errors import StepError

M = TypeVar("M", bound=BaseModel)
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
JPEG_SOI = b"\xff\xd8"
MIN_IMAGE_SIDE_PX = 8
# JPEG start-of-frame markers (baseline, progressive, ...); C4, C8 and CC are not frames
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
_SCHEMAS: dict[str, type[BaseModel]] = {
    "mapdream.v1.Odometry": schemas.Odometry,
    "mapdream.v1.Frame": schemas.Frame,
    "mapdream.v1.Sampling": schemas.Sampling,
    "mapdream.v1.StepOptions": schemas.StepOptions,
    "mapdream.v1.StepRequest": schemas.StepRequest,
    "mapdream.v1.StageTimings": schemas.StageTimings,
    "mapdream.v1.StepResponse": schemas.StepResponse,
    "mapdream.v1.ServerInfo": schemas.ServerInfo,
    "mapdream.v1.SessionInfo": schemas.SessionInfo,
    "mapdream.v1.Error": schemas.Error,
}
_PROTOS: dict[type[BaseModel], type[Message]] = {
    schemas.Odometry: pb.Odometry,
    schemas.Frame: pb.Frame,
    schemas.Sampling: pb.Sampling,
    schemas.StepOptions: pb.StepOptions,
    schemas.StepRequest: pb.StepRequest,
    schemas.StageTimings: pb.StageTimings,
    schemas.StepResponse: pb.StepResponse,
    schemas.ServerInfo: pb.ServerInfo,
    schemas.SessionInfo: pb.SessionInfo,
    schemas.Error: pb.Error,
}


def schema_for(message_type: type[Message]) -> type[BaseModel]:
    """The pydantic model that mirrors a proto message type."""
    return _SCHEMAS[message_type.DESCRIPTOR.full_name]


def to_schema(message: Message) -> BaseModel:
    """A proto message as its pydantic model (for JSON answers)."""
    data = json_format.MessageToDict(
        message, preserving_proto_field_name=True, always_print_fields_with_no_presence=True
    )
    return schema_for(type(message)).model_validate(data)


def from_schema(model: BaseModel) -> Message:
    """A pydantic model as its proto message.

    Raises:
        StepError: 422 when a number does not fit the proto's integer type.
    """
    try:
        return _PROTOS[type(model)](**model.model_dump(exclude_none=True))
    except (ValueError, TypeError) as err:
        raise StepError(422, errors.INVALID_REQUEST, f"a field is out of range: {err}") from None


def _summarize(err: ValidationError) -> str:
    parts = []
    for e in err.errors()[:5]:
        where = ".".join(str(p) for p in e["loc"]) or "body"
        parts.append(f"{where}: {e['msg']}")
    more = f" (and {err.error_count() - 5} more)" if err.error_count() > 5 else ""
    return "; ".join(parts) + more


def parse_json(model_type: type[M], body: bytes) -> M:
    """A JSON body as `model_type`, strictly: no coercion (`"0"` is not 0, `"yes"` not true).

    Raises:
        StepError: 400 `malformed_body` when the body is not JSON (not UTF-8, empty, cut
            short), 422 `invalid_request` when a field is missing, unknown or mistyped.
    """
    try:
        return model_type.model_validate_json(body, strict=True)
    except ValidationError as err:
        if any(e["type"] in ("json_invalid", "json_type") for e in err.errors()):
            raise StepError(
                400, errors.MALFORMED_BODY, f"the body is not JSON: {err.errors()[0]['msg']}"
            ) from None
        raise StepError(422, errors.INVALID_REQUEST, _summarize(err)) from None


def parse_json_request(body: bytes) -> pb.StepRequest:
    """A JSON `StepRequest` body -> the proto message (400: not JSON; 422: wrong fields)."""
    return from_schema(parse_json(schemas.StepRequest, body))


def parse_protobuf_request(body: bytes) -> pb.StepRequest:
    """A serialized `mapdream.v1.StepRequest` -> the message (400 when it does not parse)."""
    try:
        return pb.StepRequest.FromString(body)
    except DecodeError as err:
        raise StepError(
            400, errors.MALFORMED_BODY, f"the body is not a mapdream.v1.StepRequest: {err}"
        ) from None


def image_header(data: bytes) -> tuple[str, int, int]:
    """(format, width, height) of a PNG or JPEG read from its header, without decoding.

    Raises:
        StepError: 422 `bad_image` for any other format or a header that does not parse.
    """
    if data.startswith(PNG_SIGNATURE):
        if len(data) < 24 or data[12:16] != b"IHDR":
            raise StepError(422, errors.BAD_IMAGE, "a PNG without a valid IHDR header")
        width, height = struct.unpack(">II", data[16:24])
        return "png", width, height
    if data.startswith(JPEG_SOI):
        width, height, _ = jpeg_frame_header(data)
        return "jpeg", width, height
    head = data[:8].hex() if data else "nothing"
    raise StepError(422, errors.BAD_IMAGE, f"expected a JPEG or PNG image, got bytes {head}...")


def jpeg_frame_header(data: bytes) -> tuple[int, int, int]:
    """(width, height, colour components) from a JPEG's start-of-frame header.

    Raises:
        StepError: 422 `bad_image` when no frame header can be read.
    """
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            break
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # no length field
            i += 2
            continue
        (length,) = struct.unpack(">H", data[i + 2 : i + 4])
        if marker in _JPEG_SOF and i + 10 <= len(data):
            height, width = struct.unpack(">HH", data[i + 5 : i + 9])
            return width, height, data[i + 9]
        i += 2 + length
    raise StepError(422, errors.BAD_IMAGE, "a JPEG without a readable frame header")


def decode_frame(data: bytes, max_side_px: int) -> np.ndarray:
    """JPEG/PNG bytes -> uint8 RGB (H, W, 3).

    Raises:
        StepError: 422 with `bad_image` (not JPEG/PNG, or it does not decode),
            `bad_image_size` (a side over `max_side_px` or under 8 px) or `bad_channels`
            (not 8-bit with 3 colour channels: grey, RGBA, 16-bit, a CMYK JPEG).
    """
    fmt, width, height = image_header(data)
    if max(width, height) > max_side_px:
        raise StepError(
            422,
            errors.BAD_IMAGE_SIZE,
            f"the image is {width}x{height} px; the largest side accepted is {max_side_px} px",
        )
    if min(width, height) < MIN_IMAGE_SIDE_PX:
        raise StepError(
            422,
            errors.BAD_IMAGE_SIZE,
            f"the image is {width}x{height} px; each side must be at least {MIN_IMAGE_SIDE_PX} px",
        )
    if fmt == "jpeg" and jpeg_frame_header(data)[2] == 4:
        # the decoder would turn CMYK into RGB by a naive formula: refused, like RGBA
        raise StepError(
            422, errors.BAD_CHANNELS, "a CMYK (or YCCK) JPEG: expected 8-bit RGB (3 channels)"
        )
    try:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as err:
        raise StepError(422, errors.BAD_IMAGE, f"the {fmt} does not decode: {err}") from None
    if image is None:
        raise StepError(422, errors.BAD_IMAGE, f"the {fmt} does not decode (corrupt data?)")
    channels = 1 if image.ndim == 2 else image.shape[2]
    if image.dtype != np.uint8 or channels != 3:
        raise StepError(
            422,
            errors.BAD_CHANNELS,
            f"expected 8-bit RGB (3 channels), got {channels} channel(s) of {image.dtype}",
        )
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def encode_png(rgb: np.ndarray) -> bytes:
    """uint8 (H, W, 3) -> PNG bytes whose R, G, B are the array's channels 0, 1, 2."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
    assert ok, "PNG encoding of a uint8 array cannot fail"
    return buf.tobytes()


def encode_jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    """uint8 (H, W, 3) RGB -> JPEG bytes (what a robot sends)."""
    bgr = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok, "JPEG encoding of a uint8 array cannot fail"
    return buf.tobytes()
