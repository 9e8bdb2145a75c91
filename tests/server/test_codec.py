"""The codec: every wire message round-trips through its JSON model; images decode safely."""

from __future__ import annotations

import numpy as np
import pytest
from google.protobuf.message import Message

from mapdream_client import mapdream_pb2 as pb
from mapdream_server import codec
from mapdream_server.errors import StepError
from tests.server.conftest import frames

MESSAGES: list[Message] = [
    pb.StepRequest(
        session_id="s1", robot_id="r1", instruction="go to the kitchen", reset=True,
        frames=[pb.Frame(image=b"\x89PNG\x00\xff", sequence=7, capture_time_us=-3)],
        options=pb.StepOptions(
            return_bev=True, sampling=pb.Sampling(sample=True, temperature=0.5, top_k=4, seed=9)
        ),
    ),
    pb.StepRequest(session_id="bare"),
    pb.StepResponse(
        session_id="s1", actions=[pb.MOVE_FORWARD, pb.TURN_LEFT, pb.STOP], valid=True,
        bev_png=b"\x00\x01", model_version="v2", step_index=3, last_sequence=12,
        timings=pb.StageTimings(decode_ms=1.5, queue_ms=0.25, total_ms=9.0),
    ),
    pb.ServerInfo(model_version="v1", action_space=["STOP"], bev_channels=["a", "b"], ready=True),
    pb.SessionInfo(session_id="s", step_count=2, last_sequence=-1, idle_s=0.5),
    pb.Error(status=409, code="sequence_gap", message="expected 1", retry_after_s=2.0),
]  # fmt: skip


@pytest.mark.parametrize("message", MESSAGES, ids=lambda m: type(m).__name__)
def test_messages_round_trip_through_json(message):
    model = codec.to_schema(message)
    again = type(model).model_validate_json(model.model_dump_json())
    assert codec.from_schema(again) == message


@pytest.mark.parametrize("schema_type", sorted(set(codec._PROTOS), key=lambda t: t.__name__))
def test_json_models_have_exactly_the_proto_fields(schema_type):
    proto = codec._PROTOS[schema_type]
    assert set(schema_type.model_fields) == {f.name for f in proto.DESCRIPTOR.fields}


def test_a_json_body_becomes_the_same_proto():
    request = MESSAGES[0]
    body = codec.to_schema(request).model_dump_json().encode()
    assert codec.parse_json_request(body) == request
    assert codec.parse_protobuf_request(request.SerializeToString()) == request


def test_frames_decode_to_rgb_exactly():
    frame = frames(1, 0, size=40)[0]
    assert np.array_equal(codec.decode_frame(codec.encode_png(frame), 64), frame)
    smooth = np.zeros((40, 40, 3), np.uint8)
    smooth[..., 0] = np.arange(40, dtype=np.uint8)[None, :] * 6  # a red ramp: JPEG keeps it
    jpeg = codec.decode_frame(codec.encode_jpeg(smooth, quality=95), 64)
    assert jpeg.shape == smooth.shape and np.abs(jpeg.astype(int) - smooth).mean() < 4
    red = np.zeros((16, 16, 3), np.uint8)
    red[..., 0] = 255
    assert codec.decode_frame(codec.encode_png(red), 64)[0, 0].tolist() == [255, 0, 0]


def test_image_headers_give_the_size_before_decoding():
    frame = np.zeros((30, 70, 3), np.uint8)
    assert codec.image_header(codec.encode_png(frame)) == ("png", 70, 30)
    assert codec.image_header(codec.encode_jpeg(frame)) == ("jpeg", 70, 30)
    # a tiny PNG whose header claims 100000 x 100000 px is refused without decoding
    bomb = bytearray(codec.encode_png(frame))
    bomb[16:24] = (100_000).to_bytes(4, "big") * 2
    with pytest.raises(StepError) as err:
        codec.decode_frame(bytes(bomb), 4096)
    assert err.value.code == "bad_image_size"
