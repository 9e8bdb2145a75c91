"""`mapdream-bench model` in a clone without the R2R-CE reference (no ../shared)."""

from __future__ import annotations

from mapdream.sim.r2r_format import REFERENCE_DIR_ENV
from mapdream_bench.model_bench import _bench_tokenizer


def test_the_bench_tokenizer_does_without_the_reference(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv(REFERENCE_DIR_ENV, str(tmp_path / "no-reference"))
    _bench_tokenizer.cache_clear()
    tokenizer = _bench_tokenizer()
    assert tokenizer.vocab_size > 0 and _bench_tokenizer() is tokenizer
    _bench_tokenizer.cache_clear()  # later tests may have the reference
    (note,) = capsys.readouterr().err.strip().splitlines()
    assert note.startswith("note:") and REFERENCE_DIR_ENV in note


def test_compare_latency_times_both_models_in_alternating_rounds(tokenizer):
    from mapdream.model.mapdream_model import build_model
    from mapdream_bench.model_bench import compare_latency
    from tests.tiny_models import tiny_config

    fast = build_model(tiny_config(tokenizer.vocab_size), tokenizer, 0).eval()
    slow = build_model(tiny_config(tokenizer.vocab_size, history_frames=8), tokenizer, 1).eval()
    slow.version = "baseline"
    out = compare_latency(fast, slow, steps=5, rounds=2)
    assert out["baseline_version"] == "baseline"
    assert len(out["rounds_p50_ms"]) == len(out["baseline_rounds_p50_ms"]) == 2
    assert out["ratio"] == round(out["p50_ms_batch1"] / out["baseline_p50_ms_batch1"], 3)
    assert all(ms > 0 for ms in out["rounds_p50_ms"] + out["baseline_rounds_p50_ms"])
