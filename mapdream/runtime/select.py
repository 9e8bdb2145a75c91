"""Which execution path a model's decode loops take: the switch `pipeline.step` reads.

`select_runtime(model, "ort")` attaches an `OrtRuntime` to the model object (`model.runtime`),
and from then on every caller's `pipeline.step` (server, evaluator, RFT's rollouts, benches)
runs each generated map token and action token through its decode step on ONNX Runtime,
inside the one eager loop; `"torch"` removes it. The choice
lives on the model, not in each caller, so there is one step function.

Only the compact model (`mapdream.model`) on the CPU has a graph: `"ort"` for a
Janus-backbone model (its transformers modules keep eager torch) or a CUDA one is refused
with a ValueError, and `"auto"` falls back to `"torch"` there and where the runtime extra is
not installed. This module imports no ONNX Runtime: a missing `runtime` extra is said as
`RuntimeUnavailableError` when `ort` is asked.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from mapdream.runtime.modules import OrtRuntime

RUNTIMES = ("torch", "ort")  # eager torch; ONNX Runtime (mapdream.runtime.modules)
# what the --runtime flags take: "auto" is "ort" wherever it applies (the compact model on
# the CPU, the runtime extra installed) and "torch" elsewhere
CHOICES = ("auto", *RUNTIMES)
DEFAULT_RUNTIME = "auto"  # the flags' default: docs/runtime.md, "The default, and why"
# RFT's rollouts stay eager by default: whether they gain, with both decode-step graphs built
# again after every update, was not measured (docs/runtime.md, "The default, and why")
RFT_DEFAULT_RUNTIME = "torch"


class RuntimeUnavailableError(ImportError):
    """`ort` was asked but its packages (the `runtime` extra) are not installed."""


def check_runtime(name: str) -> None:
    """Raise unless runtime `name` is known and its packages import.

    Raises:
        ValueError: an unknown name (the valid ones are listed).
        RuntimeUnavailableError: `ort` without the `runtime` extra.
    """
    if name not in CHOICES:
        raise ValueError(f"unknown runtime {name!r}; expected one of {', '.join(CHOICES)}")
    if name == "ort":
        try:
            import mapdream.runtime.modules  # noqa: F401  (onnxruntime, onnx, xxhash)
        except ImportError as err:
            raise RuntimeUnavailableError(
                "runtime 'ort' needs the 'runtime' extra (pip install 'mapdream[runtime]'): "
                + str(err)
            ) from None


def resolve_runtime(model: Any, name: str) -> str:
    """The runtime `name` stands for with `model`: "auto" is "ort" for the compact model on
    the CPU when the runtime extra imports, else "torch"; "torch" and "ort" as they are.

    Why: ONNX Runtime runs only the generated tokens' decode steps (at one thread), where
    the eager step is dispatch-bound, and torch keeps the prefixes at its own threads.
    Measured side by side on an idle 2-core machine, the whole step was faster than eager
    torch's at batch 1, 8 and 16, at one and at two torch threads, with the same tokens
    (docs/runtime.md, "The default, and why").

    Raises:
        ValueError: an unknown name.
    """
    if name != "auto":
        check_runtime(name)
        return name
    from mapdream.backbones.registry import is_compact

    if not is_compact(model) or next(model.parameters()).device.type != "cpu":
        return "torch"
    try:
        check_runtime("ort")
    except RuntimeUnavailableError:
        return "torch"
    return "ort"


def select_runtime(
    model: Any,
    name: str,
    runtime: OrtRuntime | None = None,
) -> None:
    """Make `pipeline.step` decode `model` on runtime `name` ("torch", "ort" or "auto":
    `resolve_runtime`).

    Args:
        runtime: with "ort", the `OrtRuntime` to use (a server shares one across the models
            it swaps in, so that weights seen before reuse their graphs); None: a new one.
    Raises:
        ValueError: an unknown name, a model that is not the compact one, or a model that
            is not on the CPU (the ORT step reads CPU tensors; CUDA keeps eager torch).
        RuntimeUnavailableError: "ort" without the `runtime` extra.
    """
    name = resolve_runtime(model, name)
    if name == "torch":
        _set(model, None)
        return
    from mapdream.backbones.registry import is_compact

    if not is_compact(model):
        backbone = getattr(model.config, "backbone", "?")
        raise ValueError(
            f"runtime 'ort' covers the compact model only; this is a {backbone!r} backbone "
            "model, which runs on eager torch: use runtime 'torch'"
        )
    device = next(model.parameters()).device
    if device.type != "cpu":
        raise ValueError(f"runtime 'ort' runs on the CPU; this model is on {device}: use 'torch'")
    if runtime is None:
        from mapdream.runtime.modules import OrtRuntime

        runtime = OrtRuntime()
    _set(model, runtime)


def runtime_of(model: Any) -> OrtRuntime | None:
    """The ONNX Runtime the step decodes `model` on, or None for eager torch."""
    return getattr(model, "runtime", None)


def runtime_name(model: Any) -> str:
    """The name, `ort` or `torch`, of what `select_runtime` last chose for `model`."""
    return "torch" if runtime_of(model) is None else "ort"


def _set(model: Any, runtime: OrtRuntime | None) -> None:
    # a plain attribute (nn.Module keeps non-tensor objects in __dict__): not saved with
    # the weights, and `copy.deepcopy(model)` gets a runtime of its own (OrtRuntime.__deepcopy__)
    model.runtime = runtime
