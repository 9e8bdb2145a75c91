"""`mapdream-bench profile`: operators per step by kind, on a tiny checkpoint."""

from __future__ import annotations

import json

import pytest

from mapdream.model.mapdream_model import build_model
from mapdream_bench.cli import main
from mapdream_bench.profile_bench import KINDS, kind_of
from tests.tiny_models import tiny_config


@pytest.mark.parametrize(
    ("op", "kind"),
    [("aten::addmm", "matmul"), ("aten::_scaled_dot_product_flash_attention_for_cpu",
     "attention"), ("aten::native_layer_norm", "norm"), ("aten::gelu", "activation"),
     ("aten::copy_", "memory"), ("aten::t", "memory"), ("aten::log_softmax", "softmax_choice"),
     ("aten::mkldnn_convolution", "convolution"), ("aten::add", "other")],
)  # fmt: skip
def test_operators_are_grouped_by_kind(op, kind):
    assert kind_of(op) == kind


def test_the_profile_reports_every_batch_with_shares_that_add_up(tokenizer, tmp_path, capsys):
    model = build_model(tiny_config(tokenizer.vocab_size), tokenizer, seed=0).eval()
    path = model.save(tmp_path / "tiny", "tiny", "test")
    argv = ["profile", "--checkpoint", str(path), "--batches", "1,2", "--steps", "3", "--json"]
    assert main([*argv, "--threads", "1"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["model_version"] == "tiny" and out["dispatch_us_per_op"] > 0
    for batch in ("1", "2"):
        figures = out["batches"][batch]
        assert 0 < figures["ops_per_step"] <= figures["ops_per_step_nested"]
        assert set(figures["kinds"]) <= set(KINDS) | {"other"}
        assert sum(k["share"] for k in figures["kinds"].values()) == pytest.approx(1, abs=0.01)
        assert figures["p50_ms"] > 0 and figures["dispatch_share_of_p50"] > 0


def test_bad_batches_are_a_usage_error(capsys):
    with pytest.raises(SystemExit) as err:
        main(["profile", "--batches", "1,x"])
    assert err.value.code == 2 and "--batches" in capsys.readouterr().err
