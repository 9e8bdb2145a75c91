"""The shipped checkpoint's modules on ONNX Runtime: the eager loop's greedy tokens on a
fixed set of step contexts, and sampled log-probs within 1e-4 of teacher-forced ones."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from mapdream.model.decoding import SamplingConfig
from mapdream.model.mapdream_model import MapDreamModel
from mapdream.pipeline import stop_gate_bias
from mapdream.runtime.modules import OrtRuntime
from tests.runtime.conftest import contexts

CHECKPOINT = Path(__file__).resolve().parents[2] / "mapdream" / "checkpoints" / "default"


@pytest.fixture(scope="module")
def shipped():
    model = MapDreamModel.load(CHECKPOINT).eval()
    ctxs = [contexts(model, steps, seed=seed, frame_px=128) for steps, seed in [(1, 0), (4, 1)]]
    return model, ctxs, OrtRuntime()


def test_shipped_map_and_policy_greedy_match_eager(shipped):
    model, ctxs, runtime = shipped
    mm, pol = model.map_module, model.policy
    for ctx in ctxs:
        kv = mm.instruction_kv(ctx.instr_ids, ctx.instr_mask)
        with torch.inference_mode():
            eager = mm.generate(ctx, instruction_kv=kv)
            ours = mm.generate(ctx, instruction_kv=kv, decode_step=runtime.decode_step(mm.net))
        assert torch.equal(ours.tokens, eager.tokens)
        torch.testing.assert_close(ours.logprobs, eager.logprobs, atol=1e-4, rtol=0)
        with torch.inference_mode():
            codes = model.bev_tokenizer.embed_codes(eager.tokens)
            reach = torch.sigmoid(model.stop_gate(ctx, None))
            bias = stop_gate_bias(model, reach)
            kv = pol.instruction_kv(ctx.instr_ids, ctx.instr_mask)
            eager_actions = pol.generate(ctx, codes, instruction_kv=kv, logit_bias=bias)
            ours_actions = pol.generate(
                ctx, codes, instruction_kv=kv, logit_bias=bias,
                decode_step=runtime.decode_step(pol.net),
            )  # fmt: skip
        assert torch.equal(ours_actions.tokens, eager_actions.tokens)


def test_shipped_map_sampled_logprobs_match_teacher_forced(shipped):
    model, ctxs, runtime = shipped
    mm = model.map_module
    sampling = SamplingConfig(greedy=False, temperature=model.config.map_temperature)
    for i, ctx in enumerate(ctxs):
        with torch.inference_mode():
            ours = mm.generate(
                ctx, sampling, torch.Generator().manual_seed(i),
                decode_step=runtime.decode_step(mm.net),
            )  # fmt: skip
        with torch.no_grad():
            forced = mm.logprobs(ctx, ours.tokens, sampling.temperature)
        assert (ours.logprobs - forced).abs().max().item() < 1e-4
