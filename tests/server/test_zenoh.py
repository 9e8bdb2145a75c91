"""The Zenoh bridge on loopback: a second peer plays the robot (and the admin).

The server listens on a free 127.0.0.1 TCP port in peer mode, the robot connects to it
directly; multicast scouting is off on both, so nothing leaves the machine.
"""

from __future__ import annotations

import json
import os
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh
from fastapi.testclient import TestClient

from mapdream import pipeline
from mapdream_client import mapdream_pb2 as pb
from mapdream_server import cli, codec
from mapdream_server import zenoh_keys as keys
from mapdream_server.http_app import create_app
from mapdream_server.registry import ModelRegistry
from mapdream_server.service import StepService
from mapdream_server.settings import ServerSettings
from mapdream_server.zenoh_bridge import ZenohBridge
from tests.server.conftest import (
    INSTRUCTION,
    TOKEN,
    CountingStep,
    FailingStep,
    a_failed_step_leaves_the_session_usable,
    frames,
    free_port,
    make_settings,
    proto_step,
    session_idle,
)
from tests.server.conftest import wait_until as _wait_until
from tests.server.corrupt import VARIANTS, corrupt_copy

ROBOT = "robot-7"
SERVER_ID = "test-server"
WAIT_S = 30.0  # bounded waits: generous, the machine may be busy


def wait_until(condition: Callable[[], bool], what: str) -> None:
    """Poll `condition` for at most WAIT_S seconds."""
    _wait_until(condition, what, polls=int(WAIT_S * 100))


def peer_config(connect: list[str]) -> zenoh.Config:
    """A robot peer: connects to the given endpoints, listens nowhere, no scouting."""
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps("peer"))
    config.insert_json5("connect/endpoints", json.dumps(connect))
    config.insert_json5("listen/endpoints", json.dumps([]))
    config.insert_json5("scouting/multicast/enabled", "false")
    return config


def step_request(
    session_id: str, images, first: int, instruction: str = "", return_bev: bool = False
) -> pb.StepRequest:
    """A StepRequest of PNG frames numbered from `first` (robot_id left to the key)."""
    return pb.StepRequest(
        session_id=session_id,
        instruction=instruction,
        frames=[
            pb.Frame(image=codec.encode_png(f), sequence=first + i) for i, f in enumerate(images)
        ],
        options=pb.StepOptions(return_bev=return_bev),
    )


class Inbox:
    """Collects the payloads of a subscriber (Zenoh threads append, the test reads)."""

    def __init__(self) -> None:
        self.items: list[bytes] = []
        self.subscriber: zenoh.Subscriber | None = None  # held: alive as long as the inbox
        self._lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.items.append(sample.payload.to_bytes())

    def wait(self, n: int, what: str) -> list[bytes]:
        """The first n payloads, waiting for them (bounded)."""
        wait_until(lambda: len(self.items) >= n, f"{n} x {what}")
        with self._lock:
            return list(self.items[:n])


@dataclass
class Served:
    """A running service + bridge and the endpoint robots connect to."""

    service: StepService
    bridge: ZenohBridge
    endpoint: str


@pytest.fixture()
def start_server(checkpoints) -> Iterator[Callable[..., Served]]:
    """A factory of (service with v1 live, bridge on a free port); all closed at the end."""
    opened: list[Served] = []

    def start(load: bool = True, step_fn=pipeline.step, **overrides) -> Served:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        values = {"zenoh_enabled": True, "zenoh_listen": [endpoint], "server_id": SERVER_ID}
        settings = make_settings(checkpoints["v1"], **(values | overrides))
        registry = ModelRegistry(settings.device)
        if load:
            registry.load(checkpoints["v1"])
        service = StepService(settings, registry, step_fn=step_fn)
        service.start()
        bridge = ZenohBridge(service)
        served = Served(service, bridge, endpoint)
        opened.append(served)
        bridge.start()
        return served

    try:
        yield start
    finally:
        for served in opened:
            served.bridge.close()
            served.service.close()


@pytest.fixture()
def server(start_server) -> Served:
    """The default server: v1 live, admin token set."""
    return start_server()


@pytest.fixture()
def connect() -> Iterator[Callable[[str], zenoh.Session]]:
    """A factory of robot sessions connected to an endpoint; all closed at the end."""
    sessions: list[zenoh.Session] = []

    def open_robot(endpoint: str) -> zenoh.Session:
        session = zenoh.open(peer_config([endpoint]))
        sessions.append(session)
        wait_until(lambda: bool(session.info.peers_zid()), "the robot connects to the server")
        return session

    try:
        yield open_robot
    finally:
        for session in sessions:
            session.close()


@pytest.fixture()
def robot(server, connect) -> zenoh.Session:
    """A robot peer connected to `server`."""
    return connect(server.endpoint)


def query_step(robot: zenoh.Session, request: pb.StepRequest, robot_id: str = ROBOT):
    """One step over the queryable: the StepReply (fails when there is no single answer)."""
    replies = list(
        robot.get(keys.step_key(robot_id), payload=request.SerializeToString(), timeout=WAIT_S)
    )
    assert len(replies) == 1, f"expected one reply, got {len(replies)}"
    assert replies[0].ok is not None, "the step query got a ReplyError"
    return pb.StepReply.FromString(replies[0].ok.payload.to_bytes())


def frames_publisher(robot: zenoh.Session, robot_id: str = ROBOT) -> zenoh.Publisher:
    """The robot's frames publisher (reliable, blocking), once the server subscribes."""
    publisher = robot.declare_publisher(
        keys.frames_key(robot_id),
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
    )
    wait_until(lambda: publisher.matching_status, "the server's frames subscriber")
    return publisher


def subscribe(robot: zenoh.Session, key: str) -> Inbox:
    """An inbox subscribed on `key` (undeclared when the robot session closes)."""
    inbox = Inbox()
    inbox.subscriber = robot.declare_subscriber(key, inbox)
    return inbox


# --- step query ------------------------------------------------------------------------------


def test_a_query_step_gives_the_actions_of_the_service_called_directly(server, robot):
    for i, images in enumerate([frames(2, 0), frames(1, 1), frames(1, 2)]):
        first = 0 if i == 0 else i + 1
        instruction = INSTRUCTION if i == 0 else ""
        reply = query_step(robot, step_request("over-zenoh", images, first, instruction))
        direct = server.service.step(step_request("direct", images, first, instruction))
        assert reply.WhichOneof("result") == "response", reply
        got = reply.response
        assert list(got.actions) == list(direct.actions) and len(got.actions) > 0
        assert (got.valid, got.model_version, got.step_index) == (direct.valid, "v1", i)
        assert got.last_sequence == direct.last_sequence
    info = server.service.session_info("over-zenoh")
    assert info.robot_id == ROBOT  # filled in from the key


def test_a_query_asking_for_the_bev_gets_the_png_and_step_listeners_hear_it(server, robot):
    heard: list[tuple[str, int]] = []
    server.service.step_listeners.append(
        lambda request, _result, response: heard.append((request.session_id, len(response.bev_png)))
    )
    bev = query_step(robot, step_request("with-bev", frames(1, 0), 0, INSTRUCTION, True))
    plain = query_step(robot, step_request("no-bev", frames(1, 0), 0, INSTRUCTION))
    assert bev.response.bev_png.startswith(codec.PNG_SIGNATURE)
    assert plain.WhichOneof("result") == "response" and not plain.response.bev_png
    assert heard == [("with-bev", len(bev.response.bev_png)), ("no-bev", 0)]


def test_concurrent_robots_each_get_their_own_answer_once(server, connect):
    robots = [connect(server.endpoint) for _ in range(4)]
    replies: dict[int, list] = {}

    def drive(i: int) -> None:
        robot_id = f"robot-{i}"
        replies[i] = [
            query_step(
                robots[i],
                step_request(f"many-{i}", frames(1, n), n, INSTRUCTION if n == 0 else ""),
                robot_id,
            )
            for n in range(3)
        ]

    threads = [threading.Thread(target=drive, args=(i,)) for i in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(WAIT_S)
    assert sorted(replies) == [0, 1, 2, 3]
    for i, answers in replies.items():
        assert [a.response.session_id for a in answers] == [f"many-{i}"] * 3
        assert [a.response.last_sequence for a in answers] == [0, 1, 2]


def test_bad_queries_get_an_error_reply_not_silence(server, robot):
    bad_image = step_request("bad", frames(1, 0), 0, INSTRUCTION)
    bad_image.frames[0].image = b"\x89PNG\r\n\x1a\n but not really"
    reply = query_step(robot, bad_image)
    assert reply.WhichOneof("result") == "error"
    assert (reply.error.status, reply.error.code) == (422, "bad_image")
    assert reply.error.session_id == "bad"
    garbage = list(robot.get(keys.step_key(ROBOT), payload=b"\xff\xff\xff", timeout=WAIT_S))
    error = pb.StepReply.FromString(garbage[0].ok.payload.to_bytes()).error
    assert (error.status, error.code) == (400, "malformed_body")
    other = step_request("other", frames(1, 0), 0, INSTRUCTION)
    other.robot_id = "someone-else"
    mismatch = query_step(robot, other)
    assert mismatch.error.code == "invalid_request" and "differs" in mismatch.error.message
    reserved = query_step(robot, step_request("r", frames(1, 0), 0, INSTRUCTION), "server")
    assert reserved.error.code == "invalid_request"
    wild = list(robot.get("mapdream/*/step", payload=b"", timeout=WAIT_S))
    assert len(wild) == 1 and wild[0].err is not None  # a ReplyError carrying a StepReply
    assert pb.StepReply.FromString(wild[0].err.payload.to_bytes()).error.status == 422


def test_a_query_before_the_model_is_loaded_is_503_not_ready(start_server, connect):
    served = start_server(load=False)
    reply = query_step(connect(served.endpoint), step_request("s", frames(1, 0), 0, INSTRUCTION))
    assert (reply.error.status, reply.error.code) == (503, "not_ready")
    assert reply.error.retry_after_s > 0


# --- frames -> actions + bev -----------------------------------------------------------------


def test_published_frames_get_a_step_reply_on_actions_and_the_png_on_bev(server, robot):
    actions = subscribe(robot, keys.actions_key(ROBOT))
    bev = subscribe(robot, keys.bev_key(ROBOT))
    publisher = frames_publisher(robot)
    request = step_request("pubsub", frames(1, 0), 0, INSTRUCTION, return_bev=True)
    publisher.put(request.SerializeToString())
    (raw,) = actions.wait(1, "StepReply on actions")
    reply = pb.StepReply.FromString(raw)
    assert reply.WhichOneof("result") == "response", reply
    assert reply.response.session_id == "pubsub" and len(reply.response.actions) > 0
    (png,) = bev.wait(1, "PNG on bev")
    assert png.startswith(codec.PNG_SIGNATURE) and png == reply.response.bev_png
    assert codec.decode_frame(png, 4096).ndim == 3
    direct = server.service.step(step_request("direct", frames(1, 0), 0, INSTRUCTION))
    assert list(reply.response.actions) == list(direct.actions)


def test_frames_published_back_to_back_are_all_answered_in_order(server, robot):
    actions = subscribe(robot, keys.actions_key(ROBOT))
    bev = subscribe(robot, keys.bev_key(ROBOT))
    publisher = frames_publisher(robot)
    n = 6
    for i, image in enumerate(frames(n, 5)):
        request = step_request("burst", [image], i, INSTRUCTION if i == 0 else "")
        publisher.put(request.SerializeToString())  # no waiting between frames
    replies = [pb.StepReply.FromString(raw) for raw in actions.wait(n, "answers")]
    refused = [r.error for r in replies if r.WhichOneof("result") == "error"]
    assert refused == []  # none refused (no session_busy)
    assert [r.response.last_sequence for r in replies] == list(range(n))
    assert [r.response.step_index for r in replies] == list(range(n))
    assert bev.items == []  # no BEV asked, none published


def test_a_bad_frames_message_gets_an_error_on_actions(server, robot):
    actions = subscribe(robot, keys.actions_key(ROBOT))
    publisher = frames_publisher(robot)
    bad = step_request("bad-pub", frames(1, 0), 0, INSTRUCTION)
    bad.frames[0].image = b"\xff\xd8 not a jpeg"
    publisher.put(bad.SerializeToString())
    publisher.put(b"\x0a\xff")  # not a StepRequest
    first, second = (pb.StepReply.FromString(raw) for raw in actions.wait(2, "errors"))
    assert (first.error.status, first.error.code, first.error.session_id) == (
        422,
        "bad_image",
        "bad-pub",
    )
    assert (second.error.status, second.error.code) == (400, "malformed_body")
    assert server.service.sessions.info("bad-pub") is None  # nothing was started


def test_a_full_lane_answers_429_and_serves_the_rest(start_server, connect):
    held = threading.Event()
    counting = CountingStep()
    counting.hold = held
    served = start_server(step_fn=counting, zenoh_max_pending_per_session=2)
    robot = connect(served.endpoint)
    actions = subscribe(robot, keys.actions_key(ROBOT))
    publisher = frames_publisher(robot)
    try:
        for i, image in enumerate(frames(4, 9)):
            request = step_request("full", [image], i, INSTRUCTION if i == 0 else "")
            publisher.put(request.SerializeToString())
        busy = actions.wait(2, "the two refusals")  # frames 2 and 3: the lane holds 0 and 1
    finally:
        held.set()
    replies = [pb.StepReply.FromString(raw) for raw in actions.wait(4, "all answers")]
    assert [r.error.code for r in map(pb.StepReply.FromString, busy)] == ["session_busy"] * 2
    assert [r.response.last_sequence for r in replies[2:]] == [0, 1]


def test_a_step_query_the_model_does_not_finish_in_time_gets_503(start_server, connect):
    held = threading.Event()
    counting = CountingStep()
    counting.hold = held
    served = start_server(step_fn=counting, request_timeout_s=0.2)
    robot = connect(served.endpoint)
    try:
        reply = query_step(robot, step_request("slow", frames(1, 3), 0, INSTRUCTION))
    finally:
        held.set()
    assert reply.error.status == 503 and reply.error.code == "timeout"
    wait_until(lambda: session_idle(served.service, "slow"), "the held step committed and ended")
    again = query_step(robot, step_request("slow", frames(1, 4), 1, ""))
    assert again.WhichOneof("result") == "response" and again.response.last_sequence == 1


def test_a_resent_step_query_after_a_timeout_gets_the_committed_answer(start_server, connect):
    held = threading.Event()
    counting = CountingStep()
    counting.hold = held
    served = start_server(step_fn=counting, request_timeout_s=1.0)
    robot = connect(served.endpoint)
    request = step_request("retry", frames(1, 3), 0, INSTRUCTION)
    try:
        reply = query_step(robot, request)
    finally:
        held.set()
    assert reply.error.code == "timeout"
    again = query_step(robot, request)  # in flight or committed: the same step's answer
    assert again.WhichOneof("result") == "response", again.error
    assert (again.response.step_index, again.response.last_sequence) == (0, 0)
    wait_until(lambda: served.service.sessions.get("retry") is not None, "the step committed")
    once_more = query_step(robot, request)
    assert list(once_more.response.actions) == list(again.response.actions)
    assert counting.batch_sizes == [1]  # one model step for three requests


# --- info, admin, liveliness -----------------------------------------------------------------


def test_the_info_queryable_answers_server_info(server, robot):
    replies = list(robot.get(keys.INFO, timeout=WAIT_S))
    assert len(replies) == 1
    info = pb.ServerInfo.FromString(replies[0].ok.payload.to_bytes())
    assert (info.model_version, info.server_id, info.ready) == ("v1", SERVER_ID, True)
    assert list(info.action_space) == ["STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT"]
    assert info == server.service.info()


def test_a_checkpoint_announcement_swaps_only_with_the_right_token(
    server, robot, checkpoints, tmp_path: Path, caplog
):
    results = subscribe(robot, keys.ADMIN_CHECKPOINT_RESULT)
    admin = robot.declare_publisher(
        keys.ADMIN_CHECKPOINT,
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
    )
    wait_until(lambda: admin.matching_status, "the server's admin subscriber")
    v2 = str(checkpoints["v2"])
    admin.put(pb.CheckpointAnnouncement(path=v2, token="wrong").SerializeToString())
    admin.put(pb.CheckpointAnnouncement(path=v2).SerializeToString())  # no token
    admin.put(b"\xff\xff")  # not an announcement
    admin.put(
        pb.CheckpointAnnouncement(path=str(tmp_path / "none"), token=TOKEN).SerializeToString()
    )
    admin.put(pb.CheckpointAnnouncement(path=v2, version="v2", token=TOKEN).SerializeToString())
    refused, loaded = (pb.CheckpointResult.FromString(r) for r in results.wait(2, "results"))
    assert refused.server_id == SERVER_ID and refused.error.code == "bad_checkpoint"
    assert loaded.server_id == SERVER_ID and loaded.WhichOneof("result") == "info"
    assert (loaded.info.model_version, loaded.info.previous_model_version) == ("v2", "v1")
    assert server.service.registry.live.version == "v2"
    assert len(results.items) == 2  # the ignored ones got no result
    assert "the admin token is wrong" in caplog.text
    assert "an admin bearer token is required" in caplog.text
    assert "not a CheckpointAnnouncement" in caplog.text
    reply = query_step(robot, step_request("after-swap", frames(1, 0), 0, INSTRUCTION))
    assert reply.response.model_version == "v2"
    admin.put(pb.CheckpointAnnouncement(rollback=True, token=TOKEN).SerializeToString())
    (_, _, back) = (pb.CheckpointResult.FromString(r) for r in results.wait(3, "rollback"))
    assert back.info.model_version == "v1"


def test_a_corrupt_checkpoint_announced_over_zenoh_is_422_not_500(
    server, robot, checkpoints, tmp_path: Path
):
    results = subscribe(robot, keys.ADMIN_CHECKPOINT_RESULT)
    admin = robot.declare_publisher(
        keys.ADMIN_CHECKPOINT,
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
    )
    wait_until(lambda: admin.matching_status, "the server's admin subscriber")
    for variant in sorted(VARIANTS):
        bad = corrupt_copy(checkpoints["v2"], tmp_path / variant, variant)
        admin.put(pb.CheckpointAnnouncement(path=str(bad), token=TOKEN).SerializeToString())
    refused = [pb.CheckpointResult.FromString(r) for r in results.wait(len(VARIANTS), "results")]
    assert [(r.error.status, r.error.code) for r in refused] == [(422, "bad_checkpoint")] * len(
        VARIANTS
    )
    reply = query_step(robot, step_request("after-refusal", frames(1, 0), 0, INSTRUCTION))
    assert reply.response.model_version == "v1"


def test_announcements_are_ignored_when_admin_is_off(start_server, connect, checkpoints, caplog):
    served = start_server(admin_token=None)
    robot = connect(served.endpoint)
    announcement = pb.CheckpointAnnouncement(path=str(checkpoints["v2"]), token=TOKEN)
    robot.put(keys.ADMIN_CHECKPOINT, announcement.SerializeToString())
    wait_until(lambda: "admin operations are off" in caplog.text, "the ignored announcement")
    assert served.service.registry.live.version == "v1"


def test_the_liveliness_token_announces_the_server_until_it_closes(start_server, connect):
    served = start_server()
    robot = connect(served.endpoint)
    tokens = list(robot.liveliness().get(keys.SERVER_TOKENS, timeout=WAIT_S))
    assert [str(t.ok.key_expr) for t in tokens] == [keys.server_token_key(SERVER_ID)]
    changes: list[tuple[str, zenoh.SampleKind]] = []
    subscriber = robot.liveliness().declare_subscriber(
        keys.SERVER_TOKENS, lambda s: changes.append((str(s.key_expr), s.kind)), history=True
    )
    wait_until(lambda: len(changes) == 1, "the token in the subscriber's history")
    served.bridge.close()
    wait_until(lambda: len(changes) == 2, "the token's end")
    assert changes == [
        (keys.server_token_key(SERVER_ID), zenoh.SampleKind.PUT),
        (keys.server_token_key(SERVER_ID), zenoh.SampleKind.DELETE),
    ]
    subscriber.undeclare()


# --- the app and the settings ----------------------------------------------------------------


def test_the_app_serves_http_and_zenoh_together(checkpoints, connect):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = make_settings(
        checkpoints["v2"], zenoh_enabled=True, zenoh_listen=[endpoint], server_id="app"
    )
    app = create_app(settings)
    with TestClient(app) as client:
        assert isinstance(app.state.zenoh, ZenohBridge)
        wait_until(lambda: client.get("/readyz").status_code == 200, "the start-up load")
        robot = connect(endpoint)
        reply = query_step(robot, step_request("app", frames(1, 0), 0, INSTRUCTION))
        assert reply.response.model_version == "v2"
        counted = 'mapdream_requests_total{route="zenoh/step",status="200"} 1.0'
        # an answered step is counted right after its reply is sent
        wait_until(lambda: counted in client.get("/metrics").text, "the step counted")
    assert app.state.zenoh.session is None  # closed with the app


def test_zenoh_off_opens_no_session(checkpoints):
    app = create_app(make_settings(checkpoints["v1"]))  # the test settings: zenoh off
    with TestClient(app):
        assert app.state.zenoh is None


def test_zenoh_settings_from_the_environment_and_the_command_line(monkeypatch):
    s = ServerSettings()
    assert (s.zenoh_enabled, s.zenoh_listen, s.zenoh_connect) == (
        True,
        ["tcp/127.0.0.1:7447"],
        [],
    )
    assert not s.zenoh_multicast_scouting and s.server_id.endswith(f"-{os.getpid()}")
    monkeypatch.setenv("MAPDREAM_ZENOH_CONNECT", "tcp/10.0.0.1:7447, tcp/10.0.0.2:7447")
    monkeypatch.setenv("MAPDREAM_ZENOH_LISTEN", '["tcp/0.0.0.0:7447"]')
    s = cli.parse_settings(["--zenoh-multicast-scouting", "true", "--server-id", "gpu-1"])
    assert s.zenoh_connect == ["tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447"]
    assert s.zenoh_listen == ["tcp/0.0.0.0:7447"] and s.zenoh_multicast_scouting
    assert s.server_id == "gpu-1"
    s = cli.parse_settings(["--zenoh-listen", "tcp/[::]:7448", "--zenoh-enabled", "false"])
    assert s.zenoh_listen == ["tcp/[::]:7448"] and not s.zenoh_enabled
    with pytest.raises(SystemExit):
        cli.parse_settings(["--zenoh-listen", "127.0.0.1:7447"])  # no protocol
    with pytest.raises(SystemExit):
        cli.parse_settings(["--server-id", "a/b"])


def test_a_taken_endpoint_fails_the_start_loudly(server, checkpoints):
    settings = make_settings(checkpoints["v1"], zenoh_listen=[server.endpoint])
    bridge = ZenohBridge(server.service, settings)
    with pytest.raises(RuntimeError, match="cannot open the Zenoh session"):
        bridge.start()
    bridge.close()


# --- failures inside a step (issue 39) ---------------------------------------------------------


def test_after_a_model_failure_the_zenoh_session_takes_its_next_request(start_server, connect):
    failing = FailingStep()
    served = start_server(step_fn=failing)
    robot = connect(served.endpoint)

    def send(request: pb.StepRequest) -> tuple[int, str]:
        reply = query_step(robot, request)
        if reply.WhichOneof("result") == "response":
            return 200, ""
        return reply.error.status, reply.error.code

    answered = a_failed_step_leaves_the_session_usable(send, failing)
    metrics = served.service.metrics
    counted = metrics.step_errors.labels(code="internal")._value.get()
    assert counted == answered
    assert metrics.requests.labels(route="zenoh/step", status="500")._value.get() == answered


def test_a_whitespace_instruction_is_422_over_zenoh_too(server, robot):
    reply = query_step(robot, proto_step("blank", frames(1, 0)[0], 0, "  \t"))
    assert (reply.error.status, reply.error.code) == (422, "empty_instruction")
