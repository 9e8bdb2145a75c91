"""`mapdream-bench model` in a clone without the R2R-CE reference (no ../shared)."""

from __future__ import annotations

import io

import pytest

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


# --- the duration, said up front (issue 40) ----------------------------------------------------


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_the_estimate_scales_with_steps_and_the_baseline():
    from mapdream_bench.model_bench import REFERENCE_PHASE_S, estimate_s

    default = estimate_s(30, baseline=False)
    assert default == pytest.approx(sum(REFERENCE_PHASE_S.values()))
    assert 3 * 60 <= default <= 6 * 60  # "about 4.5 minutes", as --help says
    assert estimate_s(5, False) < default < estimate_s(100, False)
    assert estimate_s(30, True) > default
    assert estimate_s(30, False, scale=2.0) == pytest.approx(2 * default)


def test_progress_says_the_estimate_first_then_each_phase_and_the_time_left():
    from mapdream_bench.model_bench import REFERENCE_PHASE_S, Progress

    out, clock = io.StringIO(), FakeClock()
    progress = Progress(30, baseline=False, out=out, clock=clock)
    progress.start()
    for name in REFERENCE_PHASE_S:
        progress.phase(name)
        clock.now += 2 * REFERENCE_PHASE_S[name]  # a machine half as fast as the reference
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("mapdream-bench model: 8 phases, about 4.5 min on a 2-core CPU")
    assert lines[1] == "[1/8] batch 1 (0 s elapsed)"  # no time left yet: nothing timed
    assert lines[2].startswith("[2/8] batch 8 (66 s elapsed, about ")
    # rescaled from this machine's first phase: twice the reference, 2 x 269 s in all
    left = 2 * sum(REFERENCE_PHASE_S.values()) - 66
    assert lines[2].endswith(f"about {left / 60:.1f} min left)")
    assert len(lines) == 9 and lines[-1].startswith("[8/8] d256 x 4 map module")


def test_the_help_says_how_long_the_model_bench_takes(capsys):
    from mapdream_bench.cli import main

    with pytest.raises(SystemExit):
        main(["model", "--help"])
    assert "4.5 minutes" in " ".join(capsys.readouterr().out.split())


# --- the runtimes block (issue 42) -------------------------------------------------------------


def test_the_runtimes_block_times_both_runtimes_side_by_side(tiny_model):
    from mapdream.runtime import runtime_of
    from mapdream_bench.runtime_compare import compare_runtimes

    block, setup = compare_runtimes(
        tiny_model, ("torch", "ort"), threads=1, rounds={1: 2, 2: 2},
        flops_per_step=10**6, matmul_gflops=10.0,
    )  # fmt: skip
    assert set(block) == {"torch", "ort"} and setup["skipped"] == {}
    assert setup["timed_steps"] == {"1": 2, "2": 2} and setup["threads"] == 1
    for figures in block.values():
        for b in (1, 2):
            ms = figures[f"p50_ms_batch{b}"]
            assert ms > 0 and figures[f"steps_per_s_batch{b}"] == pytest.approx(b * 1e3 / ms, 1e-3)
            assert figures[f"share_of_matmul_peak_batch{b}"] > 0
            assert set(figures[f"stages_p50_ms_batch{b}"]) >= {"map_ms", "policy_ms", "total_ms"}
        assert figures["same_outputs_as_torch"]  # greedy: the same tokens on either runtime
    ratio = block["ort"]["vs_torch"]["p50_ms_batch1"]
    assert ratio == round(block["ort"]["p50_ms_batch1"] / block["torch"]["p50_ms_batch1"], 3)
    assert runtime_of(tiny_model) is None  # the model's own runtime is back


def test_a_runtime_without_its_extra_is_skipped_and_said(monkeypatch):
    import sys

    from mapdream_bench.runtime_compare import available

    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    for name in ("mapdream.runtime.modules", "mapdream.runtime.ort_step"):
        monkeypatch.delitem(sys.modules, name, raising=False)
    ok, skipped = available(("torch", "ort"))
    assert ok == ["torch"] and "mapdream[runtime]" in skipped["ort"]


def test_the_runtime_options_of_the_model_bench(capsys):
    from mapdream_bench.cli import _runtime_list, main
    from mapdream_bench.model_bench import RUNTIMES_PHASE, Progress

    assert _runtime_list("none") == () and _runtime_list("ort, torch") == ("ort", "torch")
    with pytest.raises(SystemExit) as exit_:
        main(["model", "--runtimes", "torch,onnx"])
    assert exit_.value.code == 2 and "onnx" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["model", "--runtime", "onnx"])
    out = io.StringIO()
    Progress(30, baseline=False, out=out, runtimes=True).start()
    assert out.getvalue().startswith("mapdream-bench model: 9 phases")
    assert Progress(30, False, out=out, runtimes=True).names[-1] == RUNTIMES_PHASE
