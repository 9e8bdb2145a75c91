from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Action(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    STOP: _ClassVar[Action]
    MOVE_FORWARD: _ClassVar[Action]
    TURN_LEFT: _ClassVar[Action]
    TURN_RIGHT: _ClassVar[Action]
STOP: Action
MOVE_FORWARD: Action
TURN_LEFT: Action
TURN_RIGHT: Action

class Odometry(_message.Message):
    __slots__ = ("x_m", "z_m", "heading_rad")
    X_M_FIELD_NUMBER: _ClassVar[int]
    Z_M_FIELD_NUMBER: _ClassVar[int]
    HEADING_RAD_FIELD_NUMBER: _ClassVar[int]
    x_m: float
    z_m: float
    heading_rad: float
    def __init__(self, x_m: _Optional[float] = ..., z_m: _Optional[float] = ..., heading_rad: _Optional[float] = ...) -> None: ...

class Frame(_message.Message):
    __slots__ = ("image", "sequence", "capture_time_us", "odometry")
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    CAPTURE_TIME_US_FIELD_NUMBER: _ClassVar[int]
    ODOMETRY_FIELD_NUMBER: _ClassVar[int]
    image: bytes
    sequence: int
    capture_time_us: int
    odometry: Odometry
    def __init__(self, image: _Optional[bytes] = ..., sequence: _Optional[int] = ..., capture_time_us: _Optional[int] = ..., odometry: _Optional[_Union[Odometry, _Mapping]] = ...) -> None: ...

class Sampling(_message.Message):
    __slots__ = ("sample", "temperature", "top_k", "seed")
    SAMPLE_FIELD_NUMBER: _ClassVar[int]
    TEMPERATURE_FIELD_NUMBER: _ClassVar[int]
    TOP_K_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    sample: bool
    temperature: float
    top_k: int
    seed: int
    def __init__(self, sample: _Optional[bool] = ..., temperature: _Optional[float] = ..., top_k: _Optional[int] = ..., seed: _Optional[int] = ...) -> None: ...

class StepOptions(_message.Message):
    __slots__ = ("return_bev", "sampling")
    RETURN_BEV_FIELD_NUMBER: _ClassVar[int]
    SAMPLING_FIELD_NUMBER: _ClassVar[int]
    return_bev: bool
    sampling: Sampling
    def __init__(self, return_bev: _Optional[bool] = ..., sampling: _Optional[_Union[Sampling, _Mapping]] = ...) -> None: ...

class StepRequest(_message.Message):
    __slots__ = ("session_id", "robot_id", "instruction", "frames", "reset", "options")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    ROBOT_ID_FIELD_NUMBER: _ClassVar[int]
    INSTRUCTION_FIELD_NUMBER: _ClassVar[int]
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    RESET_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    robot_id: str
    instruction: str
    frames: _containers.RepeatedCompositeFieldContainer[Frame]
    reset: bool
    options: StepOptions
    def __init__(self, session_id: _Optional[str] = ..., robot_id: _Optional[str] = ..., instruction: _Optional[str] = ..., frames: _Optional[_Iterable[_Union[Frame, _Mapping]]] = ..., reset: _Optional[bool] = ..., options: _Optional[_Union[StepOptions, _Mapping]] = ...) -> None: ...

class StageTimings(_message.Message):
    __slots__ = ("decode_ms", "queue_ms", "encode_ms", "map_ms", "policy_ms", "bev_decode_ms", "total_ms")
    DECODE_MS_FIELD_NUMBER: _ClassVar[int]
    QUEUE_MS_FIELD_NUMBER: _ClassVar[int]
    ENCODE_MS_FIELD_NUMBER: _ClassVar[int]
    MAP_MS_FIELD_NUMBER: _ClassVar[int]
    POLICY_MS_FIELD_NUMBER: _ClassVar[int]
    BEV_DECODE_MS_FIELD_NUMBER: _ClassVar[int]
    TOTAL_MS_FIELD_NUMBER: _ClassVar[int]
    decode_ms: float
    queue_ms: float
    encode_ms: float
    map_ms: float
    policy_ms: float
    bev_decode_ms: float
    total_ms: float
    def __init__(self, decode_ms: _Optional[float] = ..., queue_ms: _Optional[float] = ..., encode_ms: _Optional[float] = ..., map_ms: _Optional[float] = ..., policy_ms: _Optional[float] = ..., bev_decode_ms: _Optional[float] = ..., total_ms: _Optional[float] = ...) -> None: ...

class StepResponse(_message.Message):
    __slots__ = ("session_id", "actions", "valid", "bev_png", "model_version", "step_index", "last_sequence", "timings", "goal_reach")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    VALID_FIELD_NUMBER: _ClassVar[int]
    BEV_PNG_FIELD_NUMBER: _ClassVar[int]
    MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    STEP_INDEX_FIELD_NUMBER: _ClassVar[int]
    LAST_SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    GOAL_REACH_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    actions: _containers.RepeatedScalarFieldContainer[Action]
    valid: bool
    bev_png: bytes
    model_version: str
    step_index: int
    last_sequence: int
    timings: StageTimings
    goal_reach: float
    def __init__(self, session_id: _Optional[str] = ..., actions: _Optional[_Iterable[_Union[Action, str]]] = ..., valid: _Optional[bool] = ..., bev_png: _Optional[bytes] = ..., model_version: _Optional[str] = ..., step_index: _Optional[int] = ..., last_sequence: _Optional[int] = ..., timings: _Optional[_Union[StageTimings, _Mapping]] = ..., goal_reach: _Optional[float] = ...) -> None: ...

class ServerInfo(_message.Message):
    __slots__ = ("model_version", "model_config_json", "action_space", "chunk_actions", "frame_size_px", "bev_size_px", "bev_tokens", "history_frames", "max_frames_per_request", "max_instruction_chars", "max_sessions", "session_ttl_s", "server_version", "previous_model_version", "bev_channels", "max_body_bytes", "max_image_side_px", "batch_window_ms", "max_batch", "queue_limit", "ready", "server_id")
    MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    MODEL_CONFIG_JSON_FIELD_NUMBER: _ClassVar[int]
    ACTION_SPACE_FIELD_NUMBER: _ClassVar[int]
    CHUNK_ACTIONS_FIELD_NUMBER: _ClassVar[int]
    FRAME_SIZE_PX_FIELD_NUMBER: _ClassVar[int]
    BEV_SIZE_PX_FIELD_NUMBER: _ClassVar[int]
    BEV_TOKENS_FIELD_NUMBER: _ClassVar[int]
    HISTORY_FRAMES_FIELD_NUMBER: _ClassVar[int]
    MAX_FRAMES_PER_REQUEST_FIELD_NUMBER: _ClassVar[int]
    MAX_INSTRUCTION_CHARS_FIELD_NUMBER: _ClassVar[int]
    MAX_SESSIONS_FIELD_NUMBER: _ClassVar[int]
    SESSION_TTL_S_FIELD_NUMBER: _ClassVar[int]
    SERVER_VERSION_FIELD_NUMBER: _ClassVar[int]
    PREVIOUS_MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    BEV_CHANNELS_FIELD_NUMBER: _ClassVar[int]
    MAX_BODY_BYTES_FIELD_NUMBER: _ClassVar[int]
    MAX_IMAGE_SIDE_PX_FIELD_NUMBER: _ClassVar[int]
    BATCH_WINDOW_MS_FIELD_NUMBER: _ClassVar[int]
    MAX_BATCH_FIELD_NUMBER: _ClassVar[int]
    QUEUE_LIMIT_FIELD_NUMBER: _ClassVar[int]
    READY_FIELD_NUMBER: _ClassVar[int]
    SERVER_ID_FIELD_NUMBER: _ClassVar[int]
    model_version: str
    model_config_json: str
    action_space: _containers.RepeatedScalarFieldContainer[str]
    chunk_actions: int
    frame_size_px: int
    bev_size_px: int
    bev_tokens: int
    history_frames: int
    max_frames_per_request: int
    max_instruction_chars: int
    max_sessions: int
    session_ttl_s: float
    server_version: str
    previous_model_version: str
    bev_channels: _containers.RepeatedScalarFieldContainer[str]
    max_body_bytes: int
    max_image_side_px: int
    batch_window_ms: float
    max_batch: int
    queue_limit: int
    ready: bool
    server_id: str
    def __init__(self, model_version: _Optional[str] = ..., model_config_json: _Optional[str] = ..., action_space: _Optional[_Iterable[str]] = ..., chunk_actions: _Optional[int] = ..., frame_size_px: _Optional[int] = ..., bev_size_px: _Optional[int] = ..., bev_tokens: _Optional[int] = ..., history_frames: _Optional[int] = ..., max_frames_per_request: _Optional[int] = ..., max_instruction_chars: _Optional[int] = ..., max_sessions: _Optional[int] = ..., session_ttl_s: _Optional[float] = ..., server_version: _Optional[str] = ..., previous_model_version: _Optional[str] = ..., bev_channels: _Optional[_Iterable[str]] = ..., max_body_bytes: _Optional[int] = ..., max_image_side_px: _Optional[int] = ..., batch_window_ms: _Optional[float] = ..., max_batch: _Optional[int] = ..., queue_limit: _Optional[int] = ..., ready: _Optional[bool] = ..., server_id: _Optional[str] = ...) -> None: ...

class SessionInfo(_message.Message):
    __slots__ = ("session_id", "robot_id", "instruction", "step_count", "last_sequence", "frames_seen", "model_version", "idle_s", "ttl_s")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    ROBOT_ID_FIELD_NUMBER: _ClassVar[int]
    INSTRUCTION_FIELD_NUMBER: _ClassVar[int]
    STEP_COUNT_FIELD_NUMBER: _ClassVar[int]
    LAST_SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    FRAMES_SEEN_FIELD_NUMBER: _ClassVar[int]
    MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    IDLE_S_FIELD_NUMBER: _ClassVar[int]
    TTL_S_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    robot_id: str
    instruction: str
    step_count: int
    last_sequence: int
    frames_seen: int
    model_version: str
    idle_s: float
    ttl_s: float
    def __init__(self, session_id: _Optional[str] = ..., robot_id: _Optional[str] = ..., instruction: _Optional[str] = ..., step_count: _Optional[int] = ..., last_sequence: _Optional[int] = ..., frames_seen: _Optional[int] = ..., model_version: _Optional[str] = ..., idle_s: _Optional[float] = ..., ttl_s: _Optional[float] = ...) -> None: ...

class Error(_message.Message):
    __slots__ = ("status", "code", "message", "retry_after_s", "session_id")
    STATUS_FIELD_NUMBER: _ClassVar[int]
    CODE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    RETRY_AFTER_S_FIELD_NUMBER: _ClassVar[int]
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    status: int
    code: str
    message: str
    retry_after_s: float
    session_id: str
    def __init__(self, status: _Optional[int] = ..., code: _Optional[str] = ..., message: _Optional[str] = ..., retry_after_s: _Optional[float] = ..., session_id: _Optional[str] = ...) -> None: ...

class StepReply(_message.Message):
    __slots__ = ("response", "error")
    RESPONSE_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    response: StepResponse
    error: Error
    def __init__(self, response: _Optional[_Union[StepResponse, _Mapping]] = ..., error: _Optional[_Union[Error, _Mapping]] = ...) -> None: ...

class CheckpointAnnouncement(_message.Message):
    __slots__ = ("path", "version", "token", "rollback")
    PATH_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    TOKEN_FIELD_NUMBER: _ClassVar[int]
    ROLLBACK_FIELD_NUMBER: _ClassVar[int]
    path: str
    version: str
    token: str
    rollback: bool
    def __init__(self, path: _Optional[str] = ..., version: _Optional[str] = ..., token: _Optional[str] = ..., rollback: _Optional[bool] = ...) -> None: ...

class CheckpointResult(_message.Message):
    __slots__ = ("server_id", "info", "error")
    SERVER_ID_FIELD_NUMBER: _ClassVar[int]
    INFO_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    server_id: str
    info: ServerInfo
    error: Error
    def __init__(self, server_id: _Optional[str] = ..., info: _Optional[_Union[ServerInfo, _Mapping]] = ..., error: _Optional[_Union[Error, _Mapping]] = ...) -> None: ...
