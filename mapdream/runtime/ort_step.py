"""`Transformer.decode_step` on ONNX Runtime: one generated token per row, the cache in place.

The eager loop (`mapdream.model.decoding.generate`) stays the one loop: its prefix forward
runs on torch at torch's threads (matmul-bound, where ONNX Runtime was no faster), and
only each generated token's step (dispatch- and memory-bound, 36 a map) calls this
instead of `net.decode_step`. The graph reads the KVCache's own memory (IO binding over
the torch tensors: no copy of the cache) and returns the token's keys and values, which
are written into the cache here, as the eager step writes them.
"""

from __future__ import annotations

import threading
import weakref
from dataclasses import dataclass

import numpy as np
import onnxruntime as ort
import torch

from mapdream.model.transformer import KVCache, TransformerConfig


@dataclass(frozen=True)
class OrtConfig:
    """How ONNX Runtime runs the decode step."""

    # one intra-op thread: a decode step is a few hundred microseconds of small products,
    # where a second thread only adds barriers (docs/runtime.md)
    threads: int = 1
    # ORT's idle intra-op threads spin by default, which steals the cores torch needs beside
    # it; off costs nothing at one thread (there is no pool to spin)
    spinning: bool = False
    optimization: str = "all"  # "basic", "extended" or "all" graph optimizations

    def __post_init__(self) -> None:
        if self.threads < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads}")
        if self.optimization not in _LEVELS:
            raise ValueError(
                f"optimization must be one of {sorted(_LEVELS)}, got {self.optimization!r}"
            )


_LEVELS = {
    "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
    "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
    "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
}


def _session(model: bytes, config: OrtConfig) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = config.threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = _LEVELS[config.optimization]
    so.add_session_config_entry("session.intra_op.allow_spinning", "1" if config.spinning else "0")
    so.log_severity_level = 3  # warnings about unused initializers etc. are not ours to act on
    # MatMulScaleFusion would fold the graph's q scaling back into FusedMatMul's alpha,
    # which runs MLAS's slow path: 2x the score product's time at batch 8 and 16
    return ort.InferenceSession(
        model, so, providers=["CPUExecutionProvider"], disabled_optimizers=["MatMulScaleFusion"]
    )


def _bind(binding: ort.IOBinding, name: str, t: torch.Tensor, output: bool = False) -> None:
    dtype = {torch.float32: np.float32, torch.int64: np.int64, torch.bool: np.bool_}[t.dtype]
    bind = binding.bind_output if output else binding.bind_input
    bind(name, "cpu", 0, dtype, list(t.shape), t.data_ptr())


class _Bound:
    """One cache's binding: its layers' memory as inputs, small buffers for the rest."""

    def __init__(self, session: ort.InferenceSession, cache: KVCache) -> None:
        n, b, heads, _, dh = cache.k.shape
        self.cache = weakref.ref(cache)
        self.pointers = (cache.k.data_ptr(), cache.v.data_ptr(), cache.key_mask.data_ptr())
        self.binding = session.io_binding()
        self.x = torch.empty(b, heads * dh)
        self.start = torch.zeros((), dtype=torch.int64)
        self.hidden = torch.empty(b, heads * dh)
        self.new_k = torch.empty(n, b, heads, 1, dh)
        self.new_v = torch.empty(n, b, heads, 1, dh)
        _bind(self.binding, "x", self.x)
        _bind(self.binding, "start", self.start)
        _bind(self.binding, "cache_mask", cache.key_mask)
        for i in range(n):
            _bind(self.binding, f"cache_k{i}", cache.k[i])
            _bind(self.binding, f"cache_v{i}", cache.v[i])
        for name, t in (("hidden", self.hidden), ("new_k", self.new_k), ("new_v", self.new_v)):
            _bind(self.binding, name, t, output=True)

    def fits(self, cache: KVCache) -> bool:
        pointers = (cache.k.data_ptr(), cache.v.data_ptr(), cache.key_mask.data_ptr())
        return self.cache() is cache and self.pointers == pointers


def _check_cache(cache: KVCache) -> None:
    tensors = (cache.k, cache.v, cache.key_mask)
    if any(t.device.type != "cpu" for t in tensors) or {cache.k.dtype, cache.v.dtype} != {
        torch.float32
    }:
        raise ValueError("the ONNX Runtime decode step runs on CPU float32 tensors")
    if not (cache.k.is_contiguous() and cache.v.is_contiguous()):
        raise ValueError("the ONNX Runtime decode step reads contiguous caches only")


class OrtDecodeStep:
    """`net.decode_step(x, cache)` of one transformer, on ONNX Runtime: the same contract
    (x (B, 1, C) at position `cache.length`, marked real; the hidden state (B, C) out; the
    cache advances by one), CPU float32 only."""

    def __init__(self, graph: bytes, cfg: TransformerConfig, weights_hash: str,
                 config: OrtConfig | None = None) -> None:  # fmt: skip
        self.cfg, self.weights_hash = cfg, weights_hash
        self.config = config or OrtConfig()
        self.session = _session(graph, self.config)
        self._local = threading.local()  # a binding per thread: the server's worker, tests

    def __call__(self, x: torch.Tensor, cache: KVCache) -> torch.Tensor:
        p = cache.length
        if p >= cache.real_until or cache.bias is None:
            raise ValueError(f"decode_step at position {p}: mark it real first (KVCache.mark_real)")
        n, b, heads, _, dh = cache.k.shape
        if x.shape != (b, 1, heads * dh) or n != self.cfg.n_layers:
            raise ValueError(f"x {tuple(x.shape)} does not fit a cache of {tuple(cache.k.shape)}")
        if x.device.type != "cpu" or x.dtype != torch.float32:
            raise ValueError("the ONNX Runtime decode step runs on CPU float32 tensors")
        bound = getattr(self._local, "bound", None)
        if bound is None or not bound.fits(cache):  # a new cache: checked and bound once
            _check_cache(cache)
            # the graph multiplies the positions from here on by zero weights: make them
            # finite (KVCache.empty leaves them uninitialized, and 0 * NaN is NaN)
            cache.k[:, :, :, p:].zero_()
            cache.v[:, :, :, p:].zero_()
            bound = self._local.bound = _Bound(self.session, cache)
        bound.x.copy_(x.view(b, heads * dh))
        bound.start.fill_(p)
        self.session.run_with_iobinding(bound.binding)
        cache.k[:, :, :, p : p + 1] = bound.new_k
        cache.v[:, :, :, p : p + 1] = bound.new_v
        cache.length = p + 1
        return bound.hidden.clone()
