"""Progress of a simulator run (`mapdream-client --sim`): one line per finished episode.

Each line (on stderr, so stdout keeps only the JSON records) says the episode's number and
id, its actions, success, the distance left to the goal and the time it took; on a terminal
a bar over the episode's actions (out of its budget) shows the episode under way.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import Any, TextIO


class EpisodeProgress:
    """Reports the episodes of a run as they start, step and finish.

    Args:
        episodes: how many episodes the run has.
        max_steps: each episode's action budget (the bar's total).
        out: where the lines (and the bar) go; default stderr.
        bar: draw a bar over each episode's actions; None: when `out` is a terminal.
        clock: seconds, monotonic (tests pass a fake one).
    """

    def __init__(
        self,
        episodes: int,
        max_steps: int,
        out: TextIO | None = None,
        bar: bool | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.episodes, self.max_steps = episodes, max_steps
        self.out = out if out is not None else sys.stderr
        self.bar = _isatty(self.out) if bar is None else bar
        self.clock = clock
        self.lines: list[str] = []
        self._number = 0
        self._t0 = 0.0
        self._bar: Any = None

    def start(self, episode_id: str) -> None:
        """An episode begins (its bar appears)."""
        self._number += 1
        self._t0 = self.clock()
        if self.bar:
            from tqdm import tqdm

            self._bar = tqdm(
                total=self.max_steps,
                desc=f"episode {self._number}/{self.episodes} ({episode_id})",
                unit="step",
                file=self.out,
                leave=False,
                dynamic_ncols=True,
            )

    def advance(self, actions: int = 1) -> None:
        """The episode executed `actions` more actions."""
        if self._bar is not None:
            self._bar.update(actions)

    def finish(self, record: dict[str, Any]) -> str:
        """The episode ended with this record (`build_record`'s): print its line."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        line = episode_line(self._number, self.episodes, record, self.clock() - self._t0)
        self.lines.append(line)
        print(line, file=self.out, flush=True)
        return line


def episode_line(number: int, total: int, record: dict[str, Any], seconds: float) -> str:
    """`episode 2/5 (id 17): 84 steps, success, 1.20 m to goal, 12.3 s`."""
    outcome = "success" if record["sr"] >= 1.0 else "failure"
    return (
        f"episode {number}/{total} (id {record['episode_id']}): {record['steps']} steps, "
        f"{outcome}, {record['ne']:.2f} m to goal, {seconds:.1f} s"
    )


def _isatty(stream: TextIO) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):  # no isatty, or closed
        return False
