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
