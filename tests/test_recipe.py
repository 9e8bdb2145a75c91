"""`scripts/recipe.sh`, the shipped model's recipe from nothing, runs end to end on tiny
settings (SMOKE=1: every stage's own command, with --smoke or small steps), and a rerun
skips every finished stage (the recipe resumes)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
STAGES = 20


def _recipe(root: Path) -> subprocess.CompletedProcess:
    env = os.environ | {"SMOKE": "1", "ROOT": str(root), "T": f"{sys.prefix}/bin/mapdream-trainer"}
    return subprocess.run(
        ["bash", "scripts/recipe.sh"], cwd=REPO, env=env, capture_output=True, text=True,
        timeout=1800,
    )  # fmt: skip


def test_the_recipe_runs_from_nothing_to_an_evaluated_model_and_resumes(tmp_path):
    root = tmp_path / "recipe"
    first = _recipe(root)
    assert first.returncode == 0, first.stdout[-4000:] + first.stderr[-4000:]
    stages = [line for line in first.stdout.splitlines() if line.startswith("[recipe ")]
    assert len(stages) == STAGES and stages[-1].startswith(f"[recipe {STAGES}/{STAGES}")
    shipped_kind = json.loads((root / "rft" / "checkpoint" / "config.json").read_text())
    assert shipped_kind["stop_gate"] and shipped_kind["stop_gate_room_types"] >= 2  # gated
    manifest = json.loads((root / "rft" / "checkpoint" / "manifest.json").read_text())
    assert "+rft-" in manifest["model_version"]  # RFT of the room-gated model
    summary = json.loads(next((root / "eval").glob("*/summary.json")).read_text())
    assert summary["episodes"] == 1
    again = _recipe(root)
    assert again.returncode == 0, again.stderr[-4000:]
    assert again.stdout.count("done already") == STAGES  # nothing is trained twice
