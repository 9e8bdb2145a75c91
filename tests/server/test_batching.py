"""The model worker: sessions arriving together share one pipeline call; bounded queue."""

from __future__ import annotations

import threading

from tests.server.conftest import (
    INSTRUCTION,
    CountingStep,
    frames,
    json_step,
    session_idle,
    wait_until,
)


def _in_thread(results: dict, key: str, call) -> threading.Thread:
    thread = threading.Thread(target=lambda: results.__setitem__(key, call()))
    thread.start()
    return thread


def _burst(serve, waiting: str, while_held=None, **settings):
    """Hold session "a"'s step in the model, queue one step per name in `waiting`, run
    `while_held(client)`, then release; every queued step must succeed. Returns the
    counting step and the client."""
    counter = CountingStep()
    client, service = serve(step_fn=counter, **settings)
    release = threading.Event()
    counter.hold = release
    results: dict = {}
    threads = [
        _in_thread(results, "a", lambda: json_step(client, "a", frames(1, 0), 0, INSTRUCTION))
    ]
    wait_until(lambda: counter.hold is None, "the first step reached the model")
    for name in waiting:
        step = lambda n=name: json_step(client, n, frames(1, 1), 0, INSTRUCTION)  # noqa: E731
        threads.append(_in_thread(results, name, step))
    wait_until(lambda: service.batcher.depth() == len(waiting), "the steps waiting")
    if while_held is not None:
        while_held(client)
    release.set()
    for thread in threads:
        thread.join(60)
    assert all(r.status_code == 200 for r in results.values()), {
        k: r.text for k, r in results.items()
    }
    return counter, client


def test_concurrent_sessions_are_served_in_one_pipeline_call(serve):
    counter, client = _burst(serve, "bcde", max_batch=8)
    assert counter.batch_sizes == [1, 4]  # five steps, two forward passes
    metrics = client.get("/metrics").text
    assert "mapdream_batch_size_count 2.0" in metrics and "mapdream_batch_size_sum 5.0" in metrics


def test_max_batch_splits_a_burst(serve):
    counter, _ = _burst(serve, "bcd", max_batch=2)
    assert counter.batch_sizes == [1, 2, 1]


def test_a_full_queue_answers_503_with_retry_after(serve):
    def refused_while_full(client) -> None:
        refused = json_step(client, "d", frames(1, 2), 0, INSTRUCTION)
        assert refused.status_code == 503 and refused.json()["code"] == "overloaded"
        assert int(refused.headers["retry-after"]) >= 1
        busy = json_step(client, "a", frames(1, 3), 1)  # "a" is still in the model
        assert busy.status_code == 429 and busy.json()["code"] == "session_busy"
        assert "retry-after" in busy.headers

    _, client = _burst(serve, "bc", refused_while_full, queue_limit=2)
    assert client.get("/v1/sessions/d").status_code == 404  # the refused step created nothing
    info = client.get("/v1/sessions/a").json()
    assert info["step_count"] == 1 and info["last_sequence"] == 0
    assert json_step(client, "d", frames(1, 2), 0, INSTRUCTION).status_code == 200


def test_steps_of_one_session_stay_in_order(serve):
    client, _ = serve()
    assert json_step(client, "s", frames(1, 0), 0, INSTRUCTION).status_code == 200
    for seq in range(1, 6):
        r = json_step(client, "s", frames(1, seq), seq)
        assert r.status_code == 200 and r.json()["step_index"] == seq
    late = json_step(client, "s", frames(1, 9), 3)
    assert late.status_code == 409
    assert client.get("/v1/sessions/s").json()["last_sequence"] == 5


def test_a_step_the_model_does_not_finish_in_time_is_503_and_frees_its_session(serve):
    counter = CountingStep()
    client, service = serve(step_fn=counter, request_timeout_s=0.2)
    release = threading.Event()
    counter.hold = release
    try:
        late = json_step(client, "slow", frames(1, 0), 0, INSTRUCTION)
        assert late.status_code == 503 and late.json()["code"] == "timeout"
        assert int(late.headers["retry-after"]) >= 1
        busy = json_step(client, "slow", frames(1, 1), 0, INSTRUCTION, reset=True)
        assert busy.status_code == 429  # the model still owns the session's state
    finally:
        release.set()
    wait_until(lambda: counter.batch_sizes == [1], "the held step finished")
    wait_until(lambda: session_idle(service, "slow"), "the held step committed and ended")
    again = json_step(client, "slow", frames(1, 2), 1)  # the session is free and advanced
    assert again.status_code == 200 and again.json()["last_sequence"] == 1
    assert 'mapdream_step_errors_total{code="timeout"} 1.0' in client.get("/metrics").text
