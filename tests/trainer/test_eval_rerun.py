"""`mapdream-trainer eval --rerun-save DIR`: one rerun recording per episode (issue 43).

Read back with rerun's `RrdReader`: each file holds its episode's decisions (frames, BEVs,
chunks), every executed action and the path, and recording does not change a decision.
"""

from __future__ import annotations

import sys

import pytest

from mapdream.model.mapdream_model import build_model
from mapdream.sim.metrics import read_records
from mapdream_trainer.cli import main
from mapdream_trainer.evaluate import EvalConfig, evaluate
from tests.tiny_models import tiny_config

rerun = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

MAX_STEPS = 30


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, tokenizer):
    """A saved tiny model (frames at 32 px)."""
    model = build_model(tiny_config(tokenizer.vocab_size), tokenizer, seed=0).eval()
    return model.save(tmp_path_factory.mktemp("ckpt") / "checkpoint", version="tiny-test")


def _rows(path) -> dict[str, int]:
    """Entity path -> rows, over all chunks of the file's recording."""
    rows: dict[str, int] = {}
    for chunk in RrdReader(path).store().stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows


def _last_path_length(path, entity: str) -> int:
    """Points of the newest logged path."""
    strips = []
    for chunk in RrdReader(path).store().stream():
        if chunk.entity_path == entity:
            batch = chunk.to_record_batch()
            step = batch.column("step").to_pylist()
            column = batch.column("LineStrips2D:strips").to_pylist()
            strips.extend(zip(step, column, strict=True))
    return len(max(strips, key=lambda s: s[0])[1][0])


def test_batched_model_eval_writes_one_recording_per_episode(data_dir, checkpoint, tmp_path):
    common = {"episodes": 2, "data_dir": data_dir, "max_steps": MAX_STEPS, "batch": 2,
              "checkpoint": checkpoint}  # fmt: skip
    plain = evaluate(EvalConfig(out=tmp_path / "plain", **common), progress=False)
    rrd_dir = tmp_path / "rrd"
    cfg = EvalConfig(out=tmp_path / "rec", rerun_save=rrd_dir, **common)
    summary = evaluate(cfg, progress=False)
    records = read_records(tmp_path / "rec" / "episodes.jsonl")
    assert records == read_records(tmp_path / "plain" / "episodes.jsonl")  # same decisions
    assert summary["decisions"] == plain["decisions"]
    assert sorted(p.name for p in rrd_dir.iterdir()) == ["episode_1.rrd", "episode_2.rrd"]
    decisions = 0
    for record in records:
        path = rrd_dir / f"episode_{record['episode_id']}.rrd"
        (entry,) = RrdReader(path).recordings()
        assert entry.application_id == "mapdream-eval"
        rows = _rows(path)
        root = f"/episode/{record['episode_id']}"
        n = rows[f"{root}/camera"]
        for panel in ("bev/generated", "bev/gt", "actions", "latency_ms/pipeline"):
            assert rows[f"{root}/{panel}"] == n, panel
        assert rows[f"{root}/map/path"] == n + 1  # and the final path
        assert rows[f"{root}/action"] == record["steps"] + 1  # + its static series style
        assert _last_path_length(path, f"{root}/map/path") == len(record["positions"])
        for fixed in ("instruction", "map/floor", "map/reference", "map/goal"):
            assert rows[f"{root}/{fixed}"] == 1, fixed
        decisions += n
    assert decisions == summary["decisions"]


def test_the_cli_with_workers_writes_a_file_per_episode(data_dir, tmp_path):
    rrd_dir = tmp_path / "rrd"
    argv = [
        "eval",
        "--agent",
        "expert",
        "--episodes",
        "2",
        "--workers",
        "2",
        "--data-dir",
        str(data_dir),
        "--out",
        str(tmp_path / "out"),
        "--rerun-save",
        str(rrd_dir),
    ]
    assert main(argv) == 0
    records = read_records(tmp_path / "out" / "episodes.jsonl")
    for record in records:  # written by the worker that ran it; no frames (rgb off), no BEVs
        rows = _rows(rrd_dir / f"episode_{record['episode_id']}.rrd")
        root = f"/episode/{record['episode_id']}"
        assert rows[f"{root}/actions"] == record["steps"]  # the expert: one action a decision
        assert f"{root}/camera" not in rows and f"{root}/bev/generated" not in rows
    assert len(list(rrd_dir.iterdir())) == len(records) == 2


def test_a_missing_extra_stops_eval_before_any_episode(data_dir, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "rerun", None)
    argv = ["eval", "--agent", "random", "--episodes", "1", "--data-dir", str(data_dir),
            "--out", str(tmp_path / "out"), "--rerun-save", str(tmp_path / "rrd")]  # fmt: skip
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert "pip install 'mapdream-client[rerun]'" in str(exc.value)
    assert not (tmp_path / "out").exists() and not (tmp_path / "rrd").exists()


def test_eval_help_lists_at_most_seventeen_options(capsys):
    with pytest.raises(SystemExit):
        main(["eval", "--help"])
    options = [line for line in capsys.readouterr().out.splitlines() if line.startswith("  -")]
    assert any("--rerun-save" in line for line in options)
    assert len(options) <= 18  # 17 options (the 17th: --runtime, issue 42) and --help
