"""Idempotent retries: a resend of a session's latest step gets that step's answer again.

A client that timed out (or lost its connection) cannot know whether its step ran; it sends
the same request again. The server answers what the step committed, or waits for the step
still in flight, instead of 409 `sequence_out_of_order` or 429 `session_busy`.
"""

from __future__ import annotations

import threading
import time

from tests.server.conftest import INSTRUCTION, CountingStep, frames, json_step


def test_a_resent_step_gets_its_committed_answer_without_running_again(serve):
    counting = CountingStep()
    client, _ = serve(step_fn=counting)
    first = json_step(client, "s", frames(1, 0), 0, INSTRUCTION, return_bev=True)
    again = json_step(client, "s", frames(1, 0), 0, INSTRUCTION, return_bev=True)
    assert first.status_code == again.status_code == 200, again.text
    step = json_step(client, "s", frames(1, 1), 1, return_bev=True)
    resent = json_step(client, "s", frames(1, 1), 1, return_bev=True)
    assert resent.status_code == 200, resent.text
    keys = ("actions", "valid", "bev_png", "model_version", "step_index", "last_sequence")
    for a, b in ((first, again), (step, resent)):
        assert {k: a.json()[k] for k in keys} == {k: b.json()[k] for k in keys}
    assert len(counting.batch_sizes) == 2  # the resends ran no model step
    info = client.get("/v1/sessions/s").json()
    assert (info["step_count"], info["last_sequence"], info["frames_seen"]) == (2, 1, 2)
    assert "mapdream_step_replays_total 2.0" in client.get("/metrics").text


def test_only_the_latest_step_with_the_same_frames_is_replayed(serve):
    client, _ = serve()
    json_step(client, "s", frames(1, 0), 0, INSTRUCTION)
    json_step(client, "s", frames(1, 1), 1)
    older = json_step(client, "s", frames(1, 0), 0, INSTRUCTION)  # no longer the latest
    assert older.status_code == 409 and older.json()["code"] == "sequence_out_of_order"
    other_image = json_step(client, "s", frames(1, 5), 1)  # same number, another frame
    assert other_image.status_code == 409 and other_image.json()["code"] == "sequence_out_of_order"
    stale = json_step(client, "s", frames(1, 0), 0)  # an older frame, no reset
    assert stale.status_code == 409


def test_a_resend_after_a_timeout_waits_for_the_step_in_flight(serve):
    held = threading.Event()
    counting = CountingStep()
    client, _ = serve(step_fn=counting, request_timeout_s=2.0)
    assert json_step(client, "s", frames(1, 0), 0, INSTRUCTION).status_code == 200
    counting.hold = held
    try:
        timed_out = json_step(client, "s", frames(1, 1), 1)
        assert timed_out.status_code == 503 and timed_out.json()["code"] == "timeout"
        answers = []
        resend = threading.Thread(
            target=lambda: answers.append(json_step(client, "s", frames(1, 1), 1))
        )
        resend.start()
        time.sleep(0.2)  # the resend is waiting on the held step (not refused 429)
        assert not answers
    finally:
        held.set()
    resend.join(30)
    (answer,) = answers
    assert answer.status_code == 200, answer.text
    assert (answer.json()["step_index"], answer.json()["last_sequence"]) == (1, 1)
    assert len(counting.batch_sizes) == 2
    assert json_step(client, "s", frames(1, 2), 2).json()["step_index"] == 2
