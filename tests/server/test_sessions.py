"""Sessions: TTL expiry and least-recently-used eviction, with a fake clock (no sleeping)."""

from __future__ import annotations

import pytest

from mapdream import pipeline
from mapdream_server.errors import StepError
from mapdream_server.sessions import SessionStore
from tests.server.conftest import INSTRUCTION, frames, json_step


class FakeClock:
    """Monotonic seconds that only move when a test says so."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def test_an_idle_session_expires_after_its_ttl(serve):
    clock = FakeClock()
    client, _ = serve(clock=clock, session_ttl_s=60)
    assert json_step(client, "old", frames(1, 0), 0, INSTRUCTION).status_code == 200
    assert json_step(client, "kept", frames(1, 1), 0, INSTRUCTION).status_code == 200
    clock.now += 50
    assert json_step(client, "kept", frames(1, 2), 1).status_code == 200  # used: TTL restarts
    assert client.get("/v1/sessions/old").json()["idle_s"] == 50
    clock.now += 11
    assert client.get("/v1/sessions/old").status_code == 404
    assert client.get("/v1/sessions/kept").status_code == 200
    gone = json_step(client, "old", frames(1, 3), 1)
    assert gone.status_code == 404 and gone.json()["code"] == "unknown_session"
    assert 'mapdream_session_evictions_total{reason="ttl"} 1.0' in client.get("/metrics").text


def test_the_least_recently_used_session_is_evicted(serve):
    clock = FakeClock()
    client, _ = serve(clock=clock, max_sessions=2)
    for name in ("a", "b"):
        clock.now += 1
        assert json_step(client, name, frames(1, 0), 0, INSTRUCTION).status_code == 200
    clock.now += 1
    assert json_step(client, "a", frames(1, 1), 1).status_code == 200  # b is now the oldest
    clock.now += 1
    assert json_step(client, "c", frames(1, 2), 0, INSTRUCTION).status_code == 200
    assert client.get("/v1/sessions/b").status_code == 404
    assert client.get("/v1/sessions/a").json()["step_count"] == 2
    assert client.get("/v1/sessions/c").status_code == 200
    metrics = client.get("/metrics").text
    assert 'mapdream_session_evictions_total{reason="lru"} 1.0' in metrics
    assert "mapdream_sessions 2.0" in metrics


def test_busy_sessions_are_never_evicted(tiny_model):
    store = SessionStore(max_sessions=1, ttl_s=1.0, clock=FakeClock())
    first = store.checkout("a")
    first.state = pipeline.new_session(tiny_model, INSTRUCTION)
    with pytest.raises(StepError) as refused:
        store.checkout("b")
    assert refused.value.status == 503 and refused.value.code == "too_many_sessions"
    with pytest.raises(StepError) as busy:
        store.checkout("a")
    assert busy.value.status == 429
    store.release(first)
    assert store.checkout("b").session_id == "b" and store.get("a") is None


def test_a_failed_first_step_leaves_no_session(tiny_model):
    store = SessionStore(max_sessions=4, ttl_s=10.0)
    placeholder = store.checkout("x")
    store.release(placeholder)  # its step failed: state was never set
    assert store.get("x") is None and store.count() == 0
