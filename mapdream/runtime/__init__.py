"""A second execution path for the compact model's decode loops (issue 42).

The eager decode step is bound by operator dispatch (thousands of tiny ATen calls a step),
so this package exports the loaded weights' prefix forward and single-token decode step to
ONNX and runs the same token loop as `mapdream.model.decoding.generate` on ONNX Runtime.
`select_runtime(model, "ort")` switches a model's steps onto it (docs/runtime.md); importing
this package needs no ONNX Runtime, asking for "ort" does (the `runtime` extra).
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
