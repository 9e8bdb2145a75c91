"""`mapdream-bench profile`'s regions: where a step's time goes, per transformer and part.

(In tests/model: the regions are the model's transformers, encoder and decoder; the
bench's other figures are tested in tests/bench/test_profile_bench.py.)
"""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from mapdream.model.mapdream_model import build_model
from mapdream.pipeline import new_session, step
from mapdream_bench.profile_bench import region_figures, timed_regions
from tests.tiny_models import tiny_config


def _gated(tokenizer):
    return build_model(tiny_config(tokenizer.vocab_size, stop_gate=True), tokenizer, seed=0).eval()


def test_every_region_of_a_gated_step_is_timed_with_its_flops(tokenizer):
    model = _gated(tokenizer)
    out = region_figures(model, batch=2, steps=3, p50_ms=1e6)
    regions = out["regions"]
    want = {"map.prefix", "map.tokens", "policy.prefix", "policy.tokens", "gate.prefix"}
    assert want | {"frame_encoder", "bev_decoder"} == set(regions)
    for label, figures in regions.items():
        assert figures["ms"] > 0 and figures["mflop"] > 0, label
    assert out["rest_ms"] < 1e6


def test_the_regions_count_the_step_flops_and_leave_the_model_as_it_was(tokenizer):
    model = _gated(tokenizer)
    rng = np.random.default_rng(0)
    session = new_session(model, "go to the kitchen")
    frames = [[rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)]]
    step(model, [session], frames)
    counter = FlopCounterMode(display=False)
    with counter, timed_regions(model, counter) as totals:
        step(model, [session], frames)
    counted = sum(flops for _, flops in totals.values())
    assert 0.9 * counter.get_total_flops() <= counted <= counter.get_total_flops()
    for module in (model.map_module.net, model.frame_encoder, model.bev_tokenizer.decoder):
        assert "forward" not in vars(module)  # the wrappers are gone
    with torch.inference_mode():
        x = torch.zeros(1, 2, model.config.map_module.d_model)
        assert model.map_module.net(x, torch.ones(1, 2, dtype=torch.bool)).shape == x.shape
