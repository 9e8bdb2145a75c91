"""The JSON face of the wire protos: pydantic models with the proto's field names and meaning.

Each model mirrors one message of `protos/mapdream/v1/mapdream.proto` field for field (a test
checks the names), so a JSON body and an `application/x-protobuf` body carry the same
request. Bytes travel as standard base64 strings; enums as their names. These models also
give the OpenAPI schema. Conversion to and from the proto messages lives in `codec.py`.
"""

from __future__ import annotations

import base64
import binascii
from typing import Annotated, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, PlainSerializer, WithJsonSchema

from mapdream.model.decoding import MAX_TEMPERATURE, MIN_TEMPERATURE


def _from_base64(value: object) -> bytes:
    if isinstance(value, bytes):
        return value
    if not isinstance(value, str):
        raise ValueError(f"expected a base64 string, got {type(value).__name__}")
    try:
        return base64.b64decode(value, validate=True)
    except binascii.Error as err:
        raise ValueError(f"not valid base64: {err}") from None


Base64Bytes = Annotated[
    bytes,
    BeforeValidator(_from_base64),
    PlainSerializer(lambda b: base64.b64encode(b).decode("ascii"), when_used="json"),
    WithJsonSchema({"type": "string", "format": "byte", "contentEncoding": "base64"}),
]
ActionName = Literal["STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT"]
SESSION_ID_PATTERN = r"^[A-Za-z0-9._:@-]{1,128}$"  # validation.py checks protobuf bodies too
UINT32_MAX, UINT64_MAX, INT64_MAX = 2**32 - 1, 2**64 - 1, 2**63 - 1
# documented here, checked by validation.py (one code, bad_sampling, for JSON and protobuf)
TEMPERATURE_SCHEMA = {
    "anyOf": [
        {"type": "number", "enum": [0]},
        {"type": "number", "minimum": MIN_TEMPERATURE, "maximum": MAX_TEMPERATURE},
    ]
}


class _Wire(BaseModel):
    model_config = ConfigDict(extra="forbid", protected_namespaces=())


class Odometry(_Wire):
    """Where the camera stood: the robot's odometry in a fixed frame of its own (habitat's
    convention: x, z on the floor in metres, heading counter-clockwise, 0 facing -z)."""

    model_config = ConfigDict(extra="forbid", protected_namespaces=(), allow_inf_nan=False)
    x_m: float = Field(0.0, description="position along x, metres")
    z_m: float = Field(0.0, description="position along z, metres")
    heading_rad: float = Field(0.0, description="heading, radians (counter-clockwise)")


class Frame(_Wire):
    """One camera frame."""

    image: Base64Bytes = Field(description="JPEG or PNG of an RGB image, base64")
    sequence: int = Field(
        0, ge=0, le=UINT64_MAX, description="the frame's number in its episode: 0, 1, 2, ..."
    )
    capture_time_us: int = Field(
        0, ge=-INT64_MAX - 1, le=INT64_MAX, description="capture time, microseconds since the epoch"
    )
    odometry: Odometry | None = Field(
        None,
        description="optional; on all of a request's frames or none: without it the server "
        "dead-reckons the frames' poses from the actions it issued",
    )


class Sampling(_Wire):
    """How the server chooses tokens (map and actions)."""

    sample: bool = Field(False, description="false: greedy decoding (the evaluated behaviour)")
    temperature: Annotated[float, WithJsonSchema(TEMPERATURE_SCHEMA)] = Field(
        0.0,
        description=f"0 (meaning 1.0) or in [{MIN_TEMPERATURE}, {MAX_TEMPERATURE}]; "
        "other values get 422 bad_sampling",
    )
    top_k: int = Field(
        0, ge=0, le=UINT32_MAX, description="sample among the k likeliest; 0: no restriction"
    )
    seed: int = Field(0, ge=0, le=UINT64_MAX, description="seed of the sampler; 0: unseeded")


class StepOptions(_Wire):
    """Per-request options."""

    return_bev: bool = Field(False, description="put the generated BEV map (PNG) in the answer")
    sampling: Sampling | None = Field(None, description="absent: greedy")


class StepRequest(_Wire):
    """A robot's step: its newest frame(s) of the session's episode."""

    model_config = ConfigDict(
        extra="forbid",
        protected_namespaces=(),
        json_schema_extra=lambda schema: schema.setdefault("required", []).append("frames"),
    )

    session_id: str = Field(
        pattern=SESSION_ID_PATTERN,
        description="the episode's id, chosen by the client: 1-128 letters, digits and . _ : @ -",
    )
    robot_id: str = Field(
        "",
        description="who is asking (metrics, Zenoh key expressions): empty, or 1-128 letters, "
        "digits and . _ : - but not 'server' or 'admin' (one rule for HTTP and Zenoh)",
    )
    instruction: str = Field(
        "",
        description="required to start a session or with reset; empty to go on, never only "
        "whitespace (422 empty_instruction)",
        json_schema_extra={"pattern": r"^$|\S"},
    )
    # the server answers no frames with 422 no_frames (one code for JSON and protobuf), so
    # the document, not the model, says that frames are required
    frames: list[Frame] = Field(
        default_factory=list,
        description="new frames, oldest first: at least one (422 no_frames)",
        json_schema_extra={"minItems": 1},
    )
    reset: bool = Field(False, description="start a new episode under this session id")
    options: StepOptions | None = Field(None, description="options; absent: defaults")


class StageTimings(_Wire):
    """Where the server's time went for one step, in milliseconds."""

    decode_ms: float = Field(0.0, description="image decoding")
    queue_ms: float = Field(0.0, description="waiting for the model (batching included)")
    encode_ms: float = Field(0.0, description="frame encoder")
    map_ms: float = Field(0.0, description="map generation (BEV tokens)")
    policy_ms: float = Field(0.0, description="policy (action tokens)")
    bev_decode_ms: float = Field(0.0, description="BEV tokens -> image")
    total_ms: float = Field(0.0, description="request received -> response ready")


class StepResponse(_Wire):
    """The next action chunk of a session."""

    session_id: str = Field(description="the request's session id")
    actions: list[ActionName] = Field(description="up to 3 actions, to execute in order")
    valid: bool = Field(description="the policy's output parsed as a well-formed chunk")
    bev_png: Base64Bytes = Field(b"", description="the BEV map as a PNG, base64, if asked")
    model_version: str = Field(description="the checkpoint that answered")
    step_index: int = Field(description="this step's index in the episode, from 0")
    last_sequence: int = Field(description="the newest frame the server has seen")
    timings: StageTimings | None = Field(None, description="per-stage server timings")
    goal_reach: float | None = Field(
        None,
        description="a gated model's probability that the goal is within reach (STOP was vetoed"
        " below its threshold); absent: the model has no stop gate",
    )


class ServerInfo(_Wire):
    """What the server runs and the limits it enforces."""

    model_version: str = Field("", description="the live model's version")
    model_config_json: str = Field("", description="the live checkpoint's config.json")
    action_space: list[str] = Field(default_factory=list, description="action names by id")
    chunk_actions: int = Field(0, description="actions per response")
    frame_size_px: int = Field(0, description="frames are resized to this square")
    bev_size_px: int = Field(0, description="the BEV map's side")
    bev_tokens: int = Field(0, description="the map's token budget")
    history_frames: int = Field(0, description="frames of the history the model sees")
    max_frames_per_request: int = Field(0, description="frames per request, at most")
    max_instruction_chars: int = Field(0, description="instruction length, at most")
    max_sessions: int = Field(0, description="sessions kept, at most")
    session_ttl_s: float = Field(0.0, description="idle seconds before a session is dropped")
    server_version: str = Field("", description="the mapdream package version")
    previous_model_version: str = Field("", description="what a rollback returns to")
    bev_channels: list[str] = Field(default_factory=list, description="BEV PNG channels (RGB)")
    max_body_bytes: int = Field(0, description="request body size, at most")
    max_image_side_px: int = Field(0, description="frame width or height, at most")
    batch_window_ms: float = Field(0.0, description="batching window")
    max_batch: int = Field(0, description="sessions per forward pass, at most")
    queue_limit: int = Field(0, description="steps waiting for the model, at most")
    ready: bool = Field(False, description="a model is loaded and warmed up")
    server_id: str = Field("", description="this server's id (its Zenoh liveliness token)")


class SessionInfo(_Wire):
    """One server-side session."""

    session_id: str = Field(description="the session's id")
    robot_id: str = Field("", description="the robot that started the episode")
    instruction: str = Field("", description="the episode's instruction")
    step_count: int = Field(0, description="steps served in this episode")
    last_sequence: int = Field(-1, description="newest frame's number; -1: none yet")
    frames_seen: int = Field(0, description="frames received in this episode")
    model_version: str = Field("", description="the model serving this episode")
    idle_s: float = Field(0.0, description="seconds since the last step")
    ttl_s: float = Field(0.0, description="idle seconds after which the session is dropped")


class Error(_Wire):
    """A refused request: status, machine-readable code and a message a person can act on."""

    status: int = Field(description="the HTTP status")
    code: str = Field(description="machine-readable kind (docs/server.md lists them)")
    message: str = Field(description="what was wrong and what was expected")
    retry_after_s: float = Field(0.0, description="for 429 and 503: when to try again")
    session_id: str = Field("", description="the request's session, if any")


class CheckpointLoad(_Wire):
    """Admin body: load this checkpoint directory (the HTTP form of CheckpointAnnouncement)."""

    path: str = Field(
        description="checkpoint directory, as the server sees it",
        json_schema_extra={"minLength": 1, "pattern": "^[^\\x00]*$"},
    )
    version: str = Field("", description="expected model version; empty: any")
