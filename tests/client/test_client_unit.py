"""MapDreamClient over a scripted transport: sessions, sequences, retries, resets, stats."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from mapdream_client import ClientConfig, MapDreamClient, MapDreamClientError
from mapdream_client.encoding import encode_image, resize_max_side
from mapdream_client.stats import LatencyStats, summarize
from tests.client.conftest import INSTRUCTION, FakeTransport, frames, response


def _client(answers, sleep=None, **config) -> tuple[MapDreamClient, FakeTransport]:
    transport = FakeTransport(list(answers))
    cfg = ClientConfig(session_id="s", robot_id="r1", **config)
    clock = iter(range(1_000, 10**9, 1_000))
    client = MapDreamClient(
        transport, cfg, sleep=sleep or (lambda s: None), clock_us=lambda: next(clock)
    )
    return client, transport


def test_sequences_increase_and_only_the_first_step_carries_the_instruction():
    client, transport = _client([response(1, 1, 2), response(2), response(3, step_index=2)])
    client.step(frames(1, 0)[0], INSTRUCTION)
    client.step(frames(1, 1)[0])
    client.step(frames(2, 2))  # two frames since the last step
    seqs = [[f.sequence for f in r.frames] for r in transport.requests]
    assert seqs == [[0], [1], [2, 3]]
    assert [r.reset for r in transport.requests] == [True, False, False]
    assert [r.instruction for r in transport.requests] == [INSTRUCTION, "", ""]
    assert {r.session_id for r in transport.requests} == {"s"}
    assert {r.robot_id for r in transport.requests} == {"r1"}
    stamps = [f.capture_time_us for r in transport.requests for f in r.frames]
    assert stamps == sorted(stamps) and stamps[0] > 0
    assert client.next_sequence == 4


def test_step_result_fields():
    client, _ = _client([response(1, 1, 2, total_ms=7.5)])
    result = client.step(frames(1, 0)[0], INSTRUCTION)
    assert result.actions == ("MOVE_FORWARD", "MOVE_FORWARD", "TURN_LEFT")
    assert result.action_ids == (1, 1, 2) and result.valid and not result.stop
    assert result.model_version == "v1" and result.reset and result.bev is None
    assert result.server_timings_ms["total_ms"] == 7.5 and result.round_trip_ms >= 0


def test_reset_and_a_new_instruction_start_a_new_episode():
    client, transport = _client([response(1)] * 4)
    client.step(frames(1, 0)[0], INSTRUCTION)
    client.step(frames(1, 1)[0], INSTRUCTION)  # the same instruction continues
    client.reset("go to the kitchen")
    client.step(frames(1, 2)[0])
    client.step(frames(1, 3)[0], "another one")
    assert [r.reset for r in transport.requests] == [True, False, True, True]
    assert [r.frames[0].sequence for r in transport.requests] == [0, 1, 0, 0]
    assert transport.requests[2].instruction == "go to the kitchen"


def test_the_first_step_needs_an_instruction_and_a_uint8_rgb_frame():
    client, _ = _client([response(1)])
    with pytest.raises(MapDreamClientError) as err:
        client.step(frames(1, 0)[0])
    assert err.value.code == "no_instruction" and err.value.status == 0
    for bad in (np.zeros((8, 8), np.uint8), np.zeros((8, 8, 3), np.float32), np.zeros((8, 8, 4))):
        with pytest.raises(MapDreamClientError, match="bad_frame"):
            client.step(bad, INSTRUCTION)


def test_retry_after_503_and_429_with_backoff_then_success(sleeps):
    waited, sleep = sleeps
    busy = MapDreamClientError(429, "session_busy", "busy", retry_after_s=1.0)
    answers = [
        MapDreamClientError(503, "overloaded", "full", retry_after_s=2.0),
        MapDreamClientError(0, "unreachable", "refused"),
        busy,
        MapDreamClientError(0, "unreachable", "refused"),
        response(3),
    ]
    client, transport = _client(answers, sleep, backoff_initial_s=0.5, backoff_max_s=3.0)
    result = client.step(frames(1, 0)[0], INSTRUCTION)
    assert result.actions == ("TURN_RIGHT",)
    # backoff 0.5, 1, 2, 3 (capped); each at least the server's Retry-After
    assert waited == [2.0, 1.0, 2.0, 3.0]
    assert len(transport.requests) == 5 and client.stats.retries == 4
    assert all(
        r.SerializeToString() == transport.requests[0].SerializeToString()
        for r in transport.requests
    )  # the same request (same sequence) each time
    assert client.next_sequence == 1


def test_gives_up_after_max_retries_and_never_retries_refusals(sleeps):
    waited, sleep = sleeps
    down = [MapDreamClientError(503, "not_ready", "loading", 1.0) for _ in range(3)]
    client, transport = _client(down, sleep, max_retries=2)
    with pytest.raises(MapDreamClientError) as err:
        client.step(frames(1, 0)[0], INSTRUCTION)
    assert err.value.status == 503 and err.value.code == "not_ready"
    assert "gave up after 3 tries" in str(err.value) and len(waited) == 2
    assert client.next_sequence == 0  # nothing was accepted
    refusal = MapDreamClientError(422, "bad_image", "not a JPEG")
    client, transport = _client([refusal, response(1)], sleep)
    with pytest.raises(MapDreamClientError) as err:
        client.step(frames(1, 0)[0], INSTRUCTION)
    assert err.value is refusal and len(transport.requests) == 1


def test_a_timeout_is_resent_unchanged(sleeps):
    """The server answers a resend of a step that did run with that step's answer."""
    _, sleep = sleeps
    lost = MapDreamClientError(0, "timeout", "no answer")
    client, transport = _client([lost, lost, response(2)], sleep)
    assert client.step(frames(1, 0)[0], INSTRUCTION).actions == ("TURN_LEFT",)
    sent = [r.SerializeToString() for r in transport.requests]
    assert len(sent) == 3 and len(set(sent)) == 1 and client.next_sequence == 1


def test_retries_run_until_the_deadline_not_a_count():
    """A server down for 60 s: the default config keeps trying and gets through."""
    now = [0.0]
    waited: list[float] = []

    def sleep(seconds: float) -> None:
        waited.append(seconds)
        now[0] += seconds

    down_until_s = 60.0

    class Restarting(FakeTransport):
        def step(self, request):
            self.requests.append(request)
            if now[0] < down_until_s:
                raise MapDreamClientError(0, "unreachable", "connection refused")
            return response(1)

    transport = Restarting([])
    client = MapDreamClient(
        transport, ClientConfig(session_id="s"), sleep=sleep, clock_s=lambda: now[0]
    )
    assert client.step(frames(1, 0)[0], INSTRUCTION).actions == ("MOVE_FORWARD",)
    assert max(waited) == 4.0 and 60.0 <= now[0] <= 64.0  # backoff capped at 4 s
    transport = Restarting([])
    down_until_s, now[0] = 1e9, 0.0
    client = MapDreamClient(
        transport, ClientConfig(session_id="t"), sleep=sleep, clock_s=lambda: now[0]
    )
    with pytest.raises(MapDreamClientError, match=r"gave up after \d+ tries in 90.0 s"):
        client.step(frames(1, 0)[0], INSTRUCTION)
    assert now[0] == 90.0  # the last try exactly at the deadline


def test_model_changed_resets_the_episode_once_with_the_same_instruction():
    changed = MapDreamClientError(409, "model_changed", "the episode's model is gone")
    client, transport = _client([response(1), response(1), changed, response(2)])
    client.step(frames(1, 0)[0], INSTRUCTION)
    client.step(frames(1, 1)[0])
    result = client.step(frames(1, 2)[0])
    assert result.reset and result.actions == ("TURN_LEFT",) and client.stats.resets == 1
    retry = transport.requests[-1]
    assert retry.reset and retry.instruction == INSTRUCTION and retry.frames[0].sequence == 0
    assert transport.requests[-2].frames[0].sequence == 2 and not transport.requests[-2].reset
    # a second failure right after the reset is raised, not looped on
    client, _ = _client([response(1), changed, changed])
    client.step(frames(1, 0)[0], INSTRUCTION)
    with pytest.raises(MapDreamClientError, match="model_changed"):
        client.step(frames(1, 1)[0])


def test_auto_reset_off_raises_model_changed():
    changed = MapDreamClientError(409, "model_changed", "gone")
    client, _ = _client([response(1), changed], auto_reset=False)
    client.step(frames(1, 0)[0], INSTRUCTION)
    with pytest.raises(MapDreamClientError) as err:
        client.step(frames(1, 1)[0])
    assert (err.value.status, err.value.code) == (409, "model_changed")


def test_latency_stats():
    stats = LatencyStats()
    for i in range(1, 101):
        stats.record(float(i), float(i) / 2)
    rt, server = stats.round_trip(), stats.server_total()
    assert rt.count == 100 and rt.mean_ms == 50.5 and rt.max_ms == 100.0
    assert rt.p50_ms == pytest.approx(50.5) and rt.p95_ms == pytest.approx(95.05)
    assert server.p50_ms == pytest.approx(25.25)
    flat = stats.as_dict()
    assert flat["steps"] == 100 and flat["round_trip_p95_ms"] == rt.p95_ms
    assert summarize([]).count == 0 and "p95" in str(stats)
    client, _ = _client([response(1, total_ms=4.0), response(1, total_ms=6.0)])
    client.step(frames(1, 0)[0], INSTRUCTION)
    client.step(frames(1, 1)[0])
    assert client.stats.server_total().mean_ms == 5.0 and client.stats.round_trip().count == 2


def test_resize_and_encoding_on_the_client():
    big = np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    assert resize_max_side(big, 320).shape == (240, 320, 3)
    assert resize_max_side(big, 1000) is big and resize_max_side(big, None) is big
    client, transport = _client([response(1)], max_side_px=160, jpeg_quality=70)
    client.step(big, INSTRUCTION)
    sent = transport.requests[0].frames[0].image
    assert sent[:3] == b"\xff\xd8\xff"  # JPEG
    decoded = cv2.imdecode(np.frombuffer(sent, np.uint8), cv2.IMREAD_COLOR)
    assert decoded.shape == (120, 160, 3)
    smooth = np.tile(np.linspace(0, 255, 64, dtype=np.uint8)[None, :, None], (64, 1, 3))
    back = cv2.cvtColor(
        cv2.imdecode(np.frombuffer(encode_image(smooth), np.uint8), 1), cv2.COLOR_BGR2RGB
    )
    assert np.abs(back.astype(int) - smooth).mean() < 3  # RGB order kept, lossy but close
    png = encode_image(big, "png")
    rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), 1), cv2.COLOR_BGR2RGB)
    assert np.array_equal(rgb, big)  # PNG is exact


def test_config_is_validated_and_the_client_closes_its_transport():
    for bad in ({"image_format": "gif"}, {"jpeg_quality": 0}, {"max_side_px": 4}):
        with pytest.raises(ValueError):
            ClientConfig(**bad)
    client, transport = _client([])
    with client:
        assert client.info().model_version == "fake"
    assert transport.closed


def test_odometry_travels_with_each_frame_or_not_at_all():
    client, transport = _client([response(1), response(2)])
    client.step(frames(2, 0), INSTRUCTION, odometry=[(0.0, 0.0, 0.0), (1.0, -2.0, 0.5)])
    client.step(frames(1, 1)[0])
    first, second = transport.requests
    got = [(f.odometry.x_m, f.odometry.z_m, f.odometry.heading_rad) for f in first.frames]
    assert got == [(0.0, 0.0, 0.0), (1.0, -2.0, 0.5)]
    assert all(f.HasField("odometry") for f in first.frames)
    assert not second.frames[0].HasField("odometry")
    with pytest.raises(ValueError, match="2 odometry poses for 1 frames"):
        client.step(frames(1, 2)[0], odometry=[(0, 0, 0)] * 2)
    assert len(transport.requests) == 2  # refused before anything was sent
