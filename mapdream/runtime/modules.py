"""The compact model's decode steps on ONNX Runtime: what a `--runtime ort` step calls.

`OrtRuntime.decode_step(net)` gives the `OrtDecodeStep` of a transformer's current weights:
a net whose weights changed in place (an RFT update, `load_state_dict`) or a new net (a hot
swap) gets a graph built from its new weights, looked up first by the weights' hash, so
that weights seen before (a rollback) reuse theirs. `pipeline.step` passes it to the map
module's and the policy's `generate` for a model given an `OrtRuntime` by
`mapdream.runtime.select_runtime`; everything else of the step is eager torch.
"""

from __future__ import annotations

import weakref
from collections import OrderedDict

from torch import nn

from mapdream.model.transformer import Transformer
from mapdream.model.versions import weights_version
from mapdream.runtime.ort_step import OrtConfig, OrtDecodeStep
from mapdream.runtime.step_graph import build_step_graph, weights_hash

# graphs kept by weights hash: the live weights, the one before (a rollback) and a few more;
# RFT makes new weights every update, and each graph holds a copy of them (5 MB here)
KEEP_GRAPHS = 4


class OrtRuntime:
    """Decode steps on ONNX Runtime for the nets it is asked about, rebuilt on new weights."""

    def __init__(self, config: OrtConfig | None = None) -> None:
        self.config = config or OrtConfig()
        self._graphs: OrderedDict[str, bytes] = OrderedDict()  # by weights hash, newest last
        # per net: (its weights' version sum, the step built for it)
        self._steps: weakref.WeakKeyDictionary[nn.Module, tuple[int, OrtDecodeStep]] = (
            weakref.WeakKeyDictionary()
        )
        self.exports = 0  # how many graphs were built (a test watches rebuilds)

    def __deepcopy__(self, memo: dict) -> OrtRuntime:
        """A runtime of its own for a copied model (`copy.deepcopy(model)`, RFT's reference
        model): the same settings and the graphs built so far (immutable bytes, shared);
        its steps are built for the copy's nets when it first decodes."""
        copy = OrtRuntime(self.config)
        copy._graphs = self._graphs
        return copy

    def decode_step(self, net: Transformer) -> OrtDecodeStep:
        """The decode step of `net`, current with its weights."""
        version = weights_version(net)
        entry = self._steps.get(net)
        if entry is not None and entry[0] == version:
            return entry[1]
        key = weights_hash(net)
        graph = self._graphs.get(key)
        if graph is None:
            graph = build_step_graph(net)
            self.exports += 1
        self._graphs[key] = graph
        self._graphs.move_to_end(key)
        while len(self._graphs) > KEEP_GRAPHS:
            self._graphs.popitem(last=False)
        step = OrtDecodeStep(graph, net.cfg, key, self.config)
        self._steps[net] = (version, step)
        return step
