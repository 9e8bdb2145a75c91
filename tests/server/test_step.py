"""POST /step end to end: JSON and protobuf agree, and both equal the in-process pipeline."""

from __future__ import annotations

import base64

import cv2
import numpy as np

from mapdream import pipeline
from mapdream.model.mapdream_model import MapDreamModel
from mapdream_client import mapdream_pb2 as pb
from mapdream_server import codec
from tests.server.conftest import INSTRUCTION, frames, json_step

PROTOBUF = {"content-type": "application/x-protobuf"}


def _proto_step(client, session_id, images, first, instruction="", reset=False):
    request = pb.StepRequest(
        session_id=session_id,
        robot_id="robot-2",
        instruction=instruction,
        reset=reset,
        options=pb.StepOptions(return_bev=True),
        frames=[
            pb.Frame(image=codec.encode_png(f), sequence=first + i) for i, f in enumerate(images)
        ],
    )
    return client.post("/step", content=request.SerializeToString(), headers=PROTOBUF)


def test_json_protobuf_and_in_process_give_the_same_actions(serve, checkpoints):
    client, _ = serve()
    chunks = [frames(2, 0), frames(1, 1), frames(1, 2), frames(3, 3)]  # newest frame(s) only
    model = MapDreamModel.load(checkpoints["v1"])
    state = pipeline.new_session(model, INSTRUCTION)
    seq = 0
    for i, chunk in enumerate(chunks):
        instruction = INSTRUCTION if i == 0 else ""
        as_json = json_step(client, "json-session", chunk, seq, instruction, return_bev=True)
        as_proto = _proto_step(client, "proto-session", chunk, seq, instruction)
        assert as_json.status_code == 200, as_json.text
        assert (
            as_proto.status_code == 200
            and as_proto.headers["content-type"] == PROTOBUF["content-type"]
        )
        reply = pb.StepResponse.FromString(as_proto.content)
        expected = pipeline.step(model, [state], [chunk])[0]
        names = [pb.Action.Name(a) for a in expected.actions]
        assert as_json.json()["actions"] == names
        assert [pb.Action.Name(a) for a in reply.actions] == names
        assert as_json.json()["valid"] == reply.valid == expected.valid
        assert len(names) == 3  # the fixture's model answers full chunks
        bev_png = codec.encode_png(expected.bev)
        assert reply.bev_png == base64.b64decode(as_json.json()["bev_png"]) == bev_png
        seq += len(chunk)
        assert reply.step_index == i and reply.last_sequence == seq - 1
        assert reply.model_version == "v1" and reply.timings.total_ms > 0
    info = client.get("/v1/sessions/json-session").json()
    assert info["step_count"] == len(chunks) and info["last_sequence"] == seq - 1
    assert info["frames_seen"] == seq and info["instruction"] == INSTRUCTION


def test_jpeg_frames_and_the_bev_png(serve):
    client, service = serve()
    frame = frames(1, 5, size=64)[0]
    request = pb.StepRequest(
        session_id="jpeg",
        instruction=INSTRUCTION,
        frames=[pb.Frame(image=codec.encode_jpeg(frame), sequence=0)],
        options=pb.StepOptions(return_bev=True),
    )
    r = client.post("/step", content=request.SerializeToString(), headers=PROTOBUF)
    assert r.status_code == 200, r.content
    bev = cv2.imdecode(np.frombuffer(pb.StepResponse.FromString(r.content).bev_png, np.uint8), 1)
    side = service.registry.live.model.config.bev.bev_size_px
    assert bev.shape == (side, side, 3)
    # without return_bev no PNG is sent
    plain = json_step(client, "jpeg", frames(1, 6), 1)
    assert plain.status_code == 200 and plain.json()["bev_png"] == ""


def test_reset_starts_a_new_episode_and_delete_forgets(serve):
    client, _ = serve()
    assert json_step(client, "s", frames(1, 0), 0, INSTRUCTION).status_code == 200
    assert json_step(client, "s", frames(1, 1), 1).status_code == 200
    again = json_step(client, "s", frames(1, 2), 0, "go to the kitchen", reset=True)
    assert again.status_code == 200 and again.json()["step_index"] == 0
    info = client.get("/v1/sessions/s").json()
    assert info["instruction"] == "go to the kitchen" and info["step_count"] == 1
    assert client.delete("/v1/sessions/s").status_code == 204
    assert client.get("/v1/sessions/s").status_code == 404
    assert client.delete("/v1/sessions/s").status_code == 404


def test_info_describes_the_model_and_limits(serve):
    client, service = serve()
    info = client.get("/v1/info").json()
    cfg = service.registry.live.model.config
    assert info["model_version"] == "v1" and info["ready"] is True
    assert info["action_space"] == ["STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT"]
    assert info["bev_tokens"] == cfg.bev.n_tokens and info["chunk_actions"] == 3
    assert info["frame_size_px"] == cfg.frame.frame_size_px
    assert info["max_frames_per_request"] == service.settings.max_frames_per_request
    assert '"history_frames"' in info["model_config_json"]
    raw = client.get("/v1/info", headers={"accept": "application/x-protobuf"})
    assert pb.ServerInfo.FromString(raw.content).model_version == "v1"


def test_a_gated_models_reach_is_on_the_wire_and_absent_without_a_gate(serve):
    import torch

    def gated_step(model, sessions, frames, **kwargs):  # a gate that says 0.25 everywhere
        reach = torch.full((len(sessions),), 0.25)
        return pipeline.step(model, sessions, frames, reach_override=reach, **kwargs)

    client, _ = serve(step_fn=gated_step)
    as_json = json_step(client, "gated", frames(1, 0), 0, INSTRUCTION)
    assert as_json.status_code == 200, as_json.text
    assert as_json.json()["goal_reach"] == 0.25
    reply = pb.StepResponse.FromString(
        _proto_step(client, "gated-pb", frames(1, 0), 0, INSTRUCTION).content
    )
    assert reply.HasField("goal_reach") and reply.goal_reach == 0.25
    assert "STOP" not in [pb.Action.Name(a) for a in reply.actions]  # vetoed below 0.5
    plain, _ = serve()
    as_json = json_step(plain, "plain", frames(1, 0), 0, INSTRUCTION)
    assert as_json.json().get("goal_reach") is None
    reply = pb.StepResponse.FromString(
        _proto_step(plain, "plain-pb", frames(1, 0), 0, INSTRUCTION).content
    )
    assert not reply.HasField("goal_reach")
