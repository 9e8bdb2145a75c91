"""An evaluation's finished episodes on disk as they finish, so that a run cut off resumes.

`OUT/progress.jsonl` opens with the run's identity (what decides its records: the split,
the episodes, the agent, the checkpoint's manifest and every knob of the step) and holds one
line per finished episode. `evaluate` writes `episodes.jsonl` and `summary.json` once every
episode is in, then removes the file. Workers and batch size are not part of the identity:
they change how fast the episodes run, not their records.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

PROGRESS_FILE = "progress.jsonl"


def checkpoint_digest(path: Path) -> str | None:
    """The sha256 of a checkpoint's manifest (it lists every file's sha256); None without one."""
    manifest = Path(path) / "manifest.json"
    return hashlib.sha256(manifest.read_bytes()).hexdigest() if manifest.is_file() else None


def _line(index: int, result: dict) -> str:
    """One finished episode's line of the progress file."""
    return json.dumps({"index": index, "result": result}, allow_nan=False) + "\n"


class EvalProgress:
    """The episodes an evaluation has finished, read back on a rerun with the same identity."""

    def __init__(self, out: Path, identity: dict[str, Any], fresh: bool = False) -> None:
        self.path = Path(out) / PROGRESS_FILE
        self.identity = json.loads(json.dumps(identity))  # as it reads back from disk
        self.done: dict[int, dict] = {}
        if self.path.is_file() and not fresh:
            self.done = self._read()
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.path.write_text(json.dumps({"identity": self.identity}) + "\n")

    def _read(self) -> dict[int, dict]:
        lines = self.path.read_text(encoding="utf-8").splitlines()
        try:
            header = json.loads(lines[0])["identity"]
        except (IndexError, KeyError, TypeError, json.JSONDecodeError):
            raise ValueError(
                f"{self.path} is not an evaluation's progress file: pass --fresh to start over"
            ) from None
        if header != self.identity:
            differ = sorted(k for k in header.keys() | self.identity.keys()
                            if header.get(k) != self.identity.get(k))  # fmt: skip
            raise ValueError(
                f"{self.path} holds a cut-off evaluation of another run (it differs in "
                f"{', '.join(differ)}): pass --fresh to discard it, or another --out"
            )
        done = {}
        for line in lines[1:]:
            try:
                entry = json.loads(line)
                done[int(entry["index"])] = entry["result"]
            except (KeyError, TypeError, ValueError):
                break  # a line cut off mid-write: that episode runs again
        with self.path.open("w", encoding="utf-8") as f:  # without the cut-off line, if any
            f.write(lines[0] + "\n")
            f.writelines(_line(index, result) for index, result in done.items())
        return done

    def add(self, index: int, result: dict) -> None:
        """Record one finished episode (flushed at once: a kill loses at most this line)."""
        with self.path.open("a", encoding="utf-8") as f:
            f.write(_line(index, result))
        self.done[index] = result

    def finish(self) -> None:
        """Every episode is in the results: the progress file has served its purpose."""
        self.path.unlink(missing_ok=True)
