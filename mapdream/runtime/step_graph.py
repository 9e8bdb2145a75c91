"""`Transformer.decode_step` as an ONNX graph, built from the loaded weights.

One generated token per row: x (B, C) at position `start`, its keys and values attending to
the cache's real keys before `start` and to themselves. Returns the final hidden state
(B, C) and the token's keys and values of every layer, (L, B, H, 1, Dh) each, which the
caller writes into its cache: the graph reads the cache in place and never writes it.

Built with `onnx.helper` rather than traced by `torch.onnx.export`: the traced step was 156
nodes after ORT's own fusions, this one is 90 (LayerNorm with the residual add, GELU with
its bias: ORT's contrib ops) and 0.84-0.95x its time, and it builds in about 50 ms where
the trace took hundreds, so that an RFT update or a hot swap rebuilds it at little cost
(docs/runtime.md, "The decode step alone").
"""

from __future__ import annotations

import numpy as np
import onnx
import torch
import xxhash
from onnx import TensorProto, helper, numpy_helper

from mapdream.model.transformer import Transformer

GRAPH_VERSION = "4"  # 3: the decode step alone, hidden state out; 4: q scaled by a Mul
_NEG = -1e30  # a masked score: exp() of it is 0, and no finite score turns it into -inf
_MS = "com.microsoft"


def weights_hash(net: Transformer) -> str:
    """A hash of what the graph computes with: the net's tensors, their names and shapes,
    and the graph version."""
    h = xxhash.xxh3_128()
    h.update(GRAPH_VERSION.encode())
    for name, t in sorted(net.state_dict().items()):
        t = t.detach().to("cpu", torch.float32).contiguous()
        h.update(f"{name}:{tuple(t.shape)}".encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()


class _Builder:
    def __init__(self) -> None:
        self.nodes: list[onnx.NodeProto] = []
        self.inits: list[onnx.TensorProto] = []

    def const(self, name: str, value: torch.Tensor | np.ndarray) -> str:
        if isinstance(value, torch.Tensor):
            value = value.detach().to("cpu", torch.float32).numpy()
        # np.array, not np.ascontiguousarray: that makes a 0-d array 1-d
        self.inits.append(numpy_helper.from_array(np.array(value, order="C"), name))
        return name

    def op(self, op: str, inputs: list[str], outputs: list[str], **attrs) -> str:
        domain = attrs.pop("domain", None)
        self.nodes.append(helper.make_node(op, inputs, outputs, domain=domain, **attrs))
        return outputs[0]


def build_step_graph(net: Transformer) -> bytes:
    """The serialized decode-step model of `net` (eval mode: no dropout).

    Inputs: x (B, C) float, start () int64 (the token's position), cache_mask (B, T) bool
    (real keys), cache_k{i} / cache_v{i} (B, H, T, Dh) float per layer. Positions at or
    after `start` are not read as keys whatever the mask says, but are multiplied by zero
    weights: they must hold finite numbers. Outputs: hidden (B, C), new_k / new_v
    (L, B, H, 1, Dh).
    """
    cfg = net.cfg
    c, heads = cfg.d_model, cfg.n_heads
    dh = c // heads
    g = _Builder()
    g.const("pos", net.pos[0])
    g.const("zero", np.array(0.0, np.float32))
    g.const("scale", np.array(dh**-0.5, np.float32))
    g.const("neg", np.array(_NEG, np.float32))
    g.const("qkv_shape", np.array([0, 3, heads, 1, dh], np.int64))  # S = 1: no transpose
    g.const("bc_shape", np.array([0, c], np.int64))
    g.const("mask_shape", np.array([0, 1, 1, -1], np.int64))
    for i in range(3):
        g.const(f"i{i}", np.array(i, np.int64))
    g.const("one", np.array(1, np.int64))
    g.const("axis0", np.array([0], np.int64))
    g.const("first", np.array([0], np.int64))
    g.const("last", np.array([-1], np.int64))
    g.const("end", np.array([np.iinfo(np.int64).max], np.int64))
    g.const("axis3", np.array([3], np.int64))

    x = g.op("Add", ["x", g.op("Gather", ["pos", "start"], ["pe"])], ["x0"])
    # the keys before `start` that are real; later positions are this token and beyond
    t = g.op("Gather", [g.op("Shape", ["cache_mask"], ["mask_dims"]), "one"], ["t"])
    before = g.op("Less", [g.op("Range", ["i0", t, "one"], ["positions"]), "start"], ["before"])
    visible = g.op("And", ["cache_mask", before], ["visible"])
    bias = g.op("Where", [visible, "zero", "neg"], ["bias2"])
    bias = g.op("Reshape", [bias, "mask_shape"], ["bias"])  # (B, 1, 1, T)

    ln = net.blocks[0].ln1
    h = g.op(
        "LayerNormalization",
        [x, g.const("ln1_w0", ln.weight), g.const("ln1_b0", ln.bias)],
        ["h0"],
        axis=-1,
        epsilon=ln.eps,
    )
    new_k, new_v = [], []
    for i, block in enumerate(net.blocks):
        attn, mlp = block.attn, block.mlp
        qkv = g.op(
            "Gemm",
            [h, g.const(f"w_qkv{i}", attn.qkv.weight.T), g.const(f"b_qkv{i}", attn.qkv.bias)],
            [f"qkv{i}"],
        )
        qkv = g.op("Reshape", [qkv, "qkv_shape"], [f"qkv5_{i}"])  # (B, 3, H, 1, Dh)
        q, k, v = (g.op("Gather", [qkv, f"i{j}"], [f"{n}{i}"], axis=1) for j, n in enumerate("qkv"))
        # scores over the cache and over the token itself, one softmax over both; q is
        # scaled by a Mul: FusedMatMul's own alpha took MLAS's slow path (2x at batch 8)
        q = g.op("Mul", [q, "scale"], [f"q_scaled{i}"])
        past = g.op("FusedMatMul", [q, f"cache_k{i}"], [f"past{i}"], domain=_MS, transB=1)
        past = g.op("Add", [past, bias], [f"past_masked{i}"])
        own = g.op("FusedMatMul", [q, k], [f"own{i}"], domain=_MS, transB=1)
        scores = g.op("Concat", [past, own], [f"scores{i}"], axis=-1)
        p = g.op("Softmax", [scores], [f"p{i}"], axis=-1)
        p_past = g.op("Slice", [p, "first", "last", "axis3"], [f"p_past{i}"])
        p_own = g.op("Slice", [p, "last", "end", "axis3"], [f"p_own{i}"])
        y = g.op(
            "Add",
            [
                g.op("MatMul", [p_past, f"cache_v{i}"], [f"y_past{i}"]),
                g.op("Mul", [p_own, v], [f"y_own{i}"]),
            ],
            [f"y{i}"],
        )
        y = g.op("Reshape", [y, "bc_shape"], [f"y_bc{i}"])  # (B, H, 1, Dh) is (B, C)
        o = g.op("MatMul", [y, g.const(f"w_proj{i}", attn.proj.weight.T)], [f"o{i}"])
        # x + o + bias, and its LayerNorm, in one node (outputs 0 and 3)
        h2 = g.op(
            "SkipLayerNormalization",
            [o, x, g.const(f"ln2_w{i}", block.ln2.weight), g.const(f"ln2_b{i}", block.ln2.bias),
             g.const(f"b_proj{i}", attn.proj.bias)],
            [f"h2_{i}", "", "", f"x_attn{i}"],
            domain=_MS,
            epsilon=block.ln2.eps,
        )  # fmt: skip
        x = f"x_attn{i}"
        f = g.op("MatMul", [h2, g.const(f"w_fc{i}", mlp[0].weight.T)], [f"fc{i}"])
        f = g.op("FastGelu", [f, g.const(f"b_fc{i}", mlp[0].bias)], [f"gelu{i}"], domain=_MS)
        m = g.op("MatMul", [f, g.const(f"w_out{i}", mlp[2].weight.T)], [f"mlp{i}"])
        ln = net.blocks[i + 1].ln1 if i + 1 < len(net.blocks) else net.ln_f
        name = "hidden" if ln is net.ln_f else f"h{i + 1}"
        outputs = [name, "", "", f"x_mlp{i}"]
        g.op(
            "SkipLayerNormalization",
            [m, x, g.const(f"ln_w{i + 1}", ln.weight), g.const(f"ln_b{i + 1}", ln.bias),
             g.const(f"b_out{i}", mlp[2].bias)],
            outputs,
            domain=_MS,
            epsilon=ln.eps,
        )  # fmt: skip
        h, x = name, f"x_mlp{i}"
        new_k.append(g.op("Unsqueeze", [k, "axis0"], [f"k_out{i}"]))
        new_v.append(g.op("Unsqueeze", [v, "axis0"], [f"v_out{i}"]))
    g.op("Concat", new_k, ["new_k"], axis=0)
    g.op("Concat", new_v, ["new_v"], axis=0)

    n = cfg.n_layers
    inputs = [
        helper.make_tensor_value_info("x", TensorProto.FLOAT, ["B", c]),
        helper.make_tensor_value_info("start", TensorProto.INT64, []),
        helper.make_tensor_value_info("cache_mask", TensorProto.BOOL, ["B", "T"]),
    ]
    inputs += [
        helper.make_tensor_value_info(f"cache_{kind}{i}", TensorProto.FLOAT, ["B", heads, "T", dh])
        for kind in "kv"
        for i in range(n)
    ]
    outputs = [helper.make_tensor_value_info("hidden", TensorProto.FLOAT, ["B", c])]
    outputs += [
        helper.make_tensor_value_info(name, TensorProto.FLOAT, [n, "B", heads, 1, dh])
        for name in ("new_k", "new_v")
    ]
    graph = helper.make_graph(g.nodes, "decode_step", inputs, outputs, g.inits)
    model = helper.make_model(
        graph, opset_imports=[helper.make_opsetid("", 17), helper.make_opsetid(_MS, 1)]
    )
    onnx.checker.check_model(model)
    return model.SerializeToString()
