"""Checks of a step request that need no session: sizes, ids, instruction, frames, sampling.

They all run before the service touches any session, so a request refused here changes
nothing. Images are decoded here (codec.decode_frame), after the cheap checks.
"""

from __future__ import annotations

import itertools
import math
import re

import numpy as np

from mapdream.model.decoding import GREEDY, MAX_TEMPERATURE, MIN_TEMPERATURE, SamplingConfig
from mapdream_client import mapdream_pb2 as pb
from mapdream_server import codec, errors
from mapdream_server import zenoh_keys as keys
from mapdream_server.errors import StepError
from mapdream_server.settings import ServerSettings

ID_PATTERN = re.compile(r"^[A-Za-z0-9._:@-]{1,128}$")


def validate_request(
    request: pb.StepRequest, settings: ServerSettings
) -> tuple[list[np.ndarray], SamplingConfig, int]:
    """Check a step on its own and decode its frames: (frames, sampling, seed).

    Raises:
        StepError: 413, 409 (`sequence_gap` within the request) or 422; see docs/server.md.
    """
    s = settings
    size = request.ByteSize()
    if size > s.max_body_bytes:
        raise StepError(
            413,
            errors.BODY_TOO_LARGE,
            f"the request is {size} bytes; at most {s.max_body_bytes}",
        )
    if not ID_PATTERN.match(request.session_id):
        raise StepError(
            422,
            errors.INVALID_REQUEST,
            f"session_id {request.session_id[:40]!r} must be 1-128 characters of "
            "letters, digits and . _ : @ -",
        )
    if request.robot_id and not keys.valid_robot_id(request.robot_id):
        raise StepError(
            422,
            errors.INVALID_REQUEST,
            f"robot_id {request.robot_id[:40]!r}: expected {keys.ROBOT_ID_RULE}, or empty "
            "(the rule of Zenoh's key chunk, on every transport)",
        )
    if len(request.instruction) > s.max_instruction_chars:
        raise StepError(
            422,
            errors.INSTRUCTION_TOO_LONG,
            f"the instruction has {len(request.instruction)} characters; at most "
            f"{s.max_instruction_chars}",
        )
    if request.instruction and not request.instruction.strip():
        raise StepError(
            422,
            errors.EMPTY_INSTRUCTION,
            "the instruction is only whitespace: send the words, or leave it empty to go on",
        )
    n = len(request.frames)
    if n == 0:
        raise StepError(422, errors.NO_FRAMES, "a step needs at least one new frame")
    if n > s.max_frames_per_request:
        raise StepError(
            422,
            errors.TOO_MANY_FRAMES,
            f"{n} frames in one request; at most {s.max_frames_per_request}",
        )
    sequences = [f.sequence for f in request.frames]
    for a, b in itertools.pairwise(sequences):
        if b != a + 1:
            raise StepError(
                409,
                errors.SEQUENCE_GAP,
                f"the request's frames must be numbered consecutively, got {sequences}",
            )
    sampling, seed = sampling_of(request.options)
    frames = []
    for i, f in enumerate(request.frames):
        try:
            frames.append(codec.decode_frame(f.image, s.max_image_side_px))
        except StepError as err:
            err.message = f"frame {i} (sequence {f.sequence}): {err.message}"
            raise
    return frames, sampling, seed


def odometry_of(request: pb.StepRequest) -> list[tuple[float, float, float]] | None:
    """The frames' odometry (x, z, heading), or None when no frame has any (the server then
    dead-reckons). Raises StepError 422 when only some frames have it, or a value is not
    finite."""
    given = [f.HasField("odometry") for f in request.frames]
    if not any(given):
        return None
    if not all(given):
        raise StepError(
            422,
            errors.INVALID_REQUEST,
            f"odometry on {sum(given)} of the request's {len(given)} frames: give it on all "
            "of them or on none",
        )
    poses = [(f.odometry.x_m, f.odometry.z_m, f.odometry.heading_rad) for f in request.frames]
    if not all(math.isfinite(v) for p in poses for v in p):
        raise StepError(422, errors.INVALID_REQUEST, f"odometry must be finite, got {poses}")
    return poses


def sampling_of(options: pb.StepOptions) -> tuple[SamplingConfig, int]:
    """The sampling settings of a request: greedy unless `sample`; (config, seed or 0).

    The temperature is checked even when greedy, so one rule holds: 0 (meaning 1.0) or in
    the decoder's range (decoding.MIN_TEMPERATURE..MAX_TEMPERATURE, as float32 rounds them).
    """
    if not options.HasField("sampling"):
        return GREEDY, 0
    s = options.sampling
    temperature = s.temperature or 1.0  # 0 (unset) means 1.0
    if not _LOWEST <= temperature <= _HIGHEST:  # NaN fails this too
        raise StepError(
            422,
            errors.BAD_SAMPLING,
            f"temperature must be 0 (meaning 1.0) or in [{MIN_TEMPERATURE}, {MAX_TEMPERATURE}],"
            f" got {s.temperature}",
        )
    if not s.sample:
        return GREEDY, 0
    temperature = min(max(temperature, MIN_TEMPERATURE), MAX_TEMPERATURE)  # float32's 0.01
    return SamplingConfig(greedy=False, temperature=temperature, top_k=s.top_k), s.seed


# the wire's temperature is a float32: its nearest values to the bounds count as the bounds
_LOWEST, _HIGHEST = float(np.float32(MIN_TEMPERATURE)), float(np.float32(MAX_TEMPERATURE))
