"""The model worker's batching rule that `mapdream-bench serve` relies on (server/batcher.py).

A lone robot must not pay the batch window on every step, and a fleet that was served
together must be waited for (within the window) so that it stays one batch. The window
here is long (seconds) so that "waited" and "did not wait" cannot be confused by a slow,
shared machine; nothing is timed against a speed target.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

from mapdream.model.decoding import GREEDY
from mapdream_server.batcher import Batcher, StepJob

LONG_WINDOW_MS = 20_000.0  # a wait would show as a test that never finishes in time
ANSWER_S = 10.0


@dataclass(frozen=True)
class _Loaded:
    """What the batcher reads of a loaded model."""

    model: object = None
    generation: int = 1


class _Step:
    """A fake pipeline step: records each call's sessions; can hold the next call."""

    def __init__(self) -> None:
        self.calls: list[list[str]] = []
        self.hold: threading.Event | None = None

    def __call__(self, model, states, frames, **options):
        if self.hold is not None:
            event, self.hold = self.hold, None
            assert event.wait(30), "the test never released the held step"
        self.calls.append(list(states))
        return [f"result-{s}" for s in states]


def _job(session: str, **fields) -> StepJob:
    return StepJob(
        _Loaded(), session, [], GREEDY, 0, False, lambda r: None, session_id=session, **fields
    )


def _batcher(step: _Step, window_ms: float = LONG_WINDOW_MS) -> Batcher:
    batcher = Batcher(step, batch_window_ms=window_ms, max_batch=8, queue_limit=16)
    batcher.start()
    return batcher


def _serve_together(batcher: Batcher, step: _Step, sessions: str) -> None:
    """End with one batch of all `sessions`: hold the first one's step, queue the others,
    release, and send the first one's next step (the worker waits for it: it was served)."""
    release = threading.Event()
    step.hold = release
    held = batcher.submit(_job(sessions[0]))
    while step.hold is not None:
        threading.Event().wait(0.005)
    futures = [batcher.submit(_job(s)) for s in sessions[1:]]
    release.set()
    held.result(ANSWER_S)
    futures.append(batcher.submit(_job(sessions[0])))
    for future in futures:
        future.result(ANSWER_S)
    assert sorted(step.calls[-1]) == sorted(sessions), step.calls


def test_a_lone_session_does_not_wait_for_the_window():
    step = _Step()
    batcher = _batcher(step)
    try:
        for _ in range(3):  # the window is 20 s: a wait would time the test out
            assert batcher.submit(_job("solo")).result(ANSWER_S) == "result-solo"
    finally:
        batcher.close()
    assert step.calls == [["solo"]] * 3


def test_the_sessions_of_the_last_batch_are_waited_for():
    step = _Step()
    batcher = _batcher(step)
    try:
        _serve_together(batcher, step, "abc")
        first = batcher.submit(_job("a"))
        assert not first.done()  # b and c are expected back: a waits for them
        second, third = batcher.submit(_job("b")), batcher.submit(_job("c"))
        assert [f.result(ANSWER_S) for f in (first, second, third)] == [
            "result-a", "result-b", "result-c",
        ]  # fmt: skip
    finally:
        batcher.close()
    assert step.calls[-1] == ["a", "b", "c"]  # one pipeline call again


def test_a_session_that_does_not_come_back_costs_one_window_at_most():
    step = _Step()
    batcher = _batcher(step, window_ms=300.0)
    try:
        _serve_together(batcher, step, "ab")
        assert batcher.submit(_job("a")).result(ANSWER_S) == "result-a"  # b never comes
        assert batcher.submit(_job("a")).result(ANSWER_S) == "result-a"  # b no longer expected
    finally:
        batcher.close()
    assert step.calls[-2:] == [["a"], ["a"]]


def test_no_window_takes_only_what_is_already_waiting():
    step = _Step()
    batcher = _batcher(step, window_ms=0.0)
    try:
        release = threading.Event()
        step.hold = release
        held = batcher.submit(_job("a"))
        while step.hold is not None:
            threading.Event().wait(0.005)
        waiting = [batcher.submit(_job(s)) for s in "bc"]
        release.set()
        for future in (held, *waiting):
            future.result(ANSWER_S)
        assert batcher.submit(_job("a")).result(ANSWER_S) == "result-a"  # b, c not awaited
    finally:
        batcher.close()
    assert step.calls == [["a"], ["b", "c"], ["a"]]


def test_a_session_that_came_back_late_is_not_waited_for():
    """Robots that take turns (or think between steps) must not cost each other a window."""
    step = _Step()
    batcher = _batcher(step)  # 20 s: a wait for `a` would time the test out
    try:
        assert batcher.submit(_job("a")).result(ANSWER_S) == "result-a"
        late = time.perf_counter() + 60.0  # as if `a` came back a minute after its answer
        assert batcher.submit(_job("a", enqueued_s=late)).result(ANSWER_S) == "result-a"
        assert batcher.submit(_job("b")).result(ANSWER_S) == "result-b"  # `a` not awaited
    finally:
        batcher.close()
    assert step.calls == [["a"], ["a"], ["b"]]
