"""A module's weights version: what the step's caches are keyed by.

Every in-place change of a tensor bumps its version counter (an optimizer step, a
`load_state_dict`, a hot swap's copy), and the counters only grow, so their sum over a
module's parameters and buffers changes whenever its weights do. The instruction's prompt
cache, the ONNX Runtime graphs and the Janus frame-token cache are all keyed by it.
"""

from __future__ import annotations

from torch import nn


def weights_version(*modules: nn.Module) -> int:
    """The sum of the version counters of every parameter and buffer of `modules`.

    Walks `_modules` itself instead of `parameters()`: the same tensors (a tied one counted
    once per owner, which keeps the sum growing with it), without the generators and the
    memo set, about 5x faster; the step computes it several times per call.
    """
    total = 0
    stack: list[nn.Module | None] = list(modules)
    while stack:
        module = stack.pop()
        if module is None:  # a registered None submodule
            continue
        for tensor in (*module._parameters.values(), *module._buffers.values()):
            if tensor is not None:
                total += tensor._version
        stack.extend(module._modules.values())
    return total
