"""The compact model's modules decoded on ONNX Runtime: what a `--runtime ort` step calls.

`OrtRuntime` keeps one `OrtDecoder` per module and weights: a module whose weights changed
in place (an RFT update, `load_state_dict`) or a new module (a hot swap) gets graphs
exported from its new weights, looked up first by the weights' hash (in memory, then in the
cache folder). `map_generate` and `policy_generate` mirror `MapModule.generate` and
`Policy.generate` for the variants the runtime covers (one map per context, no guidance,
no group of maps); any other call raises ValueError. `pipeline.step` calls them for a model
given an `OrtRuntime` by `mapdream.runtime.select_runtime`, and the eager loop otherwise.
"""

from __future__ import annotations

import weakref
from pathlib import Path

import torch
from torch import nn

from mapdream.model.context import StepContext
from mapdream.model.decoding import GREEDY, Generated, SamplingConfig
from mapdream.model.map_module import MapModule
from mapdream.model.policy import Policy
from mapdream.model.transformer import PrefixKV, Transformer
from mapdream.model.versions import weights_version
from mapdream.runtime.export import DecoderGraphs, export_decoder
from mapdream.runtime.ort_decoder import OrtConfig, OrtDecoder


class OrtRuntime:
    """Decoders on ONNX Runtime for the modules it is asked about, rebuilt on new weights."""

    def __init__(self, config: OrtConfig | None = None, cache_dir: str | Path | None = None):
        self.config = config or OrtConfig()
        self.cache_dir = cache_dir
        self._graphs: dict[str, DecoderGraphs] = {}  # by weights hash
        # per net: (its weights' version sum, the decoder built for it)
        self._decoders: weakref.WeakKeyDictionary[nn.Module, tuple[int, OrtDecoder]] = (
            weakref.WeakKeyDictionary()
        )
        self.exports = 0  # how many graph pairs were exported (a test watches rebuilds)

    def __deepcopy__(self, memo: dict) -> OrtRuntime:
        """A runtime of its own for a copied model (`copy.deepcopy(model)`, RFT's reference
        model): the same settings and the graphs built so far (immutable bytes, shared);
        its decoders are built for the copy's modules when it first decodes."""
        copy = OrtRuntime(self.config, self.cache_dir)
        copy._graphs = self._graphs
        return copy

    def decoder(self, net: Transformer, table: nn.Embedding) -> OrtDecoder:
        """The decoder of `net` with its tied `table`, current with their weights."""
        version = weights_version(net, table)
        entry = self._decoders.get(net)
        if entry is not None and entry[0] == version:
            return entry[1]
        graphs = export_decoder(net, table, self.cache_dir, known=self._graphs)
        if graphs.weights_hash not in self._graphs:
            self._graphs[graphs.weights_hash] = graphs
        self.exports += graphs.exported
        decoder = OrtDecoder(graphs, self.config)
        self._decoders[net] = (version, decoder)
        return decoder


@torch.no_grad()
def map_generate(
    runtime: OrtRuntime,
    module: MapModule,
    ctx: StepContext,
    sampling: SamplingConfig = GREEDY,
    generator: torch.Generator | None = None,
    instruction_kv: PrefixKV | None = None,
    gumbel: torch.Tensor | None = None,
) -> Generated:
    """`module.generate(ctx, sampling, generator, instruction_kv, guidance=0, gumbel)` on
    ONNX Runtime (one map per context)."""
    if module.guidance:
        raise ValueError("map guidance is not covered by the ONNX Runtime decoder")
    prefix, mask = module.prefix(ctx, with_instruction=instruction_kv is None)
    decoder = runtime.decoder(module.net, module.codes)
    return decoder.generate(
        prefix, mask, module.bos, module.n_tokens, sampling, generator, instruction_kv, gumbel
    )


@torch.no_grad()
def policy_generate(
    runtime: OrtRuntime,
    module: Policy,
    ctx: StepContext,
    map_codes: torch.Tensor | None,
    sampling: SamplingConfig = GREEDY,
    generator: torch.Generator | None = None,
    instruction_kv: PrefixKV | None = None,
    logit_bias: torch.Tensor | None = None,
) -> Generated:
    """`module.generate(ctx, map_codes, sampling, generator, instruction_kv,
    logit_bias=logit_bias)` on ONNX Runtime (one map per context, no group)."""
    prefix, mask = module.prefix(ctx, map_codes, with_instruction=instruction_kv is None)
    decoder = runtime.decoder(module.net, module.text)
    return decoder.generate(
        prefix, mask, module.bos, module.n_out, sampling, generator, instruction_kv,
        logit_bias=logit_bias,
    )  # fmt: skip
