"""A second execution path for the compact model's generated tokens (issue 42).

A generated token's eager decode step is bound by operator dispatch (dozens of small ATen
calls), so this package builds the loaded weights' single-token decode step as an ONNX
graph (`step_graph`) and runs it on ONNX Runtime (`ort_step`) inside the one token loop,
`mapdream.model.decoding.generate`; the prefix forwards stay on torch, where ONNX Runtime
was no faster. `select_runtime(model, "ort")` switches a model's steps onto it
(docs/runtime.md); importing this package needs no ONNX Runtime, asking for "ort" does (the
`runtime` extra).
"""

from mapdream.runtime.select import (
    CHOICES,
    DEFAULT_RUNTIME,
    RFT_DEFAULT_RUNTIME,
    RUNTIMES,
    RuntimeUnavailableError,
    check_runtime,
    resolve_runtime,
    runtime_name,
    runtime_of,
    select_runtime,
)

__all__ = [
    "CHOICES",
    "DEFAULT_RUNTIME",
    "RFT_DEFAULT_RUNTIME",
    "RUNTIMES",
    "RuntimeUnavailableError",
    "check_runtime",
    "resolve_runtime",
    "runtime_name",
    "runtime_of",
    "select_runtime",
]
