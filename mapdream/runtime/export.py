"""Export a Transformer's prefix forward and decode step to ONNX, from its loaded weights.

Both graphs take the KV cache as explicit inputs, one (B, H, T_max, Dh) array per layer and
kind, with its key mask (B, T_max) and the position of their first token; they return only
the new keys and values, which the caller writes into its cache (a slice assignment, far
cheaper than a graph that copies the whole cache back out). Unwritten cache positions are
masked; the tokens of the call itself attend to each other through a causal self part, so
the graphs never read the cache at positions they are writing.

The graphs are keyed by a hash of the weights they hold (a hot swap or an RFT update gets
new ones) and may be kept in a cache folder as plain .onnx files: weights as initializers,
no pickle.
"""

from __future__ import annotations

import dataclasses
import io
import warnings
from dataclasses import dataclass
from pathlib import Path

import torch
import xxhash
from torch import nn

from mapdream.model.transformer import Transformer

# bump when the graphs' layout or math changes: cached files of an older layout are not reused
GRAPH_VERSION = "2"  # 2: the prefix graph's last layer computes the last position only
# masked scores: exp() gives 0, and a fully masked row stays finite (no inf - inf)
_NEG = torch.finfo(torch.float32).min


@dataclass(frozen=True)
class DecoderGraphs:
    """Serialized ONNX models of one decoder, and the hash of the weights they hold."""

    prefix: bytes  # (x, x_mask, start, cache_mask, k*, v*) -> (logits, new k*, new v*)
    step: bytes  # (tokens, start, cache_mask, k*, v*) -> (logits, new k*, new v*)
    weights_hash: str
    n_layers: int
    n_heads: int
    head_dim: int
    vocab: int
    max_len: int  # positions the graphs have embeddings for
    exported: int = 0  # 1 when these were exported now, 0 when found in a cache


def weights_hash(net: Transformer, table: nn.Embedding) -> str:
    """A hash of everything the graphs compute with: the transformer's and the tied
    embedding's tensors, their names and shapes, and the graph layout version."""
    h = xxhash.xxh3_128()
    h.update(GRAPH_VERSION.encode())
    for prefix, module in (("net.", net), ("table.", table)):
        for name, t in sorted(module.state_dict().items()):
            t = t.detach().to("cpu", torch.float32).contiguous()
            h.update(f"{prefix}{name}:{tuple(t.shape)}".encode())
            h.update(t.numpy().tobytes())
    return h.hexdigest()


class DecoderGraph(nn.Module):
    """The math of `Transformer.forward` with a cache, written for export.

    `tokens=True`: the decode step (one token id per row in, embedded here by the tied
    table); otherwise a chunk of embeddings (B, T, C) with its key mask. Either way the
    output is the last position's logits over the table's rows (the tied head).
    """

    def __init__(self, net: Transformer, table: nn.Embedding, tokens: bool) -> None:
        super().__init__()
        self.net, self.table, self.tokens = net, table, tokens
        self.n_heads = net.cfg.n_heads
        self.n_layers = net.cfg.n_layers

    def forward(self, first: torch.Tensor, *rest: torch.Tensor) -> tuple[torch.Tensor, ...]:
        if self.tokens:
            x = self.table(first)[:, None]  # (B, 1, C)
            x_mask = None
            start, cache_mask, *cache = rest
        else:
            x = first
            x_mask, start, cache_mask, *cache = rest
        cache_k, cache_v = cache[: self.n_layers], cache[self.n_layers :]
        b, t, c = x.shape
        dh = c // self.n_heads
        positions = start + torch.arange(t, dtype=torch.int64)
        x = x + self.net.pos[0].index_select(0, positions)
        cache_visible = cache_mask[:, None, None, :]  # (B, 1, 1, T_max)
        if x_mask is not None:  # query i sees the chunk's real keys at positions <= i
            causal = torch.ones(t, t, dtype=torch.bool).tril()
            self_visible = causal[None, None] & x_mask[:, None, None, :]
        new_k, new_v = [], []
        for layer, block in enumerate(self.net.blocks):
            h = block.ln1(x)
            qkv = block.attn.qkv(h).view(b, t, 3, self.n_heads, dh).permute(2, 0, 3, 1, 4)
            q, k, v = qkv[0] * dh**-0.5, qkv[1], qkv[2]  # (B, H, T, Dh)
            tq = t
            if layer == self.n_layers - 1 and x_mask is not None:
                # only the last position's output is read (the logits); the others are
                # wanted as keys and values alone, so the last layer stops early for them
                q, x, tq = q[:, :, -1:], x[:, -1:], 1
                self_visible = self_visible[:, :, -1:]
            past = (q @ cache_k[layer].transpose(-1, -2)).masked_fill(~cache_visible, _NEG)
            own = q @ k.transpose(-1, -2)  # (B, H, Tq, T)
            if x_mask is not None:
                own = own.masked_fill(~self_visible, _NEG)
            p = torch.softmax(torch.cat([past, own], dim=-1), dim=-1)
            t_max = past.shape[-1]
            y = p[..., :t_max] @ cache_v[layer] + p[..., t_max:] @ v
            x = x + block.attn.proj(y.transpose(1, 2).reshape(b, tq, c))
            x = x + block.mlp(block.ln2(x))
            new_k.append(k)
            new_v.append(v)
        last = self.net.ln_f(x[:, -1])  # (B, C)
        return (last @ self.table.weight.T, *new_k, *new_v)


def _names(n_layers: int) -> tuple[list[str], list[str], list[str]]:
    ks = [f"k{i}" for i in range(n_layers)]
    vs = [f"v{i}" for i in range(n_layers)]
    return ks + vs, [f"cache_{n}" for n in ks + vs], [f"new_{n}" for n in ks + vs]


def _export(graph: DecoderGraph, tokens: bool) -> bytes:
    cfg = graph.net.cfg
    dh = cfg.d_model // cfg.n_heads
    b, t, t_max = 2, 1 if tokens else 3, 8
    cache = [torch.zeros(b, cfg.n_heads, t_max, dh) for _ in range(2 * cfg.n_layers)]
    _, cache_names, new_names = _names(cfg.n_layers)
    start = torch.tensor(0, dtype=torch.int64)
    cache_mask = torch.zeros(b, t_max, dtype=torch.bool)
    if tokens:
        args = (torch.zeros(b, dtype=torch.int64), start, cache_mask, *cache)
        inputs = ["tokens", "start", "cache_mask", *cache_names]
        dynamic = {"tokens": {0: "batch"}}
    else:
        x_mask = torch.ones(b, t, dtype=torch.bool)
        args = (torch.zeros(b, t, cfg.d_model), x_mask, start, cache_mask, *cache)
        inputs = ["x", "x_mask", "start", "cache_mask", *cache_names]
        dynamic = {"x": {0: "batch", 1: "chunk"}, "x_mask": {0: "batch", 1: "chunk"}}
    dynamic["cache_mask"] = {0: "batch", 1: "t_max"}
    dynamic.update({n: {0: "batch", 2: "t_max"} for n in cache_names})
    dynamic.update({n: {0: "batch", 2: "chunk"} for n in new_names})
    dynamic["logits"] = {0: "batch"}
    buf = io.BytesIO()
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        torch.onnx.export(
            graph,
            args,
            buf,
            input_names=inputs,
            output_names=["logits", *new_names],
            dynamic_axes=dynamic,
            opset_version=17,
            dynamo=False,  # the TorchScript exporter: fast, and exact for this static graph
        )
    return buf.getvalue()


def export_decoder(
    net: Transformer,
    table: nn.Embedding,
    cache_dir: str | Path | None = None,
    known: dict[str, DecoderGraphs] | None = None,
) -> DecoderGraphs:
    """The prefix and decode-step graphs of `net` with the tied embedding `table`.

    `known`: graphs already built, by weights hash (returned as they are on a match).
    `cache_dir`: keep them there under the weights' hash and reuse them when the same
    weights come again (a file that is not a valid ONNX model is rebuilt).
    """
    cfg = net.cfg
    if cfg.d_model % cfg.n_heads:
        raise ValueError(f"d_model {cfg.d_model} is not a multiple of n_heads {cfg.n_heads}")
    if table.weight.shape[1] != cfg.d_model:
        raise ValueError(f"table width {table.weight.shape[1]} != d_model {cfg.d_model}")
    key = weights_hash(net, table)
    if known is not None and key in known:
        return dataclasses.replace(known[key], exported=0)
    meta = dict(
        weights_hash=key,
        n_layers=cfg.n_layers,
        n_heads=cfg.n_heads,
        head_dim=cfg.d_model // cfg.n_heads,
        vocab=table.weight.shape[0],
        max_len=cfg.max_len,
    )
    folder = None if cache_dir is None else Path(cache_dir) / key
    if folder is not None:
        cached = _read_cached(folder)
        if cached is not None:
            return DecoderGraphs(*cached, **meta)
    was_training = net.training
    net.eval()
    try:
        prefix = _export(DecoderGraph(net, table, tokens=False), tokens=False)
        step = _export(DecoderGraph(net, table, tokens=True), tokens=True)
    finally:
        net.train(was_training)
    if folder is not None:
        folder.mkdir(parents=True, exist_ok=True)
        for name, data in (("prefix.onnx", prefix), ("step.onnx", step)):
            tmp = folder / f".{name}.tmp"
            tmp.write_bytes(data)
            tmp.replace(folder / name)  # atomic: a reader never sees half a file
    return DecoderGraphs(prefix, step, **meta, exported=1)


def _read_cached(folder: Path) -> tuple[bytes, bytes] | None:
    """The two graphs from `folder` if both are there and parse as ONNX models."""
    import onnx

    try:
        data = tuple((folder / n).read_bytes() for n in ("prefix.onnx", "step.onnx"))
        for d in data:
            onnx.checker.check_model(onnx.load_from_string(d))
    except Exception:  # missing, truncated or foreign: OSError, protobuf's DecodeError, ...
        return None
    return data[0], data[1]
