"""The one error type of the step service: an HTTP status, a code, a message, a retry hint.

Every transport turns a `StepError` into its own reply (an HTTP response in the request's
format, a Zenoh `StepReply.error`), so the codes below are the whole contract; docs/server.md
lists them in a table.
"""

from __future__ import annotations

from mapdream_client import mapdream_pb2 as pb

# machine-readable codes (pb.Error.code), grouped by status
MALFORMED_BODY = "malformed_body"  # 400: not JSON / not a protobuf message
UNAUTHORIZED = "unauthorized"  # 401: no bearer token
FORBIDDEN = "forbidden"  # 403: wrong bearer token
UNKNOWN_SESSION = "unknown_session"  # 404: no such session and nothing to start one with
MODEL_CHANGED = "model_changed"  # 409: the session's model is no longer held: reset
SEQUENCE_GAP = "sequence_gap"  # 409: a frame number was skipped
SEQUENCE_OUT_OF_ORDER = "sequence_out_of_order"  # 409: a frame number already seen
INSTRUCTION_MISMATCH = "instruction_mismatch"  # 409: a new instruction without reset
NO_PREVIOUS_MODEL = "no_previous_model"  # 409: rollback with nothing to go back to
LOAD_IN_PROGRESS = "load_in_progress"  # 409: another checkpoint is being loaded
BODY_TOO_LARGE = "body_too_large"  # 413
UNSUPPORTED_MEDIA_TYPE = "unsupported_media_type"  # 415
INVALID_REQUEST = "invalid_request"  # 422: a field has the wrong type or form
BAD_IMAGE = "bad_image"  # 422: not a decodable JPEG/PNG
BAD_CHANNELS = "bad_channels"  # 422: not 8-bit RGB
BAD_IMAGE_SIZE = "bad_image_size"  # 422: too large or too small
EMPTY_INSTRUCTION = "empty_instruction"  # 422
INSTRUCTION_TOO_LONG = "instruction_too_long"  # 422
NO_FRAMES = "no_frames"  # 422
TOO_MANY_FRAMES = "too_many_frames"  # 422
BAD_SAMPLING = "bad_sampling"  # 422
BAD_CHECKPOINT = "bad_checkpoint"  # 422: refused: hashes, config or warm-up failed
VERSION_MISMATCH = "version_mismatch"  # 422: the checkpoint is not the announced version
SESSION_BUSY = "session_busy"  # 429: this session's previous step is still running
INTERNAL = "internal"  # 500: a server bug (logged with its traceback)
NOT_READY = "not_ready"  # 503: no model loaded yet
OVERLOADED = "overloaded"  # 503: the model queue is full
TOO_MANY_SESSIONS = "too_many_sessions"  # 503: the session table is full of busy sessions
TIMEOUT = "timeout"  # 503: the model did not answer within request_timeout_s


class StepError(Exception):
    """A refused request: what to answer, and (for 429/503) when to try again."""

    def __init__(
        self,
        status: int,
        code: str,
        message: str,
        retry_after_s: float = 0.0,
        session_id: str = "",
    ) -> None:
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.retry_after_s = retry_after_s
        self.session_id = session_id

    def to_proto(self) -> pb.Error:
        """The wire form (`mapdream.v1.Error`)."""
        return pb.Error(
            status=self.status,
            code=self.code,
            message=self.message,
            retry_after_s=self.retry_after_s,
            session_id=self.session_id,
        )

    def __repr__(self) -> str:
        return f"StepError({self.status}, {self.code!r}, {self.message!r})"


def internal(message: str = "internal error (logged)") -> StepError:
    """The 500 of a bug (its traceback goes to the log, never to the client)."""
    return StepError(500, INTERNAL, message)
