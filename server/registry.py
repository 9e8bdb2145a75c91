"""The model registry: the live model, the previous one, verified loading and hot swap.

`load` reads a checkpoint directory with `mapdream.backbones.registry.load_model` (the
implementation its config.json's `backbone` names: the compact model or the Janus-Pro +
NVILA one; every file's sha256 checked
against the manifest, the config validated, links and non-finite weights refused), runs
one warm-up step through the pipeline (its outputs must be finite), and only then makes it
live in one assignment under a lock; the model it replaces becomes
`previous`. A refused checkpoint changes nothing. `rollback` makes `previous` live again and
drops the rolled-back model (one step: there is nothing further to roll back to).

Each loaded model gets a new `generation`. Sessions are pinned to the generation that
started their episode: their cached frame embeddings come from that model's frame encoder,
so mixing models inside an episode would feed the new policy features it never saw. A
session keeps being served by its model as long as the registry still holds it (live or
previous), so a swap fails no request; once its model is gone (a second swap, or a rollback
away from it) the session's next step gets 409 `model_changed` and the client resets.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from mapdream import pipeline
from mapdream.backbones.registry import load_model
from mapdream.model.checkpoint import CheckpointError, CheckpointLimits
from mapdream.model.interfaces import StepModel
from mapdream.pipeline import StepResult
from mapdream.runtime import check_runtime, resolve_runtime, select_runtime
from mapdream_server import errors
from mapdream_server.errors import StepError

log = logging.getLogger(__name__)
StepFn = Callable[..., list[StepResult]]  # the signature of mapdream.pipeline.step
WARMUP_INSTRUCTION = "walk forward and stop"


@dataclass(frozen=True)
class LoadedModel:
    """A verified, warmed-up model and where it came from."""

    model: StepModel
    version: str
    generation: int
    path: str
    config_json: str
    loaded_at_s: float  # wall-clock seconds since the epoch


def warm_up(model: StepModel, step_fn: StepFn = pipeline.step) -> None:
    """One full step on a grey frame (proves the weights run on the device; fills caches).

    Raises:
        CheckpointError: too many actions, or a non-finite output (frame embeddings, map or
            action log-probabilities): finite weights can still overflow.
    """
    state = pipeline.new_session(model, WARMUP_INSTRUCTION)
    size = model.config.frame.frame_size_px
    frame = np.full((size, size, 3), 128, np.uint8)
    (result,) = step_fn(model, [state], [[frame]], return_bev=True)
    if len(result.actions) > model.config.chunk_actions:
        raise CheckpointError(f"warm-up produced {len(result.actions)} actions")
    outputs = {
        "frame embeddings": [state.current, *state.history],
        "map log-probabilities": [result.map_logprobs],
        "action log-probabilities": [result.action_logprobs],
    }
    for what, arrays in outputs.items():
        if not all(_finite(a) for a in arrays):
            raise CheckpointError(f"the warm-up step's {what} are not finite (NaN or infinite)")


def _finite(array: torch.Tensor | np.ndarray | tuple | None) -> bool:
    if array is None:
        return True
    if isinstance(array, tuple):  # a backbone's frame entry holds several tensors
        return all(_finite(a) for a in array)
    if isinstance(array, torch.Tensor):
        return bool(array.isfinite().all())
    return bool(np.isfinite(array).all())


class ModelRegistry:
    """Holds the live and previous models; swaps them atomically.

    Args:
        device: torch device the models are loaded to.
        step_fn: the pipeline step used for the warm-up (tests wrap it).
        limits: the largest checkpoint it loads (default: `CheckpointLimits()`).
        runtime: where each loaded model's steps decode (`mapdream.runtime.select_runtime`):
            "torch", "ort" or "auto" (ort where it applies, decided per model); the models on
            ort share one `OrtRuntime`, whose weights check gives a swapped-in checkpoint
            graphs of its own weights (found again by their hash after a rollback).
    """

    def __init__(
        self,
        device: str = "cpu",
        step_fn: StepFn = pipeline.step,
        limits: CheckpointLimits | None = None,
        runtime: str = "torch",
    ) -> None:
        check_runtime(runtime)
        self.device = device
        self._step_fn = step_fn
        self.limits = limits or CheckpointLimits()
        self.runtime = runtime
        self._ort = None  # the OrtRuntime of "ort", made on the first load
        self._lock = threading.Lock()  # guards live/previous/generation
        self._load_lock = threading.Lock()  # one load at a time
        self._live: LoadedModel | None = None
        self._previous: LoadedModel | None = None
        self._generation = 0
        self.listeners: list[Callable[[ModelRegistry], None]] = []  # called after a change

    @property
    def live(self) -> LoadedModel | None:
        """The model new episodes start on (None until the first load)."""
        return self._live

    @property
    def previous(self) -> LoadedModel | None:
        """The model a rollback returns to."""
        return self._previous

    def get(self, generation: int) -> LoadedModel | None:
        """The held model of that generation (live or previous), or None."""
        with self._lock:
            for m in (self._live, self._previous):
                if m is not None and m.generation == generation:
                    return m
        return None

    def load(self, path: str | os.PathLike, expected_version: str = "") -> LoadedModel:
        """Verify, warm up and make live the checkpoint at `path`.

        Raises:
            StepError: 409 `load_in_progress`; 422 `bad_checkpoint` (missing, corrupt, wrong
                config, warm-up failed) or `version_mismatch`. The live model is unchanged.
        """
        if not self._load_lock.acquire(blocking=False):
            raise StepError(409, errors.LOAD_IN_PROGRESS, "another checkpoint is being loaded")
        try:
            candidate = self._verify(Path(path), expected_version)
            with self._lock:
                self._generation += 1
                loaded = LoadedModel(
                    candidate,
                    candidate.version,
                    self._generation,
                    str(path),
                    candidate.config.to_json(),
                    time.time(),
                )
                self._previous, self._live = self._live, loaded
        finally:
            self._load_lock.release()
        log.info(
            "model %s (generation %d) is live, from %s", loaded.version, loaded.generation, path
        )
        self._notify()
        return loaded

    def _verify(self, path: Path, expected_version: str) -> StepModel:
        try:
            model = load_model(path, map_location=self.device, limits=self.limits)
        except CheckpointError as err:
            raise StepError(422, errors.BAD_CHECKPOINT, f"refused: {err}") from None
        except Exception as err:  # a foreign file may break any loader: refuse, never 500
            log.warning("checkpoint %s does not load", path, exc_info=True)
            raise StepError(
                422, errors.BAD_CHECKPOINT, f"refused: checkpoint {path} does not load: {err}"
            ) from None
        if expected_version and model.version != expected_version:
            raise StepError(
                422,
                errors.VERSION_MISMATCH,
                f"refused: checkpoint {path} is version {model.version!r}, "
                f"the announcement expected {expected_version!r}",
            )
        try:
            self._select_runtime(model)
        except ValueError as err:  # e.g. a Janus-backbone checkpoint under runtime 'ort'
            raise StepError(422, errors.BAD_CHECKPOINT, f"refused: {err}") from None
        try:
            warm_up(model, self._step_fn)  # with "ort": builds the decoders of its weights
        except CheckpointError as err:
            raise StepError(422, errors.BAD_CHECKPOINT, f"refused: {err}") from None
        except Exception as err:  # any failure of a foreign checkpoint is a refusal
            log.exception("warm-up of %s failed", path)
            raise StepError(
                422, errors.BAD_CHECKPOINT, f"refused: the warm-up step failed: {err}"
            ) from None
        return model

    def _select_runtime(self, model: StepModel) -> None:
        name = resolve_runtime(model, self.runtime)
        if name == "ort" and self._ort is None:
            from mapdream.runtime.modules import OrtRuntime

            self._ort = OrtRuntime()
        select_runtime(model, name, runtime=self._ort)
        log.info("model %s decodes on runtime %s (asked: %s)", model.version, name, self.runtime)

    def rollback(self) -> LoadedModel:
        """Make the previous model live again; the rolled-back one is dropped.

        Raises:
            StepError: 409 `no_previous_model`.
        """
        with self._lock:
            if self._previous is None:
                raise StepError(409, errors.NO_PREVIOUS_MODEL, "there is no previous model")
            dropped, restored = self._live, self._previous
            self._live, self._previous = restored, None
        log.info("rolled back from %s to %s", dropped.version if dropped else "-", restored.version)
        self._notify()
        return restored

    def _notify(self) -> None:
        for listener in self.listeners:
            listener(self)
