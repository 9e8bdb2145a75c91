"""`mapdream-client --sim` progress: one line per finished episode, a bar on a terminal."""

from __future__ import annotations

import io

from mapdream_client.progress import EpisodeProgress, episode_line


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


RECORD = {"episode_id": "17", "sr": 1.0, "spl": 0.8, "ne": 1.234, "steps": 84}


def test_each_finished_episode_is_one_line_with_id_steps_success_distance_and_time():
    out, clock = io.StringIO(), FakeClock()
    progress = EpisodeProgress(2, 500, out=out, clock=clock)
    progress.start("17")
    progress.advance(84)
    clock.now += 12.34
    progress.finish(RECORD)
    progress.start("18")
    clock.now += 3.0
    progress.finish(RECORD | {"episode_id": "18", "sr": 0.0, "ne": 4.0, "steps": 500})
    assert out.getvalue().splitlines() == [
        "episode 1/2 (id 17): 84 steps, success, 1.23 m to goal, 12.3 s",
        "episode 2/2 (id 18): 500 steps, failure, 4.00 m to goal, 3.0 s",
    ]
    assert progress.lines == out.getvalue().splitlines()


def test_no_bar_unless_the_stream_is_a_terminal():
    assert not EpisodeProgress(1, 10, out=io.StringIO()).bar
    assert EpisodeProgress(1, 10, out=Terminal()).bar
    closed = io.StringIO()
    closed.close()
    assert not EpisodeProgress(1, 10, out=closed).bar  # isatty raises on a closed stream


def test_on_a_terminal_a_bar_counts_the_episodes_actions_and_goes_at_its_end():
    out = Terminal()
    progress = EpisodeProgress(1, 50, out=out, clock=FakeClock())
    progress.start("7")
    for _ in range(20):
        progress.advance()
    assert progress._bar.n == 20 and progress._bar.total == 50
    progress.finish(RECORD | {"episode_id": "7", "steps": 20})
    text = out.getvalue()
    assert "episode 1/1 (7)" in text  # the bar's label
    assert text.rstrip().endswith("episode 1/1 (id 7): 20 steps, success, 1.23 m to goal, 0.0 s")
    assert progress._bar is None


def test_the_line_rounds_as_the_records_do():
    line = episode_line(3, 5, RECORD | {"ne": 0.005, "sr": 0.0}, 61.25)
    assert line == "episode 3/5 (id 17): 84 steps, failure, 0.01 m to goal, 61.2 s"
