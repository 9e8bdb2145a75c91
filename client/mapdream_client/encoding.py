"""The client's one converter between arrays and wire messages.

Frames are resized on the robot (longest side at most `max_side_px`, aspect kept,
`cv2.INTER_AREA`) before encoding, so a 1080p camera does not send megabytes for a model
that sees 224 px (the server resizes again to the model's frame size). JPEG is the default
(small, lossy); PNG is lossless, for runs that must see exactly the simulator's pixels.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from mapdream_client import mapdream_pb2 as pb
from mapdream_client.results import BAD_FRAME, BAD_REPLY, MapDreamClientError, StepResult

IMAGE_FORMATS = ("jpeg", "png")
TIMING_FIELDS = tuple(f.name for f in pb.StageTimings.DESCRIPTOR.fields)


def check_frame(frame: np.ndarray) -> np.ndarray:
    """The frame as a contiguous uint8 (H, W, 3) array; MapDreamClientError otherwise."""
    if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8:
        kind = getattr(frame, "dtype", type(frame).__name__)
        raise MapDreamClientError(0, BAD_FRAME, f"expected a uint8 RGB array, got {kind}")
    if frame.ndim != 3 or frame.shape[2] != 3:
        raise MapDreamClientError(0, BAD_FRAME, f"expected shape (H, W, 3), got {frame.shape}")
    return np.ascontiguousarray(frame)


def as_frame_list(frames: np.ndarray | Sequence[np.ndarray]) -> list[np.ndarray]:
    """One (H, W, 3) frame, an (N, H, W, 3) stack or a list of frames -> checked frames."""
    if isinstance(frames, np.ndarray) and frames.ndim == 4:
        frames = list(frames)
    elif isinstance(frames, np.ndarray):
        frames = [frames]
    out = [check_frame(f) for f in frames]
    if not out:
        raise MapDreamClientError(0, BAD_FRAME, "no frame to send")
    return out


def resize_max_side(rgb: np.ndarray, max_side_px: int | None) -> np.ndarray:
    """Shrink so that the longest side is at most `max_side_px` (never enlarges)."""
    h, w = rgb.shape[:2]
    if max_side_px is None or max(h, w) <= max_side_px:
        return rgb
    scale = max_side_px / max(h, w)
    size = (max(1, round(w * scale)), max(1, round(h * scale)))  # cv2 wants (W, H)
    return cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)


def encode_image(rgb: np.ndarray, image_format: str = "jpeg", jpeg_quality: int = 90) -> bytes:
    """uint8 (H, W, 3) RGB -> JPEG or PNG bytes (R, G, B as the array's channels 0, 1, 2)."""
    if image_format not in IMAGE_FORMATS:
        raise ValueError(f"image_format {image_format!r}; expected one of {IMAGE_FORMATS}")
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if image_format == "jpeg" else []
    ok, buf = cv2.imencode(".jpg" if image_format == "jpeg" else ".png", bgr, params)
    assert ok, "encoding a uint8 (H, W, 3) array cannot fail"
    return buf.tobytes()


def decode_png(data: bytes) -> np.ndarray:
    """PNG bytes (the server's BEV) -> uint8 (S, S, 3) with the PNG's R, G, B channels."""
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise MapDreamClientError(0, BAD_REPLY, "the BEV in the answer is not a readable PNG")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def build_frames(
    frames: list[np.ndarray],
    first_sequence: int,
    capture_time_us: int,
    max_side_px: int | None,
    image_format: str,
    jpeg_quality: int,
    odometry: Sequence[tuple[float, float, float]] | None = None,
) -> list[pb.Frame]:
    """Encoded `Frame` messages numbered from `first_sequence`, oldest first, each with its
    (x, z, heading) odometry when given."""
    out = []
    for i, f in enumerate(frames):
        frame = pb.Frame(
            image=encode_image(resize_max_side(f, max_side_px), image_format, jpeg_quality),
            sequence=first_sequence + i,
            capture_time_us=capture_time_us,
        )
        if odometry is not None:
            x, z, heading = odometry[i]
            frame.odometry.CopyFrom(pb.Odometry(x_m=x, z_m=z, heading_rad=heading))
        out.append(frame)
    return out


def to_result(response: pb.StepResponse, round_trip_ms: float, reset: bool) -> StepResult:
    """A server's `StepResponse` as a `StepResult` (the BEV PNG decoded when present)."""
    ids = tuple(int(a) for a in response.actions)
    return StepResult(
        actions=tuple(pb.Action.Name(a) for a in ids),
        action_ids=ids,
        valid=response.valid,
        bev=decode_png(response.bev_png) if response.bev_png else None,
        model_version=response.model_version,
        step_index=response.step_index,
        last_sequence=response.last_sequence,
        session_id=response.session_id,
        server_timings_ms={k: getattr(response.timings, k) for k in TIMING_FIELDS},
        round_trip_ms=round_trip_ms,
        reset=reset,
        goal_reach=response.goal_reach if response.HasField("goal_reach") else None,
    )
