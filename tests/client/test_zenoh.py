"""The Zenoh transport: against a canned queryable, then the server's bridge on loopback.

Every peer connects to an explicit 127.0.0.1 endpoint with multicast scouting off.
"""

from __future__ import annotations

import json
from collections.abc import Iterator

import pytest
import zenoh

from mapdream import pipeline
from mapdream.model.mapdream_model import MapDreamModel
from mapdream_client import ClientConfig, MapDreamClient, MapDreamClientError
from mapdream_client import mapdream_pb2 as pb
from mapdream_client.transports.zenoh import ZenohTransport, peer_config, step_key
from tests.client.conftest import INSTRUCTION, frames, free_port, response


@pytest.fixture()
def canned() -> Iterator[tuple[str, list[pb.StepRequest]]]:
    """A peer listening on a free port whose queryables answer canned replies."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("listen/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    seen: list[pb.StepRequest] = []

    def on_step(query: zenoh.Query) -> None:
        request = pb.StepRequest.FromString(query.payload.to_bytes())
        seen.append(request)
        if request.session_id == "refused":
            error = pb.Error(status=422, code="bad_image", message="not a JPEG")
            reply = pb.StepReply(error=error)
        else:
            reply = pb.StepReply(response=response(1, 1, 3, step_index=len(seen) - 1))
        query.reply(query.key_expr, reply.SerializeToString())

    def on_info(query: zenoh.Query) -> None:
        query.reply(query.key_expr, pb.ServerInfo(model_version="canned").SerializeToString())

    session = zenoh.open(config)
    entities = [
        session.declare_queryable("mapdream/robot-z/step", on_step),
        session.declare_queryable("mapdream/server/info", on_info),
    ]
    yield endpoint, seen
    for entity in entities:
        entity.undeclare()
    session.close()


def test_step_and_info_queries_with_canned_replies(canned):
    endpoint, seen = canned
    config = ClientConfig(robot_id="robot-z", session_id="zs")
    with MapDreamClient.over_zenoh([endpoint], config) as client:
        assert client.transport.connected and client.info().model_version == "canned"
        first = client.step(frames(1, 0)[0], INSTRUCTION)
        second = client.step(frames(1, 1)[0])
        assert first.actions == ("MOVE_FORWARD", "MOVE_FORWARD", "TURN_RIGHT")
        assert second.step_index == 1
    assert [r.frames[0].sequence for r in seen] == [0, 1] and seen[0].instruction == INSTRUCTION
    assert seen[0].robot_id == "robot-z" and seen[1].session_id == "zs"
    refused = ClientConfig(robot_id="robot-z", session_id="refused")
    client = MapDreamClient.over_zenoh([endpoint], refused)
    with client, pytest.raises(MapDreamClientError) as err:
        client.step(frames(1, 2)[0], INSTRUCTION)
    assert (err.value.status, err.value.code) == (422, "bad_image")


def test_no_server_is_unreachable_and_robot_ids_are_checked(sleeps):
    waited, sleep = sleeps
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    transport = ZenohTransport([endpoint], "robot-z", timeout_s=1.0, connect_timeout_s=0.1)
    assert not transport.connected
    client = MapDreamClient(transport, ClientConfig(max_retries=1), sleep=sleep)
    with client, pytest.raises(MapDreamClientError) as err:
        client.step(frames(1, 0)[0], INSTRUCTION)
    assert err.value.code == "unreachable" and endpoint in err.value.message and len(waited) == 1
    for bad in ("a/b", "robot*", "server", ""):
        with pytest.raises(ValueError, match="robot id"):
            step_key(bad)
    with pytest.raises(ValueError, match="endpoint"):
        peer_config([])


def test_zenoh_and_http_give_the_in_process_actions(live_server, checkpoint):
    """The server's own bridge: the same actions as over HTTP and as pipeline.step."""
    model = MapDreamModel.load(checkpoint)
    state = pipeline.new_session(model, INSTRUCTION)
    chunks = [frames(1, 40), frames(3, 41), frames(1, 42)]
    z_config = ClientConfig(robot_id="robot-zz", image_format="png")
    h_config = ClientConfig(robot_id="robot-hh", image_format="png")
    with (
        MapDreamClient.over_zenoh([live_server.zenoh_endpoint], z_config) as over_zenoh,
        MapDreamClient.over_http(live_server.url, h_config) as over_http,
    ):
        assert over_zenoh.info().model_version == "v1"
        for chunk in chunks:
            z = over_zenoh.step(chunk, INSTRUCTION)
            h = over_http.step(chunk, INSTRUCTION)
            expected = pipeline.step(model, [state], [chunk])[0]
            assert z.action_ids == h.action_ids == tuple(expected.actions)
            assert z.bev is not None and (z.bev == h.bev).all()
        assert z.step_index == 2 and z.last_sequence == 4
        with pytest.raises(MapDreamClientError) as err:
            over_zenoh.step(frames(1, 43, size=4)[0])
        assert (err.value.status, err.value.code) == (422, "bad_image_size")
